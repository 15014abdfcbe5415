"""Run one batch of seeds (one method on one environment) so that re-running continues:
seeds whose run directory holds a finished checkpoint are skipped, interrupted ones resume from
their checkpoint, the others train (batched, in one process). Also: the TrainConfig overrides
that every experiment command passes through, and the summary statistics over seeds."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import pandas as pd
import tyro

from kippo import checkpoint as ckpt_mod
from kippo.algo.metrics import ewma_readings
from kippo.config import TRACKING, TrainConfig, saved_fields
from kippo.envs import env_module
from kippo.errors import ConfigError
from kippo.run import locking
from kippo.run.locking import clear_directory
from kippo.run.logs import read_metrics
from kippo.training import train

# Standard deviation over seeds: numpy's population std (ddof=0). The thesis does not say which;
# with 4 seeds the sample std (ddof=1) would be 1.155 times larger.
STD_DDOF = 0

# Fields every experiment sets itself (never passed through from the command line).
CONTROLLED = frozenset({"env_id", "algo", "seed", "seeds", "run_dir", "resume", "total_timesteps", "workers",
                        "allow_env_module",
                        "runs_root", "progress"})
# Fields that may differ between a saved run and the plan without making it another run.
_NOT_IDENTITY = frozenset({"seed", "seeds", "run_dir", "resume", "progress", "device", "torch_threads", "workers",
                           "spare_core", "allow_env_module",
                           "track_tensorboard", "checkpoint_every", "runs_root", "total_timesteps", *TRACKING})


class ExperimentError(ConfigError):
    """An experiment's input is invalid (bad option, unknown hyperparameter, empty sweep, ...).
    A ConfigError, so `kippo` prints it as `kippo <command>: error: ...` with exit status 2."""


def train_field_names() -> list[str]:
    return [f.name for f in dataclasses.fields(TrainConfig)]


def check_overrides(overrides: dict, command: str, controlled: frozenset | set = CONTROLLED,
                    hint: Optional[dict] = None) -> dict:
    """Validate TrainConfig overrides: known names, none that the command sets itself."""
    names = set(train_field_names())
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ExperimentError(f"unknown train option(s) {unknown}; "
                              f"`kippo train --help` lists them: {sorted(names - CONTROLLED)}")
    clash = sorted(set(overrides) & set(controlled))
    if clash:
        hint = hint or {}
        why = "; ".join(f"--{k.replace('_', '-')}: {hint.get(k, f'set by kippo {command} itself')}" for k in clash)
        raise ExperimentError(f"{why}")
    return dict(overrides)


def overrides_from_argv(rest: list[str], command: str) -> dict:
    """Parse the arguments a command does not know as `kippo train` options; return the fields
    that differ from TrainConfig's defaults."""
    if not rest:
        return {}
    parsed = tyro.cli(TrainConfig, args=rest, prog=f"kippo {command} (options passed to kippo train)")
    default = TrainConfig()
    return {f.name: getattr(parsed, f.name) for f in dataclasses.fields(TrainConfig)
            if getattr(parsed, f.name) != getattr(default, f.name)}


def with_tracking_group(overrides: dict, command: str, out: str) -> dict:
    """The overrides, with --track: the W&B group of every run is the experiment,
    `<command>-<name of its --out folder>` (one W&B run per seed), unless --wandb-group names one."""
    if not overrides.get("track") or overrides.get("wandb_group"):
        return dict(overrides)
    return {**overrides, "wandb_group": f"{command}-{os.path.basename(os.path.abspath(out))}"}


def make_config(env_id: str, algo: str, seeds, steps: Optional[int], overrides: dict, **fixed) -> TrainConfig:
    """The TrainConfig of one batch (validated now, before any work starts)."""
    kw = dict(overrides)
    kw.update(fixed)
    kw.update(env_id=env_id, algo=algo, seeds=list(seeds), seed=int(list(seeds)[0]), total_timesteps=steps,
              progress=False)
    cfg = TrainConfig(**kw)
    cfg.resolve()  # raises ConfigError on a bad value
    return cfg


def seed_dir(base_dir: str, seed: int) -> str:
    return os.path.join(base_dir, f"s{seed}")


@dataclass
class SeedRun:
    seed: int
    run_dir: str
    final_ewma: float
    cte: float
    wall_s: float
    status: str  # "trained" | "resumed" | "skipped" | "read"
    global_step: int = 0  # the step its numbers were read at
    final_ewma_eq41: float = float("nan")  # thesis Eq. 4.1 as printed (kippo.algo.metrics.ewma_readings)


@dataclass
class BatchResult:
    env_id: str
    label: str
    cfg: TrainConfig
    runs: list[SeedRun] = field(default_factory=list)
    at_step: Optional[int] = None  # curves end here (report-only reads of runs still going)

    @property
    def trained(self) -> bool:
        return any(r.status != "skipped" for r in self.runs)

    @property
    def ewma(self) -> tuple[float, float]:
        return mean_std([r.final_ewma for r in self.runs])

    @property
    def cte(self) -> tuple[float, float]:
        return mean_std([r.cte for r in self.runs])

    @property
    def wall_s(self) -> float:
        return max((r.wall_s for r in self.runs), default=float("nan"))

    def curves(self):
        """Long DataFrame: seed, global_step, ewma_return (from each run's metrics.csv)."""
        frames = []
        for r in self.runs:
            m = read_metrics(r.run_dir)[["global_step", "ewma_return"]].copy()
            if self.at_step is not None:
                m = m[m.global_step <= self.at_step]
            m["seed"] = r.seed
            frames.append(m)
        return pd.concat(frames, ignore_index=True)


def mean_std(values) -> tuple[float, float]:
    """Mean and std over seeds, ignoring seeds without a value (no finished episode, no CTE)."""
    v = np.array([np.nan if x is None else float(x) for x in values], dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=STD_DDOF)) if len(v) > STD_DDOF else float("nan")


def typed_modules(cfg: TrainConfig) -> tuple[str, ...]:
    """The module an experiment's own env id names (`mod:Env-v0`, typed by the user): its runs'
    checkpoints may import it; a module named by a checkpoint alone stays refused."""
    mod = env_module(cfg.env_id)
    return (mod,) if mod else ()


def _planned(cfg: TrainConfig, seed: int, run_dir: str) -> dict:
    return dataclasses.replace(cfg, seed=seed, seeds=None, run_dir=run_dir, resume=None).resolve().to_dict()


def _check_same_run(saved: dict, planned: dict, run_dir: str) -> None:
    saved = saved_fields(saved)
    diff = [k for k in train_field_names() if k not in _NOT_IDENTITY and saved.get(k) != planned[k]]
    if diff:
        what = ", ".join(f"{k}={saved.get(k)!r} (planned {planned[k]!r})" for k in diff)
        raise ExperimentError(f"{run_dir!r} holds a run with other settings: {what}. Re-run with the options "
                              "that made it, or choose another --out directory")


def batch_state(cfg: TrainConfig, base_dir: str) -> dict[int, int]:
    """Iterations completed per seed (0: nothing saved). Raises ExperimentError when a saved run
    does not belong to this plan."""
    out = {}
    for s in cfg.trial_seeds:
        d = seed_dir(base_dir, s)
        planned = _planned(cfg, s, d)
        if not os.path.exists(ckpt_mod.checkpoint_path(d)):
            out[s] = 0
            continue
        ck = ckpt_mod.load(d, allow_env_module=typed_modules(cfg))
        _check_same_run(ck["config"], planned, d)
        if ck["iteration"] > planned["num_iterations"]:
            raise ExperimentError(f"{d!r} has trained {ck['iteration']} iterations, more than the "
                                  f"{planned['num_iterations']} planned (--steps {planned['total_timesteps']}); "
                                  "choose another --out directory")
        out[s] = int(ck["iteration"])
    return out


def planned_iterations(cfg: TrainConfig) -> int:
    return cfg.resolve().num_iterations


def read_batch(cfg: TrainConfig, base_dir: str, label: str = "", at_step: Optional[int] = None) -> BatchResult:
    """The seeds of `cfg` as they are in base_dir (no training), read at `at_step` (default: the
    last iteration each run reached); cfg.total_timesteps becomes the step the runs were read at."""
    for s in cfg.trial_seeds:
        _check_readable(cfg, s, seed_dir(base_dir, s))
    runs = [_read_run(seed_dir(base_dir, s), s, "read", at_step) for s in cfg.trial_seeds]
    steps = min(r.global_step for r in runs)
    return BatchResult(env_id=cfg.env_id, label=label, cfg=dataclasses.replace(cfg, total_timesteps=steps),
                       runs=runs, at_step=at_step)


def run_batch(cfg: TrainConfig, base_dir: str, label: str = "",
              callback: Optional[Callable[[int, list[dict]], None]] = None) -> BatchResult:
    """Train the seeds of `cfg` into base_dir/s<seed>, continuing what a previous call left:
    finished seeds are skipped, seeds with a checkpoint resume from it, the rest train batched.
    A Ctrl-C in training saves the checkpoints and is raised again (KeyboardInterrupt)."""
    # every seed directory is held from the first look into it to the end of its training, so no
    # other process writes, clears or reads half of it meanwhile (the trainer re-enters the lock)
    with locking.hold([seed_dir(base_dir, s) for s in cfg.trial_seeds], "run directory"):
        return _run_batch_held(cfg, base_dir, label, callback, train)


def _run_batch_held(cfg: TrainConfig, base_dir: str, label: str, callback, train) -> BatchResult:
    n_iter = planned_iterations(cfg)
    state = batch_state(cfg, base_dir)
    status = {s: ("skipped" if it == n_iter else "resumed" if it > 0 else "trained") for s, it in state.items()}
    fresh = [s for s, it in state.items() if it == 0]
    jobs: list[TrainConfig] = []
    if fresh:
        for s in fresh:  # a run directory without a checkpoint holds nothing to keep (stale metrics)
            clear_directory(seed_dir(base_dir, s))
        one = len(fresh) == 1
        jobs.append(dataclasses.replace(cfg, seeds=None if one else fresh, seed=fresh[0], resume=None, progress=False,
                                        run_dir=seed_dir(base_dir, fresh[0]) if one else base_dir))
    by_iteration: dict[int, list[int]] = {}
    for s, it in state.items():
        if 0 < it < n_iter:
            by_iteration.setdefault(it, []).append(s)
    resolved_total = cfg.resolve().total_timesteps
    for _, group in sorted(by_iteration.items()):  # one resume per iteration reached
        # workers as the batch's: a job's share (workers=1) resumes in its own process, not on one
        # worker per core beside the other jobs' (which ran --jobs 2 as 4 processes on 2 cores)
        jobs.append(TrainConfig(resume=[seed_dir(base_dir, s) for s in group], total_timesteps=resolved_total,
                                device=cfg.device, torch_threads=cfg.torch_threads, workers=cfg.workers, progress=False,
                                allow_env_module=typed_modules(cfg), **{k: getattr(cfg, k) for k in TRACKING}))
    for job in jobs:
        results = train(job, callback=callback)
        if any(r.interrupted for r in results):
            raise KeyboardInterrupt
    out = BatchResult(env_id=cfg.env_id, label=label, cfg=cfg)
    for s in cfg.trial_seeds:
        out.runs.append(_read_run(seed_dir(base_dir, s), s, status[s]))
    return out


def _check_readable(cfg: TrainConfig, seed: int, run_dir: str) -> None:
    """A report-only read refuses a run that has not started, or that ran other settings than the
    plan (its config.json; a key it lacks predates that option and is not compared), so a table
    never mixes another setting's numbers into a row."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path) or not os.path.exists(os.path.join(run_dir, "metrics.csv")):
        raise ExperimentError(f"{run_dir!r} holds no run yet (no config.json / metrics.csv): run the command "
                              "without --report-only to train it, or leave this seed/setting out")
    with open(path) as f:
        saved = json.load(f)
    planned = _planned(cfg, seed, run_dir)
    _check_same_run(saved, {k: v for k, v in planned.items() if k in saved}, run_dir)


def _read_run(run_dir: str, seed: int, status: str, at_step: Optional[int] = None) -> SeedRun:
    """A run's final numbers: its last metrics row, or the last one at or before `at_step`."""
    m = read_metrics(run_dir)
    if at_step is not None:
        m = m[m.global_step <= at_step]
    if len(m) == 0:
        raise ExperimentError(f"{run_dir!r}: metrics.csv has no rows" + (f" up to step {at_step}" if at_step else ""))
    last = m.iloc[-1]
    return SeedRun(seed=seed, run_dir=run_dir, final_ewma=_f(last["ewma_return"]), cte=_f(last["cte"]),
                   wall_s=_f(last["time_s"]), status=status, global_step=int(last["global_step"]),
                   final_ewma_eq41=_eq41(run_dir, int(last["global_step"])))


def _eq41(run_dir: str, at_step: int) -> float:
    """The final EWMA under Eq. 4.1 as printed, from the episodes up to at_step (NaN without
    episodes.csv: runs written before it existed)."""
    path = os.path.join(run_dir, "episodes.csv")
    if not os.path.exists(path):
        return float("nan")
    ep = pd.read_csv(path)
    return ewma_readings(ep.loc[ep.global_step <= at_step, "episodic_return"])["eq41_as_printed"]


def _f(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def pct_diff(value: float, baseline: float) -> float:
    """Percent difference to the baseline, as Table 4.3: 100 (value - baseline) / |baseline|."""
    if not (math.isfinite(value) and math.isfinite(baseline)) or baseline == 0:
        return float("nan")
    return 100.0 * (value - baseline) / abs(baseline)


def rows_progress(rows: list[dict]) -> tuple[int, float, Optional[float]]:
    """A trainer callback's rows (one per seed) -> global step, steps/s, mean running return."""
    ew = [r["ewma_return"] for r in rows if r["ewma_return"] == r["ewma_return"]]
    return rows[0]["global_step"], rows[0]["sps"], float(np.mean(ew)) if ew else None
