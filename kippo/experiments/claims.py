"""The thesis' Section 4.3 claims about its hyperparameters, each checked on a sweep's trials.

The thesis reads its claims off box plots and a random forest (Figures 4.3-4.10) of 7,200 runs;
a sweep of ours has tens of trials of two seeds each, so every claim here is a number with an
interval, and the verdict says how far the interval lets it go:

    supports      the interval lies on the claim's side of its threshold
    contradicts   the interval lies on the other side
    cannot tell   the interval straddles the threshold (or the sweep lacks the trials)

Each claim is one statistic of the standardised trials (`analysis.standardise`: Mean 0 = the
baseline, Std. 1 = the baseline's spread): e.g. "ω2 < 0.5 beats the baseline in mean returns" is
the median Mean of the trials with ω2 < 0.5, against 0. The interval is a percentile bootstrap
over the trials (whole trials resampled with replacement, so it carries both the seeds' noise in
each trial's Mean and the spread between the trials). A claim of no effect ("depth does not
matter") is an equivalence claim: the range of the group medians against a margin of
EQUIVALENCE_MARGIN baseline standard deviations, supported only when its interval lies below it.

Why a table of claims and not only the plots: a box plot of 24 trials always shows some trend;
whether the trend is the thesis' or the noise's is what the interval says.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd
import scipy.stats

from kippo.experiments import plots

# a no-effect claim holds when its groups' medians differ by less than this many baseline stds
EQUIVALENCE_MARGIN = 0.5
FOREST_TREES = 100    # trees of each bootstrap forest (the importance claims refit one per resample)
FOREST_REPS = 200     # resamples of the importance claims (a forest each: ~0.1 s)

# {"z_mean": [trials], "z_std": [trials], <hyperparameter>: [trials], "group:<hyperparameter>": [trials]
#  (its box-plot group label), "_params": [names], "_labels": {hyperparameter: [group labels]}}
Columns = dict


@dataclass(frozen=True)
class Claim:
    key: str
    figure: str
    text: str                                   # the thesis' claim, in short
    reads: str                                  # what the statistic is
    needs: tuple[str, ...]                      # hyperparameters that must vary in the sweep
    statistic: Callable[[Columns], float]       # of the trials; nan when a group is empty
    side: str                                   # ">": the claim is statistic > threshold; "<": below
    threshold: float
    forest: bool = False                        # refits a random forest per resample (fewer reps)


# ---------------------------------------------------------------- statistics of groups of trials

def _median(c: Columns, metric: str, mask) -> float:
    v = c[metric][mask]
    v = v[np.isfinite(v)]
    return float(np.median(v)) if len(v) else float("nan")


def _iqr(v) -> float:
    v = v[np.isfinite(v)]
    return float(np.subtract(*np.percentile(v, [75, 25]))) if len(v) >= 2 else float("nan")


def _group_medians(c: Columns, param: str, metric: str = "z_mean") -> dict:
    """{group label: median of metric} over the box plots' groups of `param` (plots.groups of the
    whole sweep, fixed across the resamples)."""
    g = c[f"group:{param}"]
    return {lab: _median(c, metric, g == lab) for lab in c["_labels"][param]}


def min_group_median(param: str) -> Callable[[Columns], float]:
    """The worst group's median Mean: > 0 says every value of `param` beats the baseline. nan when
    a group the sweep has is empty in a resample (the whole sweep's groups are the ones claimed)."""
    def f(c):
        m = list(_group_medians(c, param).values())
        return min(m) if m and all(np.isfinite(m)) else float("nan")
    return f


def median_where(param: str, test: Callable[[np.ndarray], np.ndarray], metric: str = "z_mean"):
    def f(c):
        return _median(c, metric, test(c[param]))
    return f


def min_median_where(param: str, test: Callable[[np.ndarray], np.ndarray]):
    """The worst median Mean among the values of `param` that pass `test`."""
    def f(c):
        vals = np.unique(c[param][test(c[param])])
        if not len(vals):
            return float("nan")
        return min(_median(c, "z_mean", c[param] == v) for v in vals)
    return f


def median_gap(param: str, a: Callable, b: Callable):
    """median Mean of the trials passing a minus that of those passing b."""
    def f(c):
        return _median(c, "z_mean", a(c[param])) - _median(c, "z_mean", b(c[param]))
    return f


def iqr_gap(param: str, value) -> Callable[[Columns], float]:
    """IQR of the Mean at param == value minus the smallest IQR among the other values: < 0 says
    `value` has the most compact distribution."""
    def f(c):
        v = c[param]
        others = [_iqr(c["z_mean"][v == u]) for u in np.unique(v) if u != value]
        others = [o for o in others if np.isfinite(o)]
        mine = _iqr(c["z_mean"][v == value])
        return mine - min(others) if others and np.isfinite(mine) else float("nan")
    return f


def median_range(param: str) -> Callable[[Columns], float]:
    """Largest minus smallest group median of the Mean (0: the groups agree)."""
    def f(c):
        m = [x for x in _group_medians(c, param).values() if np.isfinite(x)]
        return max(m) - min(m) if len(m) >= 2 else float("nan")
    return f


def spearman(param: str) -> Callable[[Columns], float]:
    def f(c):
        x, y = c[param], c["z_mean"]
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.sum() < 3 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
            return float("nan")
        return float(scipy.stats.spearmanr(x[ok], y[ok]).statistic)
    return f


def importance_lead(top: tuple[str, ...]) -> Callable[[Columns], float]:
    """The least important of `top` minus the most important of the rest, in a random forest's
    impurity importance for the Mean (Figure 4.3): > 0 says `top` are the most important."""
    def f(c):
        from sklearn.ensemble import RandomForestRegressor  # lazy, as analysis.importance
        params = [p for p in c["_params"] if np.ptp(c[p]) > 0 or p in top]
        rest = [p for p in params if p not in top]
        if not rest or any(np.ptp(c[p]) == 0 for p in top):
            return float("nan")
        X = np.column_stack([c[p] for p in params])
        rf = RandomForestRegressor(n_estimators=FOREST_TREES, random_state=0, n_jobs=1).fit(X, c["z_mean"])
        imp = dict(zip(params, rf.feature_importances_))
        return min(imp[p] for p in top) - max(imp[p] for p in rest)
    return f


def _below(x):
    return lambda v: v < x


def _above(x):
    return lambda v: v > x


def _at_least(x):
    return lambda v: v >= x


def _equal(x):
    return lambda v: v == x


# ---------------------------------------------------------------- the claims (thesis Section 4.3)

CLAIMS: tuple[Claim, ...] = (
    Claim("w2_most_important", "4.3", "ω2 is the most important hyperparameter for the mean",
          "importance of ω2 minus the largest other (random forest, Mean)", ("w_pred_latent",),
          importance_lead(("w_pred_latent",)), ">", 0.0, forest=True),
    Claim("top_three", "4.3", "ω2, the latent dimension and ω3 are the three most important for the mean",
          "smallest importance of the three minus the largest other", ("w_pred_latent", "latent_dim", "w_pred_state"),
          importance_lead(("w_pred_latent", "latent_dim", "w_pred_state")), ">", 0.0, forest=True),
    Claim("w1_all_beat", "4.4", "every ω1 value beats the baseline (median mean returns above it)",
          "lowest median Mean over the four ω1 ranges", ("w_rec",), min_group_median("w_rec"), ">", 0.0),
    Claim("w2_low_beats", "4.5", "ω2 below 0.5 beats the baseline in mean returns",
          "median Mean of the trials with ω2 < 0.5", ("w_pred_latent",),
          median_where("w_pred_latent", _below(0.5)), ">", 0.0),
    Claim("w2_low_better", "4.5", "ω2 below 0.5 is better than ω2 of 0.5 and above",
          "median Mean, ω2 < 0.5 minus ω2 >= 0.5", ("w_pred_latent",),
          median_gap("w_pred_latent", _below(0.5), _at_least(0.5)), ">", 0.0),
    Claim("w3_high_beats", "4.6", "ω3 above 0.25 beats the baseline in mean returns",
          "median Mean of the trials with ω3 > 0.25", ("w_pred_state",),
          median_where("w_pred_state", _above(0.25)), ">", 0.0),
    Claim("latent_32_beats", "4.7", "every latent dimension of 32 or more beats the baseline",
          "lowest median Mean over latent 32, 48, 64", ("latent_dim",),
          min_median_where("latent_dim", _at_least(32)), ">", 0.0),
    Claim("latent_16_worse", "4.7", "latent dimension 16 degrades",
          "median Mean, latent 16 minus latent >= 32", ("latent_dim",),
          median_gap("latent_dim", _equal(16), _at_least(32)), "<", 0.0),
    Claim("latent_48_mean", "4.7", "latent dimension 48 improves the mean returns",
          "median Mean of latent 48", ("latent_dim",), median_where("latent_dim", _equal(48)), ">", 0.0),
    Claim("latent_48_std", "4.7", "latent dimension 48 lowers the variability",
          "median Std. of latent 48", ("latent_dim",), median_where("latent_dim", _equal(48), "z_std"), "<", 1.0),
    Claim("horizon_all_beat", "4.8", "every prediction horizon beats the baseline (median mean above it)",
          "lowest median Mean over H", ("horizon",), min_group_median("horizon"), ">", 0.0),
    Claim("horizon_3_compact", "4.8", "horizon 3 has the most compact distribution (a good starting point)",
          "IQR of the Mean at H 3 minus the smallest IQR at another H", ("horizon",), iqr_gap("horizon", 3), "<", 0.0),
    Claim("depth_flat", "4.9", "the number of layers does not matter",
          f"range of the median Mean over 1, 2, 3 layers (margin {EQUIVALENCE_MARGIN})", ("hidden_layers",),
          median_range("hidden_layers"), "<", EQUIVALENCE_MARGIN),
    Claim("neurons_64_worse", "4.10", "64 neurons per layer is worse than more",
          "median Mean, 64 neurons minus >= 128", ("hidden_size",),
          median_gap("hidden_size", _equal(64), _at_least(128)), "<", 0.0),
    Claim("neurons_more_better", "4.10", "more neurons per layer gives better mean returns",
          "Spearman rank correlation of neurons and Mean", ("hidden_size",), spearman("hidden_size"), ">", 0.0),
)


# ---------------------------------------------------------------- checking them

def columns(std_df: pd.DataFrame, params: list[str], env: str | None = None) -> Columns:
    """The trials as arrays: the Mean and Std. averaged over the envs (env=None) or of one env, the
    hyperparameters (non-numeric ones as ordinal codes) and their box-plot groups."""
    suffix = "" if env is None else f"[{env}]"
    c = {"z_mean": std_df[f"z_mean{suffix}"].to_numpy(np.float64),
         "z_std": std_df[f"z_std{suffix}"].to_numpy(np.float64), "_params": list(params), "_labels": {}}
    for p in params:
        v = pd.to_numeric(std_df[p], errors="coerce")
        if v.isna().any():  # categorical values
            v = std_df[p].astype("category").cat.codes
        c[p] = v.to_numpy(np.float64)
        g, c["_labels"][p] = plots.groups(c[p])
        c[f"group:{p}"] = np.asarray(g)
    return c


def _take(c: Columns, idx: np.ndarray) -> Columns:
    """The resample `idx` of the trials (the names and group labels kept)."""
    return {k: (v if k.startswith("_") else v[idx]) for k, v in c.items()}


def verdict(side: str, threshold: float, lo: float, hi: float) -> str:
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return "cannot tell"
    above, below = lo > threshold, hi < threshold
    if side == ">":
        return "supports" if above else "contradicts" if below else "cannot tell"
    return "supports" if below else "contradicts" if above else "cannot tell"


def check(claim: Claim, c: Columns, reps: int = 2000, size: float = 0.95, seed: int = 0) -> dict:
    """{"value", "ci", "verdict", "why", "undefined"} of one claim on the trials `c`.

    undefined: the share of resamples in which the statistic is undefined (a group drawn empty);
    they are left out of the interval, and when more than a tenth are, the verdict is "cannot tell"."""
    n = len(c["z_mean"])
    missing = [p for p in claim.needs if p not in c or len(np.unique(c[p][np.isfinite(c[p])])) < 2]
    if missing:
        return {"value": float("nan"), "ci": (float("nan"), float("nan")), "verdict": "cannot tell",
                "why": f"{', '.join(missing)} {'does' if len(missing) == 1 else 'do'} not vary in the sweep",
                "undefined": 1.0}
    value = claim.statistic(c)
    if not np.isfinite(value):
        return {"value": value, "ci": (float("nan"), float("nan")), "verdict": "cannot tell",
                "why": "the sweep has no trials in a group the claim compares", "undefined": 1.0}
    rng = np.random.default_rng(seed)
    reps = min(reps, FOREST_REPS) if claim.forest else reps
    dist = np.array([claim.statistic(_take(c, rng.integers(0, n, n))) for _ in range(reps)])
    ok = np.isfinite(dist)
    undefined = float(1.0 - ok.mean())
    alpha = (1.0 - size) / 2.0
    lo, hi = (np.percentile(dist[ok], [100 * alpha, 100 * (1 - alpha)]) if ok.sum() >= 20
              else (float("nan"), float("nan")))
    v = verdict(claim.side, claim.threshold, float(lo), float(hi))
    why = ""
    if undefined > 0.1:
        v, why = "cannot tell", f"{undefined:.0%} of the resamples leave a compared group empty"
    return {"value": float(value), "ci": (float(lo), float(hi)), "verdict": v, "why": why, "undefined": undefined}


def check_all(std_df: pd.DataFrame, params: list[str], envs: list[str] | None = None, reps: int = 2000,
              seed: int = 0) -> pd.DataFrame:
    """One row per claim and view (the Mean over the envs, then each env when there are several)."""
    views = [None] + (list(envs) if envs and len(envs) > 1 else [])
    rows = []
    for env in views:
        c = columns(std_df, params, env)
        for claim in CLAIMS:
            r = check(claim, c, reps=reps, seed=seed)
            rows.append({"claim": claim.key, "figure": claim.figure, "thesis": claim.text, "statistic": claim.reads,
                         "env": env or "all", "claimed": f"{claim.side} {claim.threshold:g}", "value": r["value"],
                         "ci_low": r["ci"][0], "ci_high": r["ci"][1], "verdict": r["verdict"], "why": r["why"],
                         "trials": len(c["z_mean"])})
    return pd.DataFrame(rows)
