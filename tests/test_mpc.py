"""Koopman MPC (koopman_tools.mpc) and the policy's closed loop (koopman_tools.closed_loop):
known linear systems, an independent solve of the same QP, the QP's optimality conditions, the
closed loop on real envs, and bad input refused before any episode."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

import koopman_tools as kt
from kippo.envs.linear import DEFAULT_A, DEFAULT_B
from koopman_tools.closed_loop import jacobians, policy_closed_loop
from koopman_tools.mpc import (CondensedMPC, MatrixForm, MPCController, TaskCost, closed_loop_control, fit_readout,
                               linear_form, riccati, task_cost)
from koopman_tools.predictors import fit_predictors
from koopman_tools.trajectories import collect

A, B = np.asarray(DEFAULT_A), np.asarray(DEFAULT_B)


def _plan(mpc: CondensedMPC, z: np.ndarray, slot=0) -> np.ndarray:
    Bz, cz = (x[0] for x in mpc.form.inputs(np.zeros((1, mpc.m))))
    U, ok, status = mpc.plan(slot, z, Bz, cz)
    assert ok, status
    return U


@pytest.mark.parametrize("N", [1, 5, 20])
def test_unconstrained_mpc_with_the_riccati_terminal_cost_is_the_lqr_gain(N):
    """On kippo/LinearSystem-v0's true (A, B): sum_{k<N} stage costs + the DARE's P at z_N is the
    infinite-horizon cost-to-go, so the first action equals -G z (G the LQR gain) for every N."""
    q, r = np.array([1.0, 2.0, 0.5]), 0.3
    mpc = CondensedMPC(MatrixForm(A, B), N, q, r, np.zeros(3), np.array([-1e6]), np.array([1e6]), eps=1e-10)
    assert mpc.terminal == "riccati"
    P = riccati(A, B, np.diag(q), r * np.eye(1))
    G = np.linalg.solve(r * np.eye(1) + B.T @ P @ B, B.T @ P @ A)
    import control
    G_ctrl, _, _ = control.dlqr(A, B, np.diag(q), r * np.eye(1))
    np.testing.assert_allclose(G, G_ctrl, rtol=1e-9)  # the gain as python-control computes it
    for z in np.random.default_rng(N).normal(size=(4, 3)) * 2:
        np.testing.assert_allclose(_plan(mpc, z)[0], -G @ z, atol=1e-6)


def _enumerate_box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The box QP min 0.5 u'Hu + g'u, lo <= u <= hi solved by enumerating active sets (each
    variable free, at its lower or at its upper bound): the one assignment whose free part is
    stationary, feasible, and whose bound multipliers have the right signs (H > 0: it is unique)."""
    n = len(g)
    for sides in itertools.product((0, -1, 1), repeat=n):
        u = np.where(np.array(sides) == -1, lo, np.where(np.array(sides) == 1, hi, 0.0))
        free = np.array(sides) == 0
        if free.any():
            rhs = -(g[free] + H[np.ix_(free, ~free)] @ u[~free])
            u[free] = np.linalg.solve(H[np.ix_(free, free)], rhs)
        grad = H @ u + g
        ok = (np.all(u[free] >= lo[free] - 1e-12) and np.all(u[free] <= hi[free] + 1e-12)
              and np.all(grad[np.array(sides) == -1] >= -1e-12) and np.all(grad[np.array(sides) == 1] <= 1e-12))
        if ok:
            return u
    raise AssertionError("no active set satisfies the KKT conditions")


def test_a_small_constrained_instance_equals_an_independent_solve_of_the_same_qp():
    mpc = CondensedMPC(MatrixForm(A, B), 4, np.ones(3), 0.05, np.zeros(3), np.array([-0.3]), np.array([0.3]),
                       eps=1e-10)
    z = np.array([2.0, -1.5, 1.0])
    Bz, cz = (x[0] for x in mpc.form.inputs(np.zeros((1, 1))))
    H, g = mpc.qp(z, Bz, cz)
    want = _enumerate_box_qp(H, g, np.full(4, -0.3), np.full(4, 0.3))
    assert np.sum(np.isclose(np.abs(want), 0.3)) >= 1  # the box is active somewhere: a real constrained case
    np.testing.assert_allclose(_plan(mpc, z).ravel(), want, atol=1e-6)
    # and the condensed QP is the MPC's cost: J(U) evaluated by simulating the system
    U = np.random.default_rng(0).uniform(-0.3, 0.3, size=4)
    zk, J = z.copy(), 0.0
    P = mpc.P
    for k in range(4):
        J += 0.05 * U[k] ** 2
        zk = A @ zk + B[:, 0] * U[k]
        J += zk @ zk if k < 3 else zk @ P @ zk
    J0 = 0.0  # the condensed QP drops the constant: compare differences between two plans
    zk = z.copy()
    for k in range(4):
        zk = A @ zk
        J0 += zk @ zk if k < 3 else zk @ P @ zk
    np.testing.assert_allclose(0.5 * U @ H @ U + g @ U, J - J0, rtol=1e-9)


def test_with_a_tight_box_every_action_stays_in_it_and_the_optimality_conditions_hold():
    lo, hi = np.array([-0.05]), np.array([0.05])
    mpc = CondensedMPC(MatrixForm(A, B), 20, np.ones(3), 0.01, np.zeros(3), lo, hi, eps=1e-9)
    for i, z in enumerate(np.random.default_rng(1).normal(size=(5, 3)) * 3):
        U = _plan(mpc, z, slot=i).ravel()
        assert np.all(U >= lo - 1e-12) and np.all(U <= hi + 1e-12)
        Bz, cz = (x[0] for x in mpc.form.inputs(np.zeros((1, 1))))
        H, g = mpc.qp(z, Bz, cz)
        grad = H @ U + g
        scale = np.abs(g).max()
        at_lo, at_hi = np.isclose(U, lo, atol=1e-7), np.isclose(U, hi, atol=1e-7)
        free = ~(at_lo | at_hi)
        assert at_lo.any() or at_hi.any()  # the box binds
        assert np.all(np.abs(grad[free]) <= 1e-5 * scale)  # stationary where free
        assert np.all(grad[at_lo] >= -1e-5 * scale) and np.all(grad[at_hi] <= 1e-5 * scale)  # multipliers' signs


def test_a_warm_started_resolve_gives_the_same_plan():
    mpc = CondensedMPC(MatrixForm(A, B), 10, np.ones(3), 0.1, np.zeros(3), np.array([-0.2]), np.array([0.2]), eps=1e-9)
    z = np.array([1.0, 1.0, -1.0])
    first = _plan(mpc, z)
    again = _plan(mpc, z)  # second call: update + warm start from the shifted first plan
    np.testing.assert_allclose(first, again, atol=1e-6)


@pytest.fixture(scope="module")
def pendulum():
    """The shipped InvertedPendulum KIPPO agent, 4 deterministic episodes, DMDc fitted on 3."""
    torch.set_num_threads(1)
    m = kt.load("zoo:InvertedPendulum-v4")
    traj = collect(m, 4, 12345, True, max_steps=200, progress=False)
    fitted = fit_predictors(["learned", "dmdc"], m, traj, [0, 1, 2])
    return m, traj, fitted


def test_the_latent_mpc_and_lqr_run_the_real_env_beside_the_policy(pendulum):
    m, traj, fitted = pendulum
    res = closed_loop_control(m, traj, fitted, [0, 1, 2], [3], episodes=2, seed=12345, horizons=(5,), max_steps=60)
    labels = [r["label"] for r in res["controllers"]]
    assert labels == ["policy", "LQR on learned K, B", "MPC N=5 on learned K, B", "LQR on DMDc (affine)",
                      "MPC N=5 on DMDc (affine)"]
    for r in res["controllers"]:
        assert len(r["returns"]) == 2 and r["return_ci"][0] <= r["return_mean"] <= r["return_ci"][1]
        if r["N"] == 5:
            assert r["steps"] == int(np.sum(r["lengths"])) and r["failed_solves"] == 0
            assert 0 <= r["constraint_active_fraction"] <= 1 and r["solve_ms_median"] > 0
            assert r["terminal"] == "riccati"
    for r in res["controllers"]:  # every model's error on the episodes each controller drove
        assert set(r["model_cte_on_its_episodes"]) == {"learned", "dmdc"}
        assert all(v >= 0 for v in r["model_cte_on_its_episodes"].values())
    assert set(res["readouts"]) == {"lstsq", "decoder"}
    assert res["readouts"]["lstsq"]["rmse"] < 0.05  # the latent reads the pendulum's state out linearly


def test_mpc_actions_stay_in_the_action_box_in_the_real_env(pendulum):
    m, traj, fitted = pendulum
    cost = task_cost(m)
    form = linear_form("learned", m, fitted["learned"], traj, [0, 1, 2], [3], m.normalize(cost.x_target[None])[0])
    ctrl = MPCController(m, form, 10, cost)
    obs = traj.obs_raw[:30]
    u = np.concatenate([ctrl.action(obs[i:i + 1], [0]) for i in range(30)])
    assert np.all(u >= m.action_low - 1e-6) and np.all(u <= m.action_high + 1e-6)
    assert ctrl.mpc.stats.failed == 0 and len(ctrl.mpc.stats.solve_ms) == 30


def test_the_latent_linearisation_of_phi_u_matches_the_encoder(pendulum):
    """B phi_u(u) ~ B_eff u + c_eff near the linearisation point (first order: the error shrinks as du^2)."""
    m, traj, fitted = pendulum
    form = linear_form("learned", m, fitted["learned"], traj, [0, 1, 2], [3])
    u0 = np.array([[0.3]])
    Be, ce = form.inputs(u0)
    errs = []
    for du in (0.1, 0.05):
        u = u0 + du
        exact = m.encode_action(u.astype(np.float32)) @ m.B.T
        errs.append(np.abs(exact[0] - (Be[0] @ u[0] + ce[0])).max())
    assert errs[1] < errs[0] / 3  # quadratic: halving du quarters the error


def test_read_outs_are_fitted_and_scored_on_held_out_states(pendulum):
    m, traj, _ = pendulum
    ls = fit_readout(m, traj, [0, 1, 2], [3], "lstsq", np.zeros(4))
    dec = fit_readout(m, traj, [0, 1, 2], [3], "decoder", np.zeros(4))
    assert ls.C.shape == dec.C.shape == (4, m.latent_dim) and np.isfinite([ls.rmse, dec.rmse]).all()
    with pytest.raises(ValueError, match="read-out"):
        fit_readout(m, traj, [0], [1], "pca", np.zeros(4))


def test_bad_input_is_refused_before_any_episode(pendulum, monkeypatch):
    m, traj, fitted = pendulum
    import koopman_tools.mpc as mpc_mod

    def no_episode(*a, **k):
        raise AssertionError("an episode ran before the input was checked")
    monkeypatch.setattr(mpc_mod, "run_lockstep", no_episode)
    run = lambda **kw: closed_loop_control(m, traj, fitted, [0, 1, 2], [3], episodes=1, seed=0, **kw)  # noqa: E731
    with pytest.raises(ValueError, match="observation's shape"):
        run(cost=TaskCost(np.zeros(3), np.ones(3)))
    with pytest.raises(ValueError, match="finite"):
        run(cost=TaskCost(np.array([0, np.nan, 0, 0]), np.ones(4)))
    with pytest.raises(ValueError, match="horizons"):
        run(horizons=(0,))
    bad = kt.load("zoo:InvertedPendulum-v4")
    bad.K = bad.K.copy()
    bad.K[0, 0] = np.inf
    with pytest.raises(ValueError, match="not finite"):
        closed_loop_control(bad, traj, {"learned": fitted["learned"]}, [0, 1, 2], [3], episodes=1, seed=0)
    ppo = kt.load("zoo:InvertedPendulum-v4/ppo")
    with pytest.raises(ValueError, match="no latent model.*dmdc"):
        closed_loop_control(ppo, traj, {"learned": fitted["learned"]}, [0, 1, 2], [3], episodes=1, seed=0)
    with pytest.raises(ValueError, match="no MPC target for Walker2d"):
        task_cost(type("M", (), {"env_id": "Walker2d-v4", "obs_dim": 17})())


def test_the_closed_loop_jacobian_is_the_derivative_of_the_learned_loop(pendulum):
    """J_t against central differences of F(y) = K y + B phi_u(clip(pi(y))) in float64 copies of the nets."""
    m, traj, _ = pendulum
    x = traj.obs[:3].astype(np.float64)
    J = jacobians(m, x)
    km, ac = m.koopman, m.actor_critic
    import copy
    km64, ac64 = copy.deepcopy(km).double(), copy.deepcopy(ac).double()
    K, Bm = torch.as_tensor(m.K), torch.as_tensor(m.B)
    lo, hi = torch.as_tensor(m.action_low, dtype=torch.float64), torch.as_tensor(m.action_high, dtype=torch.float64)

    def F(y):
        u = torch.clamp(ac64.actor_mean(y.view(1, 1, -1))[0, 0], lo, hi)
        return K @ y + Bm @ km64.action_encoder(u.view(1, 1, -1))[0, 0]
    with torch.no_grad():
        for t in range(3):
            y = km64.encoder(torch.as_tensor(x[t]).view(1, 1, -1))[0, 0]
            h = 1e-6
            fd = torch.stack([(F(y + h * e) - F(y - h * e)) / (2 * h) for e in torch.eye(len(y), dtype=torch.float64)], 1)
            np.testing.assert_allclose(J[t], fd.numpy(), atol=1e-4)


def test_policy_closed_loop_reports_its_spectrum_and_the_dmd_beside_it(pendulum):
    m, traj, _ = pendulum
    cl = policy_closed_loop(m, traj)
    assert cl["steps"] == len(traj) and len(cl["radius"]) == len(traj)
    assert 0 <= cl["contracting_fraction"] <= 1 and cl["radius_p5"] <= cl["radius_median"] <= cl["radius_p95"]
    assert len(cl["dmd_eigenvalues"]) == m.latent_dim and cl["dmd_spectral_radius"] > 0


def test_a_replay_holds_the_policy_and_each_controller_on_the_same_seeds_for_the_viewer(pendulum, tmp_path):
    from koopman_tools.mpc import replay_trajectories
    from koopman_tools.trajectories import Trajectories
    from viz.data import split_episodes
    m, traj, fitted = pendulum
    cost = task_cost(m)
    form = linear_form("dmdc", m, fitted["dmdc"], traj, [0, 1, 2], [3], m.normalize(cost.x_target[None])[0])
    rep = replay_trajectories(m, {"MPC N=5 on DMDc": MPCController(m, form, 5, cost)}, 2, 777)
    back = Trajectories.load(rep.save(str(tmp_path / "replay.npz")))
    eps = split_episodes(back)
    assert [e.driver for e in eps] == ["policy", "policy", "MPC N=5 on DMDc", "MPC N=5 on DMDc"]
    assert [e.seed for e in eps] == [777, 778, 777, 778]
    assert back.qpos is not None  # MuJoCo states: the viewer replays the bodies
    np.testing.assert_allclose(eps[0].obs_raw[0], eps[2].obs_raw[0])  # the same reset for both drivers


@pytest.mark.parametrize("args, says", [(["--controllers", "lqr"], "--controllers lqr: unknown"),
                                        (["--controllers", "mpc", "--mpc-horizons", "0"], "--mpc-horizons 0")])
def test_kippo_inspect_refuses_bad_controller_options_before_any_work(tmp_path, capsys, args, says):
    from kippo.cli import main
    out = tmp_path / "inspect"
    assert main(["inspect", "zoo:InvertedPendulum-v4", "--out", str(out), *args]) == 2
    assert says in capsys.readouterr().err and not out.exists()
