"""Training: `train(cfg)` prepares and checks the run directories (kippo.training.resume), locks
them (kippo.run.locking: one writer per run directory; forked workers inherit the lock), then
trains the seeds batched in this process (kippo.training.loop.train_group) or splits them over
worker processes (kippo.training.workers, one per core by default)."""

from __future__ import annotations

import dataclasses
import difflib
from typing import Optional

from kippo.config import TrainConfig, check_device
from kippo.envs import check_env_id
from kippo.errors import ConfigError
from kippo.training.workers import train_on_workers
from kippo.run import locking, tracking
from kippo.run.procs import cores
from kippo.run.results import TrialResult
from kippo.training import spare_core
from kippo.training.loop import Callback, train_group
from kippo.training.resume import check_run_dirs, prepare


def train(cfg: Optional[TrainConfig] = None, callback: Optional[Callback] = None, **options) -> list[TrialResult]:
    """Train and return one TrialResult per seed (its run_dir, checkpoint, final EWMA, CTE, SPS,
    wall time and metrics rows). `cfg` is the CLI's TrainConfig; `options` are its fields by name
    (`train(env_id="Hopper-v4", seeds=[1, 2])`), on their own or over `cfg`. `callback(iteration,
    rows)` runs after each iteration with one metrics row per seed (a notebook can plot from it;
    raising KeyboardInterrupt there stops like Ctrl-C).

    Each run directory is locked for the whole training (kippo.run.locking: one writer per run
    directory; forked workers inherit the lock), and what is in it is checked under the lock."""
    cfg, run_dirs, resume = prepare(_config(cfg, options))
    check_env_id(cfg.env_id).close()  # a clear error for unknown ids / discrete actions, before work
    check_device(cfg.device)
    workers = n_workers(cfg)
    cfg = dataclasses.replace(cfg, spare_core=spare_core.resolve(cfg, workers))  # auto -> on / off
    tracking.check(cfg.track)  # --track: wandb installed, and a key or offline mode (no login prompt mid-run)
    with locking.hold(run_dirs, "run directory"):
        ckpts = check_run_dirs(cfg, run_dirs, resume)
        if workers > 1:
            return train_on_workers(cfg, run_dirs, resume, workers, callback)
        return train_group(cfg, run_dirs, ckpts, callback)


def _config(cfg: Optional[TrainConfig], options: dict) -> TrainConfig:
    """cfg with `options` set, or TrainConfig(**options); an unknown name is a ConfigError."""
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    unknown = [k for k in options if k not in names]
    if unknown:
        hints = [f"{k!r} (did you mean {difflib.get_close_matches(k, names, 1)[0]!r}?)"
                 if difflib.get_close_matches(k, names, 1) else repr(k) for k in unknown]
        raise ConfigError(f"kippo.train: no option {', '.join(hints)}; the options are TrainConfig's fields "
                          "(`kippo train --help` lists them, with - for _)")
    return dataclasses.replace(cfg or TrainConfig(), **options)


def n_workers(cfg: TrainConfig) -> int:
    """--workers, or one process per core (at most one per seed)."""
    if cfg.workers is not None:
        return min(cfg.workers, len(cfg.trial_seeds))
    return max(1, min(len(cfg.trial_seeds), cores()))
