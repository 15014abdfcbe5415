"""`kippo analyze SWEEP_DIR`: the hyperparameter analysis of thesis Section 4.3.

Standardisation (per environment, against the baseline's mean mu_b and std sigma_b over seeds):
the seeds' final returns G become (G - mu_b) / sigma_b, so a trial's

    z_mean = (mean - mu_b) / sigma_b     0 = the baseline, > 0 better
    z_std  = std / sigma_b               1 = the baseline, < 1 less variable

and, as the thesis, "Mean" / "Std." average these over the environments. Then: random-forest
importance of each hyperparameter for both (Figure 4.3), box plots per hyperparameter (Figures
4.4-4.10), contour plots per pair (Figures 4.11-4.23), with Table 4.9's colour scale; the thesis'
Section 4.3 claims checked one by one with bootstrap intervals (kippo.experiments.claims); how much
picking the best trial overstates it, and the commands that rerun the best trials on fresh seeds.
PNGs, standardized.csv, importance.csv, claims.csv and analysis.md in SWEEP_DIR/analysis (or --out).

The baseline: --baseline CSV (compare.csv of `kippo compare`, or rows like published_results.csv:
env, method, final_ewma_mean, final_ewma_std), else the sweep's own baseline rows.
"""

from __future__ import annotations

import itertools
import json
import os
import re
from dataclasses import dataclass
from typing import Annotated, Literal, Optional

import numpy as np
import pandas as pd
import tyro

from kippo.experiments import claims, plots
from kippo.experiments.reporter import Reporter
from kippo.experiments.runner import ExperimentError, train_field_names
from kippo.experiments.stats import null_overstatement
from kippo.experiments.sweep import read_results, results_path
from kippo.experiments.tables import fmt, markdown

META = {"trial_id", "kind", "algo", "env", "status", "final_ewma_mean", "final_ewma_std", "cte_mean", "cte_std",
        "wall_s", "seeds", "steps", "finished_at", "error"}


@dataclass
class AnalyzeConfig:
    sweep_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SWEEP_DIR")]
    """the sweep directory (results.csv from kippo sweep)"""
    baseline: Optional[str] = None
    """CSV with the baseline per env (compare.csv, or published_results.csv-like rows); default: the
    sweep's own baseline rows"""
    baseline_method: str = "PPO"
    """the method of the baseline rows in --baseline (column `method`, any case)"""
    baseline_source: Optional[str] = None
    """only rows of this `source` in --baseline (e.g. kippo_thesis)"""
    out: Optional[str] = None
    """output directory (default: SWEEP_DIR/analysis)"""
    n_estimators: int = 500
    """trees of the random forest"""
    random_state: int = 0
    """seed of the random forest"""
    claim_reps: int = 2000
    """bootstrap resamples of each claim's interval (the importance claims: at most 200, a forest each)"""
    fresh_top: int = 3
    """write the fresh-seed commands of this many best trials"""
    pairs: Literal["all", "thesis"] = "all"
    """contour plots of every pair of varying hyperparameters, or only the thesis' 13 (Figures 4.11-4.23)"""
    progress: bool = True
    """show progress (rich)"""


DESCRIPTION = ("Section 4.3 of the thesis on a sweep: per-env standardisation against the baseline, random-"
               "forest importance (Figure 4.3), box plots (4.4-4.10) and contour plots (4.11-4.23).")


# ---------------------------------------------------------------- inputs

def load_sweep(sweep_dir: str):
    """(results DataFrame of the last row per trial and env, hyperparameter names)."""
    if not os.path.isdir(sweep_dir):
        raise ExperimentError(f"{sweep_dir!r} is not a directory; pass the --out of a kippo sweep")
    if not os.path.exists(results_path(sweep_dir)):
        raise ExperimentError(f"{sweep_dir!r} holds no results.csv: no sweep has written there "
                              f"yet (run `kippo sweep --out {sweep_dir}` first)")
    df = read_results(sweep_dir)
    if len(df) == 0:
        raise ExperimentError(f"{results_path(sweep_dir)!r} has no results rows yet")
    spec_path = os.path.join(sweep_dir, "sweep.json")
    if os.path.exists(spec_path):
        with open(spec_path) as f:
            params = list(json.load(f)["param_names"])
    else:
        names = set(train_field_names())
        params = [c for c in df.columns if c not in META and c in names]
    if not params:
        raise ExperimentError(f"{sweep_dir!r}: no hyperparameter columns in results.csv")
    return df, params


def _norm_env(env: str) -> str:
    return re.sub(r"-v\d+$", "", env)


def baseline_table(df, cfg: AnalyzeConfig) -> tuple[dict, list[str]]:
    """{env of the sweep: (mu_b, sigma_b)} and notes on how it was chosen."""
    envs = list(dict.fromkeys(df["env"]))
    notes = []
    if cfg.baseline is not None:
        if not os.path.exists(cfg.baseline):
            raise ExperimentError(f"--baseline {cfg.baseline!r}: no such file")
        b = pd.read_csv(cfg.baseline)
        missing = {"env", "final_ewma_mean", "final_ewma_std"} - set(b.columns)
        if missing:
            raise ExperimentError(f"--baseline {cfg.baseline!r}: needs columns env, final_ewma_mean, final_ewma_std "
                                  f"(missing {sorted(missing)})")
        if "method" in b:
            b = b[b["method"].astype(str).str.lower() == cfg.baseline_method.lower()]
        if cfg.baseline_source is not None and "source" in b:
            b = b[b["source"].astype(str) == cfg.baseline_source]
        where = f"{cfg.baseline} ({cfg.baseline_method}" + (f", {cfg.baseline_source})" if cfg.baseline_source else ")")
    else:
        b = df[(df["kind"] == "baseline") & (df["status"] == "ok")]
        where = "the sweep's baseline trial"
        if len(b) == 0:
            raise ExperimentError("the sweep has no baseline rows (it ran with --no-baseline): pass "
                                  "--baseline CSV (compare.csv of kippo compare, or published_results.csv)")
    out = {}
    for env in envs:
        rows = b[b["env"] == env]
        if len(rows) == 0:  # e.g. LunarLanderContinuous-v2 (thesis) for -v3 (gymnasium 1.x)
            rows = b[b["env"].map(_norm_env) == _norm_env(env)]
            if len(rows) and rows["env"].iloc[0] != env:
                notes.append(f"{env}: baseline of {rows['env'].iloc[0]}")
        if len(rows) > 1 and "setting" in rows:
            pref = rows[rows["setting"].astype(str) == "baseline"]
            rows = pref if len(pref) else rows
        if len(rows) > 1:
            src = rows["source"].iloc[0] if "source" in rows else "first"
            notes.append(f"{env}: {len(rows)} baseline rows, the first ({src}) is used; --baseline-source chooses")
        if len(rows) == 0:
            notes.append(f"{env}: no baseline in {where}, left out")
            continue
        mu, sigma = float(rows["final_ewma_mean"].iloc[0]), float(rows["final_ewma_std"].iloc[0])
        if not (np.isfinite(mu) and np.isfinite(sigma) and sigma > 0):
            notes.append(f"{env}: baseline std {sigma} cannot standardise, left out")
            continue
        out[env] = (mu, sigma)
    if not out:
        raise ExperimentError(f"no environment of the sweep ({', '.join(envs)}) has a usable "
                              f"baseline in {where}")
    notes.insert(0, f"baseline: {where}")
    return out, notes


def standardise(df, params: list[str], baseline: dict):
    """One row per trial: its hyperparameters, z_mean and z_std averaged over the envs with a
    baseline (only trials with an ok row on every such env), and the per-env values."""
    t = df[(df["kind"] != "baseline") & (df["status"] == "ok") & df["env"].isin(list(baseline))].copy()
    for p in params:  # integer hyperparameters read back as floats next to the baseline's blanks
        v = pd.to_numeric(t[p], errors="coerce")
        if v.notna().all() and (v == v.round()).all():
            t[p] = v.astype(int)
    mu = t["env"].map(lambda e: baseline[e][0])
    sigma = t["env"].map(lambda e: baseline[e][1])
    t["z_mean"] = (t["final_ewma_mean"].astype(float) - mu) / sigma
    t["z_std"] = t["final_ewma_std"].astype(float) / sigma
    n_env = len(baseline)
    rows = []
    for tid, g in t.groupby("trial_id", sort=False):
        if g["env"].nunique() < n_env:
            continue
        row = {"trial_id": tid, **{p: g[p].iloc[0] for p in params},
               "z_mean": float(g["z_mean"].mean()), "z_std": float(g["z_std"].mean())}
        for _, r in g.iterrows():
            row[f"z_mean[{r['env']}]"] = r["z_mean"]
            row[f"z_std[{r['env']}]"] = r["z_std"]
        rows.append(row)
    return pd.DataFrame(rows)


def importance(std_df, params: list[str], n_estimators: int = 500, random_state: int = 0):
    """Impurity importance (sums to 1) of each hyperparameter in a random forest predicting
    z_mean, and one predicting z_std (Figure 4.3)."""
    from sklearn.ensemble import RandomForestRegressor  # lazy: scikit-learn (~1 s) only for the importances
    X = _design(std_df, params)
    out = {}
    for metric in ("z_mean", "z_std"):
        y = std_df[metric].to_numpy(dtype=np.float64)
        ok = np.isfinite(y)
        if ok.sum() < 2:
            out[metric] = np.full(len(params), np.nan)
            continue
        rf = RandomForestRegressor(n_estimators=n_estimators, random_state=random_state, n_jobs=1)
        rf.fit(X[ok], y[ok])
        out[metric] = rf.feature_importances_
    return pd.DataFrame(out, index=params)


def _design(std_df, params: list[str]) -> np.ndarray:
    cols = []
    for p in params:
        v = std_df[p]
        try:
            cols.append(v.astype(float).to_numpy())
        except (TypeError, ValueError):  # categorical values: ordinal codes
            cols.append(v.astype("category").cat.codes.to_numpy(dtype=np.float64))
    return np.column_stack(cols)


# ---------------------------------------------------------------- the command

def analyze(cfg: AnalyzeConfig) -> dict:
    """Write the analysis; returns {"importance", "standardized", "md", "pngs", ...paths}."""
    df, params = load_sweep(cfg.sweep_dir)
    base, notes = baseline_table(df, cfg)
    std_df = standardise(df, params, base)
    if len(std_df) < 2:
        n_ok = int(((df["kind"] != "baseline") & (df["status"] == "ok")).sum())
        raise ExperimentError(f"{len(std_df)} trial(s) finished on every env with a baseline "
                              f"({n_ok} ok rows); the analysis needs at least 2")
    out = cfg.out or os.path.join(cfg.sweep_dir, "analysis")
    os.makedirs(out, exist_ok=True)
    params = plots.ordered(params)
    varying = [p for p in params if std_df[p].nunique() > 1]
    pairs = list(itertools.combinations(varying, 2))
    if cfg.pairs == "thesis":
        pairs = [(a, b) for a, b in plots.THESIS_PAIRS if a in varying and b in varying]
    pngs = {}
    with Reporter("kippo analyze", 2 + len(varying) + len(pairs), cfg.progress) as rep:
        imp = importance(std_df, params, cfg.n_estimators, cfg.random_state)
        pngs["importance"] = plots.importance_bars(imp, os.path.join(out, "importance.png"))
        rep.step()
        for p in varying:
            pngs[f"box_{p}"] = plots.box_plot(std_df, p, os.path.join(out, f"box_{p}.png"))
            rep.step()
        for a, b in pairs:
            pngs[f"contour_{a}__{b}"] = plots.contour_plot(std_df, a, b, os.path.join(out, f"contour_{a}__{b}.png"))
            rep.step()
        checked = claims.check_all(std_df, params, envs=list(base), reps=cfg.claim_reps, seed=cfg.random_state)
        rep.step()
    paths = {"standardized": os.path.join(out, "standardized.csv"), "importance_csv": os.path.join(out, "importance.csv"),
             "claims": os.path.join(out, "claims.csv"), "md": os.path.join(out, "analysis.md")}
    std_df.to_csv(paths["standardized"], index=False)
    imp.rename_axis("hyperparameter").to_csv(paths["importance_csv"])
    checked.to_csv(paths["claims"], index=False)

    n_trials = int(df.loc[df["kind"] != "baseline", "trial_id"].nunique())
    n_err = int(((df["kind"] != "baseline") & (df["status"] != "ok")).sum())
    md = ["# kippo analyze", "",
          f"Sweep `{cfg.sweep_dir}`: {n_trials} trials ({n_err} (trial, env) rows with an error); "
          f"{len(std_df)} finished on every env with a baseline ({', '.join(base)}) enter the analysis.", ""]
    md += [f"- {n}" for n in notes] + [""]
    md += ["Standardised per env against the baseline (mean mu_b, std sigma_b): Mean = (mean - mu_b) / sigma_b "
           "(0 = baseline, blue better, red worse), Std. = std / sigma_b (1 = baseline, green less variable, "
           "purple more), each averaged over the envs (thesis Section 4.3, Table 4.9).", "",
           "## Hyperparameter importance (random forest, Figure 4.3)", ""]
    order = imp.sort_values("z_mean", ascending=False).index
    md.append(markdown(["Hyperparameter", "Importance (Mean)", "Importance (Std.)"],
                       [[p, fmt(imp.loc[p, "z_mean"], 3), fmt(imp.loc[p, "z_std"], 3)] for p in order]))
    md += ["![importance](importance.png)", "", "## Best trials (by standardised Mean)", ""]
    best = std_df.sort_values("z_mean", ascending=False).head(10)
    md.append(markdown(["trial"] + params + ["Mean", "Std."],
                       [[r["trial_id"]] + [str(r[p]) for p in params] + [fmt(r["z_mean"], 3), fmt(r["z_std"], 3)]
                        for _, r in best.iterrows()]))
    md += selection_md(df, std_df, params, cfg)
    md += claims_md(checked)
    md += ["## Effects of individual hyperparameters (box plots, Figures 4.4-4.10)", ""]
    for p in varying:
        g, labs = plots.groups(std_df[p].to_numpy())
        grp = std_df.assign(_g=g).groupby("_g")
        med = grp[["z_mean", "z_std"]].median()
        cnt = grp.size()
        md.append(f"### {plots.label(p)} (`{p}`)\n")
        md.append(markdown(["value", "trials", "median Mean", "median Std."],
                           [[lab, str(int(cnt.get(lab, 0))), fmt(med["z_mean"].get(lab), 3),
                             fmt(med["z_std"].get(lab), 3)] for lab in labs if lab in med.index]))
        md.append(f"![box {p}](box_{p}.png)\n")
    if pairs:
        md += ["## Interactions (contour plots, Figures 4.11-4.23)", ""]
        md += [f"![{a} x {b}](contour_{a}__{b}.png)" for a, b in pairs] + [""]
    with open(paths["md"], "w") as f:
        f.write("\n".join(md))
    return {"importance": imp, "standardized_df": std_df, "claims_df": checked, "pngs": pngs, "out": out,
            "notes": notes, **paths}


def claims_md(checked: pd.DataFrame) -> list[str]:
    """The claims table: one row per claim, one column per view (all envs, then each env)."""
    views = list(dict.fromkeys(checked["env"]))
    rows = []
    for _, g in checked.groupby("claim", sort=False):
        r = g.iloc[0]
        cells = []
        for v in views:
            x = g[g["env"] == v].iloc[0]
            ci = f" [{fmt(x['ci_low'], 2)}, {fmt(x['ci_high'], 2)}]" if np.isfinite(x["ci_low"]) else ""
            why = f" ({x['why']})" if x["why"] else ""
            cells.append(f"{fmt(x['value'], 2)}{ci}: **{x['verdict']}**{why}")
        rows.append([f"{r['figure']}", r["thesis"], f"{r['statistic']} {r['claimed']}", *cells])
    n = int(checked["trials"].iloc[0]) if len(checked) else 0
    return ["## The thesis' Section 4.3 claims, one by one", "",
            f"Each claim is a statistic of the {n} standardised trials with a 95 % percentile bootstrap interval "
            "over the trials (kippo.experiments.claims): **supports** when the interval lies on the claim's side "
            "of the threshold, **contradicts** when it lies on the other side, **cannot tell** when it straddles "
            f"it. A claim of no effect needs its interval below a margin of {claims.EQUIVALENCE_MARGIN} baseline "
            "standard deviations.", "",
            markdown(["Fig.", "the thesis says", "statistic, claimed"] + [f"{v}: value [95 % CI]" for v in views],
                     rows)]


def selection_md(df: pd.DataFrame, std_df: pd.DataFrame, params: list[str], cfg: AnalyzeConfig) -> list[str]:
    """How far the best trial's Mean is above what noise alone would make the best of N equal
    trials, and the commands that measure it on fresh seeds (the seeds that picked it cannot)."""
    n = len(std_df)
    seeds = str(df["seeds"].dropna().iloc[0]).split() if "seeds" in df and df["seeds"].notna().any() else []
    k = max(1, len(seeds))
    sd = float(np.nanmedian(std_df["z_std"]))  # a run's spread over seeds, in baseline stds
    best = std_df.sort_values("z_mean", ascending=False).head(max(1, cfg.fresh_top))
    lead = null_overstatement(n, k, sd) if n >= 1 and np.isfinite(sd) else float("nan")
    md = ["## Selection: how optimistic the best trial is", "",
          f"The best of {n} trials has Mean {fmt(best['z_mean'].iloc[0], 2)} on the {k} seed(s) it was picked on. "
          f"Were all {n} trials equally good, noise alone (a trial's spread over seeds, the median Std. "
          f"{fmt(sd, 2)} baseline stds, over {k} seed(s)) would put the best one {fmt(lead, 2)} above its true "
          "Mean on average (stats.null_overstatement): read the best trials' Means as that much optimistic "
          "at most. Their fresh-seed check (seeds the pick did not see, beside the baseline):", ""]
    spec = {}
    spec_path = os.path.join(cfg.sweep_dir, "sweep.json")
    if os.path.exists(spec_path):
        with open(spec_path) as f:
            spec = json.load(f)
    fresh = " ".join(str(s) for s in range(101, 101 + max(k, 4)))
    envs = " ".join(dict.fromkeys(df.loc[df["kind"] != "baseline", "env"]))
    for _, r in best.iterrows():
        algo = df.loc[df["trial_id"] == r["trial_id"], "algo"].iloc[0]
        base_algo = spec.get("baseline_algo") or "ppo"
        flags = _flags({**spec.get("overrides", {}), **{p: r[p] for p in params}})
        steps = f" --steps {spec['steps']}" if spec.get("steps") else ""
        md.append(f"- `{r['trial_id']}` (Mean {fmt(r['z_mean'], 2)}): `kippo compare --env {envs} --algos "
                  f"{base_algo} {algo} --seeds {fresh}{steps} --out runs/fresh_{r['trial_id']} {flags}`")
    return md + [""]


def _flags(values: dict) -> str:
    """`kippo train` flags for TrainConfig values (tyro's spelling: --name-with-dashes)."""
    out = []
    for name, v in values.items():
        flag = "--" + name.replace("_", "-")
        if isinstance(v, (bool, np.bool_)):
            out.append(flag if v else "--no-" + name.replace("_", "-"))
        elif isinstance(v, (list, tuple)):
            out.append(f"{flag} {' '.join(str(x) for x in v)}")
        else:
            out.append(f"{flag} {v.item() if hasattr(v, 'item') else v}")
    return " ".join(out)


def main(argv: list[str]) -> int:
    cfg = tyro.cli(AnalyzeConfig, args=argv, prog="kippo analyze", description=DESCRIPTION)
    res = analyze(cfg)
    print(f"kippo analyze: wrote {res['md']} and {len(res['pngs'])} figures in {res['out']}")
    for note in res["notes"][1:]:
        print(f"  note: {note}")
    return 0
