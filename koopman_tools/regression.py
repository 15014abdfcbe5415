"""Affine, ridge-regularised least squares for one-step linear models z' = A z + B u + c: the one
regression every linear baseline (DMDc on the state, EDMDc on lifted observables) is fitted with.

Why affine: kippo's observations are normalised, x_n = (x - mean) / std, an affine map, so even a
truly linear system x' = A x + B u has affine dynamics in x_n (x_n' = A x_n + B' u + c with
c = (A - I) mean / std). A fit without c cannot represent them and biases A.

The intercept is handled by centring (never penalised, undone exactly: c = mean(z') - A mean(z)
- B mean(u)); the ridge penalty lam * (|A|^2 + |B|^2) acts on the centred regressors. All
penalties of a grid come from one SVD of the regressor matrix, so choosing lam on validation
data costs one factorisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np


@dataclass
class AffineFit:
    """z' = A z + B u + c, fitted on n samples; conditioning of the centred regressor [z, u]."""

    A: np.ndarray  # [r, r]
    B: np.ndarray  # [r, m]
    c: np.ndarray  # [r]
    ridge: float  # the penalty used (absolute, on the centred regressors)
    rank: int  # numerical rank of the centred regressor matrix [z - mean, u - mean]
    n_regressors: int  # r + m
    condition_number: float  # s_max / s_min of that matrix (inf when rank-deficient)
    n_samples: int
    notes: list = field(default_factory=list)

    def step(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step for rows z [N, r], u [N, m]."""
        return z @ self.A.T + u @ self.B.T + self.c

    def summary(self) -> dict:
        return {"ridge": self.ridge, "rank": self.rank, "n_regressors": self.n_regressors,
                "condition_number": self.condition_number, "n_samples": self.n_samples}


class _Factored:
    """The SVD of the centred regressors, reusable for any ridge penalty."""

    def __init__(self, z: np.ndarray, u: np.ndarray, z_next: np.ndarray):
        z, u, z_next = (np.asarray(a, dtype=np.float64) for a in (z, u, z_next))
        if z.ndim != 2 or z_next.shape != z.shape or u.ndim != 2 or len(u) != len(z):
            raise ValueError(f"affine fit: z [n, r], u [n, m], z_next [n, r] with one row per sample; got "
                             f"{z.shape}, {u.shape}, {z_next.shape}")
        if len(z) < 2:
            raise ValueError(f"affine fit: need at least 2 samples, got {len(z)}")
        if not (np.isfinite(z).all() and np.isfinite(u).all() and np.isfinite(z_next).all()):
            raise ValueError("affine fit: the data contain NaN or inf")
        self.r, self.m, self.n = z.shape[1], u.shape[1], len(z)
        v = np.hstack([z, u])
        self.v_mean, self.y_mean = v.mean(0), z_next.mean(0)
        self.U, self.s, self.Wt = np.linalg.svd(v - self.v_mean, full_matrices=False)
        self.Uty = self.U.T @ (z_next - self.y_mean)  # [p, r]
        tol = self.s.max(initial=0.0) * max(v.shape) * np.finfo(np.float64).eps
        self.rank = int((self.s > tol).sum())
        self.cond = float(self.s[0] / self.s[-1]) if len(self.s) and self.s[-1] > tol else float("inf")
        self._tol = tol

    def scale(self) -> float:
        """Mean squared singular value (trace of the Gram matrix / p): relative ridge penalties
        are multiples of it, so one grid fits features of any scale."""
        return float(np.mean(self.s ** 2)) if len(self.s) else 1.0

    def solve(self, ridge: float) -> AffineFit:
        s = self.s
        if ridge > 0:
            f = s / (s ** 2 + ridge)
        else:  # minimum-norm least squares: singular values below tolerance are dropped
            f = np.where(s > self._tol, 1.0 / np.where(s > self._tol, s, 1.0), 0.0)
        M = ((self.Wt.T * f) @ self.Uty).T  # [r, r + m] = [A B]
        A, B = M[:, :self.r], M[:, self.r:]
        c = self.y_mean - M @ self.v_mean
        notes = []
        if self.rank < self.r + self.m and ridge == 0:
            notes.append(f"regressors rank-deficient ({self.rank} of {self.r + self.m}): minimum-norm solution")
        return AffineFit(A=A, B=B, c=c, ridge=float(ridge), rank=self.rank, n_regressors=self.r + self.m,
                         condition_number=self.cond, n_samples=self.n, notes=notes)


def fit_affine(z: np.ndarray, u: np.ndarray, z_next: np.ndarray, ridge: float = 0.0,
               relative: bool = False) -> AffineFit:
    """Least squares (ridge = 0: minimum-norm lstsq) or ridge regression of z' on [z, u, 1].
    relative=True: `ridge` is a multiple of the regressors' mean squared singular value."""
    if ridge < 0:
        raise ValueError(f"ridge={ridge}: must be >= 0")
    fac = _Factored(z, u, z_next)
    return fac.solve(ridge * fac.scale() if relative else ridge)


RELATIVE_RIDGES = (0.0, 1e-10, 1e-8, 1e-6, 1e-4, 1e-3, 1e-2, 1e-1)
"""The validation grid, relative to the mean squared singular value of the regressors."""


def choose_ridge(z: np.ndarray, u: np.ndarray, z_next: np.ndarray, score,
                 relative_ridges: Sequence[float] = RELATIVE_RIDGES) -> tuple[float, dict]:
    """The relative ridge penalty (of `relative_ridges`) whose fit on these samples minimises
    `score(fit)`, a validation error on other samples (lower is better; NaN/inf count as worst).
    Returns (relative ridge, {relative ridge: score})."""
    fac = _Factored(z, u, z_next)
    scale = fac.scale()
    scores, best, best_score = {}, None, np.inf
    for rel in relative_ridges:
        with np.errstate(all="ignore"):
            sc = float(score(fac.solve(rel * scale)))
        scores[float(rel)] = sc
        if np.isfinite(sc) and sc < best_score:
            best, best_score = float(rel), sc
    if best is None:
        raise ValueError("every ridge penalty of the grid gave a non-finite validation error")
    return best, scores


def condition_note(fit: AffineFit, name: str, limit: float = 1e8) -> Optional[str]:
    """A sentence for the report when a fit's regressors are ill-conditioned."""
    if fit.rank < fit.n_regressors:
        return (f"{name}: the regressors are rank-deficient (rank {fit.rank} of {fit.n_regressors}); "
                f"ridge {fit.ridge:.3g}")
    if fit.condition_number > limit:
        return f"{name}: ill-conditioned regressors (condition number {fit.condition_number:.3g}); ridge {fit.ridge:.3g}"
    return None
