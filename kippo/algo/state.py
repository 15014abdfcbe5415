"""TrainState: everything a training of S trials carries from one iteration to the next, named
once. The trainer's steps (kippo.training.loop) are plain functions of it; kippo.checkpoint.snapshot /
restore turn one trial of it into a checkpoint and back.

Every trial is independent: its own env and seed, initial weights, Adam state (Adam is
elementwise, so one optimiser over stacked [S, ...] parameters is S optimisers), minibatch
shuffles, RNG streams, normalisation statistics and episode bookkeeping.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from kippo.algo.metrics import EWMA
from kippo.algo.networks import ActorCritic, KoopmanModel, trial_generators
from kippo.algo.optim import FlatAdam
from kippo.config import TrainConfig
from kippo.envs import TrialEnvs


@dataclass
class TrainState:
    cfg: TrainConfig  # resolved; the batch's config (cfg.trial_seeds == seeds)
    seeds: list[int]
    run_dirs: list[str]
    device: torch.device
    dt: float  # seconds per agent step (for the analysis' continuous-time eigenvalues)
    envs: TrialEnvs
    ac: ActorCritic
    km: Optional[KoopmanModel]  # None for PPO / RPO
    opt_ac: FlatAdam  # its parameters live in its flat buffer (kippo.algo.optim)
    opt_km: Optional[FlatAdam]
    gens: list[torch.Generator]  # per trial: init, then action noise and RPO noise
    np_rngs: list[np.random.Generator]  # per trial: minibatch shuffles
    next_obs: np.ndarray  # [S, obs_dim] normalised observation to act on next
    next_done: np.ndarray  # [S] bool
    ewmas: list[EWMA]
    episodes: list[int]  # finished episodes per trial
    iteration: int = 0  # iterations completed
    elapsed0: list[float] = field(default_factory=list)  # wall seconds before this process (resume)
    t_start: float = field(default_factory=time.time)
    last_cte: list[Optional[float]] = field(default_factory=list)

    @property
    def S(self) -> int:
        return len(self.seeds)

    @property
    def global_step(self) -> int:
        return self.iteration * self.cfg.num_steps

    @property
    def policy_input_dim(self) -> int:
        return self.km.latent_dim if self.km is not None else self.envs.obs_dim

    def elapsed(self, s: int) -> float:
        return self.elapsed0[s] + (time.time() - self.t_start)


def build_state(cfg: TrainConfig, run_dirs: list[str], dt: float) -> TrainState:
    """A fresh state: envs reset with the seeds, networks initialised as CleanRL seeds one run."""
    seeds = cfg.trial_seeds
    S = len(seeds)
    device = torch.device(cfg.device)
    envs = TrialEnvs(cfg.env_id, S, cfg.gamma)
    gens = trial_generators(seeds)
    km = None
    if cfg.uses_koopman:
        km = KoopmanModel(S, envs.obs_dim, envs.act_dim, cfg.latent_dim, cfg.latent_action_dim, cfg.hidden_layers,
                          cfg.hidden_size, gens).to(device)
    ac = ActorCritic(S, cfg.latent_dim if km is not None else envs.obs_dim, envs.act_dim, gens).to(device)
    return TrainState(
        cfg=cfg, seeds=seeds, run_dirs=run_dirs, device=device, dt=dt, envs=envs, ac=ac, km=km,
        opt_ac=FlatAdam(ac, lr=cfg.learning_rate, eps=1e-5),
        opt_km=FlatAdam(km, lr=cfg.koopman_lr, eps=1e-5) if km is not None else None,
        gens=gens, np_rngs=[np.random.default_rng(s) for s in seeds],
        next_obs=envs.reset(seeds), next_done=np.zeros(S, dtype=bool),
        ewmas=[EWMA() for _ in range(S)], episodes=[0] * S, iteration=0,
        elapsed0=[0.0] * S, last_cte=[None] * S)
