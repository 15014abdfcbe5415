"""Figures: training curves (Figure 4.2), performance profiles (rliable), hyperparameter importance
(Figure 4.3), box plots (Figures 4.4-4.10) and contour plots (Figures 4.11-4.23), with the colour
scale of Table 4.9:

    standardised mean of final returns: blue > 0 (better than the baseline), white ~ 0, red < 0
    standardised std of final returns:  green < 1 (less variable), white ~ 1, purple > 1

i.e. a diverging colormap centred on the baseline (0 for the mean, 1 for the std ratio).
matplotlib's object API only (no pyplot): plotting never changes a notebook's backend."""

from __future__ import annotations

import itertools
import warnings

import matplotlib
import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.colors import TwoSlopeNorm
from matplotlib.figure import Figure

from kippo.experiments.stats import performance_profile
from kippo.terms import TERMS, WEIGHTS

MEAN_CMAP = "RdBu"    # red (worse) - white - blue (better)
STD_CMAP = "PRGn_r"   # green (< 1, lower variability) - white - purple (> 1)
METRICS = {"z_mean": ("Mean (standardised)", MEAN_CMAP, 0.0),
           "z_std": ("Std. (standardised)", STD_CMAP, 1.0)}

LABELS = {"latent_dim": "Latent Dim.", "horizon": "Pred. Horizon H", "hidden_layers": "Num. Layers",
          "hidden_size": "Neurons per Layer", **{t.weight: f"ω{t.symbol[1:]} ({t.label})" for t in TERMS}}


# the order of the thesis' box plots (Figures 4.4-4.10); other names follow alphabetically
ORDER = [*WEIGHTS, "latent_dim", "horizon", "hidden_layers", "hidden_size"]
# the pairs of the thesis' contour plots (Figures 4.11-4.23)
THESIS_PAIRS = [*itertools.combinations(WEIGHTS, 2), *((w, "latent_dim") for w in WEIGHTS),
                *((w, "horizon") for w in WEIGHTS), ("hidden_layers", "horizon"), ("hidden_size", "horizon"), ("horizon", "latent_dim"),
                ("hidden_layers", "hidden_size")]


def ordered(names) -> list[str]:
    return sorted(names, key=lambda n: (ORDER.index(n) if n in ORDER else len(ORDER), n))


def label(name: str) -> str:
    return LABELS.get(name, name)


def centred_norm(values, centre: float) -> TwoSlopeNorm:
    """Diverging norm centred on the baseline, symmetric so equal distances get equal colour."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    d = float(np.max(np.abs(v - centre))) if len(v) else 1.0
    d = max(d, 1e-6)
    low = centre - d
    if centre > 0 and (len(v) == 0 or v.min() >= 0):  # a ratio (std / baseline std) is never negative
        low = max(0.0, low)
    return TwoSlopeNorm(vcenter=centre, vmin=low, vmax=centre + d)


def training_curves(curves: dict, path: str, title: str = "") -> str:
    """curves: {env: [(method label, DataFrame(seed, global_step, ewma_return)), ...]}; one panel per
    environment: mean over seeds (line) and std (shaded), x = global step, y = EWMA return."""
    envs = list(curves)
    n = len(envs)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(5.2 * cols, 3.8 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, env in zip(axes, envs):
        for i, (name, df) in enumerate(curves[env]):
            wide = df.pivot_table(index="global_step", columns="seed", values="ewma_return", dropna=False)
            x = wide.index.to_numpy()
            vals = wide.to_numpy(dtype=np.float64)
            with warnings.catch_warnings():  # steps before any seed finished an episode: NaN
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(vals, axis=1), np.nanstd(vals, axis=1)
            colour = f"C{i}"
            ax.plot(x, mean, color=colour, label=f"{name} ({vals.shape[1]} seeds)", lw=1.6)
            ax.fill_between(x, mean - std, mean + std, color=colour, alpha=0.25, lw=0)
        ax.set_title(env)
        ax.set_xlabel("global step")
        ax.set_ylabel("EWMA of episodic return")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    for ax in axes[n:]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=120)
    return path


def performance_profiles(panels: list, path: str, n_taus: int = 101, seed: int = 0) -> dict:
    """rliable's performance profiles (run-score distributions, Agarwal et al. 2021, Fig. 5): one
    panel per (title, {method: scores}), scores [runs] or [runs, tasks] (normalise several tasks
    first). Each curve is the fraction of runs with a final score > tau (step-free: read it as "a
    random seed of this method beats tau with this probability"); the band is its stratified-bootstrap
    95 % interval. Where two curves' bands separate, one method stochastically dominates; a mean
    alone hides that. Taus span the pooled scores of the panel's methods.

    Returns {title: {"taus": [k], method: (profile [k], interval [2, k])}} and writes the PNG."""
    n = len(panels)
    cols = min(n, 4)
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(3.6 * cols, 3.0 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    out: dict = {}
    for ax, (title, methods) in zip(axes, panels):
        pooled = np.concatenate([np.ravel(np.asarray(v, dtype=float)) for v in methods.values()])
        lo, hi = float(pooled.min()), float(pooled.max())
        pad = 0.05 * (hi - lo or 1.0)
        taus = np.linspace(lo - pad, hi + pad, n_taus)
        out[title] = {"taus": taus}
        for i, (name, scores) in enumerate(methods.items()):
            prof, ci = performance_profile(scores, taus, ci=True, seed=seed)
            out[title][name] = (prof, ci)
            shape = np.shape(scores)
            runs = f"{shape[0]} runs" + (f" x {shape[1]} tasks" if len(shape) == 2 else "")
            ax.plot(taus, prof, color=f"C{i}", lw=1.6, label=f"{name} ({runs})")
            ax.fill_between(taus, ci[0], ci[1], color=f"C{i}", alpha=0.2, lw=0)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("final score τ")
        ax.set_ylabel("fraction of runs > τ")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=7)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.savefig(path, dpi=120)
    return out


def importance_bars(importance, path: str) -> str:
    """importance: DataFrame indexed by hyperparameter with columns z_mean, z_std (each sums to 1)."""
    names = list(importance.index)
    x = np.arange(len(names))
    fig = Figure(figsize=(max(6.0, 1.1 * len(names) + 2), 4.0), layout="constrained")
    ax = fig.subplots()
    w = 0.38
    ax.bar(x - w / 2, importance["z_mean"], w, label="Mean final returns", color="tab:blue")
    ax.bar(x + w / 2, importance["z_std"], w, label="Std. final returns", color="tab:green")
    ax.set_xticks(x, [label(n) for n in names], rotation=30, ha="right")
    ax.set_ylabel("importance (random forest)")
    ax.set_ylim(0, 1)
    ax.set_title("Hyperparameter importance")
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=120)
    return path


def groups(values, max_levels: int = 8, bins: int = 4):
    """(group label per row, ordered labels): the distinct values when there are few, else
    `bins` equal-width ranges (the loss weights' 0.00-1.00 in steps of 0.05)."""
    v = np.asarray(values, dtype=np.float64)
    uniq = np.unique(v[np.isfinite(v)])
    if len(uniq) <= max_levels:
        labs = [_num(u) for u in uniq]
        return [_num(x) for x in v], labs
    edges = np.linspace(uniq[0], uniq[-1], bins + 1)
    labs = [f"{edges[i]:.2f}–{edges[i + 1]:.2f}" for i in range(bins)]
    idx = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, bins - 1)
    return [labs[i] for i in idx], labs


def _num(x) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


def box_plot(df, param: str, path: str) -> str:
    """Two panels (standardised mean, standardised std) of the trials grouped by one hyperparameter;
    each box coloured by its median on the Table 4.9 scale, the baseline as a dashed line."""
    g, order = groups(df[param].to_numpy())
    fig = Figure(figsize=(10, 4), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, (metric, (title, cmap_name, centre)) in zip(axes, METRICS.items()):
        data = [df[metric].to_numpy()[np.array(g) == lab] for lab in order]
        data = [d[np.isfinite(d)] for d in data]
        keep = [i for i, d in enumerate(data) if len(d)]
        data, labs = [data[i] for i in keep], [order[i] for i in keep]
        norm = centred_norm(df[metric].to_numpy(), centre)
        cmap = _cmap(cmap_name)
        if data:
            bp = ax.boxplot(data, patch_artist=True, tick_labels=labs, medianprops={"color": "black"})
            for patch, d in zip(bp["boxes"], data):
                patch.set_facecolor(cmap(norm(np.median(d))))
                patch.set_edgecolor("0.3")
        ax.axhline(centre, color="0.3", ls="--", lw=1, label="baseline")
        ax.set_title(title)
        ax.set_xlabel(label(param))
        ax.grid(axis="y", alpha=0.3)
        _colorbar(fig, ax, cmap, norm)
    fig.suptitle(f"Effect of {label(param)}")
    fig.savefig(path, dpi=120)
    return path


def contour_plot(df, px: str, py: str, path: str) -> str:
    """Two panels: the standardised mean and std over a pair of hyperparameters (points averaged
    per distinct pair, then tricontourf; a scatter when the points cannot be triangulated)."""
    fig = Figure(figsize=(11, 4.4), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, (metric, (title, cmap_name, centre)) in zip(axes, METRICS.items()):
        agg = df[[px, py, metric]].dropna().groupby([px, py], as_index=False)[metric].mean()
        x, y, z = (agg[c].to_numpy(dtype=np.float64) for c in (px, py, metric))
        norm = centred_norm(z, centre)
        cmap = _cmap(cmap_name)
        levels = np.linspace(norm.vmin, norm.vmax, 17)
        drawn = False
        if len(z) >= 3 and np.ptp(x) > 0 and np.ptp(y) > 0:
            try:
                ax.tricontourf(x, y, z, levels=levels, cmap=cmap, norm=norm, extend="both")
                drawn = True
            except (ValueError, RuntimeError):  # collinear points: no triangulation
                drawn = False
        if drawn:
            ax.scatter(x, y, s=6, c="k", alpha=0.5)
        else:
            ax.scatter(x, y, c=z, cmap=cmap, norm=norm, s=60, edgecolors="0.3")
        ax.set_xlabel(label(px))
        ax.set_ylabel(label(py))
        ax.set_title(title)
        _colorbar(fig, ax, cmap, norm)
    fig.suptitle(f"{label(px)} × {label(py)}")
    fig.savefig(path, dpi=120)
    return path


def _cmap(name: str):
    return matplotlib.colormaps[name]


def _colorbar(fig, ax, cmap, norm) -> None:
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.9)
