"""`--jobs N` on this machine: each job a spawned process (a clean interpreter: no forked torch or
rich state) run by kippo.run.supervisor, training its shares (experiments.jobs) in order.

A job tells the parent where it is ("start" a share, "progress" per iteration, "done" with the
share's BatchResult), which the Reporter shows as one bar per job. When a job fails (its training
raises, or its process dies), the supervisor stops the other jobs at once, as Ctrl-C stops them:
each saves the runs it is in at their last completed iteration. Every run that finished is kept.
Then JobsFailed lists every job that failed (job, batch, seeds, error); a job that was stopped is
not a failure. Running the same plan again continues it: finished seeds are skipped,
checkpointed ones resume."""

from __future__ import annotations

import multiprocessing as mp

from kippo.config import TrainConfig
from kippo.experiments.jobs import JobPlan, Share
from kippo.run.supervisor import Channel, Supervisor
from kippo.experiments.runner import BatchResult, rows_progress, run_batch
from kippo.run.procs import cores


def run_parallel(rep, batches: list[tuple[TrainConfig, str, str]], jobs: int) -> list[BatchResult]:
    """Run (cfg, base_dir, label) batches on `jobs` processes; BatchResults in the batches' order.
    `rep` is the Reporter that shows the progress."""
    plan = JobPlan(rep, batches, jobs, cores=cores())
    current: dict[int, Share] = {}  # job -> the share it is in

    def on_message(j: int, kind: str, payload) -> None:
        if kind == "start":
            current[j] = plan.work[j][payload]
            plan.start(current[j])
            rep.job_batch(j, current[j].label, plan.n_iter[current[j].batch])
        elif kind == "progress":
            rep.job_progress(j, *payload)
        elif kind == "done":
            plan.done(current[j], payload)

    rep.jobs_start(list(range(plan.n_jobs)))
    try:
        with Supervisor(mp.get_context("spawn"), "kippo-job", [(_job, (w,)) for w in plan.work]) as sup:
            outcome = sup.wait(on_message)
    finally:
        rep.jobs_end()
    for f in outcome.failures:
        plan.fail(f.worker, current.get(f.worker), f.error, f.trace)
    return plan.results(outcome.interrupted)


def _job(channel: Channel, work: list[Share]) -> None:
    """One job, in its process: its shares in order, each as the sequential loop runs a batch."""
    for k, share in enumerate(work):
        def progress(iteration: int, rows: list[dict]) -> None:
            channel.send("progress", (iteration, *rows_progress(rows)))

        channel.send("start", k)
        channel.send("done", run_batch(share.cfg, share.base_dir, share.label, callback=progress))
