"""Adding agents to the zoo (maintainers): export a run's checkpoint into this folder, evaluate
it with frozen statistics, and rewrite index.json. Looking agents up is kippo.zoo."""

from __future__ import annotations

import os
from typing import Optional

from kippo import checkpoint as ckpt_mod
from kippo.checkpoint.format import git_commit
from kippo.agent.evaluate import EVAL_SEED, evaluate
from kippo.run.atomic import write_json
from kippo.zoo import HERE, INDEX, file_name, index


def export_run(run: str, out: str, commit: Optional[str] = None, allow_env_module: tuple[str, ...] = ()) -> dict:
    """Write run's checkpoint (a run directory or .pt) as an export to `out`; returns the export."""
    path = ckpt_mod.resolve_path(run)
    exp = ckpt_mod.export(ckpt_mod.load(path, allow_env_module=allow_env_module), source=os.path.abspath(path),
                          commit=git_commit() if commit is None else commit)
    ckpt_mod.save(exp, out)
    return exp


def add(runs: list[str], episodes: int = 10, seed: int = EVAL_SEED) -> list[dict]:
    """Export runs into the zoo (replacing an agent of the same env and algo), evaluate each with
    frozen statistics, and rewrite the index."""
    agents = {(a["env"], a["algo"]): a for a in index()}
    added = []
    for run in runs:
        ck = ckpt_mod.load(run)
        env, algo = ck["env"]["id"], ck["algo"]
        name = file_name(env, algo)
        out = os.path.join(HERE, name)
        export_run(run, out)
        ts = ck.get("train_state") or {}
        entry = {"env": env, "algo": algo, "seed": ck["config"]["seed"], "steps": int(ck["global_step"]),
                 "final_ewma": None if ts.get("ewma") is None else round(float(ts["ewma"]), 3),
                 "eval": evaluation(out, episodes, seed), "commit": git_commit(), "file": name,
                 "bytes": os.path.getsize(out)}
        agents[(env, algo)] = entry
        added.append(entry)
    _write(agents.values())
    return added


def reevaluate(episodes: Optional[int] = None, seed: Optional[int] = None) -> list[dict]:
    """Every shipped agent's eval columns again, with today's `kippo eval` (its episodes and seed
    kept unless given), the rest of the index as it was: after a change to how eval plays an
    episode, the index must say what `kippo eval` now gives."""
    agents = index()
    for a in agents:
        ev = a["eval"]
        a["eval"] = evaluation(os.path.join(HERE, a["file"]), episodes or ev["episodes"],
                               ev["seed"] if seed is None else seed)
    _write(agents)
    return agents


def verify_here() -> list[str]:
    """Replay every shipped agent's indexed eval episodes on this platform; where all of an agent's
    returns are the index's to its 3 decimals, record this platform in its eval's `also_exact_on`
    (tests/test_zoo.py then holds them exact here too). Returns the agents that differed."""
    agents, differ = index(), []
    here = platform()
    for a in agents:
        ev = a["eval"]
        rets = evaluate(os.path.join(HERE, a["file"]), episodes=ev["episodes"], seed=ev["seed"])
        if [round(float(r), 3) for r in rets] != ev["returns"]:
            differ.append(f"{a['env']}/{a['algo']}")
        elif here != ev["platform"] and here not in ev.get("also_exact_on", []):
            ev["also_exact_on"] = ev.get("also_exact_on", []) + [here]
    _write(agents)
    return differ


def evaluation(path: str, episodes: int, seed: int) -> dict:
    """The index's eval columns: `kippo eval PATH --episodes N --seed S` (episode i resets a fresh
    env with seed + i), and the platform it ran on (a chaotic env's returns are exact only there)."""
    rets = evaluate(path, episodes=episodes, seed=seed)
    return {"episodes": episodes, "seed": seed, "mean": round(float(rets.mean()), 3),
            "std": round(float(rets.std()), 3), "returns": [round(float(r), 3) for r in rets],
            "commit": git_commit(), "platform": platform()}


def platform() -> dict:
    """What a float-exact replay depends on: the libraries and the CPU's instruction set."""
    import gymnasium  # here, not at the top: only a maintainer's evaluation records the versions
    import mujoco  # here, not at the top: only a maintainer's evaluation records the versions
    import numpy  # here, not at the top: only a maintainer's evaluation records the versions
    import torch  # here, not at the top: only a maintainer's evaluation records the versions
    return {"torch": torch.__version__, "numpy": numpy.__version__, "gymnasium": gymnasium.__version__,
            "mujoco": mujoco.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability()}


def _write(agents) -> None:
    ordered = sorted(agents, key=lambda a: (a["env"], a["algo"]))
    write_json(INDEX, {"about": "agents shipped with kippo; see kippo/zoo/__init__.py", "agents": ordered})
