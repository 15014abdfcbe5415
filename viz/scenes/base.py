"""What the viewer's 3D scene is: a viz.parts.Part of one kind (MuJoCo bodies, Box2D frames, or
none), picked once by viz.scenes.scene_class. Besides drawing each frame, a scene tells the rest
of the viewer what it holds: the agent's box (where the camera looks and the latent view
stands), names for the observation dimensions, and whether it draws the predicted-state ghost."""

from __future__ import annotations

import numpy as np

from viz.parts import Part


class Scene(Part):
    kind = ""  # "mujoco", "frames" or "none"
    no_ghost = "this env is not a MuJoCo scene"  # why no ghost is drawn, when scene.ghost is None
    # the nodes a scene may hold, None where it holds none (the viewer's shortcuts and the tests read them)
    robot = ghost = scene_root = frames = image = image_key = center_body = skip = None

    def __init__(self, viewer, env, center_agent: bool) -> None:
        """`env`: a (closed) env of the model, for what the scene reads off it; `center_agent`:
        keep a locomotion agent centred (the scene moves under the camera)."""
        super().__init__(viewer)
        self.dim_names = [f"obs[{i}]" for i in range(viewer.model.obs_dim)]
        self.bounds = (np.array([0.0, -0.5, 0.0]), np.array([1.0, 0.5, 1.0]))  # the agent's box [lo, hi]


def place_camera_and_latent(server, lo: np.ndarray, hi: np.ndarray, with_latent: bool) -> tuple[tuple, float]:
    """Initial camera for the agent's box [lo, hi] (scene coordinates) with the latent view
    left of it, the pair in the part of the page the control panel leaves free (viser's
    vertical field of view is 75 degrees). Returns the latent view's (centre, half-size)."""
    side = max(float(np.max(hi - lo)), 0.3)
    cz = float(0.5 * (lo[2] + hi[2]))
    hs = 0.45 * min(max(float(hi[2] - lo[2]), 0.3), side)  # as tall as the agent (a Box2D frame: its height)
    lat = (float(lo[0]) - 0.1 * side - 1.2 * hs, 0.0, cz)
    x0 = lat[0] - hs if with_latent else float(lo[0])
    z0, z1 = min(float(lo[2]), cz - hs), max(float(hi[2]), cz + hs)
    width, height = float(hi[0]) - x0, z1 - z0
    d = max(1.05 * width, 1.3 * height, 1.0)
    look = np.array([0.5 * (x0 + float(hi[0])) + 0.3 * d, 0.0, 0.5 * (z0 + z1)])
    server.initial_camera.look_at = tuple(look)
    server.initial_camera.position = tuple(look + np.array([0.0, -d, 0.2 * d]))
    server.initial_camera.up = (0.0, 0.0, 1.0)
    return lat, hs
