"""koopman_tools on checkpoints whose truth is known: a kippo/LinearSystem-v0 checkpoint whose
normalisation, encoders and decoder are exact identities and whose (K, B) is the env's (A, B),
so the spectrum, the CTE, the EDMDc fit and the LQR gain all have exact answers; plus a PPO
checkpoint (no latent model), broken files, and `kippo inspect` end to end on InvertedPendulum."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import scipy.linalg
import torch

import koopman_tools as kt
from kippo import checkpoint as ckpt_mod
from kippo.checkpoint import CheckpointError
from kippo.config import TrainConfig
from kippo.linear_env import DEFAULT_A, DEFAULT_B
from kippo.trainer import train
from koopman_tools.loading import load_checkpoint

A = np.asarray(DEFAULT_A)
B = np.asarray(DEFAULT_B)
A_UNSTABLE = [[1.02, 0.10, 0.00], [-0.10, 1.02, 0.00], [0.00, 0.00, 0.95]]  # spectral radius ~1.025


def _train(run_dir: str, **kw) -> str:
    base = dict(env_id="kippo/LinearSystem-v0", total_timesteps=64, num_steps=64, num_minibatches=2, update_epochs=1,
                progress=False, track_tensorboard=False, run_dir=run_dir, hidden_size=16)
    base.update(kw)
    train(TrainConfig(**base))
    return ckpt_mod.checkpoint_path(run_dir)


def _identity_payload(path: str, K, Bm, env_kwargs=None) -> dict:
    """The trained dict with an identity normalisation/encoder/decoder/action encoder and (K, B)."""
    ck = load_checkpoint(path)
    d = ck["env"]["obs_dim"]
    ck["obs_norm"]["mean"] = torch.zeros(d, dtype=torch.float64)
    ck["obs_norm"]["var"] = torch.full((d,), 1 - 1e-8, dtype=torch.float64)
    km = ck["model"]["koopman"]
    for name, n in (("encoder", d), ("decoder", d), ("action_encoder", 1)):
        km[f"{name}.layers.0.weight"] = torch.eye(n)
        km[f"{name}.layers.0.bias"] = torch.zeros(n)
    km["K"] = torch.tensor(K, dtype=torch.float32)
    km["B"] = torch.tensor(Bm, dtype=torch.float32)
    if env_kwargs is not None:
        ck["env"]["kwargs"] = env_kwargs
    return ck


@pytest.fixture(scope="session")
def linear_ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("kt_linear")
    trained = _train(str(root / "run"), hidden_layers=0, latent_dim=3, latent_action_dim=1)
    out = {}
    for name, K, kw in (("identity", A, None), ("unstable", A_UNSTABLE, {"A": A_UNSTABLE}),
                        ("not_stabilisable", np.diag([1.2, 0.5, 0.3]), None)):
        Bm = [[0.0], [1.0], [1.0]] if name == "not_stabilisable" else B
        out[name] = str(root / f"{name}.pt")
        ckpt_mod.save(_identity_payload(trained, K, Bm, kw), out[name])
    return out


@pytest.fixture(scope="session")
def identity_model(linear_ckpts):
    return kt.load(linear_ckpts["identity"])


@pytest.fixture(scope="session")
def ppo_run(tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("kt_ppo") / "run")
    _train(run_dir, algo="ppo")
    return run_dir


@pytest.fixture(scope="session")
def ip_run(tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("kt_ip") / "run")
    _train(run_dir, env_id="InvertedPendulum-v4", total_timesteps=256, num_steps=128, num_minibatches=4,
           latent_dim=8, hidden_size=32)
    return run_dir


def test_denormalize_inverts_the_frozen_statistics(linear_ckpts):
    ck = ckpt_mod.load(linear_ckpts["identity"])
    ck["obs_norm"]["mean"] = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    ck["obs_norm"]["var"] = torch.tensor([4.0, 0.25, 9.0], dtype=torch.float64) - 1e-8
    raw = np.array([[3.0, -1.5, 0.5], [1.0, -2.25, -5.5]])
    # by hand: (raw - mean) / std with std = 2, 0.5, 3
    np.testing.assert_allclose(ckpt_mod.normalize_observation(ck, raw), [[1, 1, 0], [0, -0.5, -2]], atol=1e-6)
    np.testing.assert_allclose(ckpt_mod.denormalize_observation(ck, [[1, 1, 0], [0, -0.5, -2]]), raw, atol=1e-6)


# ---- the identity linear checkpoint: exact answers ---------------------------------------

def test_loaded_model_exposes_the_checkpoint(identity_model):
    m = identity_model
    assert (m.algo, m.env_id, m.obs_dim, m.act_dim, m.latent_dim, m.dt) == ("kippo", "kippo/LinearSystem-v0", 3, 1, 3, 0.05)
    assert m.has_latent_model and m.K.dtype == np.float64
    np.testing.assert_allclose(m.K, A, atol=1e-7)
    x = np.random.default_rng(0).uniform(-1, 1, (5, 3))
    np.testing.assert_allclose(m.normalize(x), x, atol=1e-6)
    np.testing.assert_allclose(m.decode(m.encode(x)), x, atol=1e-6)
    u = np.array([[0.3], [-0.7]])
    y_hat, x_hat = m.predict(x[:2], np.repeat(u[:, None], 4, axis=1))
    ref = x[:2]
    for k in range(4):
        ref = ref @ A.T + u @ B.T
        np.testing.assert_allclose(x_hat[:, k], ref, atol=1e-5)
    assert y_hat.shape == (2, 4, 3)


def test_spectrum_equals_eig_A(identity_model):
    spec = kt.spectrum(identity_model)
    ref = np.linalg.eigvals(A)
    ref = ref[np.lexsort((-ref.imag, -np.abs(ref)))]
    np.testing.assert_allclose(spec.eigenvalues, ref, atol=1e-6)
    assert spec.spectral_radius == pytest.approx(np.abs(ref).max(), abs=1e-6)
    assert spec.n_outside_unit_circle == 0 and spec.stable
    # the oscillating pair: s = log(lambda)/dt, f = angle / (2 pi dt)
    assert spec.frequency_hz[0] == pytest.approx(np.arctan2(0.1, 0.98) / (2 * np.pi * 0.05), rel=1e-5)
    np.testing.assert_allclose(spec.continuous, np.log(spec.eigenvalues) / 0.05)
    assert spec.damping_ratio[2] == pytest.approx(1.0)  # real 0.95: pure decay
    unstable = kt.spectrum(np.array(A_UNSTABLE), dt=0.05)
    assert unstable.n_outside_unit_circle == 2 and not unstable.stable


def test_cte_is_zero_on_exact_data_and_windows_respect_episodes(identity_model, tmp_path):
    traj = kt.collect(identity_model, episodes=4, seed=0, progress=False)
    rep, _ = kt.evaluate_predictions(identity_model, traj, h_max=20, baselines=("persistence",))
    assert rep.train_episodes == [0, 1, 2] and rep.test_episodes == [3]
    assert np.nanmax(rep.cte["learned"]) < 1e-5
    assert np.nanmax(rep.latent_cte) < 1e-5
    assert rep.cte["persistence"][-1] > 1e-2  # the same measure is not trivially zero
    # 200-step episodes: k steps ahead exist for 200 - k + 1 window starts of the test episode
    np.testing.assert_array_equal(rep.n_windows, 200 - np.arange(1, 21) + 1)
    kt.plot_errors(rep, str(tmp_path / "e.png"))
    assert os.path.getsize(tmp_path / "e.png") > 1000


def test_edmdc_identity_recovers_A_and_B(identity_model):
    traj = kt.collect(identity_model, episodes=3, seed=1, deterministic=False, progress=False)  # excited inputs
    b = kt.fit_baseline("edmdc_identity", traj.obs_raw, traj.next_obs_raw, traj.actions)
    np.testing.assert_allclose(b.A, A, atol=1e-8)
    np.testing.assert_allclose(b.B, B, atol=1e-8)
    # DMDc works in the coordinates z = U^T x of the SVD of X'; back in x: U A_z U^T, U B_z
    d = kt.fit_baseline("dmdc", traj.obs_raw, traj.next_obs_raw, traj.actions)
    np.testing.assert_allclose(d.C @ d.A @ d.C.T, A, atol=1e-8)
    np.testing.assert_allclose(d.C @ d.B, B, atol=1e-8)
    # polynomial observables (pykoopman's Polynomial, patched for current scikit-learn) contain x itself
    poly = kt.fit_baseline("edmdc_poly2", traj.obs_raw, traj.next_obs_raw, traj.actions)
    x0, u = traj.obs_raw[:5], traj.actions[:5, None].repeat(3, 1)
    ref = x0 @ A.T + u[:, 0] @ B.T
    np.testing.assert_allclose(poly.rollout(x0, u)[:, 0], ref, atol=1e-8)


def test_dlqr_gain_equals_scipy_riccati(identity_model):
    for Q, R in ((None, None), (2.0, 0.5)):
        res = kt.lqr(identity_model, Q=Q, R=R)
        Qm, Rm = np.eye(3) * (1 if Q is None else Q), np.eye(1) * (1 if R is None else R)
        K, Bm = identity_model.K, identity_model.B
        P = scipy.linalg.solve_discrete_are(K, Bm, Qm, Rm)
        G = np.linalg.solve(Rm + Bm.T @ P @ Bm, Bm.T @ P @ K)
        np.testing.assert_allclose(res.gain, G, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(np.sort_complex(res.closed_loop_eigenvalues), np.sort_complex(np.linalg.eigvals(K - Bm @ G)))
        assert np.abs(res.closed_loop_eigenvalues).max() < np.abs(np.linalg.eigvals(K)).max()
        assert res.controllability.controllable and res.controllability.rank == 3


def test_latent_lqr_stabilises_an_unstable_system(linear_ckpts):
    m = kt.load(linear_ckpts["unstable"])
    assert kt.spectrum(m).n_outside_unit_circle == 2
    rep = kt.run_controller(m, episodes=2, seed=0)
    env = m.make_env()
    for i, norms in enumerate(rep.controller_obs_norms):
        assert len(norms) == 201
        assert norms[-1] < 1e-2 * norms[0]
        assert np.all(norms[100:] <= norms[99] + 1e-12) or norms[-1] < 1e-6  # decays, no late growth
        obs, _ = env.reset(seed=i)  # open loop from the same initial state grows
        for _ in range(200):
            obs, *_ = env.step(np.zeros(1, dtype=np.float32))
        assert np.linalg.norm(obs) > norms[0]
    ctrl = kt.LatentLQRController(m)
    a = ctrl(np.array([50.0, -50.0, 50.0]))
    assert a.shape == (1,) and np.all(np.abs(a) <= 1.0)  # clipped to the action box
    assert rep.controller_returns.mean() > rep.policy_returns.mean()
    # the reference controller: LQR on an EDMDc fit of the (unstable) data stabilises it too
    traj = kt.collect(m, episodes=2, seed=5, deterministic=False, max_steps=30, progress=False)
    ref = kt.fit_baseline("edmdc_identity", traj.obs, traj.next_obs, traj.actions)
    brep = kt.run_controller(m, episodes=1, seed=0, controller=kt.BaselineLQRController(m, ref))
    assert brep.controller_obs_norms[0][-1] < 1e-2 * brep.controller_obs_norms[0][0]


# ---- clear errors --------------------------------------------------------------------------

def test_not_stabilisable_gives_a_clear_error(linear_ckpts):
    K, Bm = np.diag([1.2, 0.5]), np.array([[0.0], [1.0]])
    c = kt.controllability(K, Bm)
    assert c.rank == 1 and not c.stabilisable
    np.testing.assert_allclose(c.uncontrollable_modes, [1.2])
    with pytest.raises(kt.NotStabilisableError, match=r"not stabilisable.*\+1\.2000"):
        kt.lqr(K, Bm)
    res = kt.lqr(np.diag([0.5, 1.2]), Bm)  # uncontrollable but stable mode: stabilisable
    assert not res.controllability.controllable and np.abs(res.closed_loop_eigenvalues).max() < 1
    with pytest.raises(kt.NotStabilisableError, match="not stabilisable"):
        kt.LatentLQRController(kt.load(linear_ckpts["not_stabilisable"]))


def test_bad_files_give_clear_errors(tmp_path, linear_ckpts, capsys):
    import kippo.cli

    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(open(linear_ckpts["identity"], "rb").read()[:2000])
    module = tmp_path / "module.pt"
    torch.save(torch.nn.Linear(1, 1), module)
    incomplete = tmp_path / "incomplete.pt"
    ck = load_checkpoint(linear_ckpts["identity"])
    del ck["env"]
    ckpt_mod.save(ck, str(incomplete))
    cases = [(text, "not a readable kippo checkpoint"), (other, "not a kippo checkpoint"), (module, "pickled Python objects"),
             (truncated, "not a readable kippo checkpoint"), (incomplete, "lacks the field 'env'"),
             (tmp_path / "missing.pt", "no such checkpoint"), (tmp_path, "directory without")]
    for path, msg in cases:
        with pytest.raises(CheckpointError, match=msg):
            kt.load(str(path))
    assert kippo.cli.main(["inspect", str(text), "--out", str(tmp_path / "o")]) == 2
    assert "not a readable kippo checkpoint" in capsys.readouterr().err


def test_ppo_checkpoint_has_no_latent_model_but_baselines_run(ppo_run, tmp_path):
    m = kt.load(ppo_run)
    assert not m.has_latent_model and m.K is None
    msg = "is a PPO-baseline checkpoint: it has no latent model"
    for fn in (kt.spectrum, kt.lqr, kt.run_controller, kt.LatentLQRController):
        with pytest.raises(kt.NoLatentModelError, match=msg):
            fn(m)
    res = kt.inspect(ppo_run, str(tmp_path / "out"), episodes=3, h_max=5, progress=False)
    s = json.load(open(res.files["summary"]))
    assert msg in s["spectrum"]["no_latent_model"] and msg in s["control"]["no_latent_model"]
    assert set(s["prediction"]["cte"]) == set(kt.BASELINES)
    assert all(np.isfinite(v[-1]) for v in s["prediction"]["cte"].values())
    assert "No latent model" in open(res.files["html"]).read()


# ---- trajectories --------------------------------------------------------------------------

def test_trajectories_reproducible_roundtrip_and_pca(identity_model, tmp_path):
    t1 = kt.collect(identity_model, episodes=2, seed=7, deterministic=False, progress=False)
    t2 = kt.collect(identity_model, episodes=2, seed=7, deterministic=False, progress=False)
    np.testing.assert_array_equal(t1.actions, t2.actions)
    env = identity_model.make_env()
    np.testing.assert_array_equal(t1.obs_raw[t1.episode == 1][0], env.reset(seed=8)[0])  # episode i: seed + i
    assert t1.done.sum() == 2 and t1.truncated[t1.step == 199].all()
    np.testing.assert_array_equal(t1.next_obs_raw[:-1][~t1.done[:-1]], t1.obs_raw[1:][~t1.done[:-1]])
    t3 = kt.Trajectories.load(t1.save(str(tmp_path / "t.npz")))
    for k in ("obs", "actions", "latents", "episode", "done"):
        np.testing.assert_array_equal(getattr(t3, k), getattr(t1, k))
    assert t3.meta["seed"] == 7 and t3.qpos is None
    p = kt.latent_pca(t1.latents, n=2)
    np.testing.assert_allclose(p.project(t1.latents), p.coords, atol=1e-12)
    np.testing.assert_allclose(p.components @ p.components.T, np.eye(2), atol=1e-12)
    assert p.explained_variance_ratio[0] >= p.explained_variance_ratio[1]


# ---- end to end ----------------------------------------------------------------------------

def test_kippo_inspect_end_to_end_on_inverted_pendulum(ip_run, tmp_path):
    import kippo.cli

    out = tmp_path / "inspect"
    rc = kippo.cli.main(["inspect", ip_run, "--out", str(out), "--episodes", "3", "--h-max", "5", "--no-progress"])
    assert rc == 0
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and 'src="http' not in html
    s = json.loads((out / "summary.json").read_text())
    assert s["checkpoint"]["env_id"] == "InvertedPendulum-v4" and s["rollout"]["episodes"] == 3
    assert len(s["spectrum"]["magnitude"]) == 8
    assert set(s["prediction"]["cte"]) == {"learned", *kt.BASELINES} and len(s["prediction"]["horizons"]) == 5
    assert "controller_return" in s["control"] or "not_stabilisable" in s["control"]
    assert set(s["timings_s"]) >= {"load", "rollout", "spectrum", "prediction", "control", "report"}
    traj = kt.Trajectories.load(str(out / "trajectories.npz"))
    assert traj.qpos.shape == (len(traj), 2) and traj.latents.shape == (len(traj), 8)
    np.testing.assert_allclose(traj.obs_raw, np.concatenate([traj.qpos, traj.qvel], 1))  # state at obs[t]


def test_report_reads_an_unstable_K_against_dmdc(linear_ckpts, tmp_path):
    """The same unstable K (radius ~1.025) is the system's when the env has that A (DMDc finds it
    too) and the model's own when the env is stable (DMDc's radius < 1)."""
    import kippo.cli

    ck = ckpt_mod.load(linear_ckpts["identity"])  # env: the stable default A
    ck["model"]["koopman"]["K"] = torch.tensor(A_UNSTABLE, dtype=torch.float32)
    model_own = str(tmp_path / "model_own.pt")
    ckpt_mod.save(ck, model_own)
    for path, says in ((linear_ckpts["unstable"], "K's unstable modes are the system's"),
                       (model_own, "K's unstable modes are the model's own")):
        out = tmp_path / ("inspect_" + os.path.basename(path))
        assert kippo.cli.main(["inspect", path, "--out", str(out), "--episodes", "4", "--h-max", "3",
                               "--no-progress"]) == 0
        s = json.loads((out / "summary.json").read_text())
        assert not s["spectrum"]["stable"]
        assert (s["baseline_spectra"]["dmdc"]["spectral_radius"] > 1) == ("system's" in says)
        assert says in (out / "report.html").read_text()
