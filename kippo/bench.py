"""`kippo bench`: steps per second, measured in one run on one machine, printed as ratios and
written to docs/benchmarks.md. A benchmark, not a test: the machines are shared and noisy, so
only ratios measured side by side mean anything.

Measured per environment: the env alone with random actions (bare, with CleanRL's gymnasium
wrapper stack, with kippo's vectorised statistics), single-seed PPO and KIPPO, and 4-seed batched
PPO and KIPPO (aggregate steps/s). Each training measurement runs in its own process (peak RSS is
that process's) for a few iterations; the first iteration (warm-up) is not counted.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np


@dataclass
class BenchConfig:
    """Measure training throughput (steps/s) and write docs/benchmarks.md."""

    envs: list[str] = field(default_factory=lambda: ["Hopper-v4", "InvertedPendulum-v4"])
    iterations: int = 3
    """iterations of 2048 steps per training measurement (the first is warm-up)"""
    env_steps: int = 5000
    """steps for the env-only measurements"""
    seeds: int = 4
    """trials in the batched measurements"""
    out: str = "docs/benchmarks.md"
    """where to write the report ('' to skip)"""
    cleanrl_script: Optional[str] = None
    """a local copy of CleanRL's ppo_continuous_action.py (ported to gymnasium 1.x) to time beside
    kippo's PPO; kippo ships none of CleanRL's code"""


def env_only(env_id: str, steps: int, mode: str) -> float:
    import gymnasium as gym

    from kippo.envs import TrialEnvs

    rng = np.random.default_rng(0)
    if mode == "kippo":
        envs = TrialEnvs(env_id, 1, 0.99)
        envs.reset([0])
        acts = rng.uniform(-1, 1, size=(steps, 1, envs.act_dim)).astype(np.float32)
        t = time.perf_counter()
        for i in range(steps):
            envs.step(acts[i])
        return steps / (time.perf_counter() - t)
    env = gym.make(env_id)
    if mode == "wrappers":  # CleanRL's make_env
        env = gym.wrappers.FlattenObservation(env)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        env = gym.wrappers.ClipAction(env)
        env = gym.wrappers.NormalizeObservation(env)
        env = gym.wrappers.TransformObservation(env, lambda o: np.clip(o, -10, 10), env.observation_space)
        env = gym.wrappers.NormalizeReward(env, gamma=0.99)
        env = gym.wrappers.TransformReward(env, lambda r: np.clip(r, -10, 10))
    env.reset(seed=0)
    acts = rng.uniform(-1, 1, size=(steps,) + env.action_space.shape).astype(np.float32)
    t = time.perf_counter()
    for i in range(steps):
        _, _, te, tr, _ = env.step(acts[i])
        if te or tr:
            env.reset()
    return steps / (time.perf_counter() - t)


def _one(env_id: str, algo: str, seeds: int, iterations: int) -> dict:
    """Runs in a child process: train a few iterations, report steady-state SPS and peak RSS."""
    from kippo.config import TrainConfig
    from kippo.trainer import train

    with tempfile.TemporaryDirectory() as d:
        cfg = TrainConfig(env_id=env_id, algo=algo, total_timesteps=2048 * iterations, run_dir=os.path.join(d, "r"),
                          seeds=list(range(1, seeds + 1)) if seeds > 1 else None, progress=False,
                          track_tensorboard=False, checkpoint_every=10**9)
        t = time.perf_counter()
        res = train(cfg)
        wall = time.perf_counter() - t
    rows = res[0].history[1:] or res[0].history
    sps = float(np.median([r["sps"] for r in rows]))
    return {"sps": sps, "wall_s": wall, "rollout_s": float(np.median([r["rollout_s"] for r in rows])),
            "update_s": float(np.median([r["update_s"] for r in rows])), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def training(env_id: str, algo: str, seeds: int, iterations: int) -> dict:
    cmd = [sys.executable, "-m", "kippo.bench", "--one", env_id, algo, str(seeds), str(iterations)]
    out = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if out.returncode != 0:
        raise RuntimeError(f"benchmark child failed: {' '.join(cmd)}\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def cleanrl(script: str, env_id: str, iterations: int) -> float:
    """Steady-state SPS of CleanRL's script: it prints cumulative `SPS: n` after each iteration;
    iterations after the first are timed from those prints (global step = i * 2048)."""
    with tempfile.TemporaryDirectory() as d:
        out = subprocess.run([sys.executable, os.path.abspath(script), "--env-id", env_id,
                              "--total-timesteps", str(2048 * iterations)], capture_output=True, text=True, cwd=d,
                             env={**os.environ, "PYTHONWARNINGS": "ignore"})
    sps = [int(line.split()[1]) for line in out.stdout.splitlines() if line.startswith("SPS:")]
    if out.returncode != 0 or len(sps) < 2:
        raise RuntimeError(f"CleanRL script failed or printed no SPS:\n{out.stderr[-2000:]}")
    elapsed = [2048 * (i + 1) / v for i, v in enumerate(sps)]
    return 2048 * (len(sps) - 1) / (elapsed[-1] - elapsed[0])


def machine() -> str:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import torch
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, torch {torch.__version__} "
            f"({torch.backends.cpu.get_cpu_capability()}), torch threads {torch.get_num_threads()} default / 1 used")


def write_section(path: str, name: str, body: str) -> None:
    """Replace the section `name` of the benchmarks file (between its markers), keeping the others:
    kippo bench and koopman_tools.bench each own one section of docs/benchmarks.md."""
    begin, end = f"<!-- {name}: begin -->", f"<!-- {name}: end -->"
    section = f"{begin}\n{body.strip()}\n{end}"
    text = open(path).read() if os.path.exists(path) else "# Benchmarks\n"
    if begin in text and end in text:
        text = text[:text.index(begin)] + section + text[text.index(end) + len(end):]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def run(cfg: BenchConfig) -> str:
    from rich.console import Console

    console = Console()
    lines = []
    started = time.strftime("%Y-%m-%d %H:%M")
    for env_id in cfg.envs:
        r = {}
        with console.status(f"{env_id}: env only") as status:
            for mode in ("bare", "wrappers", "kippo"):
                r[f"env_{mode}"] = env_only(env_id, cfg.env_steps, mode)
            if cfg.cleanrl_script:
                status.update(f"{env_id}: CleanRL's script")
                r["cleanrl"] = cleanrl(cfg.cleanrl_script, env_id, cfg.iterations)
            for algo in ("ppo", "kippo"):
                for n in (1, cfg.seeds):
                    status.update(f"{env_id}: {algo} x{n}")
                    r[f"{algo}_x{n}"] = training(env_id, algo, n, cfg.iterations)
        p1, k1 = r["ppo_x1"]["sps"], r["kippo_x1"]["sps"]
        pn, kn = r[f"ppo_x{cfg.seeds}"]["sps"], r[f"kippo_x{cfg.seeds}"]["sps"]
        block = [
            f"### {env_id}", "",
            "| measurement | steps/s | ratio |", "|---|---:|---|",
            f"| env only, bare (random actions) | {r['env_bare']:.0f} | 1.00 x bare |",
            f"| env only, CleanRL's wrapper stack | {r['env_wrappers']:.0f} | {r['env_wrappers'] / r['env_bare']:.2f} x bare |",
            f"| env only, kippo's vectorised statistics | {r['env_kippo']:.0f} | {r['env_kippo'] / r['env_bare']:.2f} x bare |",
            f"| PPO, 1 seed | {p1:.0f} | 1.00 |",
        ] + ([f"| CleanRL ppo_continuous_action.py, 1 seed | {r['cleanrl']:.0f} | kippo PPO = {p1 / r['cleanrl']:.2f} x CleanRL |"]
             if "cleanrl" in r else []) + [
            f"| KIPPO, 1 seed | {k1:.0f} | wall time {p1 / k1:.2f} x PPO's |",
            f"| PPO, {cfg.seeds} seeds batched (aggregate) | {pn:.0f} | {pn / p1:.2f} x PPO 1 seed |",
            f"| KIPPO, {cfg.seeds} seeds batched (aggregate) | {kn:.0f} | {kn / k1:.2f} x KIPPO 1 seed |",
            "",
            f"Peak RSS: PPO x{cfg.seeds} {r[f'ppo_x{cfg.seeds}']['peak_rss_mb']:.0f} MB, "
            f"KIPPO x{cfg.seeds} {r[f'kippo_x{cfg.seeds}']['peak_rss_mb']:.0f} MB "
            f"(1 seed: PPO {r['ppo_x1']['peak_rss_mb']:.0f} MB, KIPPO {r['kippo_x1']['peak_rss_mb']:.0f} MB). "
            f"1M steps x {cfg.seeds} seeds of KIPPO at this rate: {1e6 * cfg.seeds / kn / 60:.0f} min.", "",
            "Where an iteration's time goes (median seconds per iteration: rollout = env steps + policy "
            "forward; update = GAE, windows, 10 epochs x 32 minibatches):", "",
            "| run | rollout s | update s |", "|---|---:|---:|",
        ] + [f"| {k.replace('_x', ' x')} | {r[k]['rollout_s']:.2f} | {r[k]['update_s']:.2f} |"
             for k in ("ppo_x1", "kippo_x1", f"ppo_x{cfg.seeds}", f"kippo_x{cfg.seeds}")] + [
            "",
        ]
        console.print("\n".join(block))
        lines += block
    report = "\n".join([
        "## Training throughput", "",
        f"Written by `{' '.join(['kippo bench'] + sys.argv[2:])}` on {started}.", "",
        f"Machine: {machine()}.", "",
        "Ratios are measured in the same run, on the same machine; absolute numbers move with the load "
        "on a shared machine. Training SPS is the median over iterations after the first (warm-up), "
        "2048 steps per trial per iteration, CleanRL's defaults, CPU.", "",
    ] + lines)
    if cfg.out:
        write_section(cfg.out, "kippo.bench", report)
        console.print(f"wrote {cfg.out}")
    return report


def main(argv: list[str]) -> int:
    import tyro

    run(tyro.cli(BenchConfig, args=argv, prog="kippo bench"))
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["--one"]:
        env_id, algo, seeds, iterations = sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
        import warnings
        warnings.filterwarnings("ignore")
        print(json.dumps(_one(env_id, algo, seeds, iterations)))
    else:
        sys.exit(main(sys.argv[1:]))
