"""Evaluate a checkpoint with its saved observation statistics frozen (CleanRL's evaluate builds
fresh statistics, so the policy sees differently scaled inputs and the returns it reports are
wrong). Deterministic (the mean action) by default."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import tyro

from kippo import checkpoint as ckpt_mod
from kippo.agent.policy import FrozenPolicy
from kippo.config import check_device, check_seed
from kippo.errors import ConfigError


# the first episode's env seed of every evaluation a user sees by default: kippo eval, the zoo's
# index, kippo inspect's rollouts and robustness audit, kippo view; one agent, one noise-free return
EVAL_SEED = 12345


@dataclass
class EvalConfig:
    """Evaluate a trained checkpoint (file or run directory)."""

    checkpoint: tyro.conf.Positional[str]
    """checkpoint file or run directory"""
    episodes: int = 10
    seed: int = EVAL_SEED
    """seed of the first evaluation episode (episode i uses seed + i)"""
    stochastic: bool = False
    """sample actions instead of taking the mean"""
    device: str = "cpu"
    allow_env_module: tuple[str, ...] = ()
    """Python modules the checkpoint's env id may import (`mod:Env-v0` imports `mod`, i.e. runs
    its code; refused unless named here)"""


def evaluate(checkpoint: str, episodes: int = 10, seed: int = EVAL_SEED, stochastic: bool = False,
             device: str = "cpu", ckpt: Optional[dict] = None, allow_env_module=()) -> np.ndarray:
    """Raw episodic returns of `episodes` episodes (episode i: a fresh env reset with seed + i)."""
    if episodes < 1:
        raise ConfigError(f"--episodes {episodes}: evaluate at least one episode")
    check_seed(seed)
    check_device(device)
    ckpt = ckpt if ckpt is not None else ckpt_mod.load(checkpoint, allow_env_module=allow_env_module)
    policy = FrozenPolicy(ckpt, "torch", device, seed=seed)
    returns = []
    for i in range(episodes):
        # a fresh env per episode: a reused Box2D world keeps state that reset(seed) does not clear
        # (its contact and broad-phase caches), so BipedalWalker's third episode of one env differs
        # from the same seed's episode alone; this way episode i depends on seed + i only
        env = ckpt_mod.make_env(ckpt, checkpoint)
        obs, _ = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(policy.clip(policy(obs, deterministic=not stochastic)))
            total += float(r)
            done = term or trunc
        env.close()
        returns.append(total)
    return np.asarray(returns)
