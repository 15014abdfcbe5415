"""The scene of a MuJoCo env: its bodies posed from the recorded (qpos, qvel), a grid, the agent
kept centred (locomotion), and the ghost: the predicted state at step t + k drawn as a
translucent copy when the observation is [qpos[skip:], qvel] (viz.mujoco_scene)."""

from __future__ import annotations

import numpy as np

from viz.mujoco_scene import (MujocoScene, joint_obs_names, normalise_quats, obs_qpos_skip, obs_to_qpos_qvel,
                              root_joint_body, scene_bounds)
from viz.scenes.base import Scene

GHOST_TINT = (192, 38, 211)  # viz.panels.charts.PREDICTED, the predictions' colour everywhere
GHOST_OPACITY = 0.4


class MujocoBodies(Scene):
    kind = "mujoco"
    no_ghost = "the observation is not [qpos[skip:], qvel]"

    def __init__(self, viewer, env, center_agent: bool) -> None:
        super().__init__(viewer, env, center_agent)
        s, mj_model, episodes = viewer.server, env.unwrapped.model, viewer.episodes
        ep0 = episodes[0]
        self.scene_root = s.scene.add_frame("/world", show_axes=False)
        self.robot = MujocoScene(s, mj_model, "/world/robot")
        lo, hi, has_plane = scene_bounds(mj_model, ep0.qpos[0])
        size = float(np.max(hi - lo))
        if not has_plane:
            s.scene.add_grid("/world/grid", width=max(4.0, 4 * size), height=max(4.0, 4 * size),
                             cell_size=0.25, section_size=1.0, position=(0.0, 0.0, float(lo[2])))
        else:
            s.scene.add_grid("/world/grid", width=40.0, height=40.0, cell_size=0.5, section_size=1.0,
                             position=(0.0, 0.0, 0.002), plane_opacity=0.0)
        self.center_body = root_joint_body(mj_model) if center_agent else None
        self.skip = obs_qpos_skip(mj_model, viewer.model.obs_dim, np.concatenate([e.obs_raw for e in episodes]),
                                  np.concatenate([e.qpos for e in episodes]), np.concatenate([e.qvel for e in episodes]))
        if viewer.has_latent and self.skip is not None:
            self.ghost = MujocoScene(s, mj_model, "/world/ghost", opacity=GHOST_OPACITY, tint=GHOST_TINT, static=False)
        if self.center_body is not None:  # the scene is shifted to keep the root body at x = y = 0
            root = self.robot.forward(ep0.qpos[0]).xpos[self.center_body]
            lo, hi = lo - [root[0], root[1], 0.0], hi - [root[0], root[1], 0.0]
        self.bounds = (lo, hi)
        self.dim_names = joint_obs_names(mj_model, viewer.model.obs_dim, self.skip)
        self.center_checkbox = None
        if self.center_body is not None:
            with s.gui.add_folder("View"):
                self.center_checkbox = s.gui.add_checkbox("Centre the agent", initial_value=True,
                                                          hint="keep the agent centred: the scene moves under the camera")
                self.center_checkbox.on_update(lambda _: viewer.redraw())

    def render(self, episode, frame, prediction) -> None:
        ep = self.viewer.episodes[episode]
        self.robot.pose(ep.qpos[frame], ep.qvel[frame])
        if self.center_body is not None and self.center_checkbox.value:
            p = self.robot.data.xpos[self.center_body]
            self.scene_root.position = (-float(p[0]), -float(p[1]), 0.0)
        elif self.center_body is not None:
            self.scene_root.position = (0.0, 0.0, 0.0)
        if self.ghost is None:
            return
        k = self.viewer.prediction.ghost_k(prediction)
        if k is not None:
            root = ep.qpos[min(frame + k, ep.length - 1)]  # the root coordinates the observation omits
            qpos, qvel = obs_to_qpos_qvel(prediction.pred_raw[k], self.skip, root, self.robot.model.nq)
            self.ghost.pose(normalise_quats(self.robot.model, qpos), qvel)
        self.ghost.set_visible(k is not None)
