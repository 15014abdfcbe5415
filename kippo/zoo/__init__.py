"""Trained agents that ship with kippo: exported checkpoints (kippo.checkpoint.export) with an index.

A user audits or watches a real model seconds after cloning: `kippo view zoo:Hopper-v4`,
`koopman_tools.load("zoo:Hopper-v4/ppo")`, `kippo zoo` to list them. A name is
`zoo:ENV` (the KIPPO agent) or `zoo:ENV/ALGO`. The files sit beside this module, one per agent
(`<env>__<algo>.pt`), and `index.json` says what each is: env, algo, seed, steps, the training's
final EWMA, the return `kippo eval` gives with the index's episodes and seed, the commit.

Looking agents up is here; adding them (`kippo zoo --add RUN_DIR ...`, maintainers: export and
evaluate) is kippo.agent.publish.
"""

from __future__ import annotations

import json
import os

from kippo.errors import CheckpointError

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
    env, algo = _parse(name)
    for a in index():
        if a["env"] == env and a["algo"] == algo:
            return os.path.join(HERE, a["file"])
    have = ", ".join(f"zoo:{a['env']}/{a['algo']}" for a in index()) or "none"
    raise CheckpointError(f"no shipped agent {name!r} (env {env!r}, algo {algo!r}); shipped: {have}. "
                          "`kippo zoo` lists them")


def file_name(env: str, algo: str) -> str:
    return f"{env}__{algo}.pt"
