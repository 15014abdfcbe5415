"""Koopman MPC (Korda & Mezić 2018, "Linear predictors for nonlinear dynamical systems: Koopman
operator meets model predictive control"): a convex QP over a horizon on a lifted linear model,
with the action box as exact constraints, solved by OSQP at every step, warm-started from the
previous step's shifted plan.

Every predictor of koopman_tools.predictors that has a linear lifted form controls through the
same code (`linear_form`):

- the learned model: z = y = phi_x(x_n), z' = K z + B phi_u(u), with the action encoder
  linearised at the previous action u0 (phi_u(u) ~ phi_u(u0) + J (u - u0), J = dphi_u/du at u0,
  re-linearised each step): z' = K z + (B J) u + B (phi_u(u0) - J u0);
- the affine DMDc (z = x_n) and the EDMDc fits (z = their observables of x_n):
  z' = A z + B u + c, fixed.

The task's cost is on the observation, not on the lift: x_n is read out of z linearly,
x_n ~ C z + d (`ReadOut`: the identity for DMDc, pykoopman's measurement matrix for EDMDc; for the
latent, a least-squares map fitted on the training episodes or the decoder's Jacobian at the
target, chosen by measured error). With Q = diag(q) on the normalised observation and R = r I on
the action, the QP over U = (u_0 .. u_{N-1}) is

    min  sum_{k=1}^{N-1} |C z_k + d - x*|_Q^2 + |z_N - z*|_P^2 + sum_{k=0}^{N-1} |u_k|_R^2
    s.t. u_low <= u_k <= u_high,    z_{k+1} = A z_k + B u_k + c

condensed (z eliminated: the QP has N m variables and N m box rows), with P the discrete Riccati
solution of (A, B, C'QC, R) where one exists (then, unconstrained, the MPC's first action is the
LQR gain's: LQR is the unconstrained, infinite-horizon member of the same family) and C'QC
otherwise. A solve that OSQP does not report solved falls back to the previous plan's next
action (the box's centre at the first step) and is counted (`MPCStats.failed`), never hidden.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import torch

from kippo.algo.metrics import cte, step_errors
from koopman_tools.loading import LoadedModel
from koopman_tools.predictors import AffineLinear
from koopman_tools.robustness import mean_ci
from koopman_tools.trajectories import Trajectories, run_lockstep, to_trajectories
from koopman_tools.windows import make_windows

SOLVED = ("solved",)  # OSQP statuses whose x is used; "solved inaccurate" counts as a failure


# ---- the task: a target observation and the weights of the cost ---------------------------------

@dataclass
class TaskCost:
    """What the controller drives toward: `x_target` a raw observation, `q` per observation
    dimension the weight of (x_n - x*_n)^2 on the normalised observation (0 = free), `r` the weight
    of |u|^2 (action units)."""

    x_target: np.ndarray
    q: np.ndarray
    r: float = 0.01
    note: str = ""

    def check(self, obs_dim: int) -> "TaskCost":
        x, q = np.asarray(self.x_target, dtype=np.float64), np.asarray(self.q, dtype=np.float64)
        if x.shape != (obs_dim,) or q.shape != (obs_dim,):
            raise ValueError(f"the MPC's target and weights must have the observation's shape ({obs_dim},); "
                             f"got {x.shape} and {q.shape}")
        if not (np.isfinite(x).all() and np.isfinite(q).all() and np.isfinite(self.r)):
            raise ValueError(f"the MPC's target {x}, weights {q} and r={self.r} must be finite")
        if (q < 0).any() or not q.any() or self.r <= 0:
            raise ValueError(f"the MPC's weights: q >= 0 with one > 0, and r > 0; got q={q}, r={self.r}")
        return TaskCost(x, q, float(self.r), self.note)


def _hopper(d: int) -> TaskCost:
    # obs: qpos[1:] (torso height z, torso angle, thigh, leg, foot) + qvel (vx, vz, angular, 3 joints)
    x = np.zeros(11)
    x[0], x[5] = 1.25, 1.0  # standing height; forward velocity 1 m/s
    q = np.full(11, 0.1)
    q[[0, 1, 5]] = 1.0  # height, upright torso, forward velocity; the joints loosely
    return TaskCost(x, q, 0.01, "forward velocity 1 m/s at standing height, torso upright (posture terms 0.1)")


TARGETS = {
    "InvertedPendulum-v4": lambda d: TaskCost(np.zeros(4), np.ones(4), 0.01, "cart centred, pole upright, at rest"),
    "LunarLanderContinuous-v3": lambda d: TaskCost(np.array([0, 0, 0, 0, 0, 0, 1, 1.0]),
                                                 np.array([1, 1, 1, 1, 1, 1, 0, 0.0]), 0.01,
                                                 "on the pad (x = y = 0) at rest, level (leg contacts free)"),
    "Hopper-v4": _hopper,
    "kippo/LinearSystem-v0": lambda d: TaskCost(np.zeros(d), np.ones(d), 0.01, "the origin"),
}
"""env id -> (obs_dim -> its task's target and weights), one per env where a quadratic target exists."""


def task_cost(model: LoadedModel, cost: Optional[TaskCost] = None) -> TaskCost:
    """The given cost checked, or the env's entry of TARGETS."""
    if cost is None:
        make = TARGETS.get(model.env_id)
        if make is None:
            raise ValueError(f"no MPC target for {model.env_id} (there is one for {', '.join(TARGETS)}): "
                             "pass a TaskCost(x_target, q, r)")
        cost = make(model.obs_dim)
    return cost.check(model.obs_dim)


# ---- the model's linear lifted form --------------------------------------------------------------

@dataclass
class ReadOut:
    """x_n ~ C z + d, and its error on held-out data (RMSE per normalised-observation dim)."""

    C: np.ndarray
    d: np.ndarray
    kind: str
    rmse: float = float("nan")


class LinearForm:
    """z' = A z + B u + c with x_n ~ C z + d. `inputs(u0)` gives (B, c) per row at the
    linearisation points u0 [n, m]: [n, nz, m], [n, nz] (the same for every row where B is fixed)."""

    name = ""
    time_varying = False

    def __init__(self, A: np.ndarray, B: np.ndarray, c: np.ndarray, readout: ReadOut, z_target: np.ndarray):
        self.A, self._B, self._c = np.asarray(A, np.float64), np.asarray(B, np.float64), np.asarray(c, np.float64)
        self.readout, self.z_target = readout, np.asarray(z_target, np.float64)
        if not (np.isfinite(self.A).all() and np.isfinite(self._B).all() and np.isfinite(self._c).all()):
            raise ValueError(f"{self.name or 'the model'}: its A/K, B or c is not finite: no MPC on it")

    def lift(self, x_n: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def inputs(self, u0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = len(u0)
        return np.broadcast_to(self._B, (n,) + self._B.shape), np.broadcast_to(self._c, (n,) + self._c.shape)


class MatrixForm(LinearForm):
    """A given (A, B, c) on the state itself (z = x_n, C = I): a known linear system."""

    name = "matrices"

    def __init__(self, A, B, c=None, z_target=None):
        A = np.asarray(A, np.float64)
        B = np.asarray(B, np.float64).reshape(len(A), -1)
        n = len(A)
        super().__init__(A, B, np.zeros(n) if c is None else c, ReadOut(np.eye(n), np.zeros(n), "identity", 0.0),
                         np.zeros(n) if z_target is None else z_target)

    def lift(self, x_n):
        return np.asarray(x_n, np.float64)


class AffineForm(LinearForm):
    """A fitted affine baseline (DMDc: z = x_n; EDMDc: z = its observables), fixed (A, B, c)."""

    def __init__(self, predictor: AffineLinear, x_target_n: np.ndarray):
        self.predictor, self.name = predictor, predictor.name
        z_t = predictor.lift(x_target_n[None])[0]
        super().__init__(predictor.A, predictor.B, predictor.c,
                         ReadOut(np.asarray(predictor.C, np.float64), np.zeros(len(predictor.C)), "measurement", 0.0),
                         z_t)

    def lift(self, x_n):
        return self.predictor.lift(np.asarray(x_n, np.float64))


class LatentForm(LinearForm):
    """The learned model, its action encoder linearised at each row's previous action."""

    name = "learned"
    time_varying = True

    def __init__(self, model: LoadedModel, readout: ReadOut, x_target_n: np.ndarray):
        model.require_latent_model("the latent MPC")
        self.model = model
        km = model.koopman
        dev = model.device

        def phi_u(u):  # [m] -> [La]
            return km.action_encoder(u.view(1, 1, -1))[0, 0]
        self._phi = torch.func.vmap(phi_u)
        self._jac = torch.func.vmap(torch.func.jacrev(phi_u))
        self._dev = dev
        super().__init__(model.K, model.B, np.zeros(len(model.K)), readout,
                         model.encode(x_target_n[None])[0])

    def lift(self, x_n):
        return self.model.encode(np.asarray(x_n)).astype(np.float64)

    def inputs(self, u0):
        u = torch.as_tensor(np.asarray(u0, np.float32), device=self._dev)
        with torch.no_grad():
            v0 = self._phi(u).double().cpu().numpy()  # [n, La]
            J = self._jac(u).double().cpu().numpy()  # [n, La, m]
        BJ = np.einsum("la,nam->nlm", self._B, J)  # B dphi_u/du: [n, L, m]
        c = np.einsum("la,na->nl", self._B, v0 - np.einsum("nam,nm->na", J, np.asarray(u0, np.float64)))
        return BJ, c


def fit_readout(model: LoadedModel, traj: Trajectories, train: Sequence[int], test: Sequence[int],
                kind: str, x_target_n: np.ndarray) -> ReadOut:
    """The latent's read-out x_n ~ C y + d: "lstsq" (least squares on the training episodes'
    encoded states, with an intercept) or "decoder" (the decoder's Jacobian at y* = phi_x(x*):
    its tangent there). Its RMSE is measured on the test episodes' states (all states when the
    test episodes hold none)."""
    rows_tr, rows_te = traj.rows(train), traj.rows(test)
    if rows_te.sum() == 0:
        rows_te = np.ones(len(traj), bool)
    x_tr, x_te = np.asarray(traj.obs[rows_tr], np.float64), np.asarray(traj.obs[rows_te], np.float64)
    if kind == "lstsq":
        y = model.encode(x_tr).astype(np.float64)
        Y1 = np.hstack([y, np.ones((len(y), 1))])
        W = np.linalg.lstsq(Y1, x_tr, rcond=None)[0]  # [L + 1, d]
        C, d = W[:-1].T, W[-1]
    elif kind == "decoder":
        dec = model.koopman.decoder
        y_t = torch.as_tensor(model.encode(x_target_n[None])[0], dtype=torch.float32, device=model.device)
        f = lambda y: dec(y.view(1, 1, -1))[0, 0]  # noqa: E731
        C = torch.autograd.functional.jacobian(f, y_t).double().cpu().numpy()  # [d, L]
        with torch.no_grad():
            d = f(y_t).double().cpu().numpy() - C @ y_t.double().cpu().numpy()
    else:
        raise ValueError(f"read-out {kind!r}: use 'lstsq' or 'decoder'")
    y_te = model.encode(x_te).astype(np.float64)
    rmse = float(np.sqrt(np.mean((y_te @ C.T + d - x_te) ** 2)))
    return ReadOut(C, d, kind, rmse)


READOUTS = ("lstsq", "decoder")
DEFAULT_READOUT = "lstsq"  # measured (docs/results/control.md): the smaller held-out error on every shipped agent


def linear_form(name: str, model: LoadedModel, predictor, traj: Optional[Trajectories] = None,
                train: Sequence[int] = (), test: Sequence[int] = (), x_target_n: Optional[np.ndarray] = None,
                readout: str = DEFAULT_READOUT) -> LinearForm:
    """The MPC's model for one fitted predictor of the registry: the learned model's LatentForm
    (with its read-out fitted on `traj`), an affine baseline's AffineForm; a predictor without a
    linear lifted form (persistence) is refused by name."""
    x_t = np.zeros(model.obs_dim) if x_target_n is None else np.asarray(x_target_n, np.float64)
    if predictor.is_learned:
        if not model.has_latent_model:
            raise ValueError(f"{model.name} has no latent model (a {model.algo} checkpoint): the latent MPC needs one; "
                             "control it with a baseline's MPC instead (dmdc, edmdc_rbf, edmdc_poly2)")
        if traj is None:
            raise ValueError("the latent MPC's read-out is fitted on a rollout: pass traj")
        return LatentForm(model, fit_readout(model, traj, train, test, readout, x_t), x_t)
    if isinstance(predictor, AffineLinear):
        return AffineForm(predictor, x_t)
    raise ValueError(f"predictor {name!r} has no linear lifted form: the MPC runs on the learned model, dmdc, "
                     "edmdc_rbf or edmdc_poly2")


# ---- the condensed QP ---------------------------------------------------------------------------

def riccati(A: np.ndarray, B: np.ndarray, Qz: np.ndarray, R: np.ndarray) -> Optional[np.ndarray]:
    """The stabilising solution of the discrete algebraic Riccati equation, None where there is
    none (scipy raises, or the solution is not finite). A read-out weight C'QC is often singular:
    where the plain equation fails, the nearest positive definite weight (+1e-8 trace I) is tried."""
    for eps in (0.0, 1e-8 * max(float(np.trace(Qz)), 1.0)):
        try:
            P = scipy.linalg.solve_discrete_are(A, B, Qz + eps * np.eye(len(Qz)), R)
        except (np.linalg.LinAlgError, ValueError):
            continue
        if np.isfinite(P).all():
            return P
    return None


@dataclass
class MPCStats:
    """Per step: solve time (ms, condensing + OSQP), whether any action component sat on the box,
    whether the solve failed (and the fallback was used)."""

    solve_ms: list = field(default_factory=list)
    active: list = field(default_factory=list)
    failed: int = 0
    statuses: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        t = np.asarray(self.solve_ms)
        return {"steps": len(t), "solve_ms_median": float(np.median(t)) if len(t) else float("nan"),
                "solve_ms_p95": float(np.percentile(t, 95)) if len(t) else float("nan"),
                "constraint_active_fraction": float(np.mean(self.active)) if self.active else float("nan"),
                "failed_solves": int(self.failed), "statuses": dict(self.statuses)}


class CondensedMPC:
    """The QP above for one linear form and horizon N, one OSQP instance per episode slot (each
    warm-started from its own previous plan). `plan(z0, B, c)` for one row: the N x m plan."""

    def __init__(self, form: LinearForm, N: int, q: np.ndarray, r: float, x_target_n: np.ndarray,
                 u_low: np.ndarray, u_high: np.ndarray, eps: float = 1e-6, terminal: str = "riccati"):
        if int(N) != N or N < 1:
            raise ValueError(f"the MPC's horizon N={N}: must be an integer >= 1")
        self.form, self.N = form, int(N)
        A, C, d = form.A, form.readout.C, form.readout.d
        self.nz, self.m = A.shape[0], np.asarray(u_low).size
        self.Q = np.diag(np.asarray(q, np.float64))
        self.R = float(r) * np.eye(self.m)
        self.low, self.high = np.asarray(u_low, np.float64), np.asarray(u_high, np.float64)
        self.t_stage = np.asarray(x_target_n, np.float64) - d  # C z_k should reach x* - d
        self.Qz = C.T @ self.Q @ C
        # powers of A: CA[i] = C A^i (i < N), AP[i] = A^i (i <= N), S[i] = sum_{l<=i} A^l
        AP = [np.eye(self.nz)]
        for _ in range(self.N):
            AP.append(AP[-1] @ A)
        self.AP = np.stack(AP)  # [N + 1, nz, nz]
        self.S = np.cumsum(self.AP[:-1], axis=0)  # [N, nz, nz]
        self.CA = np.einsum("dz,kzy->kdy", C, self.AP)  # [N + 1, d, nz]
        self.CS = np.einsum("dz,kzy->kdy", C, self.S)  # [N, d, nz]
        B0, _ = form.inputs(np.zeros((1, self.m)))
        self.P, self.terminal = None, "stage"
        if terminal == "riccati":
            self.P = riccati(A, B0[0], self.Qz, self.R)
            self.terminal = "riccati" if self.P is not None else "stage (no stabilising Riccati solution)"
        if self.P is None:
            self.P = self.Qz
        self.settings = dict(verbose=False, eps_abs=eps, eps_rel=eps, polishing=False, warm_starting=True,
                             max_iter=20000)
        self.solvers: dict = {}  # slot -> (OSQP, previous plan [N, m] or None)
        self._triu = None
        self.stats = MPCStats()

    def _gamma(self, B: np.ndarray):
        """The condensed input maps: stage rows G [N-1, d, N, m] (z_1..z_{N-1} read out) and the
        terminal row T [nz, N, m] (z_N), for one B [nz, m]."""
        N, m = self.N, self.m
        CAB = np.einsum("kdz,zm->kdm", self.CA[:N], B)  # C A^i B: [N, d, m]
        APB = np.einsum("kzy,ym->kzm", self.AP[:N], B)  # A^i B: [N, nz, m]
        G = np.zeros((max(N - 1, 0), CAB.shape[1], N, m))
        for k in range(1, N):  # z_k = sum_{j<k} A^{k-1-j} B u_j + ...
            G[k - 1, :, :k] = CAB[k - 1::-1].transpose(1, 0, 2)
        T = APB[::-1].transpose(1, 0, 2)  # A^{N-1-j} B for j = 0..N-1
        return G.reshape(-1, N * m), T.reshape(self.nz, N * m)

    def _hessian(self, B: np.ndarray):
        if not self.form.time_varying and getattr(self, "_static", None) is not None:
            return self._static  # a fixed B: condensed once
        G, T = self._gamma(B)
        qbar = np.tile(np.diag(self.Q), self.N - 1)  # the stage weights, Q diagonal: [(N-1) d]
        H = G.T @ (qbar[:, None] * G) + T.T @ (self.P @ T)
        H[np.diag_indices_from(H)] += np.tile(np.diag(self.R), self.N)  # R diagonal
        out = (H + H.T, G, T, qbar)  # 2 x the symmetrised Hessian: OSQP's 0.5 U'HU
        if not self.form.time_varying:
            self._static = out
        return out

    def qp(self, z0: np.ndarray, B: np.ndarray, c: np.ndarray):
        """(H, g): the QP 0.5 U'HU + g'U of one row (the matrices the tests solve independently)."""
        H, G, T, qbar = self._hessian(B)
        N = self.N
        # free response: read-out of z_1..z_{N-1} and z_N with U = 0
        free_stage = (np.einsum("kdz,z->kd", self.CA[1:N], z0) + np.einsum("kdz,z->kd", self.CS[:N - 1], c)).ravel()
        free_term = self.AP[N] @ z0 + self.S[N - 1] @ c
        e_stage = free_stage - np.tile(self.t_stage, N - 1)
        e_term = free_term - self.form.z_target
        g = 2.0 * (G.T @ (qbar * e_stage) + T.T @ (self.P @ e_term))
        return H, g

    def plan(self, slot, z0: np.ndarray, B: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, bool, str]:
        """Solve one row's QP; returns (plan [N, m], solved, status)."""
        import osqp  # imported where an MPC runs (the viewer never needs it)

        H, g = self.qp(z0, B, c)
        n = self.N * self.m
        if self._triu is None:  # H's upper triangle in CSC order (column by column), the pattern OSQP keeps
            lo = np.tril_indices(n)
            self._triu = (lo[1], lo[0])
        Px = H[self._triu]
        entry = self.solvers.get(slot)
        if entry is None:
            pattern = sp.csc_matrix(np.triu(np.ones((n, n))))  # dense: explicit zeros stay in the pattern
            pattern.data = Px.copy()
            solver = osqp.OSQP()
            solver.setup(pattern, g, sp.identity(n, format="csc"), np.tile(self.low, self.N),
                         np.tile(self.high, self.N), **self.settings)
            entry = [solver, None]
            self.solvers[slot] = entry
        else:
            solver = entry[0]
            if self.form.time_varying:
                solver.update(Px=Px, q=g)
            else:
                solver.update(q=g)
            prev = entry[1]
            if prev is not None:  # the previous plan shifted by one step, its last action repeated
                solver.warm_start(x=np.concatenate([prev[1:], prev[-1:]]).ravel())
        res = solver.solve(raise_error=False)
        status = str(res.info.status)
        ok = status in SOLVED and res.x is not None and np.isfinite(res.x).all()
        if ok:
            U = np.clip(res.x.reshape(self.N, self.m), self.low, self.high)
            entry[1] = U
        else:
            prev = entry[1]
            U = (np.concatenate([prev[1:], prev[-1:]]) if prev is not None
                 else np.tile((self.low + self.high) / 2, (self.N, 1)))
            entry[1] = U
        return U, ok, status

    def reset(self) -> None:
        self.solvers.clear()
        self.stats = MPCStats()


class MPCController:
    """Koopman MPC in the real env: each call lifts the raw observations, re-linearises (the
    learned model) at each row's previous action, solves each row's QP and returns the first
    actions. Rows are episodes (`run_lockstep(..., indexed=True)`); each keeps its solver."""

    def __init__(self, model: LoadedModel, form: LinearForm, N: int, cost: TaskCost, label: str = ""):
        self.model, self.form, self.cost = model, form, cost
        self.x_target_raw = cost.x_target
        self.x_target_n = model.normalize(cost.x_target[None])[0].astype(np.float64)
        self.mpc = CondensedMPC(form, N, cost.q, cost.r, self.x_target_n, model.action_low, model.action_high)
        self.label = label or f"MPC N={N} on {form.name}"
        self.lqr = None
        self.prev_u: dict = {}

    def action(self, raw_obs: np.ndarray, episodes: Optional[Sequence[int]] = None) -> np.ndarray:
        raw = np.atleast_2d(np.asarray(raw_obs, np.float64))
        idx = list(range(len(raw))) if episodes is None else list(episodes)
        mid = (self.model.action_low + self.model.action_high) / 2
        u0 = np.stack([self.prev_u.get(i, mid) for i in idx]).astype(np.float64)
        z = self.form.lift(self.model.normalize(raw))
        t0 = time.perf_counter()
        Bs, cs = self.form.inputs(u0)
        t_lin = (time.perf_counter() - t0) / len(idx)
        out = np.empty((len(idx), self.mpc.m))
        st = self.mpc.stats
        span = self.model.action_high - self.model.action_low
        for j, i in enumerate(idx):
            t1 = time.perf_counter()
            U, ok, status = self.mpc.plan(i, z[j], Bs[j], cs[j])
            st.solve_ms.append(1e3 * (time.perf_counter() - t1 + t_lin))
            st.statuses[status] = st.statuses.get(status, 0) + 1
            if not ok:
                st.failed += 1
            out[j] = U[0]
            st.active.append(bool(np.any(np.minimum(U[0] - self.model.action_low,
                                                    self.model.action_high - U[0]) <= 1e-4 * span)))
            self.prev_u[i] = U[0]
        return out.astype(np.float32)

    __call__ = action


class TaskLQRController:
    """LQR with the MPC's cost (Q on the read-out, R on u, the same Riccati solution as the MPC's
    terminal cost): u = u_ff - G (z - z*), clipped to the box, with the model linearised once at
    the box's centre and u_ff the least-squares input that makes z* an equilibrium
    ((I - A) z* - c = B u_ff). The unconstrained, infinite-horizon member of the MPC's family."""

    def __init__(self, model: LoadedModel, form: LinearForm, cost: TaskCost):
        self.model, self.form, self.cost = model, form, cost
        self.x_target_raw = cost.x_target
        self.x_target_n = model.normalize(cost.x_target[None])[0].astype(np.float64)
        mid = (model.action_low + model.action_high) / 2
        B, c = (x[0] for x in form.inputs(np.asarray(mid, np.float64)[None]))
        C = form.readout.C
        R = cost.r * np.eye(B.shape[1])
        Qz = C.T @ np.diag(cost.q) @ C
        P = riccati(form.A, B, Qz, R)
        if P is None:
            raise ValueError(f"{form.name}: no stabilising Riccati solution for the task's cost: no LQR")
        self.gain = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ form.A)
        self.u_ff = np.linalg.lstsq(B, (np.eye(len(form.A)) - form.A) @ form.z_target - c, rcond=None)[0]
        self.lqr = None
        self.closed_loop_spectral_radius = float(np.abs(np.linalg.eigvals(form.A - B @ self.gain)).max())

    def action(self, raw_obs: np.ndarray) -> np.ndarray:
        raw = np.atleast_2d(np.asarray(raw_obs, np.float64))
        z = self.form.lift(self.model.normalize(raw))
        u = self.u_ff - (z - self.form.z_target) @ self.gain.T
        return np.clip(u, self.model.action_low, self.model.action_high).astype(np.float32)

    __call__ = action


MPC_HORIZONS = (5, 10, 20, 40)
CONTROL_PREDICTORS = ("learned", "dmdc", "edmdc_rbf", "edmdc_poly2")
"""the registry's predictors with a linear lifted form, in the tables' order (persistence has none)."""


MODEL_ERROR_H = 10
"""the horizon of the model errors each controller row reports on its own episodes (CTE, Eq. 4.2)."""


def prediction_cte(predictor, traj: Trajectories, h: int) -> float:
    """CTE(h) of a fitted predictor on every window of `traj` (NaN where no window reaches h steps)."""
    w = make_windows(traj, h)
    with np.errstate(all="ignore"):
        e = step_errors(predictor.predict(w.states[:, 0], w.actions), w.states[:, 1:], w.mask)
    return float(cte(e)) if np.isfinite(e).all() else float("nan")


def _summary(label: str, predictor: str, N, rets, lens, seed: int, extra: Optional[dict] = None) -> dict:
    rets = np.asarray(rets, np.float64)
    return {"label": label, "predictor": predictor, "N": N, "episodes": len(rets), "returns": rets,
            "lengths": np.asarray(lens), "return_mean": float(rets.mean()), "return_ci": mean_ci(rets, seed),
            "length_mean": float(np.mean(lens)), **(extra or {})}


def closed_loop_control(model: LoadedModel, traj: Trajectories, fitted: dict, train: Sequence[int],
                        test: Sequence[int], episodes: int, seed: int, horizons: Sequence[int] = MPC_HORIZONS,
                        cost: Optional[TaskCost] = None, readout: str = DEFAULT_READOUT,
                        max_steps: Optional[int] = None, progress=None, replay_episodes: int = 0) -> dict:
    """The policy, and per predictor of `fitted` with a linear lifted form the task LQR and the
    MPC at each N in `horizons`, on the same seeded episodes (episode i resets with seed + i) in
    the real env. Returns {"cost", "readouts", "controllers": [row per controller]}; a row has
    returns, their mean and 95 % bootstrap interval, lengths, and for the MPC the solve-time
    median/p95 (ms), the constraint-active fraction and the failed solves, and every row the
    linear models' CTE(10) on that row's own episodes (does a model still predict where its
    controller takes the env?). replay_episodes > 0
    also records that many episodes of the policy, of the learned model's best MPC and of the
    best baseline MPC for the viewer (result["replay"]["trajectories"], replay_trajectories)."""
    cost = task_cost(model, cost)
    if any(int(N) != N or N < 1 for N in horizons):
        raise ValueError(f"MPC horizons {list(horizons)}: each must be an integer >= 1")
    x_t_n = model.normalize(cost.x_target[None])[0].astype(np.float64)
    rows, readouts = [], {}
    if model.has_latent_model:
        for kind in READOUTS:  # both read-outs' errors, whichever the MPC uses
            r = fit_readout(model, traj, train, test, kind, x_t_n)
            readouts[kind] = {"rmse": r.rmse}
    # every model's form first: a refused one (non-finite, no latent model) fails before any episode
    forms = {name: linear_form(name, model, fitted[name], traj, train, test, x_t_n, readout)
             for name in CONTROL_PREDICTORS if name in fitted}
    for form in forms.values():
        CondensedMPC(form, 1, cost.q, cost.r, x_t_n, model.action_low, model.action_high)  # shapes checked
    def drive(label: str, predictor: str, N, act, indexed: bool, extra: Optional[dict] = None) -> dict:
        """Run the episodes with `act`; the row: returns, lengths and every linear model's CTE(10)
        on these very episodes (the states this controller drove the env into)."""
        recs = run_lockstep(model, act, episodes, seed, max_steps, indexed=indexed)
        driven = to_trajectories(model, recs, seed, True)
        err = {n: prediction_cte(fitted[n], driven, MODEL_ERROR_H) for n in forms}
        row = _summary(label, predictor, N, driven.episode_returns, driven.episode_lengths, seed,
                       {**(extra or {}), "model_cte_on_its_episodes": err})
        if progress is not None:
            progress(row)
        return row

    policy = model.policy(episodes)
    rows.append(drive("policy", "policy", None, lambda o, r: policy.act(o, r, True), True))
    for name, form in forms.items():
        label = fitted[name].label
        try:
            lqr_ctrl = TaskLQRController(model, form, cost)
        except ValueError as e:
            rows.append({"label": f"LQR on {label}", "predictor": name, "N": "inf", "error": str(e)})
        else:
            rows.append(drive(f"LQR on {label}", name, "inf", lqr_ctrl.action, False,
                              {"closed_loop_spectral_radius": lqr_ctrl.closed_loop_spectral_radius}))
        for N in horizons:
            ctrl = MPCController(model, form, int(N), cost, f"MPC N={N} on {label}")
            row = drive(ctrl.label, name, int(N), ctrl.action, True)
            row.update(ctrl.mpc.stats.to_dict(), terminal=ctrl.mpc.terminal)
            rows.append(row)
    best = {}  # predictor -> its best MPC (by mean return) for the replay
    for r in rows:
        prev = best.get(r["predictor"])
        if isinstance(r.get("N"), int) and (prev is None or r["return_mean"] > prev["return_mean"]):
            best[r["predictor"]] = r
    replay = {}
    if replay_episodes:
        picks = [best[p] for p in ("learned",) if p in best]
        base = [best[p] for p in best if p != "learned"]
        picks += sorted(base, key=lambda r: -r["return_mean"])[:1]
        ctrls = {r["label"]: MPCController(model, forms[r["predictor"]], r["N"], cost, r["label"]) for r in picks}
        replay = {"trajectories": replay_trajectories(model, ctrls, min(replay_episodes, episodes), seed),
                  "labels": list(ctrls)}
    return {"cost": {"x_target": cost.x_target, "q": cost.q, "r": cost.r, "note": cost.note}, "replay": replay,
            "readout": readout, "readouts": readouts, "episodes": episodes, "seed": seed,
            "horizons": [int(N) for N in horizons], "controllers": rows}


def replay_trajectories(model: LoadedModel, controllers: dict, episodes: int, seed: int) -> Trajectories:
    """The policy's first `episodes` episodes and each controller's on the same seeds, recorded
    for replay (MuJoCo states included) as one Trajectories whose meta names each episode's
    driver and seed: `kippo view CHECKPOINT --trajectories FILE` shows them side by side in its
    episode list. `controllers`: label -> an MPCController/TaskLQRController (fresh or reset)."""
    policy = model.policy(episodes)
    recs = run_lockstep(model, lambda o, rows: policy.act(o, rows, True), episodes, seed, record_state=True,
                        indexed=True)
    labels = ["policy"] * episodes
    for label, ctrl in controllers.items():
        act = ctrl.action if isinstance(ctrl, TaskLQRController) else (lambda o, rows, c=ctrl: c.action(o, rows))
        recs += run_lockstep(model, act, episodes, seed, record_state=True,
                             indexed=not isinstance(ctrl, TaskLQRController))
        labels += [label] * episodes
    traj = to_trajectories(model, recs, seed, True)
    traj.meta["episode_labels"] = labels
    traj.meta["episode_seeds"] = [seed + i for i in range(episodes)] * (1 + len(controllers))
    return traj
