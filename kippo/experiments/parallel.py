"""`--jobs N`: the batches of an experiment on N worker processes, one core each.

Every batch's seeds are split into N contiguous groups ([1, 2, 3, 4] on 2 jobs: [1, 2] and
[3, 4]); job j trains group j of every batch, in the experiment's order, batched as one process
would. Each seed still has its own run directory, and batched trials equal separate runs, so the
numbers do not depend on N (to float rounding) and a re-run with another N continues the same
runs. Splitting the seeds, rather than handing whole batches to jobs, keeps the jobs equally
long when one method is slower than another (KIPPO's update costs several PPO updates)."""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
from multiprocessing import connection as mp_connection
import signal
import time


from kippo.config import TrainConfig
from kippo.workers import split
from kippo.experiments.runner import BatchResult, batch_state, planned_iterations, rows_progress, run_batch


def split_seeds(seeds: list[int], jobs: int) -> list[list[int]]:
    """Contiguous groups, the first ones one longer when the seeds do not divide evenly; no empty
    groups (the split `kippo train --workers` makes too)."""
    return [[int(s) for s in g] for g in split(list(seeds), jobs)]


class JobsFailed(RuntimeError):
    """One or more jobs of `--jobs N` failed. `failures`: (job, batch label, seeds, error text) for
    every job that failed; the other jobs were stopped as Ctrl-C stops them (see run_parallel)."""

    def __init__(self, failures: list[tuple[int, str, list[int], str]], traces: list[str]):
        self.failures, self.traces = failures, traces
        n = len(failures)
        lines = [f"{n} job{'s' if n > 1 else ''} failed:"]
        lines += [f"  job {j} ({label}, seeds {seeds}): {err}" for j, label, seeds, err in failures]
        lines.append("kept: every run that finished, and the checkpoints of the runs the other jobs were in "
                     "(each at its last completed iteration); fix the cause, then run the same command "
                     "again to continue (finished runs are skipped, the others resume)")
        super().__init__("\n".join(lines))


class _Sender:
    """A job's end of its pipe. A stop request (SIGINT) that arrives while a message is being
    written is held until the write is done, then raised: a KeyboardInterrupt half-way through a
    write would leave the parent a torn message."""

    def __init__(self, conn):
        self.conn, self.sending, self.held = conn, False, False
        signal.signal(signal.SIGINT, self._on_sigint)

    def _on_sigint(self, signum, frame) -> None:
        if self.sending:
            self.held = True
        else:
            raise KeyboardInterrupt

    def send(self, message: tuple) -> None:
        self.sending = True
        try:
            self.conn.send(message)
        finally:
            self.sending = False
        if self.held:
            self.held = False
            raise KeyboardInterrupt


def _worker(job: int, work: list[tuple[int, TrainConfig, str, str]], conn) -> None:
    """One job: its share of every batch, in order. Reports progress, results and errors on
    `conn`, its own pipe to the parent: each send is written before the call returns (no feeder
    thread), so whatever the job said before it died reaches the parent, in order, before the
    pipe's end of file."""
    import traceback
    import warnings

    # SIGINT raises KeyboardInterrupt here even when the parent ignores it (a background job
    # passes SIG_IGN on to its children): the parent's stop request must reach the trainer
    out = _Sender(conn)
    idx = None
    try:
        import gymnasium  # noqa: F401 - its import resets the DeprecationWarning filter: import it first
        warnings.simplefilter("ignore", DeprecationWarning)  # gymnasium's -v4 notices, as in the parent
        for idx, cfg, base_dir, label in work:
            def cb(iteration: int, rows: list[dict], idx=idx) -> None:
                out.send(("progress", idx, (iteration, *rows_progress(rows))))

            out.send(("start", idx, None))
            out.send(("done", idx, run_batch(cfg, base_dir, label, callback=cb)))
    except KeyboardInterrupt:  # a stop request (Ctrl-C, or another job failed): the trainer saved its checkpoints
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # one stop is enough: the last word must get through
        conn.send(("interrupted", idx, None))
    except BaseException as e:  # noqa: BLE001 - handed to the parent, which reports it
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        conn.send(("error", idx, (f"{type(e).__name__}: {e}", traceback.format_exc())))
    else:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        conn.send(("finished", None, None))
    finally:
        conn.close()


def run_parallel(rep, batches: list[tuple[TrainConfig, str, str]], jobs: int) -> list[BatchResult]:
    """Run (cfg, base_dir, label) batches on `jobs` processes; BatchResults in the batches' order,
    as the sequential loop returns them. `rep` is the Reporter that shows the progress.

    When a job fails (its training raises, or its process dies), the other jobs are stopped at
    once as Ctrl-C stops them: each saves the runs it is in at their last completed iteration.
    Every run that finished is kept. Then JobsFailed is raised, listing every job that failed
    (job, batch, seeds, error); a job that was stopped is not a failure. Running the same plan
    again continues it: finished seeds are skipped, checkpointed ones resume."""
    for cfg, base_dir, _ in batches:  # a conflicting saved run fails here, before any process starts
        batch_state(cfg, base_dir)
    n_jobs = min(jobs, max(len(cfg.trial_seeds) for cfg, _, _ in batches))
    work: list[list] = [[] for _ in range(n_jobs)]
    expected = []
    for idx, (cfg, base_dir, label) in enumerate(batches):
        groups = split_seeds(cfg.trial_seeds, n_jobs)
        expected.append(len(groups))
        for j, group in enumerate(groups):
            # one process per job already: its share trains batched in it (no worker processes of its own)
            work[j].append((idx, dataclasses.replace(cfg, seeds=group, seed=group[0], workers=1), base_dir, label))
    n_iter = [planned_iterations(cfg) for cfg, _, _ in batches]
    share = {(j, w[0]): w[1].trial_seeds for j, ws in enumerate(work) for w in ws}  # (job, batch) -> seeds

    ctx = mp.get_context("spawn")  # a clean interpreter per job (no forked torch / rich state)
    procs, conns = {}, {}
    for j, w in enumerate(work):
        reader, writer = ctx.Pipe(duplex=False)
        procs[j] = ctx.Process(target=_worker, args=(j, w, writer), name=f"kippo-job{j}")
        conns[j] = (reader, writer)
    parts: dict[int, list[BatchResult]] = {i: [] for i in range(len(batches))}
    results: list[BatchResult | None] = [None] * len(batches)
    started = {i: None for i in range(len(batches))}
    current: dict[int, int] = {}  # job -> the batch it is in
    said_last: set[int] = set()  # the jobs whose last word (finished / interrupted / error) arrived
    stopped: set[int] = set()  # the jobs asked to stop: their exit is not a failure
    failures: list[tuple[int, str, list[int], str]] = []
    traces: list[str] = []
    interrupted = False
    open_conns = {}

    def fail(j: int, err: str, trace: str = "") -> None:
        idx = current.get(j)
        label = batches[idx][2] if idx is not None else "before its first batch"
        failures.append((j, label, share.get((j, idx), []), err))
        traces.append(trace)
        stopped.update(_stop(procs, set(said_last) | stopped | {j}))

    rep.jobs_start(list(procs))
    try:
        for j, p in procs.items():
            p.start()
            reader, writer = conns[j]
            writer.close()  # the job holds the only write end: its exit is the reader's end of file
            open_conns[reader] = j
        while open_conns:
            for reader in mp_connection.wait(list(open_conns)):
                j = open_conns[reader]
                try:
                    kind, idx, payload = reader.recv()
                except EOFError:  # the job exited: everything it sent has been read
                    del open_conns[reader]
                    procs[j].join()
                    code = procs[j].exitcode
                    # a job stopped before its loop began (still importing) exits as an uncaught
                    # KeyboardInterrupt does (1) or by the signal (-2): that is the stop, not a failure
                    if j not in said_last and not (j in stopped and code in (1, -signal.SIGINT)):
                        fail(j, f"died with exit code {code}")
                    continue
                if kind == "start":
                    current[j] = idx
                    started[idx] = started[idx] or time.time()
                    rep.job_batch(j, batches[idx][2], n_iter[idx])
                elif kind == "progress":
                    rep.job_progress(j, *payload)
                elif kind == "done":
                    parts[idx].append(payload)
                    if len(parts[idx]) == expected[idx]:
                        cfg, _, label = batches[idx]
                        runs = {r.seed: r for part in parts[idx] for r in part.runs}
                        results[idx] = BatchResult(env_id=cfg.env_id, label=label, cfg=cfg,
                                                   runs=[runs[s] for s in cfg.trial_seeds])
                        rep.batch_done(results[idx], time.time() - (started[idx] or time.time()))
                elif kind == "finished":
                    said_last.add(j)
                elif kind == "interrupted":
                    said_last.add(j)
                    interrupted = interrupted or j not in stopped  # a stop we asked for is not the user's Ctrl-C
                elif kind == "error":
                    said_last.add(j)
                    fail(j, *payload)
    except KeyboardInterrupt:
        interrupted = True
        for p in procs.values():  # they got the same Ctrl-C: let them finish saving
            p.join(timeout=120)
    finally:
        for p in procs.values():
            if p.pid is not None:
                p.join(timeout=5)
                if p.is_alive():
                    p.terminate()
        for reader, _ in conns.values():
            reader.close()
        rep.jobs_end()
    if failures:
        raise JobsFailed(failures, traces)
    if interrupted:
        raise KeyboardInterrupt
    return results


def _stop(procs: dict, skip: set[int]) -> set[int]:
    """Ask the running jobs not in `skip` to stop as Ctrl-C does (they save their checkpoints
    first); returns the jobs asked."""
    asked = set()
    for j, p in procs.items():
        if j not in skip and p.is_alive() and p.pid is not None:
            try:
                os.kill(p.pid, signal.SIGINT)
                asked.add(j)
            except ProcessLookupError:
                pass
    return asked
