"""What compare / ablate / grid share: the options (environments, seeds, steps, output folder,
TrainConfig overrides), their validation before any work, and the parsing of a command line
whose unknown options are `kippo train` options passed to every run."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import warnings
from dataclasses import dataclass, field
from typing import Annotated, Optional, TypeVar

import tyro

from kippo.config import TrainConfig
from kippo.envs import check_env_id
from kippo.experiments.reporter import Reporter
from kippo.experiments.runner import (CONTROLLED, BatchResult, ExperimentError, check_overrides, overrides_from_argv,
                                      read_batch)
from kippo.run import locking, tracking
from kippo.run.cluster import check_ray_address

PASS_THROUGH = ("Any other `kippo train` option (e.g. --num-steps 64 --hidden-size 32) is passed "
                "to every run.")


@dataclass
class ExperimentOptions:
    env: tuple[str, ...] = ("InvertedPendulum-v4",)
    """environment id(s): one table row / figure panel each"""
    seeds: tuple[int, ...] = (1, 2, 3, 4)
    """the same seeds for every method; each method trains its seeds batched in one process"""
    steps: Optional[int] = None
    """environment steps per run (default: kippo train's 1,000,000)"""
    out: str = "runs/experiment"
    """output directory (tables, figures, and the runs under runs/); re-run to continue"""
    jobs: int = 1
    """processes: every method's seeds are split among them, so N jobs train N groups at once, each
    on its share of the cores (--jobs 1: one job on every core, which `kippo train` fills as it does
    alone: worker processes, or one seed and its spare core); results do not depend on it (with
    --address: N Ray tasks per method, one CPU each)"""
    address: Optional[str] = None
    """address of an existing Ray cluster: run the jobs there as Ray tasks (its nodes need this
    kippo installed and --out on a shared filesystem, at the same path)"""
    progress: bool = True
    """show progress (rich)"""
    report_only: bool = False
    """write the tables (and figures) from the runs as they are now: no training, no lock taken,
    e.g. for runs still going or to land one part of a grid while the next part trains"""
    at_step: Optional[int] = None
    """with --report-only: read every run at the last iteration at or before this step (same step for all)"""
    overrides: Annotated[dict, tyro.conf.Suppress] = field(default_factory=dict)
    """TrainConfig fields for every run (from the command line: any `kippo train` option)"""


def validate_options(opts: ExperimentOptions, command: str, controlled=CONTROLLED, hint=None) -> None:
    """Reject bad input before any work starts (the envs are made once to check them)."""
    if not opts.env:
        raise ExperimentError("give at least one environment (--env)")
    if not opts.seeds:
        raise ExperimentError("give at least one seed (--seeds)")
    if len(set(opts.seeds)) != len(opts.seeds):
        raise ExperimentError(f"--seeds {list(opts.seeds)}: seeds must be distinct")
    if opts.jobs < 1:
        raise ExperimentError(f"--jobs {opts.jobs}: give at least 1 worker process")
    if opts.steps is not None and opts.steps < 1:
        raise ExperimentError(f"--steps {opts.steps}: must be a positive number of steps")
    if opts.at_step is not None and not opts.report_only:
        raise ExperimentError(f"--at-step {opts.at_step} reads runs without training: add --report-only")
    if opts.at_step is not None and opts.at_step < 1:
        raise ExperimentError(f"--at-step {opts.at_step}: must be a positive number of steps")
    check_overrides(opts.overrides, command, controlled, hint)
    tracking.check(bool(opts.overrides.get("track")))
    if opts.address is not None and not opts.report_only:
        check_ray_address(opts.address)  # seconds, not Ray's minutes of retries
    probe_envs(opts.env)


def probe_envs(env_ids) -> None:
    """Make each env once (clear EnvError for unknown ids or discrete actions), quietly."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        for env_id in dict.fromkeys(env_ids):
            check_env_id(env_id).close()


def experiment_lock(opts: ExperimentOptions):
    """One writer per experiment directory: `with experiment_lock(opts):` holds --out for the
    whole command (kippo.run.locking; a second command on it gets a one-line error naming the
    holder). --report-only takes no lock: it only reads the runs (it is meant for runs still
    going) and writes its tables atomically."""
    if opts.report_only:
        return contextlib.nullcontext()
    return locking.hold(opts.out, "experiment directory")


def env_dir(out: str, env_id: str) -> str:
    return os.path.join(out, "runs", env_id.replace("/", "_"))


@dataclass
class PlanEntry:
    """One method/setting on one environment over the seeds: a row of the command's table."""
    env_id: str
    label: str  # its folder under <out>/runs/<env>/ and its name in the progress
    cfg: TrainConfig
    setting: object = None  # what the command's table shows for it


def run_plan(title: str, batches: list[PlanEntry], opts: ExperimentOptions) -> list[tuple[PlanEntry, BatchResult, BatchResult]]:
    """The loop compare / ablate / grid share: train (or continue; with --report-only just read,
    at --at-step) every batch under <out>/runs/<env>/<label>, then pair each with its
    environment's baseline, the env's first batch. Returns (batch, result, baseline result) in
    the plan's order."""
    work = [(b.cfg, os.path.join(env_dir(opts.out, b.env_id), b.label), f"{b.env_id} {b.label}") for b in batches]
    os.makedirs(opts.out, exist_ok=True)
    if opts.report_only:
        results = [read_batch(cfg, base_dir, label, opts.at_step) for cfg, base_dir, label in work]
    else:
        with Reporter(title, len(work), opts.progress) as rep:
            results = rep.run_all(work, opts.jobs, opts.address)
    first: dict[str, BatchResult] = {}
    for b, r in zip(batches, results):
        first.setdefault(b.env_id, r)
    return [(b, r, first[b.env_id]) for b, r in zip(batches, results)]


T = TypeVar("T")


def parse(cls: type[T], argv: list[str], command: str, description: str) -> T:
    """tyro-parse `cls`; the arguments it does not know are parsed as `kippo train` options."""
    opts, rest = tyro.cli(cls, args=argv, prog=f"kippo {command}", description=description,
                          return_unknown_args=True)
    return dataclasses.replace(opts, overrides=overrides_from_argv(rest, command))
