"""Benchmark of `kippo inspect` (not a test): the wall time of the real command, in a fresh
process as a user runs it (interpreter start and imports included), with the time of each stage
from its summary.json, for the defaults (persistence and affine DMDc: no pykoopman) and with
`--baselines all` (the EDMDc fits import pykoopman), written into its own section of
docs/benchmarks.md.

    uv run python -m benchmarks inspect [CHECKPOINT ...]

Without a checkpoint it trains a short InvertedPendulum-v4 KIPPO run first (not timed; an
untrained pendulum falls within tens of steps, so pass a trained checkpoint to time a full
10,000-step audit). The section is replaced between its markers (benchmarks.report.write_section), so
`kippo bench` and this one share the file. Each configuration runs without and with Python's
bytecode cache: with PYTHONDONTWRITEBYTECODE=1 every import is compiled from source in every
process, which costs seconds for torch, scipy and python-control alone.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time

from dataclasses import dataclass

import tyro

from benchmarks.report import command, parse, write_section
from kippo.config import TrainConfig
from kippo.training import train

CONFIGS = (("defaults", []), ("--baselines all", ["--baselines", "all"]))


def _checkpoint(tmp: str) -> str:
    cfg = TrainConfig(env_id="InvertedPendulum-v4", algo="kippo", total_timesteps=8 * 2048,
                      run_dir=os.path.join(tmp, "ip"), progress=False, track_tensorboard=False)
    return train(cfg)[0].checkpoint


def time_inspect(checkpoint: str, out: str, extra: list, env: dict) -> tuple[float, dict]:
    """(wall seconds of `python -m kippo.cli inspect CHECKPOINT --out OUT --no-progress EXTRA`,
    its summary.json)."""
    cmd = [sys.executable, "-m", "kippo.cli", "inspect", checkpoint, "--out", out, "--no-progress", *extra]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    with open(os.path.join(out, "summary.json")) as fh:
        return wall, json.load(fh)


@dataclass
class InspectBenchConfig:
    """Time `kippo inspect` on checkpoints, as fresh processes, stage by stage."""

    checkpoints: tyro.conf.Positional[tuple[str, ...]] = ()
    """checkpoints to audit (default: a short InvertedPendulum-v4 KIPPO run, trained first)"""
    out: str = "docs/benchmarks.md"
    """where to write the report ('' to skip)"""


def main(argv: list[str]) -> int:
    cfg = parse(InspectBenchConfig, argv, "inspect")
    base = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    parts = ["## kippo inspect", "",
             f"Written by `{command('inspect', cfg)}` on "
             f"{time.strftime('%Y-%m-%d %H:%M')}: `kippo inspect CHECKPOINT` (10 episodes, H_max 20) as a fresh "
             f"process; {os.cpu_count()} cores, Python {platform.python_version()}. Two conditions: without a "
             "bytecode cache (PYTHONDONTWRITEBYTECODE=1, as on the machine this ran on: every import is compiled "
             "from source in every process) and with Python's usual cache, warmed by one run first. Wall time "
             "is the whole command; `start-up and imports` is wall minus the stages (interpreter, torch, "
             "gymnasium, matplotlib, python-control; pykoopman has its own stage).", ""]
    with tempfile.TemporaryDirectory() as tmp:
        cached = {k: v for k, v in base.items() if k != "PYTHONDONTWRITEBYTECODE"}
        cached["PYTHONPYCACHEPREFIX"] = os.path.join(tmp, "pycache")
        conditions = (("no bytecode cache", {**base, "PYTHONDONTWRITEBYTECODE": "1"}), ("bytecode cache", cached))
        for ckpt in cfg.checkpoints or [_checkpoint(tmp)]:
            results = []
            for cond, env in conditions:
                if cond == "bytecode cache":  # warm-up: fills the cache (not timed)
                    time_inspect(ckpt, os.path.join(tmp, "warmup"), ["--baselines", "all"], env)
                for label, extra in CONFIGS:
                    wall, s = time_inspect(ckpt, os.path.join(tmp, "inspect"), extra, env)
                    results.append((f"{label}, {cond}", wall, s))
            s0 = results[0][2]
            parts += [f"### {s0['checkpoint']['env_id']}, checkpoint at step {s0['checkpoint']['global_step']}: "
                      f"{s0['rollout']['transitions']} transitions", "",
                      "| stage (s) | " + " | ".join(label for label, _, _ in results) + " |",
                      "|---|" + "---:|" * len(results)]
            stages = list(dict.fromkeys(k for _, _, s in results for k in s["timings_s"]))
            for k in stages:
                parts.append(f"| {k} | " + " | ".join(f"{s['timings_s'][k]:.2f}" if k in s["timings_s"] else "–"
                                                      for _, _, s in results) + " |")
            parts.append("| start-up and imports | " + " | ".join(
                f"{wall - sum(s['timings_s'].values()):.2f}" for _, wall, s in results) + " |")
            parts.append("| **wall time** | " + " | ".join(f"**{wall:.1f}**" for _, wall, _ in results) + " |")
            parts.append("")
    section = "\n".join(parts)
    if cfg.out:
        write_section(cfg.out, "benchmarks.inspect", section)
    print(section)
    return 0

