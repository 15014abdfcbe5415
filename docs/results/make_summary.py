"""Rebuild the six-row summary (thesis Table 4.3 vs this repo) from docs/results/<env>/compare_runs.csv
and published_results.csv, into docs/results/README.md and the top-level README.md (between the
`summary: begin/end` markers). Run after an environment's reproduction lands:

    uv run python docs/results/make_summary.py
"""

import csv
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
ENVS = ["InvertedPendulum-v4", "Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "LunarLanderContinuous-v3",
        "BipedalWalker-v3"]
THESIS_ID = {"LunarLanderContinuous-v3": "LunarLanderContinuous-v2"}  # the thesis ran v2


def thesis() -> dict:
    out = {}
    with open(os.path.join(HERE, "published_results.csv")) as f:
        for r in csv.DictReader(f):
            if r["source"] == "kippo_thesis" and r["table"] == "4.3":
                out[(r["env"], r["method"])] = r
    return out


def ours(env: str):
    path = os.path.join(HERE, env, "compare_runs.csv")
    if not os.path.exists(path):
        return None
    per: dict[str, list] = {}
    cte = []
    with open(path) as f:
        for r in csv.DictReader(f):
            per.setdefault(r["algo"], []).append(float(r["final_ewma"]))
            if r["algo"] == "kippo" and r["cte"]:
                cte.append(float(r["cte"]))
    if len(per.get("ppo", [])) < 4 or len(per.get("kippo", [])) < 4:
        return None
    return {k: np.array(v) for k, v in per.items()}, np.array(cte)


def pct(a: float, b: float) -> str:
    return f"{100 * (a - b) / abs(b):+.1f} %"


def table() -> str:
    th = thesis()
    rows = ["| environment | PPO (ours) | KIPPO (ours) | Δ mean / Δ std (ours) | CTE (ours) | PPO (thesis) | "
            "KIPPO (thesis) | Δ mean / Δ std (thesis) | CTE (thesis) | agrees |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for env in ENVS:
        tp, tk = th[(THESIS_ID.get(env, env), "PPO")], th[(THESIS_ID.get(env, env), "KIPPO")]
        tpm, tps, tkm, tks = (float(tp["final_ewma_mean"]), float(tp["final_ewma_std"]),
                              float(tk["final_ewma_mean"]), float(tk["final_ewma_std"]))
        thesis_cells = (f"{tpm:.1f} ± {tps:.1f} | {tkm:.1f} ± {tks:.1f} | {pct(tkm, tpm)} / {pct(tks, tps)} | "
                        f"{float(tk['cte_mean']):.3g}")
        o = ours(env)
        if o is None:
            rows.append(f"| {env} | not yet reproduced | | | | {thesis_cells} | |")
            continue
        per, cte = o
        p, k = per["ppo"], per["kippo"]
        higher, steadier = k.mean() > p.mean(), k.std() < p.std()
        verdict = ("yes" if higher and steadier else
                   "higher, not steadier" if higher else "steadier, not higher" if steadier else "no")
        rows.append(f"| {env} | {p.mean():.1f} ± {p.std():.1f} | {k.mean():.1f} ± {k.std():.1f} | "
                    f"{pct(k.mean(), p.mean())} / {pct(k.std(), p.std())} | {cte.mean():.3g} | {thesis_cells} | "
                    f"{verdict} |")
    return "\n".join(rows)


if __name__ == "__main__":
    from kippo.bench import write_section

    body = table()
    for p in (os.path.join(HERE, "README.md"), os.path.join(ROOT, "README.md")):
        write_section(p, "summary", body)
    print(body)
