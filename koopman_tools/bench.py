"""Benchmark of `kippo inspect` (not a test): the time per stage on a Hopper-v4 checkpoint with 10
episodes and H_max 20, written into its own section of docs/benchmarks.md.

    uv run python -m koopman_tools.bench [CHECKPOINT ...]

Without a checkpoint it trains a short Hopper-v4 KIPPO run first (not timed); an untrained
Hopper falls within tens of steps, so pass a trained checkpoint to time a full 10k-step audit. The section is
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
    parts = ["## kippo inspect", "",
             f"Written by `python -m koopman_tools.bench{' ' + ' '.join(argv) if argv else ''}` on "
             f"{time.strftime('%Y-%m-%d %H:%M')}: 10 episodes, H_max 20, all baselines, per checkpoint. "
             "The pykoopman import (lightning, torch._dynamo) is a fixed cost of every process.", ""]
    with tempfile.TemporaryDirectory() as tmp:
        for ckpt in argv or [_checkpoint(tmp)]:
            t = time.perf_counter()
            res = inspect(ckpt, os.path.join(tmp, "inspect"), episodes=10, h_max=20, progress=False)
            wall = time.perf_counter() - t
            s = res.summary
            parts += [f"### {s['checkpoint']['env_id']}, checkpoint at step {s['checkpoint']['global_step']}: "
                      f"{s['rollout']['transitions']} transitions, wall time {wall:.1f} s", "",
                      "| stage | seconds |", "|---|---:|"]
            parts += [f"| {k} | {v:.2f} |" for k, v in res.timings.items()] + [""]
    section = "\n".join(parts)
    write_section(out_md, "koopman_tools.bench", section)
    print(section)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
