"""What a side panel of the viewer is: a class built once with the viewer (its GUI goes into a
folder of its own), then told about the viewer's life. Every method but __init__ is optional.

Why a protocol rather than code in the viewer: the viewer's render loop, its --follow reloads
and its shutdown reach every panel the same way, so a panel is one module and one entry in
viz.panels.PANELS, and the viewer never learns what a panel draws."""

from __future__ import annotations

from typing import Optional


class Panel:
    title = ""  # the folder's label; also how tests find a panel (Viewer.panel(title))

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
