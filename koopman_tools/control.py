"""Is the learned latent model useful for control? Controllability of (K, B), a PBH
stabilisability check, discrete-time LQR with python-control, and a latent LQR controller run in
the real environment next to the trained policy.

(K, B) is a discrete-time model (one agent step), so the design is control.dlqr, never lqr.
Defaults: Q = I (latent), R = I (latent action / action), both settable."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional, Union

import numpy as np
import torch

from koopman_tools.loading import LoadedModel


class NotStabilisableError(ValueError):
    """(K, B) has an uncontrollable mode on or outside the unit circle: no state feedback can
    stabilise it, so there is no LQR solution."""


def _matrices(source: Union[LoadedModel, np.ndarray], B: Optional[np.ndarray], what: str):
    if isinstance(source, LoadedModel):
        source.require_latent_model(what)
        return source.K, source.B
    if B is None:
        raise ValueError(f"{what}: pass a LoadedModel or both K and B")
    K, B = np.asarray(source, dtype=np.float64), np.asarray(B, dtype=np.float64)
    if B.ndim == 1:
        B = B[:, None]
    if K.ndim != 2 or K.shape[0] != K.shape[1] or B.shape[0] != K.shape[0]:
        raise ValueError(f"{what}: K must be n x n and B n x m; got {K.shape} and {B.shape}")
    return K, B


def _rank(M: np.ndarray, tol: Optional[float]) -> int:
    return int(np.linalg.matrix_rank(M, tol=tol))


@dataclass
class Controllability:
    rank: int  # rank of the controllability matrix [B, KB, ..., K^{n-1} B]
    n: int
    uncontrollable_modes: np.ndarray  # eigenvalues lambda of K with rank [lambda I - K, B] < n (PBH)
    stabilisable: bool  # every uncontrollable mode has |lambda| < 1

    @property
    def controllable(self) -> bool:
        return self.rank == self.n


def controllability(source: Union[LoadedModel, np.ndarray], B: Optional[np.ndarray] = None,
                    tol: Optional[float] = None) -> Controllability:
    """Controllability rank (control.ctrb) and the PBH test per eigenvalue. `tol` is the
    singular-value threshold for the ranks (numpy's default: largest s * max(shape) * eps)."""
    import control

    K, B = _matrices(source, B, "the controllability analysis")
    n = K.shape[0]
    rank = _rank(control.ctrb(K, B), tol)
    bad = [lam for lam in np.linalg.eigvals(K)
           if _rank(np.hstack([lam * np.eye(n) - K, B.astype(complex)]), tol) < n]
    bad = np.asarray(bad, dtype=complex)
    return Controllability(rank=rank, n=n, uncontrollable_modes=bad,
                           stabilisable=bool(np.all(np.abs(bad) < 1.0)))


@dataclass
class LQRResult:
    gain: np.ndarray  # G [m, n]: v = -G y
    riccati: np.ndarray  # S [n, n], the solution of the discrete algebraic Riccati equation
    closed_loop_eigenvalues: np.ndarray  # eig(K - B G)
    open_loop_eigenvalues: np.ndarray  # eig(K)
    Q: np.ndarray
    R: np.ndarray
    controllability: Controllability

    def to_dict(self) -> dict:
        cl, ol = self.closed_loop_eigenvalues, self.open_loop_eigenvalues
        c = self.controllability
        return {"gain": self.gain, "gain_norm": float(np.linalg.norm(self.gain)),
                "closed_loop_eigenvalues_real": cl.real, "closed_loop_eigenvalues_imag": cl.imag,
                "closed_loop_spectral_radius": float(np.abs(cl).max()),
                "open_loop_spectral_radius": float(np.abs(ol).max()),
                "controllability_rank": c.rank, "n": c.n, "controllable": c.controllable,
                "stabilisable": c.stabilisable, "n_uncontrollable_modes": len(c.uncontrollable_modes),
                "Q_diag": np.diag(self.Q), "R_diag": np.diag(self.R)}


def _weight(W, n: int) -> np.ndarray:
    """None -> I; a scalar w -> w I; a matrix as given."""
    if W is None:
        return np.eye(n)
    W = np.asarray(W, dtype=np.float64)
    return W * np.eye(n) if W.ndim == 0 else W


def _weights(Q, R, n: int, m: int):
    Q, R = _weight(Q, n), _weight(R, m)
    if Q.shape != (n, n) or R.shape != (m, m):
        raise ValueError(f"Q must be {n}x{n} and R {m}x{m} (or scalars); got {Q.shape}, {R.shape}")
    return Q, R


def lqr(source: Union[LoadedModel, np.ndarray], B: Optional[np.ndarray] = None, Q=None, R=None,
        tol: Optional[float] = None) -> LQRResult:
    """Discrete-time LQR of y' = K y + B v: minimises sum y'Qy + v'Rv with v = -G y.
    Q, R: matrices or scalars (times I); default I. Raises NotStabilisableError (naming the
    offending modes) before python-control would fail inside scipy."""
    import control

    K, B = _matrices(source, B, "LQR")
    Q, R = _weights(Q, R, K.shape[0], B.shape[1])
    c = controllability(K, B, tol)
    if not c.stabilisable:
        modes = ", ".join(f"{lam.real:+.4f}{lam.imag:+.4f}j (|λ|={abs(lam):.4f})"
                          for lam in c.uncontrollable_modes if abs(lam) >= 1)
        raise NotStabilisableError(
            f"(K, B) is not stabilisable: the mode(s) {modes} cannot be moved by any input (PBH test) and do "
            "not decay on their own, so no LQR gain exists. Controllability rank "
            f"{c.rank} of {c.n}.")
    try:
        G, S, E = control.dlqr(K, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as e:
        raise NotStabilisableError(f"the discrete Riccati equation of (K, B) has no stabilising solution "
                                   f"({type(e).__name__}: {e}); (K, B) is numerically close to "
                                   "non-stabilisable (controllability rank "
                                   f"{c.rank} of {c.n})") from None
    G = np.asarray(G, dtype=np.float64)
    return LQRResult(gain=G, riccati=np.asarray(S, dtype=np.float64),
                     closed_loop_eigenvalues=np.linalg.eigvals(K - B @ G), open_loop_eigenvalues=np.linalg.eigvals(K),
                     Q=Q, R=R, controllability=c)


class LatentLQRController:
    """Regulates the latent state toward y* = phi_x(x*) with an LQR gain and turns the latent
    command into an action through the linearisation of phi_u at u = 0:
    phi_u(u) ~ c + J u, J = d phi_u / du (torch.autograd.functional.jacobian).

    design="action" (default): LQR on (K, B J) with R on the real action u, so the gain is
    optimal for the inputs phi_u can actually produce (v = B phi_u(u) only spans an act_dim-
    dimensional set; an LQR on (K, B) assumes any v). design="latent": LQR on (K, B) for v,
    then u = argmin |c + J u - v| (least squares). Both add a least-squares feed-forward that
    makes y* as close to an equilibrium as the model allows, and clip u to the action box.

    x_target: the raw observation to regulate to; default the zero raw state (for MuJoCo
    balancing tasks the upright, centred pose; for the linear env the origin)."""

    def __init__(self, model: LoadedModel, Q=None, R=None, x_target: Optional[np.ndarray] = None,
                 design: Literal["action", "latent"] = "action"):
        model.require_latent_model("the latent LQR controller")
        self.model, self.design = model, design
        km = model.koopman
        f = lambda u: km.action_encoder(u.view(1, 1, -1))[0, 0]  # noqa: E731
        u0 = torch.zeros(model.act_dim, dtype=torch.float32, device=model.device)
        with torch.no_grad():
            self.c = f(u0).cpu().numpy().astype(np.float64)  # phi_u(0) [Lu]
        self.J = torch.autograd.functional.jacobian(f, u0).detach().cpu().numpy().astype(np.float64)  # [Lu, A]
        K, B = model.K, model.B
        self.x_target_raw = np.zeros(model.obs_dim) if x_target is None else np.asarray(x_target, dtype=np.float64)
        self.y_target = model.encode(model.normalize(self.x_target_raw)[None])[0]
        resid = (np.eye(len(K)) - K) @ self.y_target - B @ self.c  # what the input must supply at y*
        if design == "action":
            self.B_u = B @ self.J
            self.lqr = lqr(K, self.B_u, Q, R)
            self.u_ff = np.linalg.lstsq(self.B_u, resid, rcond=None)[0]
        elif design == "latent":
            self.lqr = lqr(K, B, Q, R)
            self.v_ff = np.linalg.lstsq(B, (np.eye(len(K)) - K) @ self.y_target, rcond=None)[0]
        else:
            raise ValueError(f"design={design!r}: use 'action' or 'latent'")
        self.low, self.high = model.action_low, model.action_high

    def action(self, raw_obs: np.ndarray) -> np.ndarray:
        """Clipped action for one raw observation [d]."""
        y = self.model.encode(self.model.normalize(np.asarray(raw_obs))[None])[0]
        e = y - self.y_target
        if self.design == "action":
            u = self.u_ff - self.lqr.gain @ e
        else:
            v = self.v_ff - self.lqr.gain @ e
            u = np.linalg.lstsq(self.J, v - self.c, rcond=None)[0]
        return np.clip(u, self.low, self.high).astype(np.float32)

    __call__ = action


class BaselineLQRController:
    """The same regulation with a fitted baseline model instead of the latent one: z = lift(x_n)
    (for EDMDc with Identity observables z = x_n, the normalised observation), LQR on the
    baseline's (A, B), feed-forward as above, u clipped. A reference: if this balances and the
    latent LQR does not, the learned (K, B) is not yet control-grade."""

    def __init__(self, model: LoadedModel, baseline, Q=None, R=None, x_target: Optional[np.ndarray] = None):
        self.model, self.baseline = model, baseline
        self.x_target_raw = np.zeros(model.obs_dim) if x_target is None else np.asarray(x_target, dtype=np.float64)
        self.z_target = baseline.lift(model.normalize(self.x_target_raw)[None].astype(np.float64))[0]
        A, B = baseline.A, baseline.B
        self.lqr = lqr(A, B, Q, R)
        self.u_ff = np.linalg.lstsq(B, (np.eye(len(A)) - A) @ self.z_target, rcond=None)[0]
        self.low, self.high = model.action_low, model.action_high

    def action(self, raw_obs: np.ndarray) -> np.ndarray:
        z = self.baseline.lift(self.model.normalize(np.asarray(raw_obs))[None].astype(np.float64))[0]
        return np.clip(self.u_ff - self.lqr.gain @ (z - self.z_target), self.low, self.high).astype(np.float32)

    __call__ = action


@dataclass
class ControllerReport:
    controller_returns: np.ndarray
    controller_lengths: np.ndarray
    policy_returns: np.ndarray
    policy_lengths: np.ndarray
    controller_obs_norms: list = field(repr=False)  # per episode: |x_raw - x_target| per step
    policy_obs_norms: list = field(repr=False)
    lqr: Optional[LQRResult] = None
    design: str = "action"
    seed: int = 0

    def to_dict(self) -> dict:
        def stats(a):
            return {"mean": float(np.mean(a)), "std": float(np.std(a)), "all": a}
        return {"design": self.design, "seed": self.seed, "episodes": len(self.controller_returns),
                "controller_return": stats(self.controller_returns), "controller_length": stats(self.controller_lengths),
                "policy_return": stats(self.policy_returns), "policy_length": stats(self.policy_lengths),
                "lqr": None if self.lqr is None else self.lqr.to_dict()}


def _run_episodes(model: LoadedModel, act, episodes: int, seed: int, target: np.ndarray, max_steps: Optional[int]):
    env = model.make_env()
    rets, lens, norms = [], [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        total, n, done, nrm = 0.0, 0, False, [float(np.linalg.norm(obs - target))]
        while not done:
            obs, r, term, trunc, _ = env.step(act(obs))
            total, n = total + float(r), n + 1
            nrm.append(float(np.linalg.norm(obs - target)))
            done = term or trunc or (max_steps is not None and n >= max_steps)
        rets.append(total)
        lens.append(n)
        norms.append(np.asarray(nrm))
    env.close()
    return np.asarray(rets), np.asarray(lens), norms


def run_controller(model: LoadedModel, episodes: int = 10, seed: int = 0, Q=None, R=None,
                   x_target: Optional[np.ndarray] = None, design: Literal["action", "latent"] = "action",
                   max_steps: Optional[int] = None, controller=None,
                   policy_report: Optional["ControllerReport"] = None) -> ControllerReport:
    """Run the latent LQR controller (or `controller`, e.g. a BaselineLQRController) and the
    trained (deterministic) policy on the same episode seeds (episode i resets with seed + i)
    in the real environment; returns both. `policy_report`: reuse the policy's episodes of an
    earlier report with the same seeds instead of running them again."""
    ctrl = controller if controller is not None else LatentLQRController(model, Q, R, x_target, design)
    if controller is not None:
        design = type(controller).__name__
    target = ctrl.x_target_raw
    c_ret, c_len, c_nrm = _run_episodes(model, ctrl, episodes, seed, target, max_steps)
    if policy_report is not None and policy_report.seed == seed and len(policy_report.policy_returns) == episodes:
        p = policy_report
        p_ret, p_len, p_nrm = p.policy_returns, p.policy_lengths, p.policy_obs_norms
    else:
        policy = model.policy(deterministic=True, seed=seed)
        p_ret, p_len, p_nrm = _run_episodes(model, lambda o: policy.clip(policy(o)), episodes, seed, target, max_steps)
    return ControllerReport(c_ret, c_len, p_ret, p_len, c_nrm, p_nrm, ctrl.lqr, design, seed)
