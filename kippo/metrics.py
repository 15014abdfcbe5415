"""Metrics: EWMA of episodic returns, the thesis' CTE (Eq. 4.2), explained variance, and the
per-run writers (metrics.csv, episodes.csv, TensorBoard)."""

from __future__ import annotations

import csv
import math
import os
from typing import Optional

import numpy as np

from kippo.terms import TERMS

EWMA_ALPHA = 0.05


class EWMA:
    """pandas `ewm(alpha=0.05, adjust=False)`: ewma = 0.95 * ewma + 0.05 * G, first value = G.
    (Thesis Eq. 4.1 writes the weights the other way round; its footnote, "balancing smoothing of
    short-term fluctuations", fits this reading: weight 0.05 on each new return.)"""

    def __init__(self, alpha: float = EWMA_ALPHA, value: Optional[float] = None):
        self.alpha = alpha
        self.value = value

    def update(self, x: float) -> float:
        self.value = x if self.value is None else (1 - self.alpha) * self.value + self.alpha * x
        return self.value


def ewma_readings(returns, alpha: float = EWMA_ALPHA) -> dict[str, float]:
    """The final EWMA of a run's episodic returns (in episode order) under both readings of thesis
    Eq. 4.1, EWMA_t = alpha EWMA_{t-1} + (1 - alpha) G_t with alpha = 0.05:
    "ours" puts 0.05 on each new return (what the trainer logs: an average over ~40 episodes);
    "eq41_as_printed" puts 0.05 on the past, 0.95 on the new return (nearly the last return)."""
    r = np.asarray(returns, dtype=np.float64)
    if r.size == 0:
        return {"ours": float("nan"), "eq41_as_printed": float("nan")}
    ours, printed = EWMA(alpha), EWMA(1 - alpha)
    for g in r:
        ours.update(float(g))
        printed.update(float(g))
    return {"ours": ours.value, "eq41_as_printed": printed.value}


def step_errors(x_hat: np.ndarray, x: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """e(k) = mean over valid windows of mean_features |x_hat_k - x_k|, for k = 1..H.
    x_hat, x [N, H, d]; mask [N, H] (1 = valid). NaN where no window is valid at k."""
    err = np.abs(np.asarray(x_hat, dtype=np.float64) - np.asarray(x, dtype=np.float64)).mean(-1)  # [N, H]
    m = np.ones_like(err) if mask is None else np.asarray(mask, dtype=np.float64)
    n = m.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (err * m).sum(0) / np.maximum(n, 1), np.nan)


def cte(e: np.ndarray, horizon: Optional[int] = None) -> float:
    """Thesis Eq. 4.2 from the per-step errors e(k): CTE = 1/H sum_{h=1}^{H} 1/h sum_{k=1}^{h} e(k).
    With masks, each e(k) averages the windows valid at k (equal to averaging the per-window
    formula when no window is masked)."""
    e = np.asarray(e, dtype=np.float64)
    H = len(e) if horizon is None else horizon
    partial = np.cumsum(e[:H]) / np.arange(1, H + 1)
    return float(partial.mean())


def cte_curve(e: np.ndarray) -> np.ndarray:
    """CTE(H) for H = 1..len(e)."""
    e = np.asarray(e, dtype=np.float64)
    partial = np.cumsum(e) / np.arange(1, len(e) + 1)
    return np.cumsum(partial) / np.arange(1, len(e) + 1)


def explained_variance(y_pred: np.ndarray, y_true: np.ndarray) -> float:
    var_y = np.var(y_true)
    return float("nan") if var_y == 0 else float(1 - np.var(y_true - y_pred) / var_y)


METRIC_FIELDS = [
    "iteration", "global_step", "time_s", "sps", "rollout_s", "update_s", "learning_rate", "episodes", "episodic_return",
    "episodic_length", "ewma_return", "pg_loss", "value_loss", "entropy", "old_approx_kl", "approx_kl",
    "clipfrac", "explained_variance", *(t.metric for t in TERMS), "cte",
]

# CleanRL's TensorBoard tags (plus koopman/...)
TB_TAGS = {
    "learning_rate": "charts/learning_rate", "sps": "charts/SPS", "ewma_return": "charts/ewma_return",
    "value_loss": "losses/value_loss", "pg_loss": "losses/policy_loss", "entropy": "losses/entropy",
    "old_approx_kl": "losses/old_approx_kl", "approx_kl": "losses/approx_kl", "clipfrac": "losses/clipfrac",
    "explained_variance": "losses/explained_variance", **{t.metric: f"koopman/{t.metric}" for t in TERMS},
    "cte": "koopman/cte",
    # from K's eigenvalues (kippo.latent_history), not in metrics.csv: old runs' columns stay as they are
    "spectral_radius": "koopman/spectral_radius", "unstable_eigenvalues": "koopman/unstable_eigenvalues",
}


class RunWriter:
    """Appends one row per iteration to metrics.csv, one per episode to episodes.csv, and the same
    to TensorBoard. Rows are written at iteration boundaries only, so after a resume the files
    line up with the checkpoint (rows past it are dropped first)."""

    def __init__(self, run_dir: str, tensorboard: bool, resume_iteration: int = 0):
        self.run_dir = run_dir
        self.metrics_path = os.path.join(run_dir, "metrics.csv")
        self.episodes_path = os.path.join(run_dir, "episodes.csv")
        keep = lambda r: _iteration(r) is not None and _iteration(r) <= resume_iteration  # noqa: E731
        if resume_iteration:
            _truncate_csv(self.metrics_path, keep)
            _truncate_csv(self.episodes_path, keep)
        # a fresh run starts its files anew (the trainer has checked, under the run directory's
        # lock, that they hold no rows: nothing of an earlier run is dropped)
        self._open(self.metrics_path, METRIC_FIELDS, fresh=not resume_iteration)
        self._open(self.episodes_path, ["iteration", "global_step", "episodic_return", "episodic_length"],
                   fresh=not resume_iteration)
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter
            self.tb = SummaryWriter(os.path.join(run_dir, "tb"), purge_step=None)

    @staticmethod
    def _open(path: str, fields: list[str], fresh: bool = False) -> None:
        if fresh or not os.path.exists(path):
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(fields)

    def write(self, row: dict, episodes: list[tuple[int, float, int]]) -> None:
        with open(self.episodes_path, "a", newline="") as f:
            w = csv.writer(f)
            for step, ret, length in episodes:
                w.writerow([row["iteration"], step, f"{ret:.6g}", length])
        with open(self.metrics_path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(k)) for k in METRIC_FIELDS])
        if self.tb is not None:
            step = row["global_step"]
            for s, ret, length in episodes:
                self.tb.add_scalar("charts/episodic_return", ret, s)
                self.tb.add_scalar("charts/episodic_length", length, s)
            for k, tag in TB_TAGS.items():
                v = row.get(k)
                if v is not None and not (isinstance(v, float) and math.isnan(v)):
                    self.tb.add_scalar(tag, v, step)

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _iteration(row: dict) -> Optional[int]:
    """A row's iteration, or None for a row a crash or a full disk cut short (missing cells)."""
    if any(v is None for v in row.values()) or None in row:
        return None
    try:
        return int(row["iteration"])
    except (KeyError, TypeError, ValueError):
        return None


def _truncate_csv(path: str, keep) -> None:
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
        fields = rows[0].keys() if rows else None
    if fields is None:
        return
    from kippo.atomic import atomic_open
    with atomic_open(path, newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        w.writeheader()
        w.writerows(r for r in rows if keep(r))


def read_metrics(run_dir: str):
    """metrics.csv as a pandas DataFrame."""
    import pandas as pd
    return pd.read_csv(os.path.join(run_dir, "metrics.csv"))
