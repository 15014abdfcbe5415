"""`python -m benchmarks experiments`: wall time of one `kippo compare` with --jobs 1 and with
--jobs N, in one run on one machine, written to its section of docs/benchmarks.md. A benchmark,
not a test: only the ratio measured side by side means anything on a shared machine."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass

import numpy as np

from benchmarks.report import command, machine, parse, write_section
from kippo.experiments.compare import CompareConfig, compare


@dataclass
class JobsBenchConfig:
    """Time kippo compare (PPO and KIPPO over 4 seeds) with --jobs 1 and --jobs N."""

    env: str = "InvertedPendulum-v4"
    steps: int = 8192
    """steps per run (4 iterations of 2048)"""
    jobs: int = 2
    """the parallel run's --jobs (default: this machine's 2 cores)"""
    out: str = "docs/benchmarks.md"
    """where to write the report ('' to skip)"""


def _time_compare(env: str, steps: int, jobs: int) -> tuple[float, list[float]]:
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        res = compare(CompareConfig(env=(env,), seeds=(1, 2, 3, 4), algos=("ppo", "kippo"), steps=steps,
                                    out=d, jobs=jobs, progress=False, overrides={"track_tensorboard": False}))
        wall = time.perf_counter() - t
    return wall, [r.final_ewma for b in res["results"] for r in b.runs]


def run(cfg: JobsBenchConfig) -> str:
    started = time.strftime("%Y-%m-%d %H:%M")
    w1, e1 = _time_compare(cfg.env, cfg.steps, 1)
    wn, en = _time_compare(cfg.env, cfg.steps, cfg.jobs)
    same = bool(np.allclose(e1, en, rtol=1e-5))
    report = "\n".join([
        "## Experiments on several cores (`--jobs`)", "",
        f"Written by `{command('experiments', cfg)}` on {started}.", "",
        f"Machine: {machine()}.", "",
        f"`kippo compare --env {cfg.env} --seeds 1 2 3 4 --algos ppo kippo --steps {cfg.steps}`, run back to "
        "back in one process (fresh output folders; the spawned jobs' start-up is included):", "",
        "| run | wall s | ratio |", "|---|---:|---|",
        f"| --jobs 1 | {w1:.1f} | 1.00 |",
        f"| --jobs {cfg.jobs} | {wn:.1f} | {w1 / wn:.2f} x faster |", "",
        f"Final EWMAs of the 8 runs {'equal' if same else 'DIFFER'} between the two (rtol 1e-5). What each "
        "uses: `--jobs 1` trains each batch (PPO's 4 seeds, then KIPPO's) with `kippo train`'s own worker "
        "processes, one per core (4 seeds on 2 cores: 2 workers of 2 seeds, no spare-core helper: they fill "
        "the cores); `--jobs N` splits each batch's seeds over N job processes, spawned once for the whole "
        "command, each on its share of the cores. On 2 cores both train 2 seeds per process on both cores, so "
        f"the arithmetic is the same and the ratio ({w1 / wn:.2f}x) is how the processes are started and "
        "scheduled, not what they compute.", "",
    ])
    print(report)
    if cfg.out:
        write_section(cfg.out, "benchmarks.experiments", report)
        print(f"wrote {cfg.out}")
    return report


def main(argv: list[str]) -> int:
    run(parse(JobsBenchConfig, argv, "experiments"))
    return 0
