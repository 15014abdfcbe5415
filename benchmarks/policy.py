"""`python -m benchmarks policy`: actions per second of an exported policy on one core,
onnxruntime beside kippo's numpy policy (kippo.load_policy) and kippo eval's torch policy, in one
run, written to its section of docs/benchmarks.md. A benchmark, not a test: only the ratios taken
side by side mean anything on a shared machine.

One core: the measuring child is pinned to one CPU (sched_setaffinity) with one thread for every
library (OMP/OpenBLAS/MKL, torch, onnxruntime's intra- and inter-op pools). The observations are
1,000 from a real rollout of the agent. Batch 1 is a control loop's call (one observation per
step); batch 1,000 is a whole buffer at once. Repeats are interleaved (onnxruntime, numpy, torch,
onnxruntime, ...) so that a change of load hits all three alike; each cell is the median.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import onnxruntime as ort
import torch

from kippo import checkpoint as ckpt_mod
from benchmarks.report import command, machine, parse, write_section
from kippo.errors import ConfigError
from kippo.agent.onnx_export import export_onnx
from kippo.agent.policy import FrozenPolicy, load_policy

ONE_THREAD = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass
class PolicyBenchConfig:
    """Time onnxruntime against kippo's numpy and torch policies, one core."""

    agents: list[str] = field(default_factory=lambda: ["zoo:Hopper-v4/kippo", "zoo:Hopper-v4/ppo",
                                                       "zoo:BipedalWalker-v3/kippo"])
    seconds: float = 0.5
    """time per measurement (per repeat and policy)"""
    repeats: int = 5
    out: str = "docs/benchmarks.md"
    """where to write the report ('' to skip)"""
    child: bool = False
    """(internal) measure here, pinned to one core, and print JSON"""


def _rate(fn, batch: int, seconds: float) -> float:
    """Calls of fn over `seconds` (after one warm-up call) -> actions per second."""
    fn()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n * batch / (time.perf_counter() - t0)


def rollout_observations(name: str, n: int = 1000, seed: int = 7) -> np.ndarray:
    """n raw observations the agent itself visits (resets included), as the env returns them."""
    policy = load_policy(name)
    env = gym.make(policy.env_id)
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(n):
        out.append(obs)
        obs, _, term, trunc, _ = env.step(policy.predict(obs)[0])
        if term or trunc:
            obs, _ = env.reset()
    env.close()
    return np.asarray(out)


def measure(name: str, seconds: float, repeats: int) -> dict:
    """One agent's file size and actions/s per (policy, batch); run in the one-core child."""
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "policy.onnx")
        export_onnx(name, path)
        size = os.path.getsize(path)
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    obs = rollout_observations(name)
    obs32 = obs.astype(np.float32)
    numpy_policy = load_policy(name)
    torch_policy = FrozenPolicy(ckpt_mod.load(name), "torch")
    fns = {
        ("onnxruntime", 1): lambda: sess.run(["action"], {"obs": obs32[:1]}),
        ("numpy", 1): lambda: numpy_policy.predict(obs[0]),
        ("torch", 1): lambda: torch_policy.clip(torch_policy(obs[0])),
        ("onnxruntime", 1000): lambda: sess.run(["action"], {"obs": obs32}),
        ("numpy", 1000): lambda: numpy_policy.predict(obs),
    }
    rates: dict = {k: [] for k in fns}
    for _ in range(repeats):
        for (policy, batch), fn in fns.items():
            rates[(policy, batch)].append(_rate(fn, batch, seconds))
    return {"agent": name, "onnx_bytes": size, "checkpoint_bytes": os.path.getsize(ckpt_mod.resolve_path(name)),
            "rates": [{"policy": p, "batch": b, "median": float(np.median(v)), "min": float(np.min(v)),
                       "max": float(np.max(v))} for (p, b), v in rates.items()]}


def _child(cfg: PolicyBenchConfig) -> None:
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    print(json.dumps([measure(a, cfg.seconds, cfg.repeats) for a in cfg.agents]))


def run(cfg: PolicyBenchConfig) -> str:
    load = os.getloadavg()[0]
    argv = [sys.executable, "-m", "benchmarks", "policy", "--child", "--seconds", str(cfg.seconds), "--repeats",
            str(cfg.repeats), "--agents", *cfg.agents]
    out = subprocess.run(argv, env={**os.environ, **ONE_THREAD}, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"the measuring child failed:\n{out.stderr[-4000:]}")
    results = json.loads(out.stdout.strip().splitlines()[-1])
    lines = [
        "## Exported policy: actions per second, one core", "",
        f"Written by `{command('policy', cfg)}` on {time.strftime('%Y-%m-%d %H:%M')}: "
        f"one CPU (affinity), one thread per library; {machine()}; load average {load:.1f} at the start. Median of {cfg.repeats} interleaved repeats "
        f"of {cfg.seconds} s (min-max in brackets). `numpy` is `kippo.load_policy(...).predict`, `torch` kippo "
        "eval's policy (one observation at a time), `onnxruntime` the graph of `kippo export --onnx` "
        "(CPUExecutionProvider). Observations: 1,000 of a real rollout, raw.", "",
        "| agent | .onnx | .pt | batch | onnxruntime | numpy | torch | onnxruntime / numpy |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        by = {(x["policy"], x["batch"]): x for x in r["rates"]}
        for batch in (1, 1000):
            cells = []
            for p in ("onnxruntime", "numpy", "torch"):
                x = by.get((p, batch))
                cells.append("-" if x is None else f"{x['median']:,.0f} ({x['min']:,.0f}-{x['max']:,.0f})")
            ratio = by[("onnxruntime", batch)]["median"] / by[("numpy", batch)]["median"]
            lines.append(f"| {r['agent']} | {r['onnx_bytes'] / 1024:.0f} kB | {r['checkpoint_bytes'] / 1024:.0f} kB | "
                         f"{batch:,} | " + " | ".join(cells) + f" | {ratio:.2f}x |")
    body = "\n".join(lines) + "\n"
    print(body)
    if cfg.out:
        write_section(cfg.out, "benchmarks.policy", body)
    return body


def main(argv: list[str] | None = None) -> int:
    cfg = parse(PolicyBenchConfig, argv, "policy")
    if cfg.seconds <= 0 or cfg.repeats < 1:
        raise ConfigError("--seconds must be > 0 and --repeats >= 1")
    if cfg.child:
        _child(cfg)
    else:
        run(cfg)
    return 0


if __name__ == "__main__":
    sys.exit(main())
