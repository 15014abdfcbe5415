"""Evidence for every mode of a linear model z' = M z + f (the learned K with f = B phi_u(u), or
an affine DMDc's A with f = B u + c): does the data carry the mode, and do the data obey it?

For an eigenpair (lambda_i, w_i) with w_i a left eigenvector (w_i^H M = lambda_i w_i^H), the
eigenfunction psi_i(x) = w_i^H z(x) must satisfy psi_i(x_{t+1}) = lambda_i psi_i(x_t) + w_i^H f_t
on real transitions if the model is right. Along held-out trajectories this gives, per mode:

- excitation: the share of the (centred) motion of z it carries, |v_i|^2 var_t psi_i(x_t)
  normalised over modes (v_i the right eigenvector with w_i^H v_i = 1, so z = sum_i v_i psi_i);
- residual: rho_i = sqrt(sum_t |psi_i(x_{t+1}) - lambda_i psi_i(x_t) - w_i^H f_t|^2 /
  sum_t |psi_i(x_t)|^2), the residual of ResDMD (Colbrook & Townsend 2023), relative to psi_i.

rho_i also bounds how far the data's eigenvalue can be from lambda_i (for normal operators,
ResDMD's pseudospectral bound), so a mode is *supported* when it is excited (excitation >=
min_excitation) and rho_i <= residual_tol, and its *instability is supported* only when, in
addition, the whole disc |lambda - lambda_i| <= rho_i lies outside the unit circle
(|lambda_i| - rho_i > 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional, Sequence

import numpy as np

from koopman_tools.spectrum import UNIT_CIRCLE_TOL, continuous_time

def eig_with_left(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues, right eigenvectors V (columns) and left eigenvectors W (columns, w_i^H M =
    lambda_i w_i^H) scaled so that w_i^H v_i = 1 (the biorthogonal pair a modal expansion
    z = sum_i v_i (w_i^H z) needs)."""
    import scipy.linalg  # heavy (~1 s): kept off koopman_tools' import, which `kippo view`'s first frame waits for

    lam, W, V = scipy.linalg.eig(np.asarray(M, dtype=np.float64), left=True, right=True)
    d = np.einsum("ij,ij->j", W.conj(), V)  # w_i^H v_i
    with np.errstate(divide="ignore", invalid="ignore"):
        W = W / d.conj()[None, :]
    return lam.astype(complex), V.astype(complex), W.astype(complex)


RESIDUAL_TOL = 0.1
MIN_EXCITATION = 1e-3


@dataclass
class ModeEvidence:
    """Per-mode arrays [n], ordered by `order` (default: excitation, largest first)."""

    eigenvalues: np.ndarray  # complex
    magnitude: np.ndarray
    frequency_hz: np.ndarray
    damping_ratio: np.ndarray
    excitation: np.ndarray  # share of the centred motion of z, sums to 1 over modes
    residual: np.ndarray  # rho_i, relative to |psi_i|
    supported: np.ndarray  # bool: excited and residual <= residual_tol
    unstable: np.ndarray  # bool: |lambda| > 1 (+ tolerance)
    unstable_supported: np.ndarray  # bool: supported and |lambda| - residual > 1
    right: np.ndarray  # [r, n] v_i
    left: np.ndarray  # [r, n] w_i (w_i^H v_i = 1)
    n_transitions: int
    residual_tol: float
    min_excitation: float
    order: str
    dt: float

    def __len__(self) -> int:
        return len(self.eigenvalues)

    @property
    def n_supported(self) -> int:
        return int(self.supported.sum())

    @property
    def n_unstable(self) -> int:
        return int(self.unstable.sum())

    @property
    def n_unstable_supported(self) -> int:
        return int(self.unstable_supported.sum())

    def reason(self, i: int) -> str:
        if self.supported[i]:
            return "supported"
        if self.excitation[i] < self.min_excitation:
            return "not excited"
        return "residual too large"

    def rows(self, top: Optional[int] = None) -> dict:
        """Table rows {"mode 1": {...}, ...} in this object's order."""
        n = len(self) if top is None else min(top, len(self))
        return {f"mode {i + 1}": {"Re λ": float(self.eigenvalues[i].real), "Im λ": float(self.eigenvalues[i].imag),
                                  "|λ|": float(self.magnitude[i]), "f (Hz)": float(self.frequency_hz[i]),
                                  "ζ": float(self.damping_ratio[i]), "excitation": float(self.excitation[i]),
                                  "residual ρ": float(self.residual[i]), "evidence": self.reason(i)}
                for i in range(n)}

    def to_dict(self) -> dict:
        return {"eigenvalues": self.eigenvalues, "magnitude": self.magnitude, "frequency_hz": self.frequency_hz,
                "damping_ratio": self.damping_ratio, "excitation": self.excitation, "residual": self.residual,
                "supported": self.supported, "unstable": self.unstable, "unstable_supported": self.unstable_supported,
                "n_supported": self.n_supported, "n_unstable": self.n_unstable,
                "n_unstable_supported": self.n_unstable_supported, "n_transitions": self.n_transitions,
                "residual_tol": self.residual_tol, "min_excitation": self.min_excitation, "order": self.order}


def mode_evidence(M: np.ndarray, z: np.ndarray, z_next: np.ndarray, forcing: Optional[np.ndarray] = None,
                  dt: float = 1.0, residual_tol: float = RESIDUAL_TOL, min_excitation: float = MIN_EXCITATION,
                  order: Literal["excitation", "magnitude"] = "excitation") -> ModeEvidence:
    """Per-mode excitation and residual of z' = M z + forcing on transitions (z [T, r] ->
    z_next [T, r], forcing [T, r] = what enters besides M z; None = 0)."""
    M = np.asarray(M, dtype=np.float64)
    z, z_next = np.asarray(z, dtype=np.float64), np.asarray(z_next, dtype=np.float64)
    if M.ndim != 2 or M.shape[0] != M.shape[1] or z.ndim != 2 or z.shape[1] != M.shape[0] or z_next.shape != z.shape:
        raise ValueError(f"mode_evidence: M [r, r], z and z_next [T, r]; got {M.shape}, {z.shape}, {z_next.shape}")
    if len(z) < 2:
        raise ValueError(f"mode_evidence: need at least 2 transitions, got {len(z)}")
    f = np.zeros_like(z) if forcing is None else np.asarray(forcing, dtype=np.float64)
    if f.shape != z.shape:
        raise ValueError(f"mode_evidence: forcing must be [T, r] like z; got {f.shape}")
    if order not in ("excitation", "magnitude"):
        raise ValueError(f"order={order!r}: 'excitation' or 'magnitude'")
    lam, V, W = eig_with_left(M)
    Wc = W.conj()
    psi, psi_next, g = z @ Wc, z_next @ Wc, f @ Wc  # [T, n]: psi_i(x_t) = w_i^H z_t
    with np.errstate(divide="ignore", invalid="ignore"):
        res = np.sqrt(np.sum(np.abs(psi_next - lam * psi - g) ** 2, 0) / np.sum(np.abs(psi) ** 2, 0))
        energy = np.sum(np.abs(V) ** 2, 0) * np.var(psi, axis=0)
        excitation = energy / energy.sum() if energy.sum() > 0 else np.zeros(len(lam))
    res = np.where(np.isfinite(res), res, np.inf)
    mag = np.abs(lam)
    supported = (excitation >= min_excitation) & (res <= residual_tol)
    unstable = mag > 1 + UNIT_CIRCLE_TOL
    idx = (np.lexsort((-mag, -excitation)) if order == "excitation" else np.lexsort((-excitation, -mag)))
    s, freq, zeta = continuous_time(lam, dt)
    return ModeEvidence(eigenvalues=lam[idx], magnitude=mag[idx], frequency_hz=freq[idx], damping_ratio=zeta[idx],
                        excitation=excitation[idx], residual=res[idx], supported=supported[idx],
                        unstable=unstable[idx], unstable_supported=(supported & unstable & (mag - res > 1))[idx],
                        right=V[:, idx], left=W[:, idx], n_transitions=len(z), residual_tol=residual_tol,
                        min_excitation=min_excitation, order=order, dt=float(dt))


def latent_modes(model, traj, episodes: Sequence[int], **kw) -> ModeEvidence:
    """Evidence for the modes of the checkpoint's K on the transitions of `episodes`:
    z = phi_x(x_t), z_next = phi_x(x_{t+1}), forcing = B phi_u(u_t) (u applied)."""
    model.require_latent_model("the modes of K")
    rows = traj.rows(episodes)
    z = traj.latents[rows] if traj.latents is not None else model.encode(traj.obs[rows])
    zn = traj.next_latents[rows] if traj.next_latents is not None else model.encode(traj.next_obs[rows])
    forcing = model.encode_action(traj.actions[rows]) @ model.B.T
    return mode_evidence(model.K, z, zn, forcing, dt=model.dt, **kw)


def linear_modes(predictor, traj, episodes: Sequence[int], dt: float, **kw) -> ModeEvidence:
    """Evidence for the modes of a fitted affine predictor's A (DMDc: z = x) on the transitions of
    `episodes`: forcing = B u_t + c."""
    rows = traj.rows(episodes)
    z, zn = predictor.lift(traj.obs[rows]), predictor.lift(traj.next_obs[rows])
    forcing = np.asarray(traj.actions[rows], dtype=np.float64) @ predictor.B.T + predictor.c
    return mode_evidence(predictor.A, z, zn, forcing, dt=dt, **kw)


@dataclass
class ModeMatch:
    """For each reference (DMDc) mode j: the nearest K mode and whether their eigenvalues agree
    within the data's uncertainty (|lambda_i - mu_j| <= rho_i + rho_j + abs_tol)."""

    reference: np.ndarray  # [m] mu_j (the reference's order)
    nearest: np.ndarray  # [m] index into the learned ModeEvidence
    distance: np.ndarray  # [m] |lambda_i - mu_j|
    tolerance: np.ndarray  # [m] rho_i + rho_j + abs_tol
    match: np.ndarray  # [m] bool

    def to_dict(self) -> dict:
        return {"reference": self.reference, "nearest": self.nearest, "distance": self.distance,
                "tolerance": self.tolerance, "match": self.match}


def match_modes(learned: ModeEvidence, reference: ModeEvidence, abs_tol: float = 1e-3) -> ModeMatch:
    """Mode-by-mode comparison of two spectra on the same data (e.g. K against affine DMDc)."""
    d = np.abs(learned.eigenvalues[None, :] - reference.eigenvalues[:, None])  # [m, n]
    nearest = d.argmin(1) if d.size else np.zeros(0, dtype=int)
    dist = d[np.arange(len(nearest)), nearest] if d.size else np.zeros(0)
    tol = learned.residual[nearest] + reference.residual + abs_tol if d.size else np.zeros(0)
    return ModeMatch(reference=reference.eigenvalues, nearest=nearest, distance=dist, tolerance=tol, match=dist <= tol)
