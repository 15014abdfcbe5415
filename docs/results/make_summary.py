"""Rebuild the six-row summary (thesis Table 4.3 vs this repo) from docs/results/<env>/compare_runs.csv
and published_results.csv, into docs/results/README.md and the top-level README.md (between the
`summary: begin/end` markers), and the statistics over every seed we have (seeds 1-4 of
compare_runs.csv plus the fresh seeds of fresh_seeds/compare_runs.csv, where they landed) into
docs/results/README.md (`stats: begin/end`), and their performance profiles into profiles.png.
Run after an environment's runs land:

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
            "KIPPO (thesis) | Δ mean / Δ std (thesis) | CTE (thesis) | agrees | P(KIPPO > PPO) [95 % CI], our seeds |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for env in ENVS:
        tp, tk = th[(THESIS_ID.get(env, env), "PPO")], th[(THESIS_ID.get(env, env), "KIPPO")]
        tpm, tps, tkm, tks = (float(tp["final_ewma_mean"]), float(tp["final_ewma_std"]),
                              float(tk["final_ewma_mean"]), float(tk["final_ewma_std"]))
        thesis_cells = (f"{tpm:.1f} ± {tps:.1f} | {tkm:.1f} ± {tks:.1f} | {pct(tkm, tpm)} / {pct(tks, tps)} | "
                        f"{float(tk['cte_mean']):.3g}")
        o = ours(env)
        if o is None:
            rows.append(f"| {env} | not yet reproduced | | | | {thesis_cells} | | |")
            continue
        per, cte = o
        p, k = per["ppo"], per["kippo"]
        higher, steadier = k.mean() > p.mean(), k.std() < p.std()
        verdict = ("yes" if higher and steadier else
                   "higher, not steadier" if higher else "steadier, not higher" if steadier else "no")
        rows.append(f"| {env} | {p.mean():.1f} ± {p.std():.1f} | {k.mean():.1f} ± {k.std():.1f} | "
                    f"{pct(k.mean(), p.mean())} / {pct(k.std(), p.std())} | {cte.mean():.3g} | {thesis_cells} | "
                    f"{verdict} | {poi_cell(env)} |")
    return "\n".join(rows)


def poi_cell(env: str) -> str:
    """P(KIPPO > PPO) with its stratified-bootstrap interval over every seed both methods have."""
    from kippo.experiments.stats import compare_methods

    per = all_seeds(env)
    seeds = sorted(set(per.get("ppo", {})) & set(per.get("kippo", {})))
    p = np.array([float(per["ppo"][s]["final_ewma"]) for s in seeds])
    k = np.array([float(per["kippo"][s]["final_ewma"]) for s in seeds])
    st = compare_methods(k, p, seed=0)
    return f"{_ci(st['p_a_gt_b'], st['p_a_gt_b_ci'], '.2f')}, {len(seeds)} seeds"


def all_seeds(env: str) -> dict[str, dict[int, dict]]:
    """algo -> seed -> its compare_runs.csv row, over seeds 1-4 and the fresh seeds."""
    out: dict[str, dict[int, dict]] = {}
    for path in (os.path.join(HERE, env, "compare_runs.csv"), os.path.join(HERE, env, "fresh_seeds", "compare_runs.csv")):
        if os.path.exists(path):
            with open(path) as f:
                for r in csv.DictReader(f):
                    out.setdefault(r["algo"], {})[int(r["seed"])] = r
    return out


def _ci(point: float, ci, fmt: str = ".1f") -> str:
    return f"{point:{fmt}} [{ci[0]:{fmt}}, {ci[1]:{fmt}}]"


def seeds_text(seeds: list[int]) -> str:
    seeds = sorted(seeds)
    runs, start = [], seeds[0]
    for a, b in zip(seeds, seeds[1:] + [None]):
        if b != a + 1:
            runs.append(f"{start}" if start == a else f"{start}-{a}")
            start = b
    return ", ".join(runs)


def stats_table() -> str:
    """Per environment, rliable's statistics over every seed both methods have; then the six
    environments together, on the seeds all of them share, each env's scores min-max normalised
    over the pooled runs of both methods (kippo.experiments.stats.pooled_minmax)."""
    from kippo.experiments.stats import compare_methods, normalise, pooled_minmax

    rows = ["| environment | seeds | PPO mean ± std | KIPPO mean ± std | PPO IQM [95 % CI] | KIPPO IQM [95 % CI] | "
            "P(KIPPO > PPO) [95 % CI] | Eq. 4.1 as printed: PPO / KIPPO |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    shared: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    common = None
    for env in ENVS:
        per = all_seeds(env)
        seeds = sorted(set(per.get("ppo", {})) & set(per.get("kippo", {})))
        if len(seeds) < 2:
            continue
        p = np.array([float(per["ppo"][s]["final_ewma"]) for s in seeds])
        k = np.array([float(per["kippo"][s]["final_ewma"]) for s in seeds])
        st = compare_methods(k, p, seed=0)
        eq = {a: [float(per[a][s].get("final_ewma_eq41") or "nan") for s in seeds] for a in ("ppo", "kippo")}
        have = [i for i, s in enumerate(seeds) if np.isfinite(eq["ppo"][i]) and np.isfinite(eq["kippo"][i])]
        eq_cell = (f"{np.mean([eq['ppo'][i] for i in have]):.1f} / {np.mean([eq['kippo'][i] for i in have]):.1f} "
                   f"(seeds {seeds_text([seeds[i] for i in have])})" if have else "(episodes not kept)")
        rows.append(f"| {env} | {seeds_text(seeds)} ({len(seeds)}) | {p.mean():.1f} ± {p.std():.1f} | "
                    f"{k.mean():.1f} ± {k.std():.1f} | {_ci(st['iqm_b'], st['iqm_b_ci'])} | "
                    f"{_ci(st['iqm_a'], st['iqm_a_ci'])} | {_ci(st['p_a_gt_b'], st['p_a_gt_b_ci'], '.2f')} | {eq_cell} |")
        shared[env] = ({s: v for s, v in zip(seeds, p)}, {s: v for s, v in zip(seeds, k)})
        common = set(seeds) if common is None else common & set(seeds)
    if len(shared) == len(ENVS) and common and len(common) >= 2:
        cs = sorted(common)
        p = np.array([[shared[e][0][s] for e in ENVS] for s in cs])  # [runs, envs]
        k = np.array([[shared[e][1][s] for e in ENVS] for s in cs])
        low, high = pooled_minmax(p, k)
        st = compare_methods(normalise(k, low, high), normalise(p, low, high), seed=0)
        rows.append(f"| **all six** (min-max normalised per env) | {seeds_text(cs)} ({len(cs)} x 6) | "
                    f"{st['mean_b']:.2f} (normalised mean) | {st['mean_a']:.2f} (normalised mean) | {_ci(st['iqm_b'], st['iqm_b_ci'], '.2f')} | "
                    f"{_ci(st['iqm_a'], st['iqm_a_ci'], '.2f')} | {_ci(st['p_a_gt_b'], st['p_a_gt_b_ci'], '.2f')} | |")
    return "\n".join(rows)


def profiles_figure(path: str = os.path.join(HERE, "profiles.png")) -> str:
    """rliable's performance profiles of the final EWMA: one panel per environment (every seed each
    method has), and the six together (the seeds all share, min-max normalised per env as the stats
    table's last row), into profiles.png."""
    from kippo.experiments.plots import performance_profiles
    from kippo.experiments.stats import normalise, pooled_minmax

    panels, shared, common = [], {}, None
    for env in ENVS:
        per = all_seeds(env)
        if len(per.get("ppo", {})) < 2 or len(per.get("kippo", {})) < 2:
            continue
        runs = {a: {s: float(r["final_ewma"]) for s, r in per[a].items()} for a in ("ppo", "kippo")}
        panels.append((env, {"PPO": np.array(list(runs["ppo"].values())),
                             "KIPPO": np.array(list(runs["kippo"].values()))}))
        shared[env] = runs
        both = set(runs["ppo"]) & set(runs["kippo"])
        common = both if common is None else common & both
    if len(shared) == len(ENVS) and common and len(common) >= 2:
        cs = sorted(common)
        p = np.array([[shared[e]["ppo"][s] for e in ENVS] for s in cs])  # [runs, envs]
        k = np.array([[shared[e]["kippo"][s] for e in ENVS] for s in cs])
        low, high = pooled_minmax(p, k)
        panels.append((f"all six, min-max normalised (seeds {seeds_text(cs)})",
                       {"PPO": normalise(p, low, high), "KIPPO": normalise(k, low, high)}))
    performance_profiles(panels, path)
    return path


def ewma_table() -> str:
    """Which EWMA reading can the thesis' numbers be matched with? Per method, on the seeds whose
    episodes.csv gave both readings (`final_ewma` ours, `final_ewma_eq41` thesis Eq. 4.1 as printed):
    mean ± std of each, the thesis' Table 4.3 row, and the share of the 4-seed subsets of our seeds
    whose std is at most the thesis' (the thesis reports 4 seeds). A reading whose subsets never get
    as tight as the thesis' is not the one its table was computed with (at our spread)."""
    from itertools import combinations

    th = thesis()
    rows = ["| environment | method | seeds | ours (0.05 on the new return) | Eq. 4.1 as printed (0.05 on the past) | "
            "thesis Table 4.3 | 4-seed subsets with std ≤ the thesis': ours / as printed |",
            "|---|---|---|---:|---:|---:|---:|"]
    for env in ENVS:
        for algo, method in (("ppo", "PPO"), ("kippo", "KIPPO")):
            runs = all_seeds(env).get(algo, {})
            seeds = sorted(s for s, r in runs.items() if r.get("final_ewma_eq41") not in (None, "", "nan"))
            if len(seeds) < 4:
                continue
            a = np.array([float(runs[s]["final_ewma"]) for s in seeds])
            b = np.array([float(runs[s]["final_ewma_eq41"]) for s in seeds])
            tr = th[(THESIS_ID.get(env, env), method)]
            tm, ts = float(tr["final_ewma_mean"]), float(tr["final_ewma_std"])
            share = [np.mean([np.std(c) <= ts for c in combinations(x, 4)]) for x in (a, b)]
            n = len(list(combinations(seeds, 4)))
            rows.append(f"| {env} | {method} | {seeds_text(seeds)} ({len(seeds)}) | {a.mean():.1f} ± {a.std():.1f} | "
                        f"{b.mean():.1f} ± {b.std():.1f} | {tm:.1f} ± {ts:.1f} | "
                        f"{share[0]:.2f} / {share[1]:.2f} (of {n}) |")
    return "\n".join(rows)


if __name__ == "__main__":
    from kippo.bench import write_section

    body = table()
    for p in (os.path.join(HERE, "README.md"), os.path.join(ROOT, "README.md")):
        write_section(p, "summary", body)
    print(body)
    stats = stats_table()
    write_section(os.path.join(HERE, "README.md"), "stats", stats)
    print(stats)
    ewma = ewma_table()
    write_section(os.path.join(HERE, "README.md"), "ewma", ewma)
    print(ewma)
    print("wrote", profiles_figure())
