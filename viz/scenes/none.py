"""The scene of an env that is neither MuJoCo nor Box2D: nothing to draw, a note saying so."""

from __future__ import annotations

from viz.scenes.base import Scene


class NoScene(Scene):
    kind = "none"

    def __init__(self, viewer, env, center_agent: bool) -> None:
        super().__init__(viewer, env, center_agent)
        viewer.server.gui.add_markdown(f"*{viewer.model.env_id} has no 3D scene here (neither MuJoCo nor Box2D): "
                                       "charts only.*")
