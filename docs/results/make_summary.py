"""Rebuild the six-row summary (thesis Table 4.3 vs this repo) from docs/results/<env>/compare_runs.csv
and published_results.csv, into docs/results/README.md and the top-level README.md (between the
`summary: begin/end` markers; the top-level README gets the short `headline` table), and the statistics over every seed we have (seeds 1-4 of
compare_runs.csv plus the fresh seeds of fresh_seeds/compare_runs.csv, where they landed) into
docs/results/README.md (`stats: begin/end`), and their performance profiles into profiles.png; and the
table of units (what trained, from which commit, where its files are) from units.json (`units: begin/end`).
Run after an environment's runs land, or a unit's record in units.json changes:

    uv run python docs/results/make_summary.py
"""

import csv
import json
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
ENVS = ["InvertedPendulum-v4", "Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "LunarLanderContinuous-v3",
        "BipedalWalker-v3"]
THESIS_ID = {"LunarLanderContinuous-v3": "LunarLanderContinuous-v2"}  # the thesis ran v2


def _published() -> list[dict]:
    with open(os.path.join(HERE, "published_results.csv")) as f:
        return list(csv.DictReader(f))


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

    _, seeds, p, k = paired(env)
    st = compare_methods(k, p, seed=0)
    return f"{_ci(st['p_a_gt_b'], st['p_a_gt_b_ci'], '.2f')}, {len(seeds)} seeds"


def runs_csv(*parts: str) -> list[dict]:
    """The rows of one unit's per-seed CSV, docs/results/<parts> (a compare_runs.csv or
    grid_runs.csv); [] where that unit has not landed."""
    path = os.path.join(HERE, *parts)
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def all_seeds(env: str) -> dict[str, dict[int, dict]]:
    """algo -> seed -> its compare_runs.csv row, over seeds 1-4 and the fresh seeds."""
    out: dict[str, dict[int, dict]] = {}
    for r in runs_csv(env, "compare_runs.csv") + runs_csv(env, "fresh_seeds", "compare_runs.csv"):
        out.setdefault(r["algo"], {})[int(r["seed"])] = r
    return out


def paired(env: str):
    """(all_seeds(env), the seeds both PPO and KIPPO have, PPO's and KIPPO's final EWMAs on them
    [n]), or None with fewer than 2 such seeds."""
    per = all_seeds(env)
    seeds = sorted(set(per.get("ppo", {})) & set(per.get("kippo", {})))
    if len(seeds) < 2:
        return None
    p = np.array([float(per["ppo"][s]["final_ewma"]) for s in seeds])
    k = np.array([float(per["kippo"][s]["final_ewma"]) for s in seeds])
    return per, seeds, p, k


def _ci(point: float, ci, fmt: str = ".1f") -> str:
    return f"{point:{fmt}} [{ci[0]:{fmt}}, {ci[1]:{fmt}}]"


def noise_cells(n_settings: int, n_seeds: int, sd: float, lead: float) -> str:
    """The two "noise alone" cells of the selection tables: the lead six equally good settings would
    give on average, and how often they lead as far as `lead` (a Monte-Carlo p: three decimals, or
    < 0.001)."""
    from kippo.experiments.stats import null_lead_pvalue, null_overstatement

    p = null_lead_pvalue(n_settings, n_seeds, sd, lead)
    return f"{null_overstatement(n_settings, n_seeds, sd):.1f} | " + (f"{p:.3f}" if p >= 0.001 else "< 0.001")


def seeds_text(seeds: list[int]) -> str:
    seeds = sorted(seeds)
    runs, start = [], seeds[0]
    for a, b in zip(seeds, seeds[1:] + [None]):
        if b != a + 1:
            runs.append(f"{start}" if start == a else f"{start}-{a}")
            start = b
    return ", ".join(runs)


def normalised_pool():
    """The six environments together: (seeds all of them share, PPO [runs, envs], KIPPO [runs, envs]),
    each env's scores min-max normalised over the pooled runs of both methods
    (kippo.experiments.stats.pooled_minmax); None while some env lacks 2 shared seeds."""
    from kippo.experiments.stats import normalise, pooled_minmax

    runs, common = {}, None
    for env in ENVS:
        per = all_seeds(env)
        runs[env] = {a: {s: float(r["final_ewma"]) for s, r in per.get(a, {}).items()} for a in ("ppo", "kippo")}
        both = set(runs[env]["ppo"]) & set(runs[env]["kippo"])
        common = both if common is None else common & both
    if not common or len(common) < 2:
        return None
    cs = sorted(common)
    p = np.array([[runs[e]["ppo"][s] for e in ENVS] for s in cs])  # [runs, envs]
    k = np.array([[runs[e]["kippo"][s] for e in ENVS] for s in cs])
    low, high = pooled_minmax(p, k)
    return cs, normalise(p, low, high), normalise(k, low, high)


def stats_table() -> str:
    """Per environment, rliable's statistics over every seed both methods have; then the six
    environments together, on the seeds all of them share, each env's scores min-max normalised
    over the pooled runs of both methods (kippo.experiments.stats.pooled_minmax)."""
    from kippo.experiments.stats import compare_methods

    rows = ["| environment | seeds | PPO mean ± std | KIPPO mean ± std | PPO IQM [95 % CI] | KIPPO IQM [95 % CI] | "
            "P(KIPPO > PPO) [95 % CI] | Eq. 4.1 as printed: PPO / KIPPO |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    for env in ENVS:
        if paired(env) is None:
            continue
        per, seeds, p, k = paired(env)
        st = compare_methods(k, p, seed=0)
        eq = {a: [float(per[a][s].get("final_ewma_eq41") or "nan") for s in seeds] for a in ("ppo", "kippo")}
        have = [i for i, s in enumerate(seeds) if np.isfinite(eq["ppo"][i]) and np.isfinite(eq["kippo"][i])]
        eq_cell = (f"{np.mean([eq['ppo'][i] for i in have]):.1f} / {np.mean([eq['kippo'][i] for i in have]):.1f} "
                   f"(seeds {seeds_text([seeds[i] for i in have])})" if have else "(episodes not kept)")
        rows.append(f"| {env} | {seeds_text(seeds)} ({len(seeds)}) | {p.mean():.1f} ± {p.std():.1f} | "
                    f"{k.mean():.1f} ± {k.std():.1f} | {_ci(st['iqm_b'], st['iqm_b_ci'])} | "
                    f"{_ci(st['iqm_a'], st['iqm_a_ci'])} | {_ci(st['p_a_gt_b'], st['p_a_gt_b_ci'], '.2f')} | "
                    f"{eq_cell} |")
    pool = normalised_pool()
    if pool is not None:
        cs, p, k = pool
        st = compare_methods(k, p, seed=0)
        rows.append(f"| **all six** (min-max normalised per env) | {seeds_text(cs)} ({len(cs)} x 6) | "
                    f"{st['mean_b']:.2f} (normalised mean) | {st['mean_a']:.2f} (normalised mean) | "
                    f"{_ci(st['iqm_b'], st['iqm_b_ci'], '.2f')} | "
                    f"{_ci(st['iqm_a'], st['iqm_a_ci'], '.2f')} | {_ci(st['p_a_gt_b'], st['p_a_gt_b_ci'], '.2f')} | |")
    return "\n".join(rows)


def headline_table() -> str:
    """The top-level README's small table: per environment, P(KIPPO > PPO) with its interval over
    every seed both methods have (stats_table's numbers), and how many seeds that is."""
    from kippo.experiments.stats import compare_methods

    rows = ["| environment | P(KIPPO > PPO) [95 % CI] | seeds per method |", "|---|---:|---:|"]
    for env in ENVS:
        if paired(env) is None:
            continue
        _, seeds, p, k = paired(env)
        st = compare_methods(k, p, seed=0)
        rows.append(f"| {env} | {_ci(st['p_a_gt_b'], st['p_a_gt_b_ci'], '.2f')} | {len(seeds)} |")
    return "\n".join(rows)


def audit_table() -> str:
    """Does the audit go with the outcome? Per environment, across its KIPPO seeds: Spearman's rho
    of the final return with the trainer's final CTE (every committed seed), and, where the seeds'
    checkpoints were inspected (ENV/audit/audit_runs.csv, docs/results/audit_outcome.py), with K's
    spectral radius, its eigenvalues outside the unit circle and the learned model's CTE(20) over
    the best of the DMDc family on the same windows. Paired bootstrap 95 % intervals."""
    from kippo.experiments.stats import rank_correlation

    def cell(x, y) -> str:
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.sum() < 3 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
            return "–"
        r = rank_correlation(x, y, seed=0)
        return f"{r['rho']:+.2f} [{r['rho_ci'][0]:+.2f}, {r['rho_ci'][1]:+.2f}] (n {r['n']})"

    rows = ["| environment | ρ(final CTE, return), every KIPPO seed | ρ(spectral radius, return) | "
            "ρ(eigenvalues outside the unit circle, return) | ρ(learned / best DMDc CTE(20), return) |",
            "|---|---|---|---|---|"]
    for env in ENVS:
        k = all_seeds(env).get("kippo", {})
        seeds = sorted(k)
        c = [float(k[s]["cte"]) if k[s]["cte"] else np.nan for s in seeds]
        ret = [float(k[s]["final_ewma"]) for s in seeds]
        audit = [r for r in runs_csv(env, "audit", "audit_runs.csv") if r["algo"] == "kippo"]
        ar = [float(r["final_ewma"]) for r in audit]
        cells = [cell([float(r[f]) for r in audit], ar) if audit else "not inspected"
                 for f in ("spectral_radius", "n_unstable", "cte20_learned_over_best_dmdc")]
        rows.append(f"| {env} | {cell(c, ret)} | " + " | ".join(cells) + " |")
        for label, folder, algo, _ in ABLATION_ROWS:  # an ablation row whose checkpoints were inspected
            audit = [r for r in runs_csv(env, "ablation_1m", folder or "", "audit_runs.csv") if r["algo"] == algo]
            if not folder or not audit:
                continue
            runs = [r for r in runs_csv(env, "ablation_1m", folder, "compare_runs.csv") if r["algo"] == algo]
            c = [float(r["cte"]) if r["cte"] else np.nan for r in runs]
            ar = [float(r["final_ewma"]) for r in audit]
            cells = [cell([float(r[f]) for r in audit], ar)
                     for f in ("spectral_radius", "n_unstable", "cte20_learned_over_best_dmdc")]
            rows.append(f"| {env}, ablation row {label} | {cell(c, [float(r['final_ewma']) for r in runs])} | "
                        + " | ".join(cells) + " |")
    return "\n".join(rows)


# issue 36 item 2: Table 4.7's rows at 1M steps and the two controls, each row a unit's per-seed
# CSV under ENV/ablation_1m/ (label, the CSV's folder, its algo, the thesis' Table 4.7 setting);
# PPO and full KIPPO are the environment's every seed (all_seeds)
ABLATION_ROWS = [
    ("PPO", None, "ppo", "baseline (Table 4.3)"),
    ("L_rec", "rec", "kippo", "rec"),
    ("L_rec + L_pred-ls", "rec_latent", "kippo", "rec_latent"),
    ("L_rec + L_pred-ls + L_pred-ss (KIPPO)", None, "kippo", "rec_latent_state"),
    ("architecture alone (ppo_encoder)", "controls", "ppo_encoder", None),
    ("random features (ppo_random_encoder)", "controls", "ppo_random_encoder", None),
]


def ablation_scores(env: str) -> dict:
    """label -> {seed: final EWMA} of each ablation row that has landed."""
    out = {}
    for label, folder, algo, _ in ABLATION_ROWS:
        rows = (list(all_seeds(env).get(algo, {}).values()) if folder is None
                else [r for r in runs_csv(env, "ablation_1m", folder, "compare_runs.csv") if r["algo"] == algo])
        if rows:
            out[label] = {int(r["seed"]): float(r["final_ewma"]) for r in rows}
    return out


def ablation_table() -> str:
    """What carries KIPPO's gain: per environment, each row's IQM and its P against PPO and
    against full KIPPO (stratified bootstrap 95 % intervals over each row's seeds), beside the
    thesis' Table 4.7 row (4 seeds, mean ± std)."""
    from kippo.experiments.stats import compare_methods

    th = {(r["env"], r["setting"]): r for r in _published() if r["source"] == "kippo_thesis" and r["table"] == "4.7"}
    rows = ["| environment | row | seeds | IQM [95 % CI] | P(row > PPO) [95 % CI] | P(row > KIPPO) [95 % CI] | "
            "thesis Table 4.7 (4 seeds) |", "|---|---|---:|---:|---:|---:|---:|"]
    gain = ("InvertedPendulum-v4", "LunarLanderContinuous-v3")  # where KIPPO beats PPO: the controls run there
    for env in gain + tuple(e for e in ENVS if e not in gain):
        scores = ablation_scores(env)
        if set(scores) <= {"PPO", "L_rec + L_pred-ls + L_pred-ss (KIPPO)"}:
            continue  # nothing of the ablation has landed for this environment
        ppo = np.array(list(scores["PPO"].values()))
        full = np.array(list(scores["L_rec + L_pred-ls + L_pred-ss (KIPPO)"].values()))
        for label, _, _, setting in ABLATION_ROWS:
            t = th.get((THESIS_ID.get(env, env), setting)) if setting else None
            tcell = f"{float(t['final_ewma_mean']):.1f} ± {float(t['final_ewma_std']):.1f}" if t else "–"
            if label not in scores:
                why = "not yet trained" if setting or env in gain else "not run here (the controls run where KIPPO beats PPO)"
                rows.append(f"| {env} | {label} | – | {why} | | | {tcell} |")
                continue
            x = np.array(list(scores[label].values()))
            vs_p = compare_methods(x, ppo, seed=0)
            vs_k = compare_methods(x, full, seed=0)
            pc = "–" if label == "PPO" else _ci(vs_p["p_a_gt_b"], vs_p["p_a_gt_b_ci"], ".2f")
            kc = "–" if label.endswith("(KIPPO)") else _ci(vs_k["p_a_gt_b"], vs_k["p_a_gt_b_ci"], ".2f")
            rows.append(f"| {env} | {label} | {len(x)} | {_ci(vs_p['iqm_a'], vs_p['iqm_a_ci'])} | {pc} | {kc} | "
                        f"{tcell} |")
    if len(rows) == 2:
        rows.append("| (no row of the ablation at 1M has landed yet) | | | | | | |")
    return "\n".join(rows)


OUTCOME_LINKS = os.path.join(ROOT, "koopman_tools", "outcome_links.json")


def outcome_links() -> dict:
    """What `kippo inspect`'s report says about its CTE and the agent (koopman_tools.verdicts.
    outcome_verdict): per environment, Spearman's rho of the final return with the final CTE
    across our KIPPO seeds, with its paired bootstrap interval (audit_table's first column)."""
    from kippo.experiments.stats import rank_correlation

    out = {}
    for env in ENVS:
        k = all_seeds(env).get("kippo", {})
        pairs = [(float(r["cte"]), float(r["final_ewma"])) for r in k.values() if r["cte"]]
        if len(pairs) < 3:
            continue
        r = rank_correlation([c for c, _ in pairs], [e for _, e in pairs], seed=0)
        out[env] = {"rho": round(r["rho"], 4), "rho_ci": [round(v, 4) for v in r["rho_ci"]], "seeds": r["n"]}
    return out


def subsets_table() -> str:
    """Could four lucky seeds of ours give the thesis' row? Per environment and method with at least
    8 seeds: of all 4-seed subsets of our seeds, the range of their means and the share whose mean
    reaches the thesis' Table 4.3 mean (the thesis reports 4 seeds). A share near 0 says that, with
    our code, the thesis' number is not a lucky draw of seeds: selection of the setting on those
    same seeds, the deviations or the software must account for it."""
    from itertools import combinations

    th = thesis()
    rows = ["| environment | method | our seeds | 4-seed subset means: range | thesis' mean | subsets reaching it |",
            "|---|---|---:|---:|---:|---:|"]
    for env in ENVS:
        per = all_seeds(env)
        for algo, method in (("ppo", "PPO"), ("kippo", "KIPPO")):
            runs = per.get(algo, {})
            if len(runs) < 8:
                continue
            v = np.array([float(r["final_ewma"]) for r in runs.values()])
            means = np.array([np.mean(c) for c in combinations(v, 4)])
            t = float(th[(THESIS_ID.get(env, env), method)]["final_ewma_mean"])
            rows.append(f"| {env} | {method} | {len(v)} | {means.min():.1f} to {means.max():.1f} | {t:.1f} | "
                        f"{np.sum(means >= t)} of {len(means)} ({np.mean(means >= t):.0%}) |")
    return "\n".join(rows)


def seeds_figure(path: str = os.path.join(HERE, "seeds.png")) -> str:
    """Every seed's final EWMA per environment and method (seeds 1-4 filled, fresh seeds 5-12 open),
    our IQM with its 95 % interval (black), and the thesis' Table 4.3 mean ± std (red): where the
    thesis' mark lies outside our interval, our code does not reproduce that row."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from kippo.experiments.stats import iqm, stratified_bootstrap_ci

    th = thesis()
    fig = Figure(figsize=(13, 5.6), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    rng = np.random.default_rng(0)
    for ax, env in zip(axes, ENVS):
        per = all_seeds(env)
        for x, (algo, method) in enumerate((("ppo", "PPO"), ("kippo", "KIPPO"))):
            runs = per.get(algo, {})
            if not runs:
                continue
            seeds = sorted(runs)
            v = np.array([float(runs[s]["final_ewma"]) for s in seeds])
            jitter = rng.uniform(-0.12, 0.12, len(v))
            old = np.array([s <= 4 for s in seeds])
            ax.scatter(x - 0.15 + jitter[old], v[old], s=22, color=f"C{x}", zorder=3)
            ax.scatter(x - 0.15 + jitter[~old], v[~old], s=22, facecolors="none", edgecolors=f"C{x}", zorder=3)
            point, ci = stratified_bootstrap_ci(iqm, v, seed=0)
            ax.errorbar(x + 0.12, point, yerr=[[point - ci[0]], [ci[1] - point]], fmt="s", color="k", ms=4,
                        capsize=3)
            t = th[(THESIS_ID.get(env, env), method)]
            tm, ts = float(t["final_ewma_mean"]), float(t["final_ewma_std"])
            ax.errorbar(x + 0.3, tm, yerr=ts, fmt="D", color="tab:red", ms=4, capsize=3)
        n = {a: len(per.get(a, {})) for a in ("ppo", "kippo")}
        ax.set_xticks([0, 1], [f"PPO ({n['ppo']})", f"KIPPO ({n['kippo']})"])
        ax.set_xlim(-0.5, 1.6)
        ax.set_title(env, fontsize=10)
        ax.set_ylabel("final EWMA return")
        ax.grid(axis="y", alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker="o", ls="", color="grey", label="one seed, 1-4"),
               Line2D([], [], marker="o", ls="", mfc="none", color="grey", label="one fresh seed, 5-12"),
               Line2D([], [], marker="s", color="k", label="ours: IQM, 95 % CI"),
               Line2D([], [], marker="D", color="tab:red", label="thesis Table 4.3: mean ± std, 4 seeds")]
    fig.legend(handles=handles, loc="outside lower center", ncols=4, fontsize=8)
    fig.savefig(path, dpi=120)
    return path


def grid_runs(env: str) -> list[dict]:
    """The finished runs of ENV/grid/grid_runs.csv (the grid's settings and its baseline), [] before
    the grid has landed."""
    return [r for r in runs_csv(env, "grid", "grid_runs.csv") if r["final_ewma"] not in ("", "nan")]


def grid_settings(env: str) -> dict[tuple[int, int], dict[int, dict]]:
    """(latent dim, horizon) -> seed -> run row, for the six settings of Tables 4.5/4.6 on seeds 1-4:
    the grid's settings (ENV/grid/grid_runs.csv, label ..._L<l>_H<h>) and the selected setting
    (the env's default), whose seeds 1-4 are compare_runs.csv's KIPPO rows."""
    import re

    from kippo.config import ENV_DEFAULTS

    out: dict[tuple[int, int], dict[int, dict]] = {}
    runs = grid_runs(env)
    if not runs:
        return out
    for r in runs:
        m = re.search(r"_L(\d+)_H(\d+)", r["label"])
        if m:
            out.setdefault((int(m.group(1)), int(m.group(2))), {})[int(r["seed"])] = r
    d = ENV_DEFAULTS[env]
    selected = {s: r for s, r in all_seeds(env).get("kippo", {}).items() if s <= 4}
    out.setdefault((d["latent_dim"], d["horizon"]), selected)
    return out


def grid_baseline(env: str) -> dict[int, dict]:
    """seed -> run row of the grid's own PPO baseline (ENV/grid/grid_runs.csv, algo ppo): the same
    seeds 1-4 as the reproduction's PPO, trained again with the grid (another commit or machine
    draws other trajectories from the same seeds, so it is a second sample, not a copy)."""
    return {int(r["seed"]): r for r in grid_runs(env) if r["algo"] == "ppo"}


def thesis_grid() -> dict:
    """The thesis' Tables 4.5/4.6 from published_results.csv: (thesis env id, (latent, H)) -> its KIPPO
    row, six distinct settings per env (the selected one is in both tables), and (env id, "ppo") -> its
    PPO row."""
    th: dict = {}
    with open(os.path.join(HERE, "published_results.csv")) as f:
        for r in csv.DictReader(f):
            if r["source"] == "kippo_thesis" and r["table"] in ("4.5", "4.6") and r["method"] == "KIPPO":
                lat, hor = (int(x.split("=")[1]) for x in r["setting"].split())
                th[(r["env"], (lat, hor))] = r
            elif r["source"] == "kippo_thesis" and r["table"] == "4.5" and r["method"] == "PPO":
                th[(r["env"], "ppo")] = r
    return th


def grid_table() -> str:
    """Tables 4.5/4.6 with our code next to the thesis' rows, per environment whose grid has landed:
    final EWMA mean ± std over seeds 1-4 and CTE, each setting, and P(setting > the grid's PPO) and
    P(setting > the selected setting) over those seeds (95 % stratified-bootstrap intervals,
    kippo.experiments.stats.compare_methods); the selected setting (the default, the thesis' pick) is
    marked."""
    from kippo.config import ENV_DEFAULTS
    from kippo.experiments.stats import compare_methods

    def p_cell(v: np.ndarray, ref: dict) -> str:  # P(this setting > ref) over the seeds, 95 % interval
        if not ref:
            return "–"
        st = compare_methods(v, np.array([float(r["final_ewma"]) for r in ref.values()]), seed=0)
        return f"{st['p_a_gt_b']:.2f} [{st['p_a_gt_b_ci'][0]:.2f}, {st['p_a_gt_b_ci'][1]:.2f}]"

    th = thesis_grid()
    rows = ["| environment | setting (latent, H) | seeds | ours: final EWMA | ours: CTE | P(> the grid's PPO) | "
            "P(> selected) | thesis: final EWMA | thesis: CTE |", "|---|---|---|---:|---:|---:|---:|---:|---:|"]
    for env in ENVS:
        grid = grid_settings(env)
        if len(grid) < 2:
            continue
        d = ENV_DEFAULTS[env]
        base = grid_baseline(env)
        if base:
            v = np.array([float(r["final_ewma"]) for r in base.values()])
            t = th.get((THESIS_ID.get(env, env), "ppo"))
            thesis = f"{float(t['final_ewma_mean']):.1f} ± {float(t['final_ewma_std']):.1f} | – |" if t else "– | – |"
            rows.append(f"| {env} | PPO (the grid's baseline) | {seeds_text(list(base))} | "
                        f"{v.mean():.1f} ± {v.std():.1f} | – | – | – | {thesis}")
        selected = grid.get((d["latent_dim"], d["horizon"]), {})
        # the thesis' settings we have not trained yet stay in the table, so a part-way grid shows what is missing
        tid = THESIS_ID.get(env, env)
        thesis_keys = {k for e, k in th if e == tid and k != "ppo"}
        for key in sorted(set(grid) | thesis_keys, key=lambda k: (k[1] != d["horizon"], k[0], k[1])):
            t = th.get((tid, key))
            thesis = (f"{float(t['final_ewma_mean']):.1f} ± {float(t['final_ewma_std']):.1f} | "
                      f"{float(t['cte_mean']):.3g} |" if t else "– | – |")
            mark = " (selected)" if key == (d["latent_dim"], d["horizon"]) else ""
            if key not in grid:
                rows.append(f"| {env} | {key[0]}, {key[1]} | – | not run yet | – | – | – | {thesis}")
                continue
            runs = grid[key]
            v = np.array([float(r["final_ewma"]) for r in runs.values()])
            cte = [float(r["cte"]) for r in runs.values() if r.get("cte")]
            rows.append(f"| {env} | {key[0]}, {key[1]}{mark} | {seeds_text(list(runs))} | "
                        f"{v.mean():.1f} ± {v.std():.1f} | {np.mean(cte):.3g} | {p_cell(v, base)} | "
                        f"{'–' if mark else p_cell(v, selected)} | {thesis}")
    return "\n".join(rows) if len(rows) > 2 else "(no environment's grid has landed yet)"


def best_fresh(env: str, setting: tuple[int, int]) -> list[float]:
    """Final EWMAs of a non-default setting's fresh seeds (5-12), the unit a grid whose best of six
    is not the default needs: ENV/selection/L<latent>_H<horizon>/compare_runs.csv, KIPPO rows."""
    rows = runs_csv(env, "selection", f"L{setting[0]}_H{setting[1]}", "compare_runs.csv")
    return [float(r["final_ewma"]) for r in rows if r["algo"] == "kippo" and int(r["seed"]) > 4]


def selection_table() -> str:
    """The selection effect, measured: per environment whose six settings have seeds 1-4, the best
    of six on seeds 1-4 (what Table 4.3 would report) against the same setting on the fresh seeds
    5-12 (kippo.experiments.stats.selection_effect). Fresh seeds exist for the selected (default)
    setting (fresh_seeds/); if our best is another one, its fresh seeds come from best_fresh. Beside
    it, how level the settings are: the best's lead over the mean of the settings on seeds 1-4, and
    the lead noise alone would give six equally good ones (null_overstatement), and how often noise
    alone leads that far (null_lead_pvalue)."""
    from kippo.config import ENV_DEFAULTS
    from kippo.experiments.stats import selection_effect

    rows = ["| environment | settings | best of them on seeds 1-4 | its mean, seeds 1-4 | its mean, fresh seeds | "
            "overstatement [95 % CI] | best - mean of the settings, seeds 1-4 | noise alone would give | "
            "P(noise alone leads this far) | the selected setting: seeds 1-4 / fresh |",
            "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for env in ENVS:
        grid = grid_settings(env)
        if len(grid) < 6:
            continue
        d = ENV_DEFAULTS[env]
        sel = (d["latent_dim"], d["horizon"])
        picked = {k: [float(r["final_ewma"]) for r in v.values()] for k, v in grid.items()}
        fresh_rows = {s: r for s, r in all_seeds(env).get("kippo", {}).items() if s > 4}
        fresh = [float(r["final_ewma"]) for r in fresh_rows.values()]
        sel_cell = f"{np.mean(picked[sel]):.1f} / " + (f"{np.mean(fresh):.1f} ({len(fresh)})" if fresh else "–")
        best = max(picked, key=lambda k: np.mean(picked[k]))  # selection_effect's pick, for the row without fresh seeds
        # six equally good settings at the pooled per-seed spread (ddof 1): the winner's curse of noise alone
        sd = float(np.sqrt(np.mean([np.var(v, ddof=1) for v in picked.values()])))
        lead = np.mean(picked[best]) - np.mean([np.mean(v) for v in picked.values()])
        k = min(map(len, picked.values()))
        level = f"{lead:.1f} | {noise_cells(len(picked), k, sd, lead)}"
        fresh_b = fresh if best == sel else best_fresh(env, best)
        if len(fresh_b) >= 2:
            r = selection_effect(picked, fresh_b, seed=0)
            rows.append(f"| {env} | {len(picked)} | {best[0]}, {best[1]} | {r['picked_mean']:.1f} | "
                        f"{r['fresh_mean']:.1f} ({len(fresh_b)} seeds) | "
                        f"{_ci(r['overstatement'], r['overstatement_ci'])} | {level} | {sel_cell} |")
        else:
            rows.append(f"| {env} | {len(picked)} | {best[0]}, {best[1]} | {np.mean(picked[best]):.1f} | "
                        f"(its fresh seeds not run) | – | {level} | {sel_cell} |")
    return "\n".join(rows) if len(rows) > 2 else "(no environment has all six settings on seeds 1-4 yet)"


def thesis_selection_table() -> str:
    """The winner's curse in the thesis' own Tables 4.5/4.6, whose seeds we cannot rerun: how far its
    best of six settings (Table 4.3's KIPPO row) stands above the mean of the six, against what noise
    alone would make of six equally good settings on 4 seeds at the tables' pooled spread
    (kippo.experiments.stats.null_overstatement; the mean of six estimates their common mean then, so
    best - mean of six has that expectation). Far above it: the settings differ in truth. Next to it,
    our KIPPO at the selected setting over all our seeds."""
    th = thesis_grid()
    rows = ["| environment | thesis: PPO | thesis: best of six | mean of six | best - mean of six | "
            "pooled std per seed | noise alone would give | P(noise alone leads this far) | "
            "ours: KIPPO, selected setting (seeds) |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for env in ENVS:
        tid = THESIS_ID.get(env, env)
        six = [r for (e, k), r in th.items() if e == tid and k != "ppo"]
        if len(six) != 6:
            raise ValueError(f"{tid}: {len(six)} settings in published_results.csv's Tables 4.5/4.6, expected 6")
        m = np.array([float(r["final_ewma_mean"]) for r in six])
        sd = float(np.sqrt(np.mean([float(r["final_ewma_std"]) ** 2 for r in six])))
        n_seeds = int(six[0]["seeds"])
        k = [float(r["final_ewma"]) for r in all_seeds(env).get("kippo", {}).values()]
        rows.append(f"| {env} | {float(th[(tid, 'ppo')]['final_ewma_mean']):.1f} | {m.max():.1f} | {m.mean():.1f} | "
                    f"{m.max() - m.mean():.1f} | {sd:.1f} | {noise_cells(6, n_seeds, sd, m.max() - m.mean())} | "
                    f"{np.mean(k):.1f} ({len(k)}) |")
    return "\n".join(rows)


SWITCH_ENV = "Hopper-v4"


def switches_table() -> str:
    """Item 4 of issue 19, the deviations measured: each thesis-reading switch alone (kippo.config
    SWITCHES, the non-default value) on SWITCH_ENV's fresh seeds, from
    ENV/switches/<switch>_<value>/compare_runs.csv, against the default KIPPO and PPO on the same
    seeds (fresh_seeds/compare_runs.csv): IQM with its interval, the difference of means to the default
    (the effect in returns), P(switch > default), P(switch > PPO)."""
    from kippo.config import SWITCHES
    from kippo.experiments.stats import compare_methods

    base = all_seeds(SWITCH_ENV)
    rows = ["| switch (alone) | seeds | its mean ± std | its IQM [95 % CI] | default KIPPO, same seeds: IQM | "
            "switch - default: mean [95 % CI] | P(switch > default) [95 % CI] | P(switch > PPO) [95 % CI] |",
            "|---|---|---:|---:|---:|---:|---:|---:|"]
    for name, choices in SWITCHES.items():
        value = choices[1]
        runs = {int(r["seed"]): float(r["final_ewma"])
                for r in runs_csv(SWITCH_ENV, "switches", f"{name}_{value}", "compare_runs.csv")
                if r["final_ewma"] not in ("", "nan")}
        seeds = sorted(set(runs) & set(base.get("kippo", {})) & set(base.get("ppo", {})))
        if len(seeds) < 2:
            continue
        x = np.array([runs[s] for s in seeds])
        k = np.array([float(base["kippo"][s]["final_ewma"]) for s in seeds])
        p = np.array([float(base["ppo"][s]["final_ewma"]) for s in seeds])
        vs_k, vs_p = compare_methods(x, k, seed=0), compare_methods(x, p, seed=0)
        rows.append(f"| `--{name.replace('_', '-')} {value}` | {seeds_text(seeds)} ({len(seeds)}) | "
                    f"{x.mean():.1f} ± {x.std():.1f} | {_ci(vs_k['iqm_a'], vs_k['iqm_a_ci'])} | "
                    f"{_ci(vs_k['iqm_b'], vs_k['iqm_b_ci'])} | {_ci(vs_k['mean_diff'], vs_k['mean_diff_ci'])} | "
                    f"{_ci(vs_k['p_a_gt_b'], vs_k['p_a_gt_b_ci'], '.2f')} | "
                    f"{_ci(vs_p['p_a_gt_b'], vs_p['p_a_gt_b_ci'], '.2f')} |")
    return "\n".join(rows) if len(rows) > 2 else "(no switch's runs have landed yet)"


def profiles_figure(path: str = os.path.join(HERE, "profiles.png")) -> str:
    """rliable's performance profiles of the final EWMA: one panel per environment (every seed each
    method has), and the six together (normalised_pool, as the stats table's last row), into
    profiles.png."""
    from kippo.experiments.plots import performance_profiles

    panels = []
    for env in ENVS:
        per = all_seeds(env)
        if len(per.get("ppo", {})) < 2 or len(per.get("kippo", {})) < 2:
            continue
        panels.append((env, {m: np.array([float(r["final_ewma"]) for r in per[a].values()])
                             for a, m in (("ppo", "PPO"), ("kippo", "KIPPO"))}))
    pool = normalised_pool()
    if pool is not None:
        cs, p, k = pool
        panels.append((f"all six, min-max normalised (seeds {seeds_text(cs)})", {"PPO": p, "KIPPO": k}))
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


UNITS_JSON = os.path.join(HERE, "units.json")
UNIT_FIELDS = ("unit", "env", "item", "command", "commit", "wall", "status", "files", "result", "notes")
UNIT_STATUSES = ("done", "running", "planned", "lost")


def units() -> list[dict]:
    """The records of units.json: one per unit of training work (its commands, commit, wall time,
    status, files under docs/results, result and notes: the lab log, as data)."""
    with open(UNITS_JSON, encoding="utf-8") as f:
        return json.load(f)["units"]


def _cell(text: str) -> str:
    return text.replace("|", "\\|") if text else "–"


def units_table() -> str:
    """The short table of units.json (one row per unit, no commands in the cells), and below it a
    collapsed list of each unit's commands; the rest of each record (result, notes) stays in the
    JSON."""
    rows = ["| unit | env | item | status | wall | commit | files |", "|---|---|---|---|---|---|---|"]
    cmds = []
    for u in units():
        commit = u["commit"] + (f" (resumed at {u['resumed_at']})" if u.get("resumed_at") else "")
        files = f"`{u['files']}`" if u["files"] else "–"
        rows.append(f"| {_cell(u['unit'])} | {u['env']} | {_cell(u['item'])} | {u['status']} | {_cell(u['wall'])} | "
                    f"{_cell(commit)} | {files} |")
        line = "; ".join(f"`{c}`" for c in u["command"]) or "(not recorded)"
        if u.get("land"):
            line += "; read / landed with " + "; ".join(f"`{c}`" for c in u["land"])
        cmds.append(f"- {u['unit']} ({u['env']}): {line}")
    return "\n".join(rows + ["", "<details><summary>Each unit's commands (what trains, in order; then how its runs "
                              "were read or landed)</summary>", ""] + cmds + ["", "</details>"])


# every generated section: (markdown file, section name) -> the function that writes its body;
# tests/test_results_docs.py checks the committed files against these
RESULTS_README = os.path.join(HERE, "README.md")
SECTIONS = {
    (RESULTS_README, "summary"): table, (os.path.join(ROOT, "README.md"), "headline"): headline_table,
    (RESULTS_README, "stats"): stats_table, (RESULTS_README, "ewma"): ewma_table,
    (RESULTS_README, "subsets"): subsets_table, (RESULTS_README, "grid"): grid_table,
    (RESULTS_README, "selection"): selection_table, (RESULTS_README, "switches"): switches_table,
    (RESULTS_README, "thesis_selection"): thesis_selection_table, (RESULTS_README, "units"): units_table,
    (RESULTS_README, "audit"): audit_table, (RESULTS_README, "ablation"): ablation_table,
}


if __name__ == "__main__":
    from kippo.run.sections import write_section

    bodies: dict = {}
    for (path, name), make in SECTIONS.items():
        if make not in bodies:
            bodies[make] = make()
            print(bodies[make])
        write_section(path, name, bodies[make])
    with open(OUTCOME_LINKS, "w") as f:
        json.dump(outcome_links(), f, indent=1, sort_keys=True)
        f.write("\n")
    print("wrote", OUTCOME_LINKS)
    print("wrote", profiles_figure())
    print("wrote", seeds_figure())
