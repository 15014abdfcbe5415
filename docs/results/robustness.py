"""The robustness audit of the six KIPPO/PPO zoo pairs (koopman_tools.robustness): per env and
agent, the deterministic return of 10 episodes under observation and action noise of sizes 0,
0.01, 0.03, 0.1, 0.3, and KIPPO's latent CTE(20) under the observation noise; each pair compared
episode by episode (same reset seeds, same noise draws). Writes

    docs/results/robustness.json   every number (the audits and the comparisons)
    docs/results/robustness.png    return and CTE against sigma, one row per env
    docs/results/robustness.md     the tables and one sentence per comparison, between the
                                   `robustness: begin/end` markers (the reading above them is
                                   written by hand and kept)

Seed 12345 is the zoo index's evaluation seed; the script checks that each sigma = 0 row is
`kippo eval`'s return on this machine (episode by episode) and counts the episodes in which the
index's (computed where the agents were exported) agree. Run (about 5-15 minutes on 2 cores):

    nice -n 5 uv run python docs/results/robustness.py
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time

import numpy as np
import torch

from kippo.run.sections import write_section
from kippo.evaluate import evaluate
from kippo.run.atomic import write_text
from kippo.zoo import index
from koopman_tools.report import jsonable
from koopman_tools.robustness import SIGMAS, audit, compare, plot_robustness_grid, verdict_text

HERE = os.path.dirname(os.path.abspath(__file__))
ENVS = ["InvertedPendulum-v4", "Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "LunarLanderContinuous-v3",
        "BipedalWalker-v3"]
COMMAND = "nice -n 5 uv run python docs/results/robustness.py"
HEADER = """# Robustness of the zoo agents to observation and action noise

`kippo inspect CHECKPOINT --against OTHER` audits one pair; this page is the six KIPPO/PPO zoo pairs,
written by `docs/results/robustness.py` (the definitions: `koopman_tools/robustness.py`).
"""


def _ci(ci) -> str:
    return "–" if ci is None else f"[{ci[0]:.4g}, {ci[1]:.4g}]"


def _pts(x: float) -> str:
    """A fraction as signed percentage points, never "-0"."""
    return f"{round(100 * x):+d}"


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.0f} %"


def returns_table(results: dict) -> str:
    """env, agent, sigma -> return mean [95 % CI] ± std and retained, per kind; CTE under obs noise."""
    h_max = next(iter(results.values()))["audits"][0]["h_max"]
    lines = [f"| env | agent | σ | obs noise: return mean [95 % CI] (std) | kept | CTE({h_max}) | action noise: return "
             "mean [95 % CI] (std) | kept |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for env, r in results.items():
        for a in r["audits"]:
            for o, u in zip(a["obs"], a["action"]):
                cte = "–" if o["cte"] is None else f"{o['cte']:.4f}"
                lines.append(f"| {env} | {a['label']} | {o['sigma']:g} | {o['mean']:.1f} {_ci(o['ci'])} ({o['std']:.1f}) | "
                             f"{_pct(o['retained'])} | {cte} | {u['mean']:.1f} {_ci(u['ci'])} ({u['std']:.1f}) | "
                             f"{_pct(u['retained'])} |")
    return "\n".join(lines)


def comparison_table(results: dict) -> str:
    """env, sigma > 0 -> KIPPO's kept fraction minus PPO's, with its interval and verdict, per kind."""
    lines = ["| env | σ | obs noise: kept KIPPO − PPO [95 % CI] | verdict | action noise: kept KIPPO − PPO [95 % CI] "
             "| verdict |", "|---|---:|---:|---|---:|---|"]
    for env, r in results.items():
        c = r["comparison"]
        for o, u in zip(c["obs"], c["action"]):
            if o["sigma"] == 0:
                continue
            cells = [f"{_pts(x['difference'])} points [{_pts(x['ci'][0])}, {_pts(x['ci'][1])}] | "
                     f"{x['verdict'] + ' keeps more' if x['verdict'] else 'no difference shown'}"
                     if x["difference"] is not None else "– | –" for x in (o, u)]
            lines.append(f"| {env} | {o['sigma']:g} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def sentences(results: dict, sigmas=(0.1, 0.3)) -> str:
    out = []
    for env, r in results.items():
        lines = [verdict_text(r["comparison"], kind, s) for kind in ("obs", "action") for s in sigmas]
        out.append(f"- **{env}**: " + "; ".join(lines) + ".")
    return "\n".join(out)


def eval_check(results: dict) -> str:
    """Sentences on whether every sigma = 0 row is `kippo eval` on this machine: exactly, episode by
    episode (`kippo eval` of episode i alone, a fresh env), and for the agents where `kippo eval`'s
    own N-episode run (one env reset N times) differs, say so: that env's reset is not clean. Then
    how many episodes the zoo index's eval returns (computed where the agents were exported)
    reproduce: where they do not, float rounding alone has moved a chaotic episode, the floor
    against which small-sigma differences are read."""
    alone_bad, reused_bad, agree, total, moved = [], [], 0, 0, []
    for env, r in results.items():
        for a in r["audits"]:
            name, n, seed = f"zoo:{env}/{a['algo']}", a["episodes"], a["seed"]
            mine = np.asarray(a["obs"][0]["returns"])
            alone = np.array([evaluate(name, episodes=1, seed=seed + i)[0] for i in range(n)])
            if not np.array_equal(mine, alone):
                alone_bad.append(f"{env}/{a['algo']}")
            reused = evaluate(name, episodes=n, seed=seed)
            if not np.array_equal(alone, reused):
                reused_bad.append(f"{env}/{a['algo']} (first at episode index {int(np.argmax(alone != reused))}, 0-based)")
            ev = next(x for x in index() if x["env"] == env and x["algo"] == a["algo"])["eval"]
            if ev["seed"] == seed and ev["episodes"] == n:
                d = np.abs(np.round(reused, 3) - np.asarray(ev["returns"]))
                agree, total = agree + int((d < 1.5e-3).sum()), total + len(d)
                moved += d[d >= 1.5e-3].tolist()
    n_agents = sum(len(r["audits"]) for r in results.values())
    out = [f"Every σ = 0 row is `kippo eval`'s returns on this machine, exactly, episode by episode (`kippo eval` "
           f"of episode i alone; {n_agents} agents checked)." if not alone_bad else
           f"σ = 0 differs from `kippo eval` of each episode alone for {', '.join(alone_bad)}: a bug."]
    if reused_bad:
        out.append(f"`kippo eval`'s own {n}-episode run, one env reset {n} times, differs from its episodes run alone "
                   f"for {', '.join(reused_bad)}: that env does not reset cleanly, so there an eval episode depends on "
                   "the episodes before it, not on its seed alone; the audit gives every episode a fresh env.")
    if total:
        out.append(f"The zoo index's eval returns (`kippo zoo`, same seeds, computed where the agents were exported) "
                   f"agree with `kippo eval` here in {agree} of {total} episodes"
                   + (f"; in the others float rounding alone moved the return by {np.median(moved):.0f} (median; up "
                      f"to {np.max(moved):.0f}): differences of that size at small σ are no effect of the noise."
                      if moved else "."))
    return " ".join(out)


def _boxes(results: dict) -> str:
    """Which half-widths the action noise was scaled by, per env."""
    hw = {env: r["audits"][0]["action_half_width"] for env, r in results.items()}
    groups: dict = {}
    for env, h in hw.items():
        groups.setdefault(", ".join(f"{x:g}" for x in sorted(set(h))), []).append(env)
    return "; ".join(f"half-width {k}: {', '.join(v)}" for k, v in groups.items())


def section(results: dict, wall: float, per_agent: dict) -> str:
    a0 = next(iter(results.values()))["audits"][0]
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE).stdout.strip()
    check = eval_check(results)
    slowest = max(per_agent, key=per_agent.get)
    return "\n\n".join([
        f"Command: `{COMMAND}` (commit {commit}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, torch threads 1): **wall time {wall / 60:.1f} min** for {len(per_agent)} agents × "
        f"{a0['episodes']} episodes × {len(a0['sigmas'])} σ × 2 noise kinds (σ = 0 run once per agent; slowest "
        f"agent {slowest}, {per_agent[slowest]:.0f} s). Seeds {a0['seed']}…{a0['seed'] + a0['episodes'] - 1} (episode i "
        f"resets with {a0['seed']} + i). {check}",
        "**Definitions.** Observation noise: N(0, σ²) added to the normalised observation (after the frozen "
        "statistics and the [−10, 10] clip, clipped again), so σ is in units of each input's training-time std. "
        "Action noise: σ × the action box's half-width × N(0, 1) added to the policy's mean action before the "
        f"env's clip ({_boxes(results)}). Each episode has its own noise "
        "stream, the same draws at every σ and for both agents of a pair. \"Kept\": mean over episodes of 1 + "
        "(R_i(σ) − R_i(0)) / |mean R(0)|, the fraction of the agent's own noise-free return it keeps. "
        f"CTE({a0['h_max']}): KIPPO's latent model on the noise-free rollout's windows, its encoder fed the window "
        "start plus noise of the same σ, the targets clean. Intervals: 95 % bootstrap percentile intervals over "
        f"the {a0['episodes']} episodes; the comparison pairs episode i of KIPPO with episode i of PPO (same reset "
        "seed and noise draws).",
        "### Return and CTE per env, agent and σ", returns_table(results),
        "### KIPPO against PPO: the kept fractions' difference (positive: KIPPO keeps more)", comparison_table(results),
        "### The same, as sentences (σ = 0.1 and 0.3)", sentences(results),
        "![robustness](robustness.png)"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--envs", nargs="*", default=ENVS)
    p.add_argument("--out", default=HERE, help="directory of the three files (default: docs/results)")
    args = p.parse_args()
    torch.set_num_threads(1)
    results, per_agent = {}, {}
    t0 = time.perf_counter()
    for env in args.envs:
        audits = []
        for algo in ("kippo", "ppo"):
            a = audit(f"zoo:{env}/{algo}", SIGMAS, args.episodes, args.seed, label=algo.upper())
            per_agent[f"{env}/{algo}"] = a["wall_s"]
            print(f"{env}/{algo}: {a['wall_s']:.1f} s", flush=True)
            audits.append(a)
        results[env] = {"audits": audits, "comparison": compare(audits[0], audits[1], args.seed)}
    wall = time.perf_counter() - t0
    os.makedirs(args.out, exist_ok=True)
    write_text(os.path.join(args.out, "robustness.json"),
               json.dumps(jsonable({"command": COMMAND, "wall_s": wall, "results": results}), indent=1))
    plot_robustness_grid({env: r["audits"] for env, r in results.items()}, os.path.join(args.out, "robustness.png"))
    md = os.path.join(args.out, "robustness.md")
    if not os.path.exists(md):
        write_text(md, HEADER)
    write_section(md, "robustness", section(results, wall, per_agent))
    print(f"wrote {md} ({wall / 60:.1f} min)")


if __name__ == "__main__":
    main()
