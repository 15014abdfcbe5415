"""The numbers a training reports: EWMA of episodic returns, the thesis' CTE (Eq. 4.2), explained
variance. Plain numpy, no files (the writers are kippo.run.logs); koopman_tools reuses the CTE."""

from __future__ import annotations

from typing import Optional

import numpy as np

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
