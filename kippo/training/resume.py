"""Before a training touches anything: the resolved config, its run directories and (on resume)
the checkpoints to continue, each checked so that bad input gets one clear error before any work,
and nothing already saved is lost (a fresh run never writes over an earlier run's files).

`prepare` runs before the run directories are locked (nothing is written); `check_run_dirs` runs
under their locks and re-reads what another process may have written since."""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Optional

from kippo import checkpoint as ckpt_mod
from kippo.config import TRACKING, TrainConfig, saved_fields
from kippo.errors import ConfigError


def check_run_dirs(cfg: TrainConfig, run_dirs: list[str], resume: Optional[list[str]]) -> Optional[list[dict]]:
    """Under the run directories' locks: a fresh run refuses a directory holding a checkpoint or
    the metrics of an earlier run (appending would mix two runs); a resumed one re-reads its
    checkpoints (another process may have written them since `_prepare`). Temp files a killed
    writer left are removed. Returns the checkpoints to resume from."""
    for d in run_dirs:
        ckpt_mod.remove_orphan_temps(d)
    if resume:
        return [ckpt_mod.load(p, allow_env_module=cfg.allow_env_module) for p in resume]
    for d in run_dirs:
        if os.path.exists(ckpt_mod.checkpoint_path(d)):
            raise ConfigError(f"{d!r} already holds a checkpoint; continue it with --resume {d} "
                              "or choose another --run-dir")
        stale = [n for n in ("metrics.csv", "episodes.csv") if _has_rows(os.path.join(d, n))]
        if stale:
            raise ConfigError(f"{d!r} holds {' and '.join(stale)} of a run that stopped before its first checkpoint; "
                              f"delete them (or the directory) to start afresh there, or choose another --run-dir")
    return None


def _has_rows(path: str) -> bool:
    """Whether a CSV file holds more than its header line."""
    try:
        with open(path, "rb") as f:
            return len([ln for ln in f.read(1 << 16).splitlines() if ln.strip()]) > 1
    except FileNotFoundError:
        return False


def _default_run_dir(cfg: TrainConfig, seed: int) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return os.path.join(cfg.runs_root, f"{cfg.env_id.replace('/', '_')}__{cfg.algo}__s{seed}__{stamp}")


_NOT_CONFIG = ("seed", "seeds", "run_dir", "resume", "workers", "spare_core", "allow_env_module")


def _export_refused(d: str) -> ConfigError:
    return ConfigError(f"--resume {d}: an exported checkpoint (no optimiser or RNG state) cannot be resumed; "
                       "resume the run directory it was exported from, or train anew with its options")


def _resume_target(d: str, cfg: TrainConfig) -> tuple[str, str]:
    """kippo.checkpoint.resume_target, except that a loose export is named as what it is."""
    try:
        return ckpt_mod.resume_target(d)
    except ConfigError:
        if os.path.isfile(d) and ckpt_mod.is_export(ckpt_mod.load(d, allow_env_module=cfg.allow_env_module)):
            raise _export_refused(d) from None
        raise


def prepare(cfg: TrainConfig) -> tuple[TrainConfig, list[str], Optional[list[str]]]:
    """The resolved config, the run directories and (on resume) the checkpoint paths, before any
    work (nothing is written here)."""
    if not cfg.resume:
        new = cfg.resolve()
        seeds = new.trial_seeds
        if new.run_dir is not None:
            run_dirs = [new.run_dir] if len(seeds) == 1 else [f"{new.run_dir.rstrip('/')}/s{s}" for s in seeds]
        else:
            run_dirs = [_default_run_dir(new, s) for s in seeds]
        for d in run_dirs:
            if os.path.exists(d) and not os.path.isdir(d):
                raise ConfigError(f"--run-dir {d!r} is a file, not a directory; choose another --run-dir")
            if os.path.exists(ckpt_mod.checkpoint_path(d)):
                raise ConfigError(f"{d!r} already holds a checkpoint; continue it with --resume {d} "
                                  "or choose another --run-dir")
        return new, run_dirs, None
    targets = [_resume_target(d, cfg) for d in cfg.resume]
    run_dirs, paths = [t[0] for t in targets], [t[1] for t in targets]
    ckpts = [ckpt_mod.load(p, allow_env_module=cfg.allow_env_module) for p in paths]
    saved = [c["config"] for c in ckpts]
    for d, ck in zip(cfg.resume, ckpts):
        if ckpt_mod.is_export(ck):
            raise _export_refused(d)
    base = {k: v for k, v in saved[0].items() if k not in _NOT_CONFIG}
    for d, sv in zip(cfg.resume[1:], saved[1:]):
        if {k: v for k, v in sv.items() if k not in _NOT_CONFIG} != base:
            raise ConfigError(f"--resume: {d!r} was trained with another config than {cfg.resume[0]!r}; "
                              "resume runs of one batch (same config, different seeds) together")
    if len(set(run_dirs)) != len(run_dirs):
        raise ConfigError(f"--resume {' '.join(cfg.resume)}: the same run directory twice; give each run once")
    seeds = [sv["seed"] for sv in saved]
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--resume: the runs {' '.join(cfg.resume)} have the same seed {seeds}; resume them one "
                          "at a time")
    trained = max(int(c["global_step"]) for c in ckpts)
    if cfg.total_timesteps is not None and cfg.total_timesteps < trained:
        raise ConfigError(f"--total-timesteps {cfg.total_timesteps}: {cfg.resume[0]!r} has already trained {trained} "
                          "steps; give a larger budget to continue, or leave it out (the saved run's)")
    fields = saved_fields({k: v for k, v in saved[0].items() if k != "allow_env_module"})
    new = dataclasses.replace(
        TrainConfig.from_dict(fields), seed=seeds[0], seeds=seeds if len(seeds) > 1 else None,
        total_timesteps=cfg.total_timesteps if cfg.total_timesteps is not None else saved[0]["total_timesteps"],
        device=cfg.device, progress=cfg.progress, torch_threads=cfg.torch_threads, workers=cfg.workers,
        spare_core=cfg.spare_core,
        resume=list(cfg.resume), allow_env_module=tuple(cfg.allow_env_module),
        **{k: getattr(cfg, k) for k in TRACKING}).resolve()  # this command's --track (W&B), not the run's
    return new, run_dirs, paths
