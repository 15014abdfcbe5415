"""A small linear system x' = A x + B u with a Box action space, registered with gymnasium as
`kippo/LinearSystem-v0`. Its exact dynamics are known, so tests and demos can check that a
learned latent model (or a DMDc fit, or an LQR design) finds what is really there."""

from __future__ import annotations

from typing import Optional

import gymnasium as gym
import numpy as np

DEFAULT_A = [[0.98, 0.10, 0.00], [-0.10, 0.98, 0.00], [0.00, 0.00, 0.95]]
DEFAULT_B = [[0.0], [0.10], [0.05]]


class LinearSystemEnv(gym.Env):
    """x_{t+1} = A x_t + B u_t; reward -(|x|^2 + 0.1 |u|^2); x_0 ~ U(-1, 1); no termination
    (TimeLimit truncates). Observation = state (fully observed)."""

    metadata = {"render_modes": []}

    def __init__(self, A=None, B=None, dt: float = 0.05, action_bound: float = 1.0, init_scale: float = 1.0):
        self.A = np.asarray(DEFAULT_A if A is None else A, dtype=np.float64)
        self.B = np.asarray(DEFAULT_B if B is None else B, dtype=np.float64)
        n, m = self.B.shape
        if self.A.shape != (n, n):
            raise ValueError(f"A must be {n}x{n} to match B ({n}x{m}); got {self.A.shape}")
        self.dt = float(dt)
        self.init_scale = float(init_scale)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float64)
        self.action_space = gym.spaces.Box(-action_bound, action_bound, (m,), np.float32)
        self.x = np.zeros(n)

    def reset(self, *, seed: Optional[int] = None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-self.init_scale, self.init_scale, size=self.A.shape[0])
        return self.x.copy(), {}

    def step(self, action):
        u = np.asarray(action, dtype=np.float64).reshape(-1)
        reward = -float(self.x @ self.x + 0.1 * u @ u)
        self.x = self.A @ self.x + self.B @ u
        return self.x.copy(), reward, False, False, {}

    # exact snapshot for resume (see kippo.envs)
    def get_state(self) -> dict:
        return {"x": self.x.tolist()}

    def set_state(self, state: dict) -> None:
        self.x = np.asarray(state["x"], dtype=np.float64)


def register() -> None:
    if "kippo/LinearSystem-v0" not in gym.registry:
        gym.register("kippo/LinearSystem-v0", entry_point="kippo.envs.linear:LinearSystemEnv",
                     max_episode_steps=200)
