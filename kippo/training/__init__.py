"""Training: `train(cfg)` prepares and checks the run directories (kippo.training.resume), locks
them (kippo.run.locking: one writer per run directory; forked workers inherit the lock), then
trains the seeds batched in this process (kippo.training.loop.train_group) or splits them over
worker processes (kippo.executors.train_workers, one per core by default)."""

from __future__ import annotations

from typing import Optional

from kippo.config import TrainConfig, check_device
from kippo.envs import check_env_id
from kippo.executors.train_workers import train_on_workers
from kippo.run import locking, tracking
from kippo.run.procs import cores
from kippo.run.results import TrialResult
from kippo.training.loop import Callback, train_group
from kippo.training.resume import check_run_dirs, prepare


def train(cfg: TrainConfig, callback: Optional[Callback] = None) -> list[TrialResult]:
    """Train and return one TrialResult per seed. `callback(iteration, rows)` runs after each
    iteration with one metrics row per seed (a notebook can plot from it; raising
    KeyboardInterrupt there stops like Ctrl-C).

    Each run directory is locked for the whole training (kippo.run.locking: one writer per run
    directory; forked workers inherit the lock), and what is in it is checked under the lock."""
    cfg, run_dirs, resume = prepare(cfg)
    check_env_id(cfg.env_id).close()  # a clear error for unknown ids / discrete actions, before work
    check_device(cfg.device)
    tracking.check(cfg.track)  # --track: wandb installed, and a key or offline mode (no login prompt mid-run)
    with locking.hold(run_dirs, "run directory"):
        ckpts = check_run_dirs(cfg, run_dirs, resume)
        workers = n_workers(cfg)
        if workers > 1:
            return train_on_workers(train_group, cfg, run_dirs, resume, workers, callback)
        return train_group(cfg, run_dirs, ckpts, callback)


def n_workers(cfg: TrainConfig) -> int:
    """--workers, or one process per core (at most one per seed)."""
    if cfg.workers is not None:
        return min(cfg.workers, len(cfg.trial_seeds))
    return max(1, min(len(cfg.trial_seeds), cores()))
