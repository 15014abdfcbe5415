"""Prediction windows of a rollout and the episode splits every predictor is fitted and scored on.

Windows come from kippo.algo.rollout.build_windows (the trainer's windows): a window starting at t
holds x_t..x_{t+H} and u_t..u_{t+H-1}; step k is masked once the episode has ended, so no window
crosses an episode boundary. Episodes are split in order: the first `train_frac` fit the
baselines, the rest are scored; a predictor that tunes itself splits its training episodes once
more (`split_validation`), so the test episodes are never seen before scoring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from kippo.algo.rollout import build_windows
from koopman_tools.trajectories import Trajectories


@dataclass
class Windows:
    states: np.ndarray  # [N, H+1, d] normalised observations x_t..x_{t+H}
    actions: np.ndarray  # [N, H, A] applied actions u_t..u_{t+H-1}
    mask: np.ndarray  # [N, H]: 1 where x_{t+k} exists in x_t's episode
    episode: np.ndarray  # [N]
    start_step: np.ndarray  # [N]

    def subset(self, rows: np.ndarray) -> "Windows":
        return Windows(self.states[rows], self.actions[rows], self.mask[rows], self.episode[rows], self.start_step[rows])

    def of_episodes(self, episodes: Sequence[int]) -> "Windows":
        return self.subset(np.isin(self.episode, np.asarray(list(episodes), dtype=np.int64)))

    def __len__(self) -> int:
        return len(self.episode)


def make_windows(traj: Trajectories, h_max: int) -> Windows:
    """All H_max-step windows of a rollout (one per step), masked at episode ends, with the
    applied (clipped) actions: the input the env executed, the one the trainer's latent model
    and every baseline are fitted on, and the one every predictor is scored with."""
    if h_max < 1:
        raise ValueError(f"h_max={h_max}: the horizon must be >= 1")
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64)).unsqueeze(0)  # noqa: E731
    w = build_windows(t(traj.obs), t(traj.next_obs), t(traj.actions), t(traj.done.astype(np.float64)), h_max)
    return Windows(w.states[0].numpy(), w.acts[0].numpy(), w.mask[0].numpy(), traj.episode.copy(), traj.step.copy())


def split_episodes(n_episodes: int, train_frac: float = 0.7) -> tuple[list[int], list[int]]:
    """First ceil(train_frac * n) episodes for fitting, the rest for scoring (at least one each
    when n >= 2; with one episode both are that episode, and the report says so)."""
    if n_episodes < 1:
        raise ValueError("no episodes to split")
    if not 0 < train_frac < 1:
        raise ValueError(f"train_frac={train_frac}: must be in (0, 1)")
    if n_episodes == 1:
        return [0], [0]
    n_train = min(max(1, math.ceil(train_frac * n_episodes)), n_episodes - 1)
    return list(range(n_train)), list(range(n_train, n_episodes))


def split_validation(traj: Trajectories, episodes: Sequence[int], val_frac: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Row masks (fit, validation) inside the given training episodes: the last ceil(val_frac * n)
    episodes validate; with one episode, its last val_frac of steps do (the fit keeps the
    transitions before them, so no fitted pair is validated on)."""
    eps = sorted(int(e) for e in episodes)
    rows = traj.rows(eps)
    if len(eps) >= 2:
        n_val = min(max(1, math.ceil(val_frac * len(eps))), len(eps) - 1)
        val = traj.rows(eps[-n_val:])
        return rows & ~val, val
    steps = traj.step[rows]
    cut = int(np.floor((1 - val_frac) * (steps.max() + 1))) if len(steps) else 0
    return rows & (traj.step < cut), rows & (traj.step >= cut)
