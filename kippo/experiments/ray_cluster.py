"""`--address`: an experiment's jobs as Ray tasks on an existing cluster, instead of processes here.

Each share (one batch on one job's seeds, experiments.jobs) is one Ray task of one CPU, all
submitted at once; the cluster runs as many as it has CPUs for. A task trains its share as a job
would (runner.run_batch) and writes the runs itself, into the run directories under --out made
absolute: that path must name the same directory on every node (a shared filesystem, mounted at
the same path everywhere), and every node needs this kippo installed (the same version, or a
resumed run would not continue bit for bit). The results are the same files as a local run's.

A task whose worker dies (SIGKILL, the OOM killer, a lost node) is retried by Ray, up to
MAX_RETRIES times: the retry's run_batch resumes each seed from its checkpoint, as a rerun of
the command would, so the results still equal an uninterrupted run's. A task that raises is not
retried: it is a failure, and the other tasks are cancelled, which raises KeyboardInterrupt in a
running one (ray.cancel), so it saves its checkpoints as Ctrl-C does. A Ctrl-C here cancels every
task the same way. Then JobsFailed lists every failure, as with local jobs.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import warnings

from kippo.config import TrainConfig
from kippo.errors import first_line
from kippo.experiments.jobs import JobPlan, Share
from kippo.experiments.runner import BatchResult, run_batch

MAX_RETRIES = 3  # per task, for worker deaths only (an exception is not retried)


def run_on_ray(rep, batches: list[tuple[TrainConfig, str, str]], jobs: int, address: str) -> list[BatchResult]:
    """Run (cfg, base_dir, label) batches as Ray tasks on the cluster at `address`, their seeds
    split over `jobs` tasks each; BatchResults in the batches' order."""
    plan = JobPlan(rep, [(cfg, os.path.abspath(base_dir), label) for cfg, base_dir, label in batches], jobs)
    ray, connected = _connect(address)
    try:
        rep.log(f"{sum(map(len, plan.work))} Ray tasks on the cluster at {address}")
        return _run(ray, plan)
    finally:
        if connected:
            ray.shutdown()


def _connect(address: str):
    """The ray module, connected to `address` (and whether this call connected it)."""
    # the nodes run their own installed kippo: no `uv run` runtime env, which would upload the
    # working directory (and the runs in it) to the cluster
    os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
    import ray  # optional heavy dependency: imported only when --address is given

    if ray.is_initialized():
        return ray, False
    ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    return ray, True


def _run(ray, plan: JobPlan) -> list[BatchResult]:
    task = ray.remote(_run_share).options(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)
    shares = {}
    for work in plan.work:
        for share in work:
            shares[task.remote(share)] = share
            plan.start(share)
    pending, interrupted = list(shares), False
    while pending:
        try:
            ready, pending = ray.wait(pending, num_returns=1)
        except KeyboardInterrupt:
            if interrupted:
                raise  # the second Ctrl-C: stop waiting
            interrupted = True
            _cancel(ray, pending)
            continue
        for ref in ready:
            share = shares[ref]
            try:
                plan.done(share, ray.get(ref))
            except ray.exceptions.TaskCancelledError:  # stopped: another task failed, or a Ctrl-C
                pass
            except ray.exceptions.RayTaskError as e:  # the task raised
                plan.fail(share.job, share, f"{type(e.cause).__name__}: {e.cause}", str(e))
                _cancel(ray, pending)
            except ray.exceptions.RayError as e:  # its worker died more than MAX_RETRIES times
                plan.fail(share.job, share, f"{type(e).__name__}: {first_line(e)}")
                _cancel(ray, pending)
    return plan.results(interrupted)


def _cancel(ray, refs: list) -> None:
    """Stop these tasks as Ctrl-C stops a run: KeyboardInterrupt in a running one (it saves its
    checkpoints), and a pending one never starts."""
    for ref in refs:
        ray.cancel(ref, force=False)


def _run_share(share: Share) -> BatchResult:
    """A Ray task: one share, continuing what its run directories hold (a retry resumes)."""
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGINT) in (signal.SIG_IGN, signal.SIG_DFL):
        # ray.cancel interrupts a task through SIGINT's handler, which a worker of a cluster
        # started with SIGINT ignored (a background job) does not have
        signal.signal(signal.SIGINT, signal.default_int_handler)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # gymnasium's -v4 notices, as here
        return run_batch(share.cfg, share.base_dir, share.label)
