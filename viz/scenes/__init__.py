"""The viewer's 3D scene, one class per kind of env, all viz.scenes.base.Scene parts:

    MujocoBodies  MuJoCo envs with recorded qpos/qvel: posed bodies, grid, centring, the ghost
    Box2DFrames   Box2D envs: the replayed frame of each step as an image
    NoScene       anything else: no 3D scene, a note

scene_class is the one place that picks the kind; make_scene builds the scene for a viewer.
Adding a kind: one module here and one test in scene_class."""

from __future__ import annotations

from viz.box2d_frames import is_box2d
from viz.scenes.base import Scene, place_camera_and_latent
from viz.scenes.box2d import Box2DFrames
from viz.scenes.mujoco import MujocoBodies
from viz.scenes.none import NoScene


def scene_class(env, has_qpos: bool) -> type[Scene]:
    """The kind of scene for `env` (a made env of the model); `has_qpos`: the trajectories
    recorded MuJoCo's qpos/qvel (a saved rollout may not have)."""
    mj_model = getattr(env.unwrapped, "model", None)
    if has_qpos and mj_model is not None and type(mj_model).__module__.startswith("mujoco"):
        return MujocoBodies
    if is_box2d(env):
        return Box2DFrames
    return NoScene


def make_scene(viewer, center_agent: bool) -> Scene:
    """The scene of viewer.model's env for viewer.traj, built into viewer.server."""
    env = viewer.model.make_env()
    try:
        return scene_class(env, viewer.traj.qpos is not None)(viewer, env, center_agent)
    finally:
        env.close()


__all__ = ["Box2DFrames", "NoScene", "Scene", "make_scene", "place_camera_and_latent", "scene_class"]
