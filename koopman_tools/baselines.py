"""Reference predictors for the learned latent model, fitted on the same normalised observations
and applied actions: persistence (x_hat_k = x_0), DMDc, and EDMDc with Identity, RBF and
polynomial observables (pykoopman). Each is fitted on one-step pairs (x_t, u_t) -> x_{t+1} of the
training episodes only (rows are samples, so no pair straddles an episode end) and rolled out
open-loop in its own lifted space, z_0 = phi(x_0), z_k = A z_{k-1} + B u_{k-1}, x_hat_k = C z_k,
exactly as the learned model is."""

from __future__ import annotations

import warnings
from typing import Callable, Optional, Protocol

import numpy as np

BASELINES = ("persistence", "dmdc", "edmdc_identity", "edmdc_rbf", "edmdc_poly2")


class Baseline(Protocol):
    name: str

    def fit(self, x: np.ndarray, x_next: np.ndarray, u: np.ndarray) -> "Baseline": ...

    def rollout(self, x0: np.ndarray, actions: np.ndarray) -> np.ndarray: ...


class Persistence:
    """x_hat_k = x_0: the error any useful model must beat."""

    name = "persistence"

    def fit(self, x, x_next, u) -> "Persistence":
        return self

    def rollout(self, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return np.repeat(np.asarray(x0, dtype=np.float64)[:, None, :], actions.shape[1], axis=1)


def _polynomial_observables(degree: int):
    """pykoopman 1.2.1's Polynomial checks `n_input_features_`, which scikit-learn >= 1.2 no longer
    sets, and calls PolynomialFeatures._combinations with an old signature. This subclass sets
    the attribute after fit and transforms with scikit-learn's own PolynomialFeatures.transform
    (same column order: 1, x_i, then the products), keeping pykoopman's measurement matrix."""
    import pykoopman as pk
    from sklearn.preprocessing import PolynomialFeatures

    class Polynomial(pk.observables.Polynomial):
        def fit(self, x, y=None):
            super().fit(x, y)
            self.n_input_features_ = self.n_features_in_
            return self

        def transform(self, x):
            return PolynomialFeatures.transform(self, np.asarray(x, dtype=np.float64))

    return Polynomial(degree=degree)


class KoopmanBaseline:
    """A pykoopman.Koopman model (observables + DMDc/EDMDc regressor)."""

    def __init__(self, name: str, make_observables: Callable[[np.ndarray], object], make_regressor: Callable[[], object]):
        self.name = name
        self._make_observables = make_observables
        self._make_regressor = make_regressor
        self.model = None

    def fit(self, x: np.ndarray, x_next: np.ndarray, u: np.ndarray) -> "KoopmanBaseline":
        import pykoopman as pk

        x, x_next, u = (np.asarray(a, dtype=np.float64) for a in (x, x_next, u))
        if len(x) < 2:
            raise ValueError(f"{self.name}: need at least 2 training transitions, got {len(x)}")
        self.model = pk.Koopman(observables=self._make_observables(x), regressor=self._make_regressor(), quiet=True)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.model.fit(x, y=x_next, u=u)
        return self

    @property
    def A(self) -> np.ndarray:
        return np.asarray(self.model.A)

    @property
    def B(self) -> np.ndarray:
        return np.asarray(self.model.B)

    @property
    def C(self) -> np.ndarray:
        return np.asarray(self.model.C)

    @property
    def eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.A)

    def lift(self, x: np.ndarray) -> np.ndarray:
        """x [N, d] -> z [N, r], the coordinates the regressor's A and B act on."""
        return np.asarray(self.model.phi(np.asarray(x, dtype=np.float64).T)).T

    def rollout(self, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """x0 [N, d], actions [N, H, A] -> x_hat [N, H, d] (lifted-space recursion)."""
        A, B, C = self.A, self.B, self.C
        z = self.lift(x0)
        out = np.empty((len(x0), actions.shape[1], C.shape[0]))
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(actions.shape[1]):
                z = z @ A.T + np.asarray(actions[:, k], dtype=np.float64) @ B.T
                out[:, k] = np.real(z @ C.T)
        return out


def _rbf_observables(n_centers: int, kernel_width: Optional[float], seed: int):
    """Gaussian RBFs (plus the state) centred on n_centers training states drawn with `seed`
    (pykoopman's default draws from numpy's global RNG); kernel_width None = 1 / median distance
    from the samples to the centres, so the features neither vanish nor saturate."""
    import pykoopman as pk

    def make(x: np.ndarray):
        rng = np.random.default_rng(seed)
        n = min(n_centers, len(x))
        centers = x[rng.choice(len(x), size=n, replace=False)]
        w = kernel_width
        if w is None:
            sub = x[rng.choice(len(x), size=min(len(x), 500), replace=False)]
            med = float(np.median(np.linalg.norm(sub[:, None] - centers[None], axis=-1)))
            w = 1.0 / med if med > 0 else 1.0
        return pk.observables.RadialBasisFunction(rbf_type="gauss", n_centers=n, centers=centers.T.copy(),
                                                  kernel_width=w, include_state=True)
    return make


def make_baseline(name: str, seed: int = 0, n_centers: int = 20, kernel_width: Optional[float] = None,
                  dmdc_rank: Optional[int] = None):
    """One unfitted baseline by name (see BASELINES; `edmdc_polyN` for degree N)."""
    if name == "persistence":
        return Persistence()
    import pykoopman as pk  # ~10 s the first time (it imports lightning): only when needed

    identity = lambda x: pk.observables.Identity()  # noqa: E731
    if name == "dmdc":
        return KoopmanBaseline(name, identity, lambda: pk.regression.DMDc(svd_rank=dmdc_rank))
    if name == "edmdc_identity":
        return KoopmanBaseline(name, identity, pk.regression.EDMDc)
    if name == "edmdc_rbf":
        return KoopmanBaseline(name, _rbf_observables(n_centers, kernel_width, seed), pk.regression.EDMDc)
    if name.startswith("edmdc_poly"):
        degree = int(name[len("edmdc_poly"):] or 2)
        return KoopmanBaseline(name, lambda x: _polynomial_observables(degree), pk.regression.EDMDc)
    raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(BASELINES)} (edmdc_polyN for degree N)")


def fit_baseline(name: str, x: np.ndarray, x_next: np.ndarray, u: np.ndarray, **kw):
    """make_baseline(name, **kw).fit(x, x_next, u): rows are one-step samples."""
    return make_baseline(name, **kw).fit(x, x_next, u)


def fit_baselines(traj, episodes, names=BASELINES, **kw) -> dict:
    """Fit every named baseline on the transitions of `episodes` of a Trajectories."""
    rows = traj.rows(episodes)
    x, xn, u = traj.obs[rows], traj.next_obs[rows], traj.actions[rows]
    return {n: fit_baseline(n, x, xn, u, **kw) for n in names}
