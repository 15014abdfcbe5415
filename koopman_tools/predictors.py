"""Every model that predicts x_{t+1..t+k} from x_t and the applied actions, behind one protocol and
one registry, so `kippo inspect`, the notebooks and the viewer score and draw the same thing.

    p = make_predictor("dmdc", model).fit(traj, train_episodes)
    x_hat = p.predict(x0, actions)   # x0 [N, d], actions [N, H, A] -> x_hat [N, H, d]

States are normalised observations (what the policy and the latent model see); actions are the
applied (clipped) ones. A predictor is fitted on one-step pairs (x_t, u_t) -> x_{t+1} of the
training episodes (rows are samples, so no pair straddles an episode end) and rolled out open
loop: z_0 = lift(x_0), z_k = A z_{k-1} + B u_{k-1} + c, x_hat_k = C z_k, exactly as the learned
model is (y_k = K y_{k-1} + B phi_u(u_{k-1}), x_hat_k = phi_x^-1(y_k)).

Every predictor answers the whole protocol (Predictor), so no caller asks which one it holds:
`is_learned` (the checkpoint's own model, or a baseline fitted here: how tables and verdicts
group them), `has_latents` (whether predict_with_latents returns a latent rollout),
`eigenvalues` (of its linear map, None where it has none), `encode` and `start` (what the
viewer draws at k = 0). BasePredictor answers them for a baseline.

Adding a predictor: one class (a BasePredictor with `name`, `label`, `fit`, `predict` and
`describe`), one PREDICTORS entry.
pykoopman (20-35 s to import: lightning, pydmd) is imported only by the observable-based EDMDc
fits, when they run; DMDc is the affine least squares of koopman_tools.regression.
"""

from __future__ import annotations

import sys
import warnings
from typing import Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from kippo.algo.metrics import cte, step_errors
from koopman_tools.loading import LoadedModel
from koopman_tools.regression import AffineFit, choose_ridge, condition_note, fit_affine
from koopman_tools.trajectories import Trajectories
from koopman_tools.windows import make_windows, split_validation

LEARNED = "learned"


@runtime_checkable
class Predictor(Protocol):
    name: str
    label: str  # for legends and tables
    is_learned: bool  # the checkpoint's own latent model (needs one), not a baseline fitted on the rollout
    has_latents: bool  # predict_with_latents returns latents (else None)

    def fit(self, traj: Trajectories, episodes: Sequence[int]) -> "Predictor": ...

    def predict(self, x0: np.ndarray, actions: np.ndarray) -> np.ndarray: ...

    def predict_with_latents(self, x0: np.ndarray, actions: np.ndarray) -> tuple[Optional[np.ndarray], np.ndarray]:
        """(latents y_hat [N, H, L] or None, states x_hat [N, H, d])."""

    def encode(self, x: np.ndarray) -> Optional[np.ndarray]:
        """The latents of states x [N, d] ([N, L]), None without latents."""

    def start(self, x0: np.ndarray) -> np.ndarray:
        """x_hat_0 [N, d]: the state the rollout starts from as the predictor sees it."""

    @property
    def eigenvalues(self) -> Optional[np.ndarray]:
        """Eigenvalues of its linear map, None where it has none (or is not fitted yet)."""

    def describe(self) -> dict: ...


def _check(x0: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x0, actions = np.asarray(x0, dtype=np.float64), np.asarray(actions, dtype=np.float64)
    if x0.ndim != 2 or actions.ndim != 3 or len(x0) != len(actions):
        raise ValueError(f"predict: x0 [N, d] and actions [N, H, A]; got {x0.shape} and {actions.shape}")
    return x0, actions


class BasePredictor:
    """The protocol's answers for a baseline on the state itself: fitted here, no latents, no
    linear map, and its rollout starts at x_0. Subclasses define name, label, fit, predict and
    describe, and override what they have (e.g. eigenvalues)."""

    name = label = ""
    is_learned = False
    has_latents = False

    def predict(self, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def predict_with_latents(self, x0: np.ndarray, actions: np.ndarray) -> tuple[Optional[np.ndarray], np.ndarray]:
        return None, self.predict(x0, actions)

    def encode(self, x: np.ndarray) -> Optional[np.ndarray]:
        return None

    def start(self, x0: np.ndarray) -> np.ndarray:
        return np.asarray(x0, dtype=np.float64)

    @property
    def eigenvalues(self) -> Optional[np.ndarray]:
        return None


class LearnedModel(BasePredictor):
    """The checkpoint's own latent model; `fit` checks there is one (it was trained already)."""

    name, label = LEARNED, "learned K, B"
    is_learned = has_latents = True

    def __init__(self, model: Optional[LoadedModel] = None, seed: int = 0):
        if model is None:
            raise ValueError("the learned predictor needs a LoadedModel")
        model.require_latent_model("the learned predictor")
        self.model = model

    def fit(self, traj: Trajectories, episodes: Sequence[int]) -> "LearnedModel":
        return self

    def predict_with_latents(self, x0: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(latents y_hat [N, H, L], decoded states x_hat [N, H, d])."""
        x0, actions = _check(x0, actions)
        return self.model.predict(x0, actions)

    def predict(self, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return self.predict_with_latents(x0, actions)[1]

    def encode(self, x: np.ndarray) -> np.ndarray:
        return self.model.encode(x)

    def start(self, x0: np.ndarray) -> np.ndarray:
        """decode(encode(x_0)): the model's own picture of the start."""
        return self.model.decode(self.model.encode(x0))

    @property
    def eigenvalues(self) -> np.ndarray:
        return np.linalg.eigvals(self.model.K)

    def describe(self) -> dict:
        return {"kind": "latent model of the checkpoint", "latent_dim": self.model.latent_dim, "notes": []}


class Persistence(BasePredictor):
    """x_hat_k = x_0: the error any useful model must beat."""

    name, label = "persistence", "persistence"

    def __init__(self, model: Optional[LoadedModel] = None, seed: int = 0):
        pass

    def fit(self, traj: Trajectories, episodes: Sequence[int]) -> "Persistence":
        return self

    def predict(self, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
        x0, actions = _check(x0, actions)
        return np.repeat(x0[:, None, :], actions.shape[1], axis=1)

    def describe(self) -> dict:
        return {"kind": "x_hat_k = x_0", "notes": []}


class AffineLinear(BasePredictor):
    """z' = A z + B u + c on lifted coordinates z = lift(x), x_hat = C z. Subclasses define the
    lift; `validate` = choose the ridge penalty on a validation split of the training episodes
    (the fit then uses all of them)."""

    name = label = ""
    validate = False

    def __init__(self, model: Optional[LoadedModel] = None, seed: int = 0, validation_horizon: int = 20):
        self.seed, self.validation_horizon = seed, validation_horizon
        self.affine: Optional[AffineFit] = None
        self.C: Optional[np.ndarray] = None
        self.notes: list[str] = []
        self.validation: dict = {}
        self.relative_ridge = 0.0

    # ---- the lift (identity here) -------------------------------------------------------------
    def fit_lift(self, x: np.ndarray) -> None:
        self.C = np.eye(x.shape[1])

    def lift(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64)

    # ---- fit / predict ------------------------------------------------------------------------
    def _pairs(self, traj: Trajectories, rows: np.ndarray):
        return self.lift(traj.obs[rows]), np.asarray(traj.actions[rows], dtype=np.float64), self.lift(traj.next_obs[rows])

    def fit(self, traj: Trajectories, episodes: Sequence[int]) -> "AffineLinear":
        rows = traj.rows(episodes)
        if rows.sum() < 2:
            raise ValueError(f"{self.name}: need at least 2 training transitions, got {int(rows.sum())}")
        self.fit_lift(np.asarray(traj.obs[rows], dtype=np.float64))
        if self.validate:
            fit_rows, val_rows = split_validation(traj, episodes)
            if fit_rows.sum() >= 2 and val_rows.sum() >= 1:
                w = make_windows(traj, self.validation_horizon)
                w = w.subset(val_rows)

                valid = w.mask.sum(0) > 0  # horizons some validation window reaches

                def score(f: AffineFit) -> float:  # CTE on the validation windows; a divergence is inf
                    e = step_errors(self._rollout(f, w.states[:, 0], w.actions), w.states[:, 1:], w.mask)[valid]
                    return cte(e) if len(e) and np.isfinite(e).all() else np.inf
                self.relative_ridge, self.validation = choose_ridge(*self._pairs(traj, fit_rows), score)
            else:
                self.notes.append(f"{self.name}: too few training episodes/steps for a validation split; no ridge")
        self.affine = fit_affine(*self._pairs(traj, rows), ridge=self.relative_ridge, relative=True)
        self.notes += self.affine.notes
        note = condition_note(self.affine, self.name)
        if note:
            self.notes.append(note)
        return self

    def _rollout(self, f: AffineFit, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
        z = self.lift(x0)
        out = np.empty((len(x0), actions.shape[1], self.C.shape[0]))
        with np.errstate(over="ignore", invalid="ignore"):
            for k in range(actions.shape[1]):
                z = f.step(z, actions[:, k])
                out[:, k] = z @ self.C.T
        return out

    def predict(self, x0: np.ndarray, actions: np.ndarray) -> np.ndarray:
        if self.affine is None:
            raise ValueError(f"{self.name}: fit it before predicting")
        x0, actions = _check(x0, actions)
        return self._rollout(self.affine, x0, actions)

    @property
    def A(self) -> np.ndarray:
        return self.affine.A

    @property
    def B(self) -> np.ndarray:
        return self.affine.B

    @property
    def c(self) -> np.ndarray:
        return self.affine.c

    @property
    def eigenvalues(self) -> Optional[np.ndarray]:
        """Eigenvalues of A (the constant term c shifts the fixed point, not the spectrum); None
        before the fit."""
        return None if self.affine is None else np.linalg.eigvals(self.A)

    def describe(self) -> dict:
        d = {"kind": self.label, "lifted_dim": int(self.A.shape[0]), **self.affine.summary(),
             "relative_ridge": self.relative_ridge, "notes": list(self.notes)}
        if self.validation:
            d["validation_cte"] = {str(k): v for k, v in self.validation.items()}
        return d


class DMDc(AffineLinear):
    """Affine DMDc on the normalised state, x' = A x + B u + c, full rank, plain least squares:
    numpy only (no pykoopman)."""

    name, label = "dmdc", "DMDc (affine)"


# ---- observable-based EDMDc (pykoopman observables, the same affine ridge regression) ----------

_IMPORT_NOTES: list[str] = []


def _pykoopman():
    """Import pykoopman (the first time: 20-35 s) with its warnings recorded, not shown."""
    if "pykoopman" not in sys.modules:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            import pykoopman  # noqa: F401 - optional heavy dep (20-35 s): only the EDMDc fits need it
        _IMPORT_NOTES.extend(sorted({f"pykoopman import: {w.category.__name__}: {str(w.message)[:200]}" for w in caught}))
    import pykoopman  # already imported above: this only binds the name
    return pykoopman


class _Observables(AffineLinear):
    """EDMDc with pykoopman observables (fitted on the training states); x_hat = C z with C
    pykoopman's measurement matrix. Every warning pykoopman emits is kept in `notes`."""

    validate = True

    def make_observables(self, pk, x: np.ndarray):
        raise NotImplementedError

    def _recorded(self, fn, *a):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = fn(*a)
        for w in caught:
            msg = f"{self.name}: pykoopman {w.category.__name__}: {str(w.message)[:200]}"
            if msg not in self.notes:
                self.notes.append(msg)
        return out

    def fit_lift(self, x: np.ndarray) -> None:
        pk = _pykoopman()
        self.notes.extend(n for n in _IMPORT_NOTES if n not in self.notes)
        self.observables = self.make_observables(pk, x)
        self._recorded(self.observables.fit, x)
        self.C = np.asarray(self.observables.measurement_matrix_, dtype=np.float64)

    def lift(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self._recorded(self.observables.transform, np.asarray(x, dtype=np.float64)), dtype=np.float64)


class EDMDcRBF(_Observables):
    """Gaussian RBFs plus the state, centred on `n_centers` training states picked by farthest-point
    sampling (from a seeded start, over at most 2,000 seeded draws of the training states), so the
    centres cover the visited states instead of piling up where a resting policy spends its time
    (near-duplicate centres give near-duplicate features: a rank-deficient regression); kernel
    width 1 / (median distance between the centres), so the features neither vanish nor saturate."""

    name, label = "edmdc_rbf", "EDMDc (RBF)"
    n_centers = 20

    def make_observables(self, pk, x: np.ndarray):
        rng = np.random.default_rng(self.seed)
        pool = x[rng.choice(len(x), size=min(len(x), 2000), replace=False)]
        chosen = [int(rng.integers(len(pool)))]
        dist = np.linalg.norm(pool - pool[chosen[0]], axis=1)
        while len(chosen) < min(self.n_centers, len(pool)) and dist.max() > 0:
            chosen.append(int(dist.argmax()))
            dist = np.minimum(dist, np.linalg.norm(pool - pool[chosen[-1]], axis=1))
        centers = pool[chosen]
        n = len(centers)
        pair = np.linalg.norm(centers[:, None] - centers[None], axis=-1)[np.triu_indices(n, 1)]
        med = float(np.median(pair)) if len(pair) else 0.0
        self.kernel_width = 1.0 / med if med > 0 else 1.0
        return pk.observables.RadialBasisFunction(rbf_type="gauss", n_centers=n, centers=centers.T.copy(),
                                                  kernel_width=self.kernel_width, include_state=True)

    def describe(self) -> dict:
        return {**super().describe(), "n_centers": int(self.C.shape[1] - self.C.shape[0]), "kernel_width": self.kernel_width}


def _polynomial(pk, degree: int):
    """pykoopman 1.2.1's Polynomial checks `n_input_features_`, which scikit-learn >= 1.2 no longer
    sets, and calls PolynomialFeatures._combinations with an old signature. This subclass sets
    the attribute after fit and transforms with scikit-learn's own PolynomialFeatures.transform
    (same column order: x_i, then the products), keeping pykoopman's measurement matrix. No bias
    column: the regression's intercept is the constant observable."""
    from sklearn.preprocessing import PolynomialFeatures  # heavy (~1 s at koopman_tools' import): pykoopman's path only

    class Polynomial(pk.observables.Polynomial):
        def fit(self, x, y=None):
            super().fit(x, y)
            self.n_input_features_ = self.n_features_in_
            return self

        def transform(self, x):
            return PolynomialFeatures.transform(self, np.asarray(x, dtype=np.float64))

    return Polynomial(degree=degree, include_bias=False)


class EDMDcPoly2(_Observables):
    """All monomials of the state up to degree 2 (pykoopman's Polynomial observables)."""

    name, label = "edmdc_poly2", "EDMDc (poly2)"
    degree = 2

    def make_observables(self, pk, x: np.ndarray):
        return _polynomial(pk, self.degree)


PREDICTORS = {cls.name: cls for cls in (LearnedModel, Persistence, DMDc, EDMDcRBF, EDMDcPoly2)}
"""name -> predictor class; each is built as cls(model=..., seed=...)."""

LEARNED_PREDICTORS = tuple(n for n, c in PREDICTORS.items() if c.is_learned)
"""the checkpoint's own model(s): scored wherever the checkpoint has a latent model."""
BASELINES = tuple(n for n, c in PREDICTORS.items() if not c.is_learned)
NEEDS_PYKOOPMAN = tuple(n for n, c in PREDICTORS.items() if issubclass(c, _Observables))
DEFAULT_BASELINES = tuple(n for n in BASELINES if n not in NEEDS_PYKOOPMAN)
"""persistence and DMDc: what `kippo inspect` fits unless told otherwise (no pykoopman import)."""


def learned_predictors(model: LoadedModel) -> tuple[str, ...]:
    """The learned predictors this checkpoint has: LEARNED_PREDICTORS, none for a PPO one."""
    return LEARNED_PREDICTORS if model.has_latent_model else ()


def make_predictor(name: str, model: Optional[LoadedModel] = None, seed: int = 0) -> Predictor:
    """One unfitted predictor by name (see PREDICTORS)."""
    if name not in PREDICTORS:
        raise ValueError(f"unknown predictor {name!r}; choose from {', '.join(PREDICTORS)}")
    return PREDICTORS[name](model=model, seed=seed)


def fit_predictors(names: Sequence[str], model: Optional[LoadedModel], traj: Trajectories,
                   episodes: Sequence[int], seed: int = 0) -> dict:
    """{name: fitted predictor} on the transitions of `episodes`."""
    return {n: make_predictor(n, model, seed).fit(traj, episodes) for n in names}
