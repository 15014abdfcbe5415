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
from koopman_tools.trajectories import run_lockstep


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
    import control  # python-control, heavy (scipy.signal...): only the LQR analyses import it, never the viewer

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
    import control  # python-control, heavy (scipy.signal...): only the LQR analyses import it, never the viewer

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
        """Clipped action for one raw observation [d] -> [A], or a batch [N, d] -> [N, A]."""
        raw = np.asarray(raw_obs)
        y = self.model.encode(self.model.normalize(np.atleast_2d(raw)))
        e = y - self.y_target
        if self.design == "action":
            u = self.u_ff - e @ self.lqr.gain.T
        else:
            v = self.v_ff - e @ self.lqr.gain.T
            u = np.linalg.lstsq(self.J, (v - self.c).T, rcond=None)[0].T
        u = np.clip(u, self.low, self.high).astype(np.float32)
        return u[0] if raw.ndim == 1 else u

    __call__ = action


class BaselineLQRController:
    """The same regulation with a fitted affine baseline z' = A z + B u + c (koopman_tools.
    predictors; for DMDc z = x_n, the normalised observation) instead of the latent model: LQR
    on (A, B), a least-squares feed-forward that makes z* as close to an equilibrium as the model
    allows ((I - A) z* - c = B u_ff), u clipped. A reference: if this balances and the latent LQR
    does not, the learned (K, B) is not yet control-grade."""

    def __init__(self, model: LoadedModel, baseline, Q=None, R=None, x_target: Optional[np.ndarray] = None):
        self.model, self.baseline = model, baseline
        self.x_target_raw = np.zeros(model.obs_dim) if x_target is None else np.asarray(x_target, dtype=np.float64)
        self.z_target = baseline.lift(model.normalize(self.x_target_raw)[None].astype(np.float64))[0]
        A, B = baseline.A, baseline.B
        c = np.asarray(getattr(baseline, "c", np.zeros(len(A))), dtype=np.float64)
        self.lqr = lqr(A, B, Q, R)
        self.u_ff = np.linalg.lstsq(B, (np.eye(len(A)) - A) @ self.z_target - c, rcond=None)[0]
        self.low, self.high = model.action_low, model.action_high

    def action(self, raw_obs: np.ndarray) -> np.ndarray:
        """Clipped action for one raw observation [d] -> [A], or a batch [N, d] -> [N, A]."""
        raw = np.asarray(raw_obs)
        z = self.baseline.lift(self.model.normalize(np.atleast_2d(raw)).astype(np.float64))
        u = np.clip(self.u_ff - (z - self.z_target) @ self.lqr.gain.T, self.low, self.high).astype(np.float32)
        return u[0] if raw.ndim == 1 else u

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
    controller_states: list = field(default_factory=list, repr=False)  # per episode: raw states [T + 1, d]
    policy_states: list = field(default_factory=list, repr=False)
    target: Optional[np.ndarray] = None  # the raw target state x*

    def to_dict(self) -> dict:
        def stats(a):
            return {"mean": float(np.mean(a)), "std": float(np.std(a)), "all": a}
        return {"design": self.design, "seed": self.seed, "episodes": len(self.controller_returns),
                "controller_return": stats(self.controller_returns), "controller_length": stats(self.controller_lengths),
                "policy_return": stats(self.policy_returns), "policy_length": stats(self.policy_lengths),
                "lqr": None if self.lqr is None else self.lqr.to_dict()}


def _run_episodes(model: LoadedModel, act, episodes: int, seed: int, target: np.ndarray, max_steps: Optional[int],
                  indexed: bool = False):
    """Returns, lengths and |x_raw - target| per step (initial state included) of `episodes`
    episodes run side by side (koopman_tools.trajectories.run_lockstep)."""
    recs = run_lockstep(model, act, episodes, seed, max_steps, indexed=indexed)
    rets = np.asarray([float(np.sum(r["rewards"])) for r in recs])
    lens = np.asarray([len(r["rewards"]) for r in recs])
    states = [np.concatenate([np.asarray(r["obs_raw"][:1]), np.asarray(r["next_obs_raw"])]) for r in recs]
    return rets, lens, [np.linalg.norm(x - target, axis=1) for x in states], states


def policy_runs(traj, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, list]:
    """The same three figures from a deterministic Trajectories (koopman_tools.collect) of the
    policy, so a controller is compared with the policy's episodes without running them again."""
    states = [np.concatenate([traj.obs_raw[traj.episode == e][:1], traj.next_obs_raw[traj.episode == e]])
              for e in range(traj.n_episodes)]
    return (traj.episode_returns.astype(np.float64), traj.episode_lengths,
            [np.linalg.norm(x - target, axis=1) for x in states], states)


def run_controller(model: LoadedModel, episodes: int = 10, seed: int = 0, Q=None, R=None,
                   x_target: Optional[np.ndarray] = None, design: Literal["action", "latent"] = "action",
                   max_steps: Optional[int] = None, controller=None,
                   policy_report: Optional["ControllerReport"] = None, policy_trajectories=None) -> ControllerReport:
    """Run the latent LQR controller (or `controller`, e.g. a BaselineLQRController) and the
    trained (deterministic) policy on the same episode seeds (episode i resets with seed + i)
    in the real environment; returns both. The policy's episodes are reused instead of run again
    from `policy_report` (an earlier report with the same seeds) or `policy_trajectories` (a
    deterministic koopman_tools.collect with the same seed and episode count, no max_steps)."""
    ctrl = controller if controller is not None else LatentLQRController(model, Q, R, x_target, design)
    if controller is not None:
        design = type(controller).__name__
    target = ctrl.x_target_raw
    c_ret, c_len, c_nrm, c_x = _run_episodes(model, ctrl, episodes, seed, target, max_steps)
    pt = policy_trajectories
    if policy_report is not None and policy_report.seed == seed and len(policy_report.policy_returns) == episodes:
        p = policy_report
        p_ret, p_len, p_nrm, p_x = p.policy_returns, p.policy_lengths, p.policy_obs_norms, p.policy_states
    elif (pt is not None and max_steps is None and pt.n_episodes == episodes and pt.meta.get("seed") == seed
          and pt.meta.get("deterministic", False)):
        p_ret, p_len, p_nrm, p_x = policy_runs(pt, target)
    else:
        policy = model.policy(episodes)  # the deterministic policy, episode i in slice i (as collect runs it)
        p_ret, p_len, p_nrm, p_x = _run_episodes(model, policy.act, episodes, seed, target, max_steps, indexed=True)
    return ControllerReport(c_ret, c_len, p_ret, p_len, c_nrm, p_nrm, ctrl.lqr, design, seed, c_x, p_x, target)
