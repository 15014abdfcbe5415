"""`kippo bench` (`python -m benchmarks training`): steps per second, measured in one run on one machine, printed as ratios and
written to docs/benchmarks.md. A benchmark, not a test: the machines are shared and noisy, so
only ratios measured side by side mean anything.

Measured per environment: the env alone with random actions (bare, with CleanRL's gymnasium
wrapper stack, with kippo's vectorised statistics), single-seed PPO and KIPPO, and 4-seed PPO and
KIPPO (aggregate steps/s over the worker processes `kippo train --seeds` uses). Each training
measurement runs in its own process tree for a few iterations; the first iteration (warm-up) is
not counted. `--against REV` measures a second checkout (a git worktree of REV) measurement by
measurement in the same run, so before/after is a ratio taken minutes apart under the same load.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Optional

import gymnasium as gym
import numpy as np
from rich.console import Console

from benchmarks import floor as bench_floor
from benchmarks.report import command, machine, parse, read_section, write_section  # noqa: F401 - read_section: the docs' tests
from kippo.envs import TrialEnvs, check_env_id
from kippo.errors import ConfigError
from kippo.run.procs import cores

# the measuring code of one training, run as a script on either checkout's packages (PYTHONPATH)
ONE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "training_one.py")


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
    against: tuple[str, ...] = ()
    """git revisions (e.g. main, HEAD~3) to measure beside this checkout in the same run, each
    from a temporary worktree, measurement by measurement"""
    repeats: int = 1
    """measure each training this many times, the checkouts alternating, and report the median
    (a shared machine drifts by tens of percent over minutes: alternating repeats cancel it)"""


def env_only(env_id: str, steps: int, mode: str) -> float:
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


def _supports(root: Optional[str], options: dict) -> bool:
    """Whether the checkout at root (None: this one) has these TrainConfig fields (an --against
    checkout from before --spare-core or --kernels does not: its KIPPO is its one-core KIPPO)."""
    if root is None or not options:
        return True
    try:
        with open(os.path.join(root, "kippo", "config.py")) as f:
            text = f.read()
    except OSError:
        return False
    return all(re.search(rf"^\s+{name}: ", text, re.M) for name in options)


def training(env_id: str, algo: str, seeds: int, iterations: int, root: Optional[str] = None, **options) -> dict:
    """One measurement in a fresh process, of this checkout or of the checkout at `root`;
    options: TrainConfig fields (this checkout's)."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    if root is not None:  # the other checkout's packages first on the path
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    # this file's measuring code, run on the other checkout's packages (PYTHONPATH): every checkout
    # is measured the same way, whatever its own bench did
    cmd = [sys.executable, ONE, env_id, algo, str(seeds), str(iterations)] + [f"{k}={v}" for k, v in options.items()]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=root)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark child failed: {' '.join(cmd)} (in {root or 'this checkout'})\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


class Worktree:
    """A temporary git worktree of `rev` (detached), removed afterwards."""

    def __init__(self, rev: str):
        repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        git = lambda *a: subprocess.run(["git", "-C", repo, *a], capture_output=True, text=True)
        sha = git("rev-parse", "--short", rev)
        if sha.returncode != 0:
            raise ConfigError(f"--against {rev!r}: not a git revision of {repo} ({sha.stderr.strip()}); "
                              "give a branch, tag or commit, e.g. --against main")
        self.rev, self.sha, self.repo, self.git = rev, sha.stdout.strip(), repo, git
        self.path = tempfile.mkdtemp(prefix=f"kippo-bench-{self.sha}-")

    def __enter__(self) -> "Worktree":
        out = self.git("worktree", "add", "--detach", self.path, self.sha)
        if out.returncode != 0:
            raise RuntimeError(f"git worktree add failed: {out.stderr.strip()}")
        return self

    def __exit__(self, *exc) -> None:
        self.git("worktree", "remove", "--force", self.path)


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


# issue 35's targets: (figure, target text, value from the results, unit); r_by_env: env -> results
def targets(r_by_env: dict, cleanrl_sps: Optional[float], seeds: int, base: Optional[dict]) -> list[tuple]:
    r = r_by_env["Hopper-v4"]
    p1, k1, k1c, pn, kn = (r[k]["sps"] for k in ("ppo_x1", "kippo_x1", "kippo_x1_onecore", f"ppo_x{seeds}",
                                                  f"kippo_x{seeds}"))
    out = [
        ("KIPPO / PPO wall time, 1 seed, one core (--spare-core off)", "<= 1.6x", p1 / k1c, "x"),
        ("KIPPO / PPO wall time, 1 seed, with the spare core (the default)", "<= 1.25x", p1 / k1, "x"),
        (f"KIPPO {seeds} x 1M steps wall (min; aggregate steps/s)", "<= 20 min (>= 3,500 steps/s)",
         1e6 * seeds / kn / 60, "min"),
    ]
    if "HalfCheetah-v4" in r_by_env:
        out.append((f"HalfCheetah-v4 KIPPO (H 10), {seeds} x 1M steps wall", "<= 40 min",
                    1e6 * seeds / r_by_env["HalfCheetah-v4"][f"kippo_x{seeds}"]["sps"] / 60, "min"))
    if base is not None:
        out += [("PPO 1 seed, this checkout / the first --against", ">= 0.95x (not slower, within noise)",
                 p1 / base["ppo_x1"]["sps"], "x"),
                (f"PPO {seeds} seeds, this checkout / the first --against", ">= 0.95x (not slower, within noise)",
                 pn / base[f"ppo_x{seeds}"]["sps"], "x")]
    out += [
        ("1-seed PPO vs CleanRL's script", ">= 1.5x", p1 / cleanrl_sps if cleanrl_sps else None, "x"),
        (f"memory, {seeds}-seed KIPPO (MB: PSS summed over its processes; a checkout that does not report "
         "PSS: its peak RSS)", "<= 1,024 MB", _memory(r[f"kippo_x{seeds}"]), "MB"),
    ]
    return out


def at_floor(r_by_env: dict, floors: dict, seeds: int, workers: int) -> dict:
    """What the speed targets' figures would be if the representation's update ran at its floor
    (its GEMMs at this core's rate plus the fast tanh, `benchmarks.floor`) and everything else took
    what it took in this run: the best the issue's lever 2 (the representation near the matmul rate)
    can give on this CPU with this arithmetic. A target this misses is out of reach here whatever
    the representation's code does. r_by_env: env -> one checkout's results; floors: env -> floor
    seconds per iteration (fast); workers: the worker processes several seeds train on.

    One seed: KIPPO's iteration less the representation's measured share (KIPPO's one-core update
    less PPO's) plus the floor; with the spare core, the update's work (PPO's share plus the floor)
    split evenly over two cores, no hand-off. Several seeds: a worker's iteration (2048 steps of
    each of its seeds / aggregate steps/s) with its representation share (KIPPO's update less PPO's,
    both of that many seeds) replaced by its seeds' floors."""
    out = {}
    r = r_by_env.get("Hopper-v4")
    if r is None or "Hopper-v4" not in floors:
        return out
    fl = floors["Hopper-v4"]
    it = lambda k: 2048 / r[k]["sps"]  # seconds per iteration, one seed
    rep1 = r["kippo_x1_onecore"]["update_s"] - r["ppo_x1"]["update_s"]
    out["one core"] = (it("kippo_x1_onecore") - rep1 + fl) / it("ppo_x1")
    ppo_share = r["ppo_x1"]["update_s"]
    out["spare core"] = (it("kippo_x1") - r["kippo_x1"]["update_s"] + (ppo_share + fl) / 2) / it("ppo_x1")

    def several(rr: dict, floor_s: float) -> float:  # minutes for seeds x 1M at the floor
        t_w = 2048 * seeds / rr[f"kippo_x{seeds}"]["sps"]  # one worker's iteration, seconds
        rep_w = rr[f"kippo_x{seeds}"]["update_s"] - rr[f"ppo_x{seeds}"]["update_s"]
        t_w = t_w - rep_w + seeds / workers * floor_s
        return 1e6 / 2048 * t_w / 60  # 1M steps of each seed: 1e6 / 2048 worker iterations

    out["seeds"] = several(r, fl)
    if "HalfCheetah-v4" in r_by_env and "HalfCheetah-v4" in floors:
        out["halfcheetah"] = several(r_by_env["HalfCheetah-v4"], floors["HalfCheetah-v4"])
    return out


def _median(results: list[dict]) -> dict:
    """Each number's median over repeated measurements of one training."""
    return {k: float(np.median([x[k] for x in results])) if isinstance(results[0][k], (int, float)) else results[0][k]
            for k in results[0]}


def _memory(m: dict) -> float:
    pss = m.get("pss_mb")
    return pss if pss is not None and pss == pss else m["peak_rss_mb"]


_LIMITS = {"<= 1.6x": lambda v: v <= 1.6, "<= 1.25x": lambda v: v <= 1.25,
           "<= 20 min (>= 3,500 steps/s)": lambda v: v <= 20, "<= 40 min": lambda v: v <= 40,
           ">= 0.95x (not slower, within noise)": lambda v: v >= 0.95, ">= 1.5x": lambda v: v >= 1.5,
           "<= 1,024 MB": lambda v: v <= 1024}


def _fmt(v: Optional[float], unit: str) -> str:
    if v is None:
        return "not measured"
    return f"{v:.2f}x" if unit == "x" else f"{v:.0f} {unit}"


def run(cfg: BenchConfig) -> str:
    console = Console()
    lines = []
    started = time.strftime("%Y-%m-%d %H:%M")
    with contextlib.ExitStack() as stack:
        others = [stack.enter_context(Worktree(rev)) for rev in cfg.against]
        sides = [("this checkout", None)] + [(o.rev if o.rev == o.sha else f"{o.rev} ({o.sha})", o.path)
                                             for o in others]
        cleanrl_sps = None
        by_env: dict[str, dict] = {}
        floors: list = []
        achieved: dict[str, dict] = {}
        for env_id in cfg.envs:
            r: dict[str, dict] = {name: {} for name, _ in sides}
            with console.status(f"{env_id}: env only") as status:
                env = {mode: env_only(env_id, cfg.env_steps, mode) for mode in ("bare", "wrappers", "kippo")}
                if cfg.cleanrl_script:
                    status.update(f"{env_id}: CleanRL's script")
                    env["cleanrl"] = cleanrl(cfg.cleanrl_script, env_id, cfg.iterations)
                    if env_id == "Hopper-v4":
                        cleanrl_sps = env["cleanrl"]
                status.update(f"{env_id}: the representation's floor")
                floors.append(bench_floor.measure(env_id))  # first, on a core nothing else uses
                onecore, comp = ({"spare_core": "off"}, "_onecore"), ({"kernels": "compiled"}, "_compiled")
                for algo, n, (options, suffix) in (("ppo", 1, ({}, "")), ("kippo", 1, ({}, "")), ("kippo", 1, onecore),
                                                   ("kippo", 1, comp), ("ppo", cfg.seeds, ({}, "")),
                                                   ("kippo", cfg.seeds, ({}, "")), ("kippo", cfg.seeds, comp)):
                    key = f"{algo}_x{n}{suffix}"
                    got: dict[str, list] = {}
                    for rep in range(cfg.repeats):
                        for name, root in reversed(sides):  # the other checkout first, then this one
                            if not _supports(root, options):  # an older checkout: one core and one arithmetic
                                continue
                            status.update(f"{env_id}: {key} ({name}, {rep + 1}/{cfg.repeats})")
                            got.setdefault(name, []).append(training(env_id, algo, n, cfg.iterations, root,
                                                                     **options))
                    for name, root in sides:
                        if name in got:
                            r[name][key] = _median(got[name])
                        elif "spare_core" in options:  # an older checkout's KIPPO on one core is its KIPPO
                            r[name][key] = r[name][f"{algo}_x{n}"]
            block = _env_block(env_id, env, r, sides, cfg.seeds)
            console.print("\n".join(block))
            lines += block
            by_env[env_id] = r
            rep = lambda x: x["kippo_x1_onecore"]["update_s"] - x["ppo_x1"]["update_s"]
            achieved[env_id] = {"fast": rep(r[sides[0][0]])}
            if len(sides) > 1:
                achieved[env_id]["reference"] = rep(r[sides[1][0]])
        floor_block = bench_floor.report(floors, achieved)
        console.print("\n".join(floor_block))
        lines += floor_block
        if "Hopper-v4" in by_env:
            block = _targets_block(by_env, sides, cleanrl_sps, cfg.seeds,
                                   {f.env_id: f.floor_s("fast") for f in floors})
            console.print("\n".join(block))
            lines += block
    argv = command("training", cfg)
    report = "\n".join([
        "## Training throughput", "",
        f"Written by `{argv}` on {started}.", "",
        f"Machine: {machine()}.", "",
        "Ratios are measured in the same run, on the same machine; absolute numbers move with the load "
        "on a shared machine. Training SPS is the median over iterations after the first (warm-up), "
        "2048 steps per trial per iteration, CleanRL's defaults, CPU. Several seeds: the aggregate over "
        "the worker processes `kippo train --seeds` starts (one per core)."
        + (f" Each training measured {cfg.repeats} times, the checkouts alternating: the median." if cfg.repeats > 1
           else ""), "",
    ] + lines)
    if cfg.out:
        write_section(cfg.out, "benchmarks.training", report)
        console.print(f"wrote {cfg.out}")
    return report


def _env_block(env_id: str, env: dict, r: dict, sides: list, seeds: int) -> list[str]:
    names = [n for n, _ in sides]
    head = "| measurement | " + " | ".join(f"{n} steps/s" for n in names) + " |"
    rows = [f"### {env_id}", "", head, "|---|" + "---:|" * len(names),
            f"| env only, bare (random actions) | {env['bare']:.0f} |" + " |" * (len(names) - 1),
            f"| env only, CleanRL's wrapper stack | {env['wrappers']:.0f} |" + " |" * (len(names) - 1),
            f"| env only, kippo's vectorised statistics | {env['kippo']:.0f} |" + " |" * (len(names) - 1)]
    if "cleanrl" in env:
        rows.append(f"| CleanRL ppo_continuous_action.py, 1 seed | {env['cleanrl']:.0f} |" + " |" * (len(names) - 1))
    for key, what in (("ppo_x1", "PPO, 1 seed"), ("kippo_x1", "KIPPO, 1 seed (the default: the spare core)"),
                      ("kippo_x1_onecore", "KIPPO, 1 seed, one core (--spare-core off; older checkouts: KIPPO, 1 seed)"),
                      ("kippo_x1_compiled", "KIPPO, 1 seed, --kernels compiled"),
                      (f"ppo_x{seeds}", f"PPO, {seeds} seeds (aggregate)"),
                      (f"kippo_x{seeds}", f"KIPPO, {seeds} seeds (aggregate)"),
                      (f"kippo_x{seeds}_compiled", f"KIPPO, {seeds} seeds (aggregate), --kernels compiled")):
        rows.append(f"| {what} | " + " | ".join(f"{r[n][key]['sps']:.0f}" if key in r[n] else "" for n in names)
                    + " |")
    rows += ["", "Ratios (each checkout's own):", "", "| ratio | " + " | ".join(names) + " |",
             "|---|" + "---:|" * len(names)]
    ratio = {
        "KIPPO wall time / PPO's, 1 seed": lambda x: x["ppo_x1"]["sps"] / x["kippo_x1"]["sps"],
        "KIPPO wall time / PPO's, 1 seed, one core": lambda x: x["ppo_x1"]["sps"] / x["kippo_x1_onecore"]["sps"],
        f"PPO {seeds} seeds / 1 seed": lambda x: x[f"ppo_x{seeds}"]["sps"] / x["ppo_x1"]["sps"],
        f"KIPPO {seeds} seeds / 1 seed": lambda x: x[f"kippo_x{seeds}"]["sps"] / x["kippo_x1"]["sps"],
    }
    if "cleanrl" in env:
        ratio["PPO 1 seed / CleanRL's script"] = lambda x: x["ppo_x1"]["sps"] / env["cleanrl"]
    for what, f in ratio.items():
        rows.append(f"| {what} | " + " | ".join(f"{f(r[n]):.2f}x" for n in names) + " |")
    for other in names[1:]:
        rows += ["", f"Speed-up of this checkout over {other} (same run): "
                 + ", ".join(f"{k.replace('_x', ' x')} {r[names[0]][k]['sps'] / r[other][k]['sps']:.2f}x"
                             for k in r[names[0]] if k in r[other]) + "."]
    rows += ["", "Memory (MB: PSS summed over the processes at the end / peak RSS summed, shared pages counted in "
             "each process) and where an iteration's time goes (median seconds; rollout = env steps + policy "
             "forward, update = GAE, windows, 10 epochs x 32 minibatches; several seeds: one worker's):", "",
             "| run | " + " | ".join(f"{n}: PSS / RSS / rollout s / update s" for n in names) + " |",
             "|---|" + "---|" * len(names)]
    pss = lambda m: f"{m['pss_mb']:.0f}" if m.get("pss_mb") is not None and m["pss_mb"] == m["pss_mb"] else "-"
    for k in r[names[0]]:
        rows.append(f"| {k.replace('_x', ' x')} | " + " | ".join(
            f"{pss(r[n][k])} / {r[n][k]['peak_rss_mb']:.0f} / {r[n][k]['rollout_s']:.2f} / {r[n][k]['update_s']:.2f}"
            if k in r[n] else "-" for n in names) + " |")
    return rows + [""]


def _targets_block(by_env: dict, sides: list, cleanrl_sps: Optional[float], seeds: int,
                   floors: Optional[dict] = None) -> list[str]:
    names = [n for n, _ in sides]
    base = by_env["Hopper-v4"][names[1]] if len(names) > 1 else None
    figs = {n: targets({e: r[n] for e, r in by_env.items()}, cleanrl_sps, seeds, base if n == names[0] else None)
            for n in names}
    bound = at_floor({e: r[names[0]] for e, r in by_env.items()}, floors or {}, seeds, min(seeds, cores()))
    bound_of = {"<= 1.6x": bound.get("one core"), "<= 1.25x": bound.get("spare core"),  # target -> its floor figure
                "<= 20 min (>= 3,500 steps/s)": bound.get("seeds"), "<= 40 min": bound.get("halfcheetah")}
    rows = ["### Targets (issue 35)", "",
            "The last column is `at_floor`: the figure if this checkout's representation ran at its floor (the "
            "section above: its GEMMs at this core's rate plus the fast tanh) and everything else took what it "
            "took here; with the spare core, the update's work split evenly over both cores. A target that "
            "column misses is out of this CPU's reach with this arithmetic, whatever the representation's code "
            "does.", "",
            "| figure | target | " + " | ".join(names) + " | this checkout | at the floor |",
            "|---|---|" + "---:|" * len(names) + "---|---:|"]
    for what, target, _, unit in figs[names[0]]:
        vals = [next((f[2] for f in figs[n] if f[0] == what), None) for n in names]
        if unit == "min":
            cells = [f"{v:.0f} min ({1e6 * seeds / v / 60:.0f} steps/s)" if v else "-" for v in vals]
        else:
            cells = [_fmt(v, unit) for v in vals]
        v0 = vals[0]
        verdict = "not measured" if v0 is None else ("pass" if _LIMITS[target](v0) else "miss")
        b = bound_of.get(target)
        cell = ""
        if b is not None:
            reach = "within" if _LIMITS[target](b) else "out of"
            cell = (f"{_fmt(b, unit)} ({reach} reach)" if unit == "x"
                    else f"{b:.0f} min ({1e6 * seeds / b / 60:.0f} steps/s; {reach} reach)")
        rows.append(f"| {what} | {target} | " + " | ".join(cells) + f" | {verdict} | {cell} |")
    return rows + [""]


def main(argv: list[str]) -> int:
    cfg = parse(BenchConfig, argv, "training")
    for env_id in cfg.envs:  # a clear one-line error for an unknown id, before any measurement
        check_env_id(env_id).close()
    run(cfg)
    return 0

