"""The scene of a Box2D env: the frame of each step, rendered by replaying the episode
(viz.box2d_frames.FrameReplayer, on a thread), as an upright image."""

from __future__ import annotations

from typing import Optional

import numpy as np

from viz.box2d_frames import FrameReplayer
from viz.scenes.base import Scene

IMAGE_WIDTH = 6.0  # scene units; the height follows the first frame's aspect ratio


class Box2DFrames(Scene):
    kind = "frames"

    def __init__(self, viewer, env, center_agent: bool) -> None:
        super().__init__(viewer, env, center_agent)
        self.frames = self._replayer()
        self._image_w, self._image_h = IMAGE_WIDTH, 4.0
        placeholder = np.full((40, 60, 3), 235, dtype=np.uint8)
        # viser draws an image in its local xy plane with the top row towards local -y, seen from
        # local -z: -90 deg about x stands it upright (top up, +z) facing a camera at -y.
        c = np.cos(np.pi / 4)
        self.image = viewer.server.scene.add_image(
            "/frame", placeholder, render_width=self._image_w, render_height=self._image_h, wxyz=(c, -c, 0.0, 0.0),
            position=(0.0, 0.0, self._image_h / 2), format="jpeg", cast_shadow=False, receive_shadow=False)
        self.image_key: Optional[tuple[int, int]] = None  # (episode, frame) on screen
        self._image_size_set = False
        self.bounds = (np.array([-self._image_w / 2, 0.0, 0.0]), np.array([self._image_w / 2, 0.0, self._image_h]))

    def _replayer(self) -> FrameReplayer:
        v = self.viewer
        return FrameReplayer(v.model.make_env, [ep.seed for ep in v.episodes], [ep.actions for ep in v.episodes],
                             [ep.states_raw for ep in v.episodes], on_ready=lambda e: v.redraw())

    def render(self, episode, frame, prediction) -> None:
        if self.image_key == (episode, frame):
            return
        img = self.frames.frame(episode, frame)  # None until replayed: on_ready redraws
        if img is None:
            return
        self.image_key = (episode, frame)
        self.image.image = img
        if not self._image_size_set:
            self._image_size_set = True
            h, w = img.shape[:2]
            self._image_h = self._image_w * h / w
            self.image.render_height = self._image_h
            self.image.position = (0.0, 0.0, self._image_h / 2)

    def reload(self) -> None:
        self.frames.stop()
        self.frames = self._replayer()
        self.image_key = None

    def stop(self) -> None:
        self.frames.stop()
