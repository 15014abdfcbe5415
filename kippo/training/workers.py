"""`kippo train --seeds ...` on several cores: the seeds split over worker processes.

One process steps its trials' envs and runs their networks on one core, so a second core stays
idle however the work inside a process is arranged. Here the seeds are split into contiguous
groups ([1, 2, 3, 4] on 2 workers: [1, 2] and [3, 4]), each group trained batched by
`kippo.training.loop.train_group` (passed in as `loop`: this module imports nothing of the
training, which calls it) in a worker process (kippo.run.supervisor); the parent shows one
progress bar (steps/s summed over the workers) and calls the user's callback once per iteration
with every seed's row. On Linux the workers are forked: they share the parent's imported torch
(~570 MB resident per process here, most of it the same pages) instead of loading their own.
Elsewhere they are spawned. A seed's numbers do not depend on the split (the trainer's arithmetic
is S-invariant), and every seed keeps its own run directory and checkpoint, so a run trained on N
workers resumes on M.

Ctrl-C stops every worker (the supervisor forwards it): each saves its checkpoints at its last
completed iteration and returns. With a callback the workers go in step: after each iteration
each waits for the parent's word, so a callback that raises KeyboardInterrupt stops every seed at
that same iteration, as in one process. A worker's error is raised in the parent after the others
have stopped.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import sys
import time
from typing import Optional

from kippo import checkpoint as ckpt_mod
from kippo.config import TrainConfig
from kippo.run.supervisor import Channel, Supervisor
from kippo.run.procs import memory_mb, split
from kippo.run.progress import Progress
from kippo.run.results import TrialResult
from kippo.training.loop import Callback, train_group

try:
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - scikit-learn's dependency, so normally installed
    threadpool_limits = None


def train_on_workers(cfg: TrainConfig, run_dirs: list[str], resume: Optional[list[str]], workers: int,
                     callback: Optional[Callback] = None) -> list[TrialResult]:
    """Train cfg.trial_seeds (resolved cfg) on `workers` processes, each running train_group on
    its group; TrialResults in seed order."""
    seeds = cfg.trial_seeds
    groups = split(list(range(len(seeds))), workers)
    targets = [(_train_group, (dataclasses.replace(cfg, seeds=[seeds[i] for i in g] if len(g) > 1 else None,
                                                   seed=seeds[g[0]], progress=False, workers=1),
                               [run_dirs[i] for i in g], [resume[i] for i in g] if resume else None,
                               callback is not None))
               for g in groups]
    start_it = min(int(ckpt_mod.load(p, allow_env_module=cfg.allow_env_module)["iteration"])
                   for p in resume) if resume else 0
    # fork shares the parent's imports (the parent has started no threads yet); spawn elsewhere
    ctx = mp.get_context("fork" if sys.platform == "linux" else "spawn")
    t0 = time.time()
    with Supervisor(ctx, "kippo-worker", targets) as sup:
        lockstep = _Lockstep(sup, len(groups), callback,
                             Progress(cfg, len(seeds), start_it) if cfg.progress else None)  # its thread after the forks
        try:
            outcome = sup.wait(lockstep.on_message)
        finally:
            lockstep.close()
    if outcome.failures:  # the first one; the others stopped as Ctrl-C stops them
        f = outcome.failures[0]
        raise f.as_exception(f"training worker {f.worker} (seeds {[seeds[i] for i in groups[f.worker]]})")
    wall = time.time() - t0
    done = [r for j in range(len(groups)) for r in outcome.values.get(j, ([], 0.0))[0]]
    sps = sum(len(r.history) for r in done) * cfg.num_steps / wall if wall > 0 else float("nan")
    total_mem = memory_mb() + sum(mem for _, mem in outcome.values.values())  # every process, at its end
    interrupted = outcome.interrupted or lockstep.stopped
    out = [dataclasses.replace(r, wall_s=wall, sps=sps, interrupted=r.interrupted or interrupted,
                               memory_mb=total_mem) for r in done]
    if len(out) != len(seeds):  # a worker stopped before its loop: report what exists
        raise KeyboardInterrupt
    return out


class _Lockstep:
    """The parent's side of the workers' rows: once every worker has sent an iteration's rows,
    one progress update and one callback with all of them, then the word each worker waits for
    ("stop" when the callback raised KeyboardInterrupt)."""

    def __init__(self, sup: Supervisor, n_workers: int, callback: Optional[Callback], progress: Optional[Progress]):
        self.sup, self.n, self.callback, self.progress = sup, n_workers, callback, progress
        self.pending: dict[int, dict[int, list[dict]]] = {}  # iteration -> worker -> its rows
        self.stopped = False

    def on_message(self, j: int, kind: str, payload) -> None:
        iteration, rows = payload  # kind == "rows"
        self.pending.setdefault(iteration, {})[j] = rows
        if len(self.pending[iteration]) < self.n:
            return
        got = self.pending.pop(iteration)
        all_rows = [r for k in range(self.n) for r in got[k]]
        if self.progress is not None:
            self.progress.update(all_rows[0]["global_step"], all_rows, sps=sum(got[k][0]["sps"] for k in got))
        if self.callback is not None:
            word = "go"
            try:
                self.callback(iteration, all_rows)
            except KeyboardInterrupt:  # the callback asks to stop: every seed here
                self.stopped, word = True, "stop"
            self.sup.tell(word)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.close()


def _train_group(channel: Channel, cfg: TrainConfig, run_dirs: list[str], resume: Optional[list[str]],
                 in_step: bool) -> tuple[list[TrialResult], float]:
    """A worker: its group of seeds, batched; its results and its memory at the end."""
    if threadpool_limits is not None:
        threadpool_limits(cfg.torch_threads)  # numpy's BLAS: one core per worker, as torch
    ckpts = [ckpt_mod.load(p, allow_env_module=cfg.allow_env_module) for p in resume] if resume else None

    def report(iteration: int, rows: list[dict]) -> None:
        channel.send("rows", (iteration, rows))
        if in_step and channel.recv() == "stop":  # in step with the parent's callback
            channel.stop()

    return train_group(cfg, run_dirs, ckpts, callback=report), memory_mb()
