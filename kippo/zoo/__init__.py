"""Trained agents that ship with kippo: exported checkpoints (kippo.checkpoint.export) with an index.

A user audits or watches a real model seconds after cloning: `kippo view zoo:Hopper-v4`,
`koopman_tools.load("zoo:Hopper-v4/ppo")`, `kippo zoo` to list them. A name is
`zoo:ENV` (the KIPPO agent) or `zoo:ENV/ALGO`. The files sit beside this module, one per agent
(`<env>__<algo>.pt`), and `index.json` says what each is: env, algo, seed, steps, the training's
final EWMA, the return `kippo eval` gives with the index's episodes and seed, the commit.

`kippo zoo --add RUN_DIR ...` (maintainers) exports runs into this folder and evaluates them.
"""

from __future__ import annotations

import json
import os
import subprocess
from typing import Optional

PREFIX = "zoo:"
HERE = os.path.dirname(os.path.abspath(__file__))
INDEX = os.path.join(HERE, "index.json")
DEFAULT_ALGO = "kippo"


def is_name(path) -> bool:
    return isinstance(path, str) and path.startswith(PREFIX)


def index() -> list[dict]:
    """The shipped agents, one dict each (see the module docstring)."""
    if not os.path.exists(INDEX):
        return []
    with open(INDEX, encoding="utf-8") as f:
        return json.load(f)["agents"]


def _parse(name: str) -> tuple[str, str]:
    body = name[len(PREFIX):]
    env, _, algo = body.partition("/")
    return env, (algo or DEFAULT_ALGO)


def resolve(name: str) -> str:
    """The file of the agent `zoo:ENV[/ALGO]`; ZooError listing what ships when there is none."""
    from kippo.checkpoint import CheckpointError

    env, algo = _parse(name)
    for a in index():
        if a["env"] == env and a["algo"] == algo:
            return os.path.join(HERE, a["file"])
    have = ", ".join(f"zoo:{a['env']}/{a['algo']}" for a in index()) or "none"
    raise CheckpointError(f"no shipped agent {name!r} (env {env!r}, algo {algo!r}); shipped: {have}. "
                          "`kippo zoo` lists them")


def file_name(env: str, algo: str) -> str:
    return f"{env}__{algo}.pt"


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE,
                              timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def export_run(run: str, out: str, commit: Optional[str] = None) -> dict:
    """Write run's checkpoint (a run directory or .pt) as an export to `out`; returns the export."""
    from kippo import checkpoint as ckpt_mod

    path = ckpt_mod.resolve_path(run)
    exp = ckpt_mod.export(ckpt_mod.load(path), source=os.path.abspath(path),
                          commit=git_commit() if commit is None else commit)
    ckpt_mod.save(exp, out)
    return exp


def add(runs: list[str], episodes: int = 10, seed: int = 12345) -> list[dict]:
    """Export runs into the zoo (replacing an agent of the same env and algo), evaluate each with
    frozen statistics, and rewrite the index."""
    from kippo import checkpoint as ckpt_mod
    from kippo.atomic import write_json
    from kippo.evaluate import evaluate

    agents = {(a["env"], a["algo"]): a for a in index()}
    added = []
    for run in runs:
        ck = ckpt_mod.load(run)
        env, algo = ck["env"]["id"], ck["algo"]
        name = file_name(env, algo)
        out = os.path.join(HERE, name)
        export_run(run, out)
        rets = evaluate(out, episodes=episodes, seed=seed)
        ts = ck.get("train_state") or {}
        entry = {"env": env, "algo": algo, "seed": ck["config"]["seed"], "steps": int(ck["global_step"]),
                 "final_ewma": None if ts.get("ewma") is None else round(float(ts["ewma"]), 3),
                 "eval": {"episodes": episodes, "seed": seed, "mean": round(float(rets.mean()), 3),
                          "std": round(float(rets.std()), 3), "returns": [round(float(r), 3) for r in rets]},
                 "commit": git_commit(), "file": name, "bytes": os.path.getsize(out)}
        agents[(env, algo)] = entry
        added.append(entry)
    ordered = sorted(agents.values(), key=lambda a: (a["env"], a["algo"]))
    write_json(INDEX, {"about": "agents shipped with kippo; see kippo/zoo/__init__.py", "agents": ordered})
    return added
