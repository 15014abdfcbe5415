"""Progress of an experiment's batches (rich): one bar over the batches, one over the current
batch's iterations (or one per job with --jobs). Runs them sequentially (runner.run_batch), on
worker processes (experiments.local) or as Ray tasks (experiments.ray_cluster): imports flow
runner <- jobs, local, ray_cluster <- reporter."""

from __future__ import annotations

import time
import warnings
from typing import Optional

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from kippo.config import TrainConfig
from kippo.experiments.local import run_parallel
from kippo.experiments.ray_cluster import run_on_ray
from kippo.experiments.runner import BatchResult, batch_state, planned_iterations, rows_progress, run_batch


def progress_info(global_step: int, sps: float, ewma) -> str:
    """The text beside a batch's bar: step, steps/s of the process (all its seeds), running return."""
    return f"step {global_step}  {sps:.0f} SPS" + (f"  EWMA {ewma:.1f}" if ewma is not None else "")


class Reporter:
    """rich progress for a list of batches: one bar over the batches, one over the current
    batch's environment steps (the trainer's own bar is off: rich shows one live display)."""

    def __init__(self, title: str, total: int, enabled: bool = True):
        self.console = Console(stderr=False)
        self.enabled = enabled
        self.title = title
        self.total = total
        self.p = None
        self.job_tasks: dict[int, int] = {}  # --jobs: job -> its progress task

    def __enter__(self):
        if self.enabled:
            self.p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                              TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=self.console)
            self.p.start()
            self.overall = self.p.add_task(self.title, total=self.total, info="")
            self.current = None
        return self

    def __exit__(self, *exc):
        if self.p is not None:
            self.p.stop()

    def log(self, msg: str) -> None:
        """Print a line (rich markup) above the bars."""
        if self.enabled:
            self.console.print(msg)

    def step(self) -> None:
        """One item of the overall bar done (for work that is not a training batch)."""
        if self.p is not None:
            self.p.advance(self.overall)

    def run(self, cfg: TrainConfig, base_dir: str, label: str) -> BatchResult:
        """run_batch with progress."""
        n_iter = planned_iterations(cfg)
        if self.p is not None:
            done = min(batch_state(cfg, base_dir).values()) if cfg.trial_seeds else 0
            if self.current is not None:
                self.p.remove_task(self.current)
            self.current = self.p.add_task(f"  {label}", total=n_iter, completed=done, info="")
        t0 = time.time()

        def cb(iteration: int, rows: list[dict]) -> None:
            if self.p is not None:
                self.p.update(self.current, completed=iteration, info=progress_info(*rows_progress(rows)))

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            res = run_batch(cfg, base_dir, label, callback=cb)
        if self.p is not None:
            self.p.update(self.current, completed=n_iter)
        self.batch_done(res, time.time() - t0)
        return res

    def run_all(self, batches: list[tuple[TrainConfig, str, str]], jobs: int = 1,
                address: Optional[str] = None) -> list[BatchResult]:
        """(cfg, base_dir, label) batches in order: here, on `jobs` processes (kippo.experiments.local),
        or with `address` as Ray tasks on that cluster, each batch's seeds split over `jobs` tasks
        (kippo.experiments.ray_cluster)."""
        if address is not None:
            return run_on_ray(self, batches, jobs, address)
        if jobs <= 1:
            return [self.run(cfg, base_dir, label) for cfg, base_dir, label in batches]
        return run_parallel(self, batches, jobs)

    def batch_done(self, res: BatchResult, seconds: float) -> None:
        m, s = res.ewma
        how = "finished before: skipped" if not res.trained else f"trained in {seconds:.0f} s"
        self.log(f"{escape(res.label)}: final EWMA {m:.2f} ± {s:.2f} over {len(res.runs)} seeds ({how})")
        if self.p is not None:
            self.p.advance(self.overall)

    # ---- the progress of parallel jobs (one bar per job, over its current batch's iterations)
    def jobs_start(self, jobs: list[int]) -> None:
        if self.p is not None:
            self.job_tasks = {j: self.p.add_task(f"  job {j}: starting", total=None, info="") for j in jobs}

    def job_batch(self, job: int, label: str, n_iter: int) -> None:
        if job in self.job_tasks:
            self.p.reset(self.job_tasks[job], total=n_iter, completed=0, description=f"  job {job}: {escape(label)}")

    def job_progress(self, job: int, iteration: int, global_step: int, sps: float, ewma) -> None:
        if job in self.job_tasks:
            self.p.update(self.job_tasks[job], completed=iteration, info=progress_info(global_step, sps, ewma))

    def jobs_end(self) -> None:
        for t in self.job_tasks.values():
            self.p.remove_task(t)
        self.job_tasks = {}
