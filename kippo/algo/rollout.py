"""Rollout storage for S trials x T steps, GAE, and the H-step prediction windows with masks.

Layout is [S, T, ...] (trial first). CleanRL's convention holds: `dones[:, t]` is the done flag
of the step *before* t (obs[:, t] is then the first observation of a new episode); `ended[:, t]`
is the done flag of transition t itself, used for the windows.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch


class RolloutStorage:
    def __init__(self, num: int, steps: int, obs_dim: int, act_dim: int):
        S, T = num, steps
        self.obs = np.zeros((S, T, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((S, T, obs_dim), dtype=np.float32)  # real next obs of transition t
        self.actions = np.zeros((S, T, act_dim), dtype=np.float32)  # policy samples (for the PPO ratio)
        self.applied = np.zeros((S, T, act_dim), dtype=np.float32)  # clipped: what the env executed
        self.logprobs = np.zeros((S, T), dtype=np.float32)
        self.rewards = np.zeros((S, T), dtype=np.float32)
        self.dones = np.zeros((S, T), dtype=np.float32)
        self.ended = np.zeros((S, T), dtype=np.float32)
        self.values = np.zeros((S, T), dtype=np.float32)


def compute_gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, next_value: np.ndarray,
                next_done: np.ndarray, gamma: float, gae_lambda: float) -> tuple[np.ndarray, np.ndarray]:
    """CleanRL's GAE, vectorised over trials. rewards/values/dones [S, T]; next_* [S].
    Returns (advantages, returns) [S, T] float32."""
    S, T = rewards.shape
    adv = np.zeros((S, T), dtype=np.float32)
    lastgaelam = np.zeros(S, dtype=np.float32)
    for t in reversed(range(T)):
        if t == T - 1:
            nextnonterminal = 1.0 - next_done.astype(np.float32)
            nextvalues = next_value
        else:
            nextnonterminal = 1.0 - dones[:, t + 1]
            nextvalues = values[:, t + 1]
        delta = rewards[:, t] + gamma * nextvalues * nextnonterminal - values[:, t]
        lastgaelam = delta + gamma * gae_lambda * nextnonterminal * lastgaelam
        adv[:, t] = lastgaelam
    return adv, adv + values


@dataclass
class HorizonWindows:
    """The representation's H-step windows, one per step t (build_windows): what its losses read."""
    states: torch.Tensor  # [S, N, H+1, d] x_t, x_{t+1}, ..., x_{t+H}
    acts: torch.Tensor  # [S, N, H, A] u_t .. u_{t+H-1}
    mask: torch.Tensor  # [S, N, H] 1 where x_{t+h} is a target (in x_t's episode, inside the rollout)

    def rows(self, mb: torch.Tensor, ar: Optional[torch.Tensor] = None) -> "HorizonWindows":
        """Rows mb [S, M] of each trial (trial s's rows mb[s]): [S, M, ...]."""
        ar = torch.arange(mb.shape[0], device=mb.device)[:, None] if ar is None else ar  # [S, 1]
        return HorizonWindows(self.states[ar, mb], self.acts[ar, mb], self.mask[ar, mb])

    def copy_(self, other: "HorizonWindows") -> None:
        for name in ("states", "acts", "mask"):
            getattr(self, name).copy_(getattr(other, name))


def build_windows(obs: torch.Tensor, next_obs: torch.Tensor, actions: torch.Tensor, ended: torch.Tensor,
                  horizon: int, keep_terminal: bool = True) -> HorizonWindows:
    """Forward windows of H+1 consecutive states and H actions starting at each step t.

    obs, next_obs [S, T, d]; actions [S, T, A]; ended [S, T] (1 where transition t ended an episode).
    Returns states [S, T, H+1, d] (x_t, x_{t+1}, ..., x_{t+H}), acts [S, T, H, A] (u_t..u_{t+H-1})
    and mask [S, T, H] where mask[..., h-1] = m_h = 1 iff x_{t+h} is in x_t's episode and inside
    this rollout: transitions t..t+h-1 exist and none of t..t+h-2 ended an episode. Targets past
    an episode end or past the rollout's edge are zero-filled and masked, never used.

    keep_terminal=False (--terminal-target masked) is Algorithm 1 line 14's mask instead, the
    cumulative product of 1 - d over transitions t..t+h-1: a target reached by the transition
    that ended the episode (x_{t+h} the terminal state) is masked too.
    """
    S, T, d = obs.shape
    H = horizon
    pad = lambda x, value=0.0: torch.cat([x, x.new_full((S, H, *x.shape[2:]), value)], dim=1)
    # unfold(1, H, 1) gives [S, T+1, ..., H] windows; keep the first T and move H before features
    nxt = pad(next_obs).unfold(1, H, 1)[:, :T].movedim(-1, 2)  # [S, T, H, d]: next_obs[t+j]
    acts = pad(actions).unfold(1, H, 1)[:, :T].movedim(-1, 2)  # [S, T, H, A]: actions[t+j]
    states = torch.cat([obs.unsqueeze(2), nxt], dim=2)  # [S, T, H+1, d]
    exists = pad(torch.ones_like(ended)).unfold(1, H, 1)[:, :T]  # [S, T, H]: t+j < T
    cont = pad(1.0 - ended).unfold(1, H, 1)[:, :T]  # [S, T, H]: 1 - ended[t+j]
    if keep_terminal:  # alive[h-1] = prod_{j < h-1} (1 - ended[t+j])
        alive = torch.cat([torch.ones_like(cont[..., :1]), torch.cumprod(cont, -1)[..., :-1]], -1)
    else:  # alive[h-1] = prod_{j <= h-1} (1 - ended[t+j])
        alive = torch.cumprod(cont, -1)
    mask = exists * alive
    return HorizonWindows(states, acts, mask)
