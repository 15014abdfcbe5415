"""What the viewer is made of: parts, each built once with the viewer and then told about its life
the same way, so the viewer never learns what a part draws. Two kinds of part: the scene
(viz.scenes: MuJoCo bodies, Box2D frames or none) and the side panels (viz.panels.PANELS, the
prediction panel first). Every method is optional."""

from __future__ import annotations

from typing import Optional


class Part:
    def __init__(self, viewer) -> None:
        self.viewer = viewer

    def start(self) -> None:
        """The server runs and the first frame is drawn: start background work here, not in
        __init__, so it does not compete with the first frame."""

    def render(self, episode: int, frame: int, prediction: Optional[object]) -> None:
        """A frame is drawn (under the viewer's render lock, inside server.atomic()); prediction
        is the viz.data.Prediction from that frame or None."""

    def reload(self) -> None:
        """The viewer now shows another checkpoint of the run (--follow): viewer.model,
        viewer.traj and viewer.episodes are the new ones (called under the render lock)."""

    def stop(self) -> None:
        """The viewer stops: end threads (they are daemons; do not wait long)."""
