"""Benchmark of `kippo inspect` (not a test): the time per stage on a Hopper-v4 checkpoint with 10
episodes and H_max 20, written into its own section of docs/benchmarks.md.

    uv run python -m koopman_tools.bench [CHECKPOINT]

Without a checkpoint it trains a short Hopper-v4 KIPPO run first (not timed). The section is
replaced between its markers (kippo.bench.write_section), so `kippo bench` and this one share the file.
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

def _checkpoint(tmp: str) -> str:
    from kippo.config import TrainConfig
    from kippo.trainer import train

    cfg = TrainConfig(env_id="Hopper-v4", algo="kippo", total_timesteps=2 * 2048, run_dir=os.path.join(tmp, "hopper"),
                      progress=False, track_tensorboard=False)
    return train(cfg)[0].checkpoint


def main(argv: list[str]) -> int:
    from kippo.bench import write_section
    from koopman_tools.report import inspect

    out_md = "docs/benchmarks.md"
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = argv[0] if argv else _checkpoint(tmp)
        t = time.perf_counter()
        res = inspect(ckpt, os.path.join(tmp, "inspect"), episodes=10, h_max=20, progress=False)
        wall = time.perf_counter() - t
    s = res.summary
    rows = "\n".join(f"| {k} | {v:.2f} |" for k, v in res.timings.items())
    section = "\n".join([
        "## kippo inspect", "",
        f"Written by `python -m koopman_tools.bench{' ' + argv[0] if argv else ''}` on {time.strftime('%Y-%m-%d %H:%M')}: "
        f"{s['checkpoint']['env_id']} checkpoint at step {s['checkpoint']['global_step']}, 10 episodes "
        f"({s['rollout']['transitions']} transitions), H_max 20, all baselines. Wall time {wall:.1f} s.", "",
        "| stage | seconds |", "|---|---:|", rows,
    ])
    write_section(out_md, "koopman_tools.bench", section)
    print(section)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
