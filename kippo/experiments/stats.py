"""rliable's statistics over per-seed final returns: "does KIPPO beat PPO?", per environment and
aggregated over environments (Agarwal et al. 2021, "Deep RL at the edge of the statistical precipice").

Why not rliable itself: rliable 1.2.0 needs arch < 8, arch 7.2 does not import under pandas 3 and
arch 8 rejects the `random_state=None` rliable passes, so its definitions are implemented here on
numpy / scipy.stats and tests/test_stats.py checks them against numbers made by the real rliable
(tests/data/rliable_reference.py).

Scores are a matrix [runs, tasks] (rliable's layout: scores[n, m] is run n on task m; a task is an
environment here), a vector [runs] for one task, or a dict {task: [runs]} (columns in the dict's
order). Two methods may have different numbers of runs but need the same tasks.

    iqm(s), mean(s)                       aggregate point estimates (rliable's aggregate_iqm / _mean)
    probability_of_improvement(x, y)      P(X > Y), ties 1/2, per task, averaged over tasks
    stratified_bootstrap_ci(f, *s)        rliable's stratified bootstrap percentile interval of f
    performance_profile(s, taus)          fraction of runs with score > tau (run-score distribution)
    normalise(s, low, high), pooled_minmax(*s)   min-max per task, to aggregate over environments
    compare_methods(a, b)                 all of the above for a results table / notebook
    selection_effect(picked_on, fresh)    how much a best-of-N pick overstates its setting on new seeds
    null_overstatement(n, seeds, sd)      ... and how much it would if all N settings were equally good
    null_lead_pvalue(n, seeds, sd, lead)  how often noise alone puts the best of N `lead` above their mean
    rank_correlation(x, y)                Spearman's rho of paired per-seed values, with a paired bootstrap interval

Randomness is a numpy Generator (`seed`: an int, a Generator or None), so intervals are
deterministic given a seed. The default is 10,000 resamples (rliable uses 50,000 for intervals):
the Monte-Carlo error of a 95 % percentile endpoint is then about sqrt(5) times rliable's, well
below the width of any interval over 4-10 seeds, and compare_methods takes tens of milliseconds.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any, Union

import numpy as np
import scipy.integrate
import scipy.stats

ArrayLike = Any
Scores = Union[ArrayLike, Mapping[Any, ArrayLike]]
Seed = Union[int, np.random.Generator, None]

DEFAULT_REPS = 10_000
"""bootstrap resamples (rliable: 50,000 for intervals, 2,000 for performance profiles)"""
_CHUNK_ELEMENTS = 1 << 21
"""elements of one chunk of resamples (bounds memory: a few temporaries of ~16 MB of float64)"""


# ---- inputs ------------------------------------------------------------------------------------

def _matrix(scores: Scores, name: str = "scores", tasks: list | None = None) -> tuple[np.ndarray, list | None]:
    """scores -> (float matrix [runs, tasks], the task keys of a dict input or None).
    `tasks`: the column order a dict must follow (that of the other method)."""
    keys = None
    if isinstance(scores, Mapping):
        keys = list(scores)
        if tasks is not None:
            if set(keys) != set(tasks):
                raise ValueError(f"{name} has tasks {sorted(map(str, keys))}, expected {sorted(map(str, tasks))}")
            keys = list(tasks)
        cols = []
        for k in keys:
            c = np.asarray(scores[k], dtype=float)
            if c.ndim != 1:
                raise ValueError(f"{name}[{k!r}] must be a vector [runs], got shape {c.shape}")
            cols.append(c)
        if not cols:
            raise ValueError(f"{name} has no tasks")
        if len({len(c) for c in cols}) > 1:
            raise ValueError(f"{name}: every task needs the same number of runs (a [runs, tasks] matrix), "
                             f"got {dict(zip(keys, map(len, cols)))}")
        s = np.stack(cols, axis=1)
    else:
        s = np.asarray(scores, dtype=float)
        if s.ndim == 1:
            s = s[:, None]  # [runs] -> [runs, 1 task]
        elif s.ndim != 2:
            raise ValueError(f"{name} must be [runs] or [runs, tasks], got shape {s.shape}")
    if s.shape[0] == 0 or s.shape[1] == 0:
        raise ValueError(f"{name} needs at least one run and one task, got shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{name} has non-finite values (a diverged run?): drop or fix them first")
    return s, keys


def _matrices(*scores: Scores, names: tuple[str, ...] | None = None) -> tuple[list[np.ndarray], list | None]:
    """Several methods on the same tasks -> ([runs_i, tasks] matrices, task keys or None). Dicts
    are aligned on the first one's keys; arrays must have the same number of columns."""
    names = names or tuple(f"scores[{i}]" for i in range(len(scores)))
    dicts = [isinstance(s, Mapping) for s in scores]
    if any(dicts) and not all(dicts):
        raise ValueError(f"{' and '.join(names)} must all be dicts {{task: [runs]}} or all be arrays")
    mats, keys = [], None
    for i, (sc, name) in enumerate(zip(scores, names)):
        m, k = _matrix(sc, name, tasks=keys)
        keys = k if i == 0 else keys
        mats.append(m)
    if len({m.shape[1] for m in mats}) > 1:
        shapes = ", ".join(f"{n} {m.shape}" for n, m in zip(names, mats))
        raise ValueError(f"the methods need the same tasks (columns of [runs, tasks]): {shapes}")
    return mats, keys


def _pair(x: Scores, y: Scores) -> tuple[np.ndarray, np.ndarray, list | None]:
    """Two methods on the same tasks: x [n, tasks], y [m, tasks], tasks aligned by key for dicts."""
    (xs, ys), keys = _matrices(x, y, names=("x", "y"))
    return xs, ys, keys


# ---- batched statistics: arrays [B, runs, tasks] -> [B] or [B, k] -----------------------------

def _iqm_b(s: np.ndarray) -> np.ndarray:
    # s [B, runs, tasks] -> [B]: 25 % trimmed mean of all runs x tasks of each resample
    return scipy.stats.trim_mean(s.reshape(s.shape[0], -1), proportiontocut=0.25, axis=1)


def _mean_b(s: np.ndarray) -> np.ndarray:
    # s [B, runs, tasks] -> [B]: mean over tasks of the per-task mean over runs
    return s.mean(axis=1).mean(axis=1)


def _poi_b(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    # x [B, n, tasks], y [B, m, tasks] -> [B]. Per task, the Mann-Whitney U of x: over all n x m
    # pairs, a win counts 1 and a tie 1/2. From the rank sum of x in the pooled sample (average ranks
    # for ties, as scipy.stats.mannwhitneyu), U = R_x - n (n + 1) / 2: O((n + m) log(n + m)) per
    # task instead of the n m comparisons, and exact (half-integers). P = U / (n m), mean over tasks.
    n, m = x.shape[1], y.shape[1]
    ranks = scipy.stats.rankdata(np.concatenate([x, y], axis=1), method="average", axis=1)  # [B, n+m, T]
    u = ranks[:, :n].sum(axis=1) - n * (n + 1) / 2                                           # [B, T]
    return (u / (n * m)).mean(axis=1)


def _profile_b(s: np.ndarray, taus: np.ndarray) -> np.ndarray:
    # s [B, runs, tasks], taus [k] -> [B, k]: fraction of the runs x tasks scores above each tau
    return (s[:, None, :, :] > taus[None, :, None, None]).mean(axis=(2, 3))


# ---- point estimates ---------------------------------------------------------------------------

def iqm(scores: Scores) -> float:
    """Interquartile mean over all runs and tasks: rliable's aggregate_iqm, i.e.
    scipy.stats.trim_mean(scores, 0.25, axis=None) of the flattened [runs, tasks] matrix. It drops
    the lowest and highest quarter of the run scores (robust to an outlier seed, unlike the mean) yet
    uses half of them (less noisy than the median)."""
    s, _ = _matrix(scores)
    return float(scipy.stats.trim_mean(s, proportiontocut=0.25, axis=None))


def mean(scores: Scores) -> float:
    """Mean over tasks of each task's mean over runs: rliable's aggregate_mean."""
    s, _ = _matrix(scores)
    return float(np.mean(np.mean(s, axis=0)))


def probability_of_improvement(x: Scores, y: Scores) -> float:
    """P(X > Y): rliable's probability_of_improvement. Per task, the probability that a random run
    of X scores above a random run of Y, ties counting 1/2 (the Mann-Whitney U of X over n*m), then
    averaged over tasks. x [n, tasks] and y [m, tasks] may have different numbers of runs. It only
    compares scores within a task, so it needs no normalisation and is unchanged by any increasing
    per-task map; 0.5 means neither method tends to score higher."""
    xs, ys, _ = _pair(x, y)
    return float(_poi_b(xs[None], ys[None])[0])


def performance_profile(scores: Scores, taus: ArrayLike, *, ci: bool = False, reps: int = DEFAULT_REPS,
                        size: float = 0.95, seed: Seed = 0):
    """Run-score distribution, rliable's create_performance_profile (use_score_distribution=True):
    for each tau, the fraction of all runs x tasks with score > tau (strict). taus [k] -> profile [k].
    With ci=True, returns (profile [k], interval [2, k]) from the stratified bootstrap (10,000
    resamples by default; rliable's default for profiles is 2,000, for speed only)."""
    s, _ = _matrix(scores)
    t = np.asarray(taus, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"taus must be a non-empty vector, got shape {t.shape}")
    func = functools.partial(_profile_b, taus=t)
    if not ci:
        return func(s[None])[0]
    return stratified_bootstrap_ci(func, s, reps=reps, size=size, seed=seed, batched=True)


_BATCHED: dict[Callable, Callable] = {iqm: _iqm_b, mean: _mean_b, probability_of_improvement: _poi_b}


# ---- stratified bootstrap ----------------------------------------------------------------------

def stratified_bootstrap_ci(func: Callable, *scores: Scores, reps: int = DEFAULT_REPS, size: float = 0.95,
                            method: str = "percentile", seed: Seed = 0, batched: bool = False):
    """Point estimate and bootstrap interval of `func(*scores)`, as rliable's get_interval_estimates.

    Stratified: each resample draws, within each task (column) separately, as many runs as it has,
    with replacement, so every task keeps its runs and the interval is the uncertainty from the
    seeds on this fixed set of environments (rliable's task_bootstrap=False). Several score matrices
    (e.g. x and y of probability_of_improvement) are resampled independently of each other, as
    rliable's StratifiedIndependentBootstrap does. `method`: "percentile" (rliable's default: the
    (1-size)/2 and (1+size)/2 quantiles of the resampled statistic, numpy's linear interpolation as
    arch's) or "basic" (2 * point - those quantiles, swapped).

    func: iqm, mean or probability_of_improvement (run vectorised), any function of [runs, tasks]
    matrices returning a scalar or a vector (called once per resample: slower), or, with
    batched=True, a function of stacks [B, runs, tasks] returning [B] or [B, k].
    Returns (point: float or array [k], interval: array [2] or [2, k], row 0 lower, row 1 upper).
    The same seed, scores and reps give the same interval (the resamples are drawn in chunks whose
    size depends only on the shapes).
    """
    if not scores:
        raise ValueError("give at least one score matrix")
    if not 0.0 < size < 1.0:
        raise ValueError(f"size must be strictly between 0 and 1, got {size}")
    if int(reps) != reps or reps < 1:
        raise ValueError(f"reps must be a positive integer, got {reps}")
    reps = int(reps)
    if method not in ("percentile", "basic"):
        raise ValueError(f"method must be 'percentile' or 'basic', got {method!r}")
    mats, _ = _matrices(*scores, names=("x", "y") if len(scores) == 2 else None)
    fast = next((v for k, v in _BATCHED.items() if k is func), None)
    if fast is None and batched:
        fast = func
    point = fast(*(m[None] for m in mats))[0] if fast is not None else np.asarray(func(*mats), dtype=float)

    rng = np.random.default_rng(seed)
    n_tasks = mats[0].shape[1]
    per_rep = sum(m.shape[0] for m in mats) * n_tasks  # elements of one resample of all matrices
    chunk = max(1, min(reps, _CHUNK_ELEMENTS // per_rep))
    cols = np.arange(n_tasks)
    stats = []
    for start in range(0, reps, chunk):
        b = min(chunk, reps - start)
        # m [runs, tasks] -> [b, runs, tasks]: entry (r, i, t) is run idx[r, i, t] of task t
        res = [m[rng.integers(0, m.shape[0], size=(b, m.shape[0], n_tasks)), cols] for m in mats]
        if fast is not None:
            stats.append(np.asarray(fast(*res), dtype=float))
        else:
            stats.append(np.stack([np.asarray(func(*(r[j] for r in res)), dtype=float) for j in range(b)]))
    dist = np.concatenate(stats, axis=0)  # [reps] or [reps, k]
    alpha = (1.0 - size) / 2.0
    interval = np.percentile(dist, [100.0 * alpha, 100.0 * (1.0 - alpha)], axis=0)  # [2] or [2, k]
    if method == "basic":
        interval = 2.0 * np.asarray(point) - interval[::-1]
    point = float(point) if np.ndim(point) == 0 else np.asarray(point)
    return point, interval


# ---- normalisation -----------------------------------------------------------------------------

def normalise(scores: ArrayLike, low: ArrayLike, high: ArrayLike) -> np.ndarray:
    """(scores - low) / (high - low), per task: scores [runs] or [runs, tasks], low / high scalars or
    [tasks]. Needed before iqm / mean aggregate several environments, whose returns have unrelated
    scales (Hopper ~2000, BipedalWalker ~200); probability_of_improvement needs none.

    The choice we propose for the six environments (pooled_minmax): per environment, low = the
    lowest and high = the highest final return among the runs of BOTH methods on it. Every
    environment then lies in [0, 1], with the same weight, and the aggregate does not depend on any
    environment's reward scale. rliable's Atari uses random / human reference scores instead; we have
    no such agreed references for these environments, and z-scores against PPO (kippo analyze) are
    unbounded and divide by the std of a few seeds. Caveats: the scale comes from the data (a new
    seed can move it), the bootstrap treats low / high as fixed, and 0 / 1 mean "worst / best run
    seen", not "random / solved"."""
    s = np.asarray(scores, dtype=float)
    lo, hi = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
    if s.ndim not in (1, 2):
        raise ValueError(f"scores must be [runs] or [runs, tasks], got shape {s.shape}")
    n_tasks = 1 if s.ndim == 1 else s.shape[1]
    for name, v in (("low", lo), ("high", hi)):
        if v.ndim > 1 or (v.ndim == 1 and v.shape[0] != n_tasks):
            raise ValueError(f"{name} must be a scalar or [tasks] = [{n_tasks}], got shape {v.shape}")
    if np.any(hi <= lo):
        raise ValueError(f"high must exceed low for every task (low {lo}, high {hi})")
    return (s - lo) / (hi - lo)


def pooled_minmax(*scores: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """(low [tasks], high [tasks]): per task, the min and the max over the runs of all given methods
    (arrays [runs] or [runs, tasks], same tasks): the low / high of normalise (see there why)."""
    if not scores:
        raise ValueError("give at least one score matrix")
    mats, _ = _matrices(*scores)
    pooled = np.concatenate(mats, axis=0)  # [all runs, tasks]
    return pooled.min(axis=0), pooled.max(axis=0)


# ---- the table row -----------------------------------------------------------------------------

def _iqm_and_mean_b(s: np.ndarray) -> np.ndarray:
    # s [B, runs, tasks] -> [B, 2]: IQM and mean of the same resamples
    return np.stack([_iqm_b(s), _mean_b(s)], axis=1)


def _diff_of_means_b(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    # x [B, n, tasks], y [B, m, tasks] -> [B]: mean over runs and tasks of x minus that of y
    return x.mean(axis=(1, 2)) - y.mean(axis=(1, 2))


def compare_methods(a: Scores, b: Scores, seed: Seed = 0, reps: int = DEFAULT_REPS, size: float = 0.95) -> dict:
    """Method a against method b on one environment (vectors [runs]) or several ([runs, tasks] or
    dicts {env: [runs]}; normalise them first for iqm / mean to mean anything across environments).

    Returns {"n_tasks", "n_runs_a", "n_runs_b", "iqm_a", "iqm_a_ci", "iqm_b", "iqm_b_ci", "mean_a",
    "mean_a_ci", "mean_b", "mean_b_ci", "p_a_gt_b", "p_a_gt_b_ci", "mean_diff", "mean_diff_ci",
    "reps", "size"}, each *_ci a (lower, upper) tuple of the stratified-bootstrap percentile interval
    (`size`, 95 % by default); mean_diff is mean_a - mean_b, the effect in the scores' own units
    (returns, or normalised scores), a and b resampled independently as for P(a > b).
    The intervals of a, of b, of P(a > b) and of the difference use four independent streams spawned
    from `seed` (the first three as before the difference was added: spawning one more child leaves
    the earlier children unchanged, so published intervals did not move)."""
    xa, xb, keys = _pair(a, b)
    ga, gb, gp, gd = np.random.default_rng(seed).spawn(4)
    out: dict = {"n_tasks": xa.shape[1], "n_runs_a": xa.shape[0], "n_runs_b": xb.shape[0]}
    if keys is not None:
        out["tasks"] = keys
    for tag, s, g in (("a", xa, ga), ("b", xb, gb)):
        point, ci = stratified_bootstrap_ci(_iqm_and_mean_b, s, reps=reps, size=size, seed=g, batched=True)
        out[f"iqm_{tag}"], out[f"iqm_{tag}_ci"] = float(point[0]), (float(ci[0, 0]), float(ci[1, 0]))
        out[f"mean_{tag}"], out[f"mean_{tag}_ci"] = float(point[1]), (float(ci[0, 1]), float(ci[1, 1]))
    point, ci = stratified_bootstrap_ci(probability_of_improvement, xa, xb, reps=reps, size=size, seed=gp)
    out["p_a_gt_b"], out["p_a_gt_b_ci"] = point, (float(ci[0]), float(ci[1]))
    point, ci = stratified_bootstrap_ci(_diff_of_means_b, xa, xb, reps=reps, size=size, seed=gd, batched=True)
    out["mean_diff"], out["mean_diff_ci"] = float(point), (float(ci[0]), float(ci[1]))
    out["reps"], out["size"] = int(reps), size
    return out


# ---- association across seeds (the audit against the outcome) --------------------------------

def _spearman_b(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman's rho of each row pair [B, n] (ties: average ranks); NaN where a row is constant."""
    rx = scipy.stats.rankdata(x, axis=1)
    ry = scipy.stats.rankdata(y, axis=1)
    rx = rx - rx.mean(1, keepdims=True)
    ry = ry - ry.mean(1, keepdims=True)
    den = np.sqrt((rx * rx).sum(1) * (ry * ry).sum(1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (rx * ry).sum(1) / np.where(den > 0, den, 1.0), np.nan)


def rank_correlation(x: ArrayLike, y: ArrayLike, seed: Seed = 0, reps: int = DEFAULT_REPS, size: float = 0.95) -> dict:
    """Spearman's rank correlation of paired per-seed values (x[i], y[i] from seed i, e.g. final
    CTE and final return), with a paired percentile bootstrap interval: each resample draws seeds
    with replacement and keeps each seed's pair together. Resamples in which x or y is constant
    (rho undefined) are left out, and their share is returned ("undefined"); with few seeds the
    interval is wide, which is the point of giving it.

    Returns {"rho", "rho_ci" (lower, upper), "n", "p" (scipy's two-sided test of rho = 0),
    "undefined", "reps", "size"}."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"x and y must be paired vectors of one length, got shapes {x.shape} and {y.shape}")
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    n = len(x)
    if n < 3:
        raise ValueError(f"a rank correlation needs at least 3 finite pairs, got {n}")
    rho = float(_spearman_b(x[None], y[None])[0])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(int(reps), n))  # [reps, n]: the seeds of each resample
    dist = _spearman_b(x[idx], y[idx])
    defined = dist[np.isfinite(dist)]
    alpha = (1.0 - size) / 2.0
    lo, hi = np.percentile(defined, [100.0 * alpha, 100.0 * (1.0 - alpha)]) if len(defined) else (np.nan, np.nan)
    p = float(scipy.stats.spearmanr(x, y).pvalue) if np.isfinite(rho) else float("nan")
    return {"rho": rho, "rho_ci": (float(lo), float(hi)), "n": n, "p": p,
            "undefined": float(1.0 - len(defined) / len(dist)), "reps": int(reps), "size": size}


# ---- selection (the winner's curse) -----------------------------------------------------------

def selection_effect(picked_on: Mapping[Any, ArrayLike], fresh: ArrayLike, seed: Seed = 0, reps: int = DEFAULT_REPS,
                     size: float = 0.95) -> dict:
    """How much picking the best of several settings on the seeds it is then reported on overstates
    that setting (thesis Table 4.4: "the best-performing values are reported").

    picked_on: {setting: final scores [runs]} on the seeds the pick was made on (e.g. 1-4);
    fresh: the scores of the picked setting (the one with the highest mean in picked_on) on new seeds.
    Returns {"best", "n_settings", "picked_mean", "fresh_mean", "overstatement" (picked - fresh mean),
    "overstatement_ci" (stratified bootstrap of the difference of the two means, the pick held
    fixed: the seeds' uncertainty only), "rank_of_mean" ({setting: mean on the pick seeds})}.
    A positive overstatement that its interval keeps above 0 is the winner's curse measured; the
    fresh seeds were not used to pick, so their mean is unbiased for the picked setting."""
    if len(picked_on) < 1:
        raise ValueError("picked_on needs at least one setting")
    means = {k: float(np.mean(_matrix(v, f"picked_on[{k!r}]")[0])) for k, v in picked_on.items()}
    best = max(means, key=means.get)
    x = _matrix(picked_on[best], "picked_on[best]")[0]
    y = _matrix(fresh, "fresh")[0]
    if x.shape[1] != 1 or y.shape[1] != 1:
        raise ValueError("selection_effect takes one task: scores [runs]")
    point, ci = stratified_bootstrap_ci(_diff_of_means_b, x, y, reps=reps, size=size, seed=seed, batched=True)
    return {"best": best, "n_settings": len(picked_on), "picked_mean": means[best], "fresh_mean": float(y.mean()),
            "overstatement": float(point), "overstatement_ci": (float(ci[0]), float(ci[1])),
            "rank_of_mean": dict(sorted(means.items(), key=lambda kv: -kv[1]))}


def expected_max_of_normals(n: int) -> float:
    """E[max of n independent standard normals] (0 for n = 1, 1/sqrt(pi) for n = 2, ~1.267 for 6), by
    quadrature of x * n * phi(x) * Phi(x)^(n-1)."""
    if int(n) != n or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    n = int(n)
    if n == 1:
        return 0.0
    f = lambda x: x * n * scipy.stats.norm.pdf(x) * scipy.stats.norm.cdf(x) ** (n - 1)  # noqa: E731
    return float(scipy.integrate.quad(f, -np.inf, np.inf)[0])


def null_overstatement(n_settings: int, n_seeds: int, sd: float) -> float:
    """What picking the best of n_settings overstates it by when all of them are equally good: each
    setting's score is the mean of n_seeds runs of spread sd (normal), so the best mean exceeds the
    common true mean by sd / sqrt(n_seeds) * E[max of n_settings standard normals] on average.

    Why: it is the winner's curse the noise alone makes, the yardstick for a measured selection
    effect (selection_effect) and for a published best-of-N table whose seeds we cannot rerun. Real
    differences between the settings make the pick's overstatement smaller than this."""
    if n_seeds < 1:
        raise ValueError(f"n_seeds must be at least 1, got {n_seeds!r}")
    if not np.isfinite(sd) or sd < 0:
        raise ValueError(f"sd must be a finite number >= 0, got {sd!r}")
    return float(sd) / np.sqrt(n_seeds) * expected_max_of_normals(n_settings)


def null_lead_pvalue(n_settings: int, n_seeds: int, sd: float, lead: float, draws: int = 200_000,
                     seed: Seed = 0) -> float:
    """P(best - mean of n_settings >= lead) when all of them are equally good (each the mean of n_seeds
    normal runs of spread sd): how often noise alone puts the best of N this far above the mean of the
    N. A small value says the settings differ in truth (or sd understates the spread). Monte Carlo over
    `draws` replays of the N settings (the standard error of a p near 0.05 is ~0.0005 at the default)."""
    if int(n_settings) != n_settings or n_settings < 2:
        raise ValueError(f"n_settings must be an integer >= 2 (a lead needs two settings), got {n_settings!r}")
    if n_seeds < 1:
        raise ValueError(f"n_seeds must be at least 1, got {n_seeds!r}")
    if not np.isfinite(sd) or sd <= 0:
        raise ValueError(f"sd must be a finite number > 0, got {sd!r}")
    rng = np.random.default_rng(seed)
    means = rng.standard_normal((draws, int(n_settings))) * (float(sd) / np.sqrt(n_seeds))  # [draws, settings]
    return float(np.mean(means.max(axis=1) - means.mean(axis=1) >= lead))
