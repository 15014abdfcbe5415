"""An experiment's batches over N jobs (`--jobs N`), whichever backend runs them.

Every batch's seeds are split into N contiguous groups ([1, 2, 3, 4] on 2 jobs: [1, 2] and
[3, 4]); job j trains group j of every batch (its shares), in the experiment's order, batched as
one process would. Each seed still has its own run directory, and batched trials equal separate
runs, so the numbers do not depend on N (to float rounding) and a re-run with another N continues
the same runs. Splitting the seeds, rather than handing whole batches to jobs, keeps the jobs
equally long when one method is slower than another (KIPPO's update costs several PPO updates).

A backend (experiments.local: processes here; experiments.ray_cluster: Ray tasks) runs the shares
and hands each finished one to `JobPlan.done`, which puts a batch together once all its shares are
in, and each failure to `JobPlan.fail`; `JobPlan.results` then raises JobsFailed listing every one.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Optional

from kippo.config import TrainConfig
from kippo.experiments.runner import BatchResult, batch_state, planned_iterations
from kippo.run.procs import split


class JobsFailed(RuntimeError):
    """One or more jobs of `--jobs N` failed. `failures`: (job, batch label, seeds, error text) for
    every job that failed; the other jobs were stopped as Ctrl-C stops them. `traces`: each failed
    job's traceback ("" for a job that died)."""

    def __init__(self, failures: list[tuple[int, str, list[int], str]], traces: list[str]):
        self.failures, self.traces = failures, traces
        n = len(failures)
        lines = [f"{n} job{'s' if n > 1 else ''} failed:"]
        lines += [f"  job {j} ({label}, seeds {seeds}): {err}" for j, label, seeds, err in failures]
        lines.append("kept: every run that finished, and the checkpoints of the runs the other jobs were in "
                     "(each at its last completed iteration); fix the cause, then run the same command "
                     "again to continue (finished runs are skipped, the others resume)")
        super().__init__("\n".join(lines))


@dataclass
class Share:
    """One batch on one job's seeds: what a job trains of that batch."""
    batch: int  # its index in the plan
    job: int
    cfg: TrainConfig  # the batch's config on the job's seeds, trained in one process (workers=1)
    base_dir: str
    label: str


class JobPlan:
    """The batches (cfg, base_dir, label) split into the shares of `jobs` jobs (`work[j]`: job j's,
    in the batches' order), and what has come back of them. `rep` (the Reporter) hears of each
    batch as it completes."""

    def __init__(self, rep, batches: list[tuple[TrainConfig, str, str]], jobs: int, cores: Optional[int] = None):
        for cfg, base_dir, _ in batches:  # a conflicting saved run fails here, before any job starts
            batch_state(cfg, base_dir)
        self.rep, self.batches = rep, batches
        self.n_jobs = min(jobs, max(len(cfg.trial_seeds) for cfg, _, _ in batches))
        cores_per_job = 1 if cores is None else cores // self.n_jobs  # None: one CPU per job (a Ray task)
        self.work: list[list[Share]] = [[] for _ in range(self.n_jobs)]
        self.expected: list[int] = []  # batch -> its number of shares
        for idx, (cfg, base_dir, label) in enumerate(batches):
            groups = split(list(cfg.trial_seeds), self.n_jobs)  # contiguous, as `kippo train --workers` splits
            self.expected.append(len(groups))
            for j, group in enumerate(groups):
                # one process per job already: its share trains batched in it (no worker processes of its
                # own), and with the spare core only where the job has a second core to itself
                spare = "off" if cfg.spare_core == "auto" and cores_per_job < 2 else cfg.spare_core
                share_cfg = dataclasses.replace(cfg, seeds=group, seed=group[0], workers=1, spare_core=spare)
                self.work[j].append(Share(idx, j, share_cfg, base_dir, label))
        self.n_iter = [planned_iterations(cfg) for cfg, _, _ in batches]
        self.parts: dict[int, list[BatchResult]] = {i: [] for i in range(len(batches))}
        self.finished: list[Optional[BatchResult]] = [None] * len(batches)
        self.started: dict[int, float] = {}
        self.failures: list[tuple[int, str, list[int], str]] = []
        self.traces: list[str] = []

    def start(self, share: Share) -> None:
        """A share began: its batch's clock starts with its first share."""
        self.started.setdefault(share.batch, time.time())

    def done(self, share: Share, part: BatchResult) -> None:
        """A share finished; its batch's BatchResult once every share is in (seeds in its order)."""
        idx = share.batch
        self.parts[idx].append(part)
        if len(self.parts[idx]) < self.expected[idx]:
            return
        cfg, _, label = self.batches[idx]
        runs = {r.seed: r for p in self.parts[idx] for r in p.runs}
        self.finished[idx] = BatchResult(env_id=cfg.env_id, label=label, cfg=cfg, runs=[runs[s] for s in cfg.trial_seeds])
        self.rep.batch_done(self.finished[idx], time.time() - self.started.get(idx, time.time()))

    def fail(self, job: int, share: Optional[Share], err: str, trace: str = "") -> None:
        """Job `job` failed in `share` (None: before its first one)."""
        if share is None:
            self.failures.append((job, "before its first batch", [], err))
        else:
            self.failures.append((job, share.label, share.cfg.trial_seeds, err))
        self.traces.append(trace)

    def results(self, interrupted: bool) -> list[BatchResult]:
        """Every batch's result in the batches' order, as the sequential loop returns them; raises
        JobsFailed when a job failed, else KeyboardInterrupt when the run was interrupted."""
        if self.failures:
            raise JobsFailed(self.failures, self.traces)
        if interrupted or any(r is None for r in self.finished):
            raise KeyboardInterrupt
        return self.finished
