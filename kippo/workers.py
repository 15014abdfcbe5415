"""`kippo train --seeds ...` on several cores: the seeds split over worker processes.

One process steps its trials' envs and runs their networks on one core, so a second core stays
idle however the work inside a process is arranged. Here the seeds are split into contiguous
groups ([1, 2, 3, 4] on 2 workers: [1, 2] and [3, 4]), each group trained batched by
`kippo.training.loop.train_group` in a child process; the parent shows one progress bar (steps/s
summed over the workers) and calls the user's callback once per iteration with every seed's row.
On Linux the workers are forked: they share the parent's imported torch (~570 MB resident per
process here, most of it the same pages) instead of loading their own. Elsewhere they are
spawned. A seed's numbers do not depend on the split (the trainer's arithmetic is S-invariant), and
every seed keeps its own run directory and checkpoint, so a run trained on N workers resumes on M.

Ctrl-C reaches every process of the terminal's group: each worker saves its checkpoints at its
last completed iteration and returns. With a callback the workers go in step: after each
iteration each waits for the parent's word, so a callback that raises KeyboardInterrupt stops
every seed at that same iteration, as in one process. A worker's error is raised in the parent
after the others have stopped.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import pickle
import queue as queue_mod
import signal
import sys
import time
import warnings
from typing import Optional

import gymnasium  # noqa: F401 - its import resets the DeprecationWarning filter: before ours
import numpy as np
from threadpoolctl import threadpool_limits

from kippo import checkpoint as ckpt_mod
from kippo.config import TrainConfig
from kippo.run.progress import Progress
from kippo.run.results import TrialResult
from kippo.run.procs import memory_mb


def split(items: list, n: int) -> list[list]:
    """Contiguous groups, the first ones one longer when n does not divide len(items); none empty."""
    idx = np.array_split(np.arange(len(items)), min(n, len(items)))
    return [[items[i] for i in g] for g in idx if len(g)]


def _worker(target, j: int, cfg: TrainConfig, run_dirs: list[str], resume: Optional[list[str]], q,
            acks=None) -> None:
    warnings.simplefilter("ignore", DeprecationWarning)
    # a parent started with SIGINT ignored (a background job) passes that on: the parent's stop
    # request (SIGINT) must still raise KeyboardInterrupt here
    signal.signal(signal.SIGINT, signal.default_int_handler)
    threadpool_limits(cfg.torch_threads)  # numpy's BLAS: one core per worker, as torch
    try:
        ckpts = [ckpt_mod.load(p, allow_env_module=cfg.allow_env_module) for p in resume] if resume else None
        def report(iteration: int, rows: list[dict]) -> None:
            q.put(("rows", j, iteration, rows))
            if acks is not None and acks.get() == "stop":  # in step with the parent's callback
                raise KeyboardInterrupt

        res = target(cfg, run_dirs, ckpts, callback=report)
        q.put(("done", j, res, memory_mb()))
    except KeyboardInterrupt:  # before the loop started: nothing to save
        q.put(("interrupted", j, None))
    except BaseException as e:  # noqa: BLE001 - handed to the parent, which raises it
        try:
            pickle.dumps(e)
        except Exception:  # noqa: BLE001 - an exception that does not pickle: its text
            e = RuntimeError(f"{type(e).__name__}: {e}")
        q.put(("error", j, e))
    finally:
        q.put(("exit", j, None))


def train_on_workers(target, cfg: TrainConfig, run_dirs: list[str], resume: Optional[list[str]], workers: int,
                     callback=None) -> list:
    """Train cfg.trial_seeds (resolved cfg) on `workers` processes, each running
    `target(cfg, run_dirs, ckpts, callback)` (kippo.training.loop.train_group, passed in so that
    this module needs nothing of the training); TrialResults in seed order."""

    seeds = cfg.trial_seeds
    groups = split(list(range(len(seeds))), workers)
    jobs = []
    for g in groups:
        sub = [seeds[i] for i in g]
        jobs.append((dataclasses.replace(cfg, seeds=sub if len(sub) > 1 else None, seed=sub[0], progress=False,
                                         workers=1),
                     [run_dirs[i] for i in g], [resume[i] for i in g] if resume else None))
    # fork shares the parent's imports (the parent has started no threads yet); spawn elsewhere
    ctx = mp.get_context("fork" if sys.platform == "linux" else "spawn")
    q = ctx.Queue()
    acks = [ctx.Queue() for _ in jobs] if callback is not None else [None] * len(jobs)
    procs = [ctx.Process(target=_worker, args=(target, j, *job, q, acks[j]), name=f"kippo-worker{j}")
             for j, job in enumerate(jobs)]
    start_it = 0
    if resume:
        start_it = min(int(ckpt_mod.load(p, allow_env_module=cfg.allow_env_module)["iteration"]) for p in resume)
    progress = Progress(cfg, len(seeds), start_it) if cfg.progress else None
    t0 = time.time()
    pending: dict[int, dict[int, list[dict]]] = {}  # iteration -> worker -> its rows
    parts: dict[int, list] = {}
    mem: dict[int, float] = {}
    exited: set[int] = set()
    failure: Optional[BaseException] = None
    interrupted = False
    for p in procs:
        p.start()
    try:
        while len(exited) < len(procs):
            try:
                try:
                    kind, j, *payload = q.get(timeout=1.0)
                except queue_mod.Empty:
                    for j, p in enumerate(procs):  # a worker that died without a word (segfault, OOM killer)
                        if j not in exited and not p.is_alive() and p.exitcode not in (0, None):
                            exited.add(j)
                            failure = failure or RuntimeError(f"training worker {j} (seeds "
                                                              f"{[seeds[i] for i in groups[j]]}) died with exit "
                                                              f"code {p.exitcode}")
                            _interrupt(procs, exited)
                    continue
                if kind == "rows":
                    iteration, rows = payload
                    pending.setdefault(iteration, {})[j] = rows
                    if len(pending[iteration]) == len(procs):
                        got = pending.pop(iteration)
                        all_rows = [r for k in range(len(procs)) for r in got[k]]
                        if progress is not None:
                            progress.update(all_rows[0]["global_step"], all_rows,
                                            sps=sum(got[k][0]["sps"] for k in got))
                        if callback is not None:
                            word = "go"
                            try:
                                callback(iteration, all_rows)
                            except KeyboardInterrupt:  # the callback asks to stop: every seed here
                                interrupted, word = True, "stop"
                            for a in acks:
                                a.put(word)
                elif kind == "done":
                    parts[j], mem[j] = payload
                elif kind == "interrupted":
                    interrupted = True
                elif kind == "error":
                    failure = failure or payload[0]
                    _interrupt(procs, exited | {j})
                elif kind == "exit":
                    exited.add(j)
            except KeyboardInterrupt:  # Ctrl-C: the workers got it too; let them save
                interrupted = True
    finally:
        if progress is not None:
            progress.close()
        for p in procs:
            p.join(timeout=60)
            if p.is_alive():
                p.terminate()
    if failure is not None:
        raise failure
    wall = time.time() - t0
    done = [r for j in range(len(procs)) for r in parts.get(j, [])]
    sps = sum(len(r.history) for r in done) * cfg.num_steps / wall if wall > 0 else float("nan")
    total_mem = memory_mb() + sum(mem.values())  # this process and every worker, at their ends
    out: list[TrialResult] = [dataclasses.replace(r, wall_s=wall, sps=sps, interrupted=r.interrupted or interrupted,
                                                  memory_mb=total_mem) for r in done]
    if len(out) != len(seeds):  # a worker stopped before its loop: report what exists
        raise KeyboardInterrupt
    return out


def _interrupt(procs, exited: set[int]) -> None:
    """Ask the running workers to stop as Ctrl-C does (they save their checkpoints first)."""
    for j, p in enumerate(procs):
        if j not in exited and p.is_alive() and p.pid is not None:
            try:
                os.kill(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
