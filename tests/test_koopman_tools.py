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
from kippo.errors import CheckpointError
from kippo.config import TrainConfig
from kippo.envs.linear import DEFAULT_A, DEFAULT_B
from kippo.training import train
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
    rep, _ = kt.evaluate_predictions(identity_model, traj, h_max=20, predictors=("learned", "persistence"))
    assert rep.train_episodes == [0, 1, 2] and rep.test_episodes == [3]
    assert np.nanmax(rep.cte["learned"]) < 1e-5
    assert np.nanmax(rep.latent_cte) < 1e-5
    assert rep.cte["persistence"][-1] > 1e-2  # the same measure is not trivially zero
    # 200-step episodes: k steps ahead exist for 200 - k + 1 window starts of the test episode
    np.testing.assert_array_equal(rep.n_windows, 200 - np.arange(1, 21) + 1)
    kt.plot_errors(rep, str(tmp_path / "e.png"))
    assert os.path.getsize(tmp_path / "e.png") > 1000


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
    # the reference controller: LQR on the affine DMDc fit of the (unstable) data stabilises it too
    traj = kt.collect(m, episodes=2, seed=5, deterministic=False, max_steps=30, progress=False)
    ref = kt.make_predictor("dmdc").fit(traj, [0, 1])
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
    cases = [(text, "not a readable kippo checkpoint"), (other, "not a kippo checkpoint"), (module, "pickled Python code or objects"),
             (truncated, "not a readable kippo checkpoint"), (incomplete, "env is missing"),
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
    assert set(s["prediction"]["cte"]) == set(kt.DEFAULT_BASELINES)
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
    assert set(s["prediction"]["cte"]) == {"learned", *kt.DEFAULT_BASELINES} and len(s["prediction"]["horizons"]) == 5
    assert "controller_return" in s["control"] or "not_stabilisable" in s["control"]
    assert set(s["timings_s"]) >= {"load", "rollout", "spectrum and modes", "prediction", "control", "plots", "report"}
    traj = kt.Trajectories.load(str(out / "trajectories.npz"))
    assert traj.qpos.shape == (len(traj), 2) and traj.latents.shape == (len(traj), 8)
    np.testing.assert_allclose(traj.obs_raw, np.concatenate([traj.qpos, traj.qvel], 1))  # state at obs[t]


# ---- affine baselines, per-mode evidence and verdicts on known linear systems ------------------

MU = np.array([1.0, -2.0, 0.5])  # a non-zero normalisation mean
SIGMA = np.array([2.0, 1.5, 3.0])
SHORT = {"max_episode_steps": 60}  # gym.make's cap: an unstable system stays far from the +-10 clip


def _affine_identity_payload(path: str, K, Bm, env_kwargs, mean=MU, std=SIGMA) -> dict:
    """Like _identity_payload, with normalisation statistics (mean, std) and an encoder that
    undoes them exactly: phi_x(x_n) = std * x_n + mean = the raw state, phi_x^-1 its inverse. So
    the latent model y' = K y + B u is exact for K = A, while the normalised dynamics the
    baselines see are affine: x_n' = S^-1 A S x_n + S^-1 B u + S^-1 (A - I) mean."""
    ck = _identity_payload(path, K, Bm, env_kwargs)
    ck["obs_norm"]["mean"] = torch.tensor(mean, dtype=torch.float64)
    ck["obs_norm"]["var"] = torch.tensor(np.asarray(std) ** 2 - 1e-8, dtype=torch.float64)
    km = ck["model"]["koopman"]
    km["encoder.layers.0.weight"] = torch.diag(torch.tensor(std, dtype=torch.float32))
    km["encoder.layers.0.bias"] = torch.tensor(mean, dtype=torch.float32)
    km["decoder.layers.0.weight"] = torch.diag(torch.tensor(1 / np.asarray(std), dtype=torch.float32))
    km["decoder.layers.0.bias"] = torch.tensor(-np.asarray(mean) / np.asarray(std), dtype=torch.float32)
    return ck


@pytest.fixture(scope="session")
def affine_ckpts(linear_ckpts, tmp_path_factory):
    """Exact checkpoints with a non-zero normalisation mean: `stable` (env A, K = A), `unstable`
    (env and K = A_UNSTABLE: the instability is the system's) and `spurious` (stable env A, K =
    A_UNSTABLE: the instability is the model's)."""
    root = tmp_path_factory.mktemp("kt_affine")
    out = {}
    for name, K, env in (("stable", A, {**SHORT}), ("unstable", A_UNSTABLE, {"A": A_UNSTABLE, **SHORT}),
                         ("spurious", A_UNSTABLE, {**SHORT})):
        out[name] = str(root / f"{name}.pt")
        ckpt_mod.save(_affine_identity_payload(linear_ckpts["identity"], K, B, env), out[name])
    return out


def test_affine_dmdc_recovers_the_normalised_dynamics_with_a_nonzero_mean(affine_ckpts):
    m = kt.load(affine_ckpts["stable"])
    traj = kt.collect(m, episodes=6, seed=3, deterministic=False, progress=False)  # sampled: u excites B
    assert np.abs(traj.obs.mean(0)).max() > 0.5  # the data really are off-centre
    d = kt.make_predictor("dmdc").fit(traj, range(6))
    S, Si = np.diag(SIGMA), np.diag(1 / SIGMA)
    # by hand: x_n' = S^-1 A S x_n + S^-1 B u + S^-1 (A - I) mu
    np.testing.assert_allclose(d.A, Si @ A @ S, atol=1e-5)
    np.testing.assert_allclose(d.B, Si @ B, atol=1e-5)
    np.testing.assert_allclose(d.c, Si @ (A - np.eye(3)) @ MU, atol=1e-5)
    ev = np.sort_complex(np.linalg.eigvals(A))
    np.testing.assert_allclose(np.sort_complex(d.eigenvalues), ev, atol=1e-5)
    assert d.describe()["rank"] == 4 and np.isfinite(d.describe()["condition_number"])
    # the same least squares without the constant cannot fit affine dynamics: biased eigenvalues
    V = np.hstack([traj.obs, traj.actions]).astype(np.float64)
    M = np.linalg.lstsq(V, traj.next_obs.astype(np.float64), rcond=None)[0].T
    assert np.abs(np.sort_complex(np.linalg.eigvals(M[:, :3])) - ev).max() > 1e-3
    # the learned (exact) model and DMDc both predict to float32 resolution: a tie, not a ranking
    rep, _ = kt.evaluate_predictions(m, traj, h_max=10, predictors=("learned", "persistence", "dmdc"))
    assert rep.at_floor("dmdc") and rep.at_floor("learned") and not rep.at_floor("persistence")
    assert rep.ranking()[0] == ["learned", "dmdc"] and rep.ranking()[1] == ["persistence"]
    assert 1e-9 < rep.floor[0] < 1e-6


def test_dmdc_agrees_with_pykoopman_edmdc_on_a_constant_observable(affine_ckpts):
    """Where both apply (EDMDc with observables [1, x], no regularisation), pykoopman's EDMDc and
    koopman_tools' affine least squares are the same model."""
    import pykoopman as pk

    from koopman_tools.predictors import _polynomial

    m = kt.load(affine_ckpts["stable"])
    traj = kt.collect(m, episodes=3, seed=4, deterministic=False, progress=False)
    d = kt.make_predictor("dmdc").fit(traj, range(3))
    x, xn, u = (np.asarray(a, dtype=np.float64) for a in (traj.obs, traj.next_obs, traj.actions))
    obs = _polynomial(pk, 1)
    obs.include_bias = True  # features [1, x]
    km = pk.Koopman(observables=obs, regressor=pk.regression.EDMDc(), quiet=True).fit(x, y=xn, u=u)
    A_pk, B_pk = np.asarray(km.A), np.asarray(km.B)  # lifted: row 0 is the constant's
    np.testing.assert_allclose(A_pk[1:, 1:], d.A, atol=1e-7)
    np.testing.assert_allclose(A_pk[1:, 0], d.c, atol=1e-7)
    np.testing.assert_allclose(B_pk[1:], d.B, atol=1e-7)


def test_edmdc_observables_are_ridge_regularised_on_validation_episodes(affine_ckpts):
    m = kt.load(affine_ckpts["stable"])
    traj = kt.collect(m, episodes=5, seed=6, deterministic=False, progress=False)
    fitted = kt.fit_predictors(["edmdc_rbf", "edmdc_poly2"], m, traj, range(4))
    for name, p in fitted.items():
        d = p.describe()
        assert d["validation_cte"] and d["relative_ridge"] in [float(k) for k in d["validation_cte"]]
        assert min(d["validation_cte"].values()) == d["validation_cte"][str(d["relative_ridge"])]
        assert d["rank"] <= d["n_regressors"] and d["condition_number"] > 1
    assert fitted["edmdc_rbf"].describe()["n_centers"] == 20 and fitted["edmdc_rbf"].kernel_width > 0
    # the affine dynamics lie in both dictionaries (they contain x): held-out one-step error ~0
    rep, _ = kt.evaluate_predictions(m, traj, h_max=20, predictors=("edmdc_rbf", "edmdc_poly2", "persistence"),
                                     fitted=fitted)
    for name in fitted:
        assert rep.step_error[name][0] < 1e-3 * rep.step_error["persistence"][0]
        assert np.isfinite(rep.cte[name]).all() and rep.cte[name][-1] < 1e-2 * rep.cte["persistence"][-1]


def test_pykoopman_warnings_are_collected_not_hidden(affine_ckpts):
    import warnings

    from koopman_tools.predictors import EDMDcPoly2

    class Noisy(EDMDcPoly2):
        def make_observables(self, pk, x):
            obs = super().make_observables(pk, x)
            fit = obs.fit

            def noisy_fit(x, y=None):
                warnings.warn("ill-conditioned matrix (test)", RuntimeWarning)
                return fit(x, y)
            obs.fit = noisy_fit
            return obs

    m = kt.load(affine_ckpts["stable"])
    traj = kt.collect(m, episodes=3, seed=0, deterministic=False, progress=False)
    p = Noisy().fit(traj, range(3))
    assert any("RuntimeWarning: ill-conditioned matrix (test)" in n for n in p.describe()["notes"])


def test_default_predictors_never_import_pykoopman(affine_ckpts):
    import subprocess
    import sys

    code = ("import sys, koopman_tools as kt\n"
            f"m = kt.load({affine_ckpts['stable']!r})\n"
            "t = kt.collect(m, episodes=2, progress=False)\n"
            "r, f = kt.evaluate_predictions(m, t, h_max=3)\n"
            "assert set(f) == {'learned', 'persistence', 'dmdc'}, f\n"
            "assert 'pykoopman' not in sys.modules\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]


def test_mode_evidence_by_hand():
    """z' = diag(0.9, 0.5, 0) z on random samples; the model M = diag(0.8, 0.5, 1.3): mode 1's
    residual is |0.9 - 0.8| = 0.1, mode 2's is 0, mode 3 (|lambda| 1.3) is never excited."""
    rng = np.random.default_rng(0)
    z = np.c_[rng.normal(0, 2.0, 500), rng.normal(0, 1.0, 500), np.zeros(500)]
    zn = z * [0.9, 0.5, 0.0]
    ev = kt.mode_evidence(np.diag([0.8, 0.5, 1.3]), z, zn, dt=0.1)
    np.testing.assert_allclose(ev.eigenvalues, [0.8, 0.5, 1.3])  # ranked by excitation, not |lambda|
    np.testing.assert_allclose(ev.residual[:2], [0.1, 0.0], atol=1e-12)
    v1, v2 = np.var(z[:, 0]), np.var(z[:, 1])
    np.testing.assert_allclose(ev.excitation, [v1 / (v1 + v2), v2 / (v1 + v2), 0.0])
    assert ev.supported.tolist() == [True, True, False] and ev.reason(2) == "not excited"
    assert ev.unstable.tolist() == [False, False, True] and not ev.unstable_supported.any()
    by_mag = kt.mode_evidence(np.diag([0.8, 0.5, 1.3]), z, zn, order="magnitude")
    np.testing.assert_allclose(by_mag.eigenvalues, [1.3, 0.8, 0.5])
    # a known forcing enters the residual: z' = M z + f is exact again
    f = rng.normal(size=z.shape)
    exact = kt.mode_evidence(np.diag([0.9, 0.5, 0.2]), z, zn + f, forcing=f)
    assert exact.residual[:2].max() < 1e-12
    with pytest.raises(ValueError, match="forcing must be"):
        kt.mode_evidence(np.eye(3), z, zn, forcing=f[:, :2])


def _inspect(path, tmp_path, name, **kw):
    import io

    from rich.console import Console

    res = kt.inspect(path, str(tmp_path / name), episodes=6, h_max=5, deterministic=False, progress=False,
                     console=Console(file=io.StringIO()), **kw)
    return res, json.load(open(res.files["summary"])), open(res.files["html"]).read()


def test_the_systems_instability_on_a_truly_unstable_system(affine_ckpts, tmp_path):
    """env and K = A_UNSTABLE (radius ~1.025), normalisation mean != 0: K's unstable pair has
    residual ~0 on held-out data, the affine DMDc finds the same pair, so it is the system's."""
    m = kt.load(affine_ckpts["unstable"])
    traj = kt.collect(m, episodes=6, seed=0, deterministic=False, progress=False)
    modes = kt.latent_modes(m, traj, [4, 5])
    assert modes.n_unstable == 2 and modes.n_unstable_supported == 2
    assert modes.residual.max() < 1e-4
    np.testing.assert_allclose(np.sort_complex(modes.eigenvalues), np.sort_complex(np.linalg.eigvals(A_UNSTABLE)), atol=1e-6)
    res, s, html = _inspect(affine_ckpts["unstable"], tmp_path, "unstable")
    assert s["modes"]["n_unstable_supported"] == 2 and s["baseline_spectra"]["dmdc"]["spectral_radius"] > 1.02
    stab = [v for v in s["verdicts"] if v["topic"] == "stability"]
    assert any("2 of K's 2 unstable modes are the system's instability" in v["text"] for v in stab), stab
    assert not any("the model's instability" in v["text"] for v in stab)
    assert all(v["cites"] for v in s["verdicts"])  # every interpretive sentence names its evidence
    assert "the system&#x27;s instability" in html or "the system's instability" in html


def test_a_spurious_unstable_mode_is_the_models(affine_ckpts, tmp_path):
    """Stable env A, K = A_UNSTABLE: K's pair is the right eigenfunction with the wrong
    eigenvalue (residual |1.02 - 0.98| = 0.04 by hand), its disc reaches inside the unit circle
    (|lambda| - rho = 0.985 < 1) and the affine DMDc finds a stable system: the model's."""
    m = kt.load(affine_ckpts["spurious"])
    traj = kt.collect(m, episodes=6, seed=0, deterministic=False, progress=False)
    modes = kt.latent_modes(m, traj, [4, 5])
    pair = modes.unstable
    assert pair.sum() == 2
    np.testing.assert_allclose(modes.residual[pair], 0.04, atol=2e-3)
    assert not modes.unstable_supported.any()
    res, s, html = _inspect(affine_ckpts["spurious"], tmp_path, "spurious")
    assert s["baseline_spectra"]["dmdc"]["spectral_radius"] < 1
    stab = " ".join(v["text"] for v in s["verdicts"] if v["topic"] == "stability")
    assert "2 of K's 2 unstable modes are the model's instability, not the system's" in stab, stab
    assert "system's instability under" not in stab
    assert "NOT SUPPORTED" not in html or "instability not supported" in html
    assert "instability not supported" in html


def test_report_escapes_hostile_checkpoint_values(linear_ckpts, tmp_path):
    hostile = "<script>alert(1)</script>$\\frac{"  # HTML, and mathtext for the plot titles
    ck = ckpt_mod.load(linear_ckpts["identity"])
    ck["created"] = hostile  # free text: it reaches the report
    ck["versions"]["kippo"] = hostile
    ck["env"]["kwargs"] = {"max_episode_steps": 30}
    path = str(tmp_path / "hostile.pt")
    ckpt_mod.save(ck, path)
    res, s, html = _inspect(path, tmp_path, "hostile")
    assert s["checkpoint"]["created"] == hostile  # the value is kept (summary.json is data) ...
    assert "<script" not in html and "&lt;script&gt;alert(1)&lt;/script&gt;" in html  # ... and escaped in HTML
    assert os.path.getsize(res.files["errors_png"]) > 1000
    # typed fields cannot carry text at all: the one validator refuses them before any analysis
    for edit in (lambda c: c.__setitem__("global_step", hostile), lambda c: c["config"].__setitem__("seed", hostile)):
        bad = ckpt_mod.load(linear_ckpts["identity"])
        edit(bad)
        ckpt_mod.save(bad, path)
        with pytest.raises(CheckpointError, match="not a complete kippo checkpoint"):
            kt.load(path)


def test_plots_give_every_model_its_own_style_and_label_their_axes(affine_ckpts, tmp_path):
    from koopman_tools.prediction import STYLES, style

    styles = [tuple(map(str, (style(n)["color"], style(n)["ls"], style(n)["marker"]))) for n in kt.PREDICTORS]
    for k in range(3):  # colour, line style and marker each distinct per model
        assert len({st[k] for st in styles}) == len(styles), styles
    assert set(STYLES) >= set(kt.PREDICTORS)
    res, s, html = _inspect(affine_ckpts["stable"], tmp_path, "plots")
    assert all(os.path.getsize(res.files[k]) > 1000 for k in ("errors_png", "spectrum_png", "control_png"))
    from koopman_tools.figures import control_figure
    from koopman_tools.prediction import errors_figure

    m = kt.load(affine_ckpts["stable"])
    traj = kt.collect(m, episodes=3, seed=0, deterministic=False, progress=False)
    rep, fitted = kt.evaluate_predictions(m, traj, h_max=5, predictors=list(kt.PREDICTORS))
    fig = errors_figure(rep)
    for ax in fig.axes:
        assert "normalised" in ax.get_ylabel() and ax.get_xlabel()
        drawn = [(str(ln.get_color()), str(ln.get_linestyle()), ln.get_marker()) for ln in ax.get_lines()]
        assert len(drawn) == len(kt.PREDICTORS) and len(set(drawn)) == len(drawn)
    ctrl = kt.run_controller(m, episodes=1, seed=0, controller=kt.BaselineLQRController(m, fitted["dmdc"]))
    cf = control_figure({"LQR on dmdc": ctrl}, m.normalize)
    panels = [ax for ax in cf.axes if ax.get_visible()]
    assert len(panels) == m.obs_dim and all("normalised" in ax.get_ylabel() for ax in panels)
    first = cf.axes[0].get_lines()[0].get_ydata()  # x_n[0] - x*_n[0] of the first episode, by hand
    x0 = ctrl.controller_states[0][:, 0]
    np.testing.assert_allclose(first, (x0 - MU[0]) / SIGMA[0] - (0 - MU[0]) / SIGMA[0], atol=1e-5)


def test_affine_ridge_regression_by_hand():
    """z' = 2 z + 3 u + 1: least squares recovers it; ridge lam on the centred regressors shrinks
    the slope to sum(z~ z~') / (sum(z~^2) + lam) (one regressor, by hand) and the intercept
    follows from the means, unpenalised."""
    z = np.array([[0.0], [1.0], [2.0], [4.0]])
    u = np.array([[1.0], [0.0], [2.0], [1.0]])
    zn = 2 * z + 3 * u + 1
    f = kt.fit_affine(z, u, zn)
    np.testing.assert_allclose([f.A[0, 0], f.B[0, 0], f.c[0]], [2, 3, 1], atol=1e-12)
    assert f.rank == 2 and f.n_regressors == 2 and f.n_samples == 4
    zt, ynt = z[:, 0] - z.mean(), (2 * z[:, 0] + 1) - (2 * z[:, 0] + 1).mean()
    g = kt.fit_affine(z, np.zeros((4, 0)), 2 * z + 1, ridge=3.5)
    slope = (zt @ ynt) / (zt @ zt + 3.5)
    np.testing.assert_allclose(g.A[0, 0], slope, rtol=1e-12)
    np.testing.assert_allclose(g.c[0], (2 * z + 1).mean() - slope * z.mean(), rtol=1e-12)
    rel = kt.fit_affine(z, np.zeros((4, 0)), 2 * z + 1, ridge=0.5, relative=True)  # 0.5 x mean s^2 = 0.5 sum z~^2
    np.testing.assert_allclose(rel.A[0, 0], (zt @ ynt) / (1.5 * (zt @ zt)), rtol=1e-12)
    dup = kt.fit_affine(np.c_[z, z], u, np.c_[zn, zn])  # two identical regressors: rank-deficient, said so
    assert dup.rank == 2 and dup.n_regressors == 3 and not np.isfinite(dup.condition_number) and dup.notes
    with pytest.raises(ValueError, match="NaN or inf"):
        kt.fit_affine(np.array([[np.nan], [1.0]]), np.zeros((2, 1)), np.zeros((2, 1)))


def test_a_stable_K_that_misses_the_systems_instability_is_said_so(linear_ckpts, affine_ckpts, tmp_path):
    """env A_UNSTABLE but K = the stable default A: DMDc's unstable pair is supported by the data
    and K has no unstable mode to match it."""
    ck = ckpt_mod.load(affine_ckpts["unstable"])
    ck["model"]["koopman"]["K"] = torch.tensor(A, dtype=torch.float32)
    path = str(tmp_path / "misses.pt")
    ckpt_mod.save(ck, path)
    res, s, html = _inspect(path, tmp_path, "misses")
    texts = [v["text"] for v in s["verdicts"] if v["topic"] == "stability"]
    assert any(t.startswith("The affine DMDc has 2 unstable modes whose instability the held-out data support")
               for t in texts), texts
    assert any(t.startswith("K is stable") for t in texts)
    assert s["dmdc_modes"]["n_unstable_supported"] == 2


def test_inspect_rejects_unknown_baselines_clearly(linear_ckpts, tmp_path, capsys):
    import kippo.cli

    assert kippo.cli.main(["inspect", linear_ckpts["identity"], "--out", str(tmp_path / "o"),
                           "--baselines", "dmdc", "edmdc_cubic"]) == 2
    err = capsys.readouterr().err
    assert "--baselines edmdc_cubic: unknown" in err and "edmdc_rbf" in err
    with pytest.raises(ValueError, match="unknown predictor"):
        kt.make_predictor("edmdc_cubic")
    with pytest.raises(ValueError, match="fit it before predicting"):
        kt.make_predictor("dmdc").predict(np.zeros((1, 3)), np.zeros((1, 2, 1)))


def test_ridge_validation_never_prefers_a_diverging_fit():
    """choose_ridge on data where the unregularised fit explodes on a validation rollout: its
    score is inf (EDMDc's validation CTE is inf for any diverging window), and a finite penalty
    is chosen instead of it."""
    from koopman_tools.regression import choose_ridge

    rng = np.random.default_rng(1)
    z = rng.normal(size=(40, 2))
    z[:, 1] = z[:, 0] + 1e-9 * rng.normal(size=40)  # two nearly identical regressors
    zn = 0.5 * z
    zn[:, 1] += 1e-7 * rng.normal(size=40)  # noise the collinear pair amplifies

    def score(f):
        x = np.array([[1.0, -1.0]])  # off the training manifold: an ill-posed A blows up
        for _ in range(50):
            x = f.step(x, np.zeros((1, 0)))
        return float(np.abs(x).sum()) if np.isfinite(x).all() and np.abs(x).max() < 1e6 else np.inf

    rel, scores = choose_ridge(z, np.zeros((40, 0)), zn, score)
    assert not np.isfinite(scores[0.0]) and rel > 0 and np.isfinite(scores[rel])


def test_ranking_ties_models_at_the_float32_floor_by_hand():
    from koopman_tools.prediction import FLOOR_TIE, PredictionReport

    floor = np.full(5, 1e-8)
    errs = {"poly": 0.5 * floor, "rbf": 2 * floor, "dmdc": 10 * floor, "persistence": np.full(5, 1e-3),
            "diverged": np.array([1e-3, 1.0, np.inf, np.nan, np.nan])}
    rep = PredictionReport(horizons=np.arange(1, 6), step_error=errs, cte={k: np.zeros(5) for k in errs},
                           latent_step_error=None, latent_cte=None, n_windows=np.full(5, 10), floor=floor,
                           train_episodes=[0], test_episodes=[1])
    assert FLOOR_TIE < 10
    # poly's 0.5 x floor is no better than rbf's 2 x floor: both round-off, one tied group
    assert rep.ranking() == [["poly", "rbf"], ["dmdc"], ["persistence"], ["diverged"]]
    np.testing.assert_allclose(rep.ranked_cte("poly"), rep.floor_cte)  # clipped at the floor
    assert rep.at_floor("rbf") and not rep.at_floor("dmdc")


# ---- the predictor protocol ----------------------------------------------------------------------

def test_every_registered_predictor_answers_the_protocol(affine_ckpts):
    """Learned model and baselines alike: what a caller needs is declared or answered by every
    predictor (is_learned, has_latents, predict_with_latents, encode, start, eigenvalues), with
    the numbers of the model behind it, so no caller branches on a name or on hasattr."""
    from koopman_tools.predictors import AffineLinear

    m = kt.load(affine_ckpts["stable"])
    traj = kt.collect(m, episodes=3, seed=1, deterministic=False, progress=False)
    x0, acts = traj.obs[:4].astype(np.float64), np.stack([traj.actions[i:i + 5] for i in range(4)])
    assert kt.LEARNED_PREDICTORS == (kt.LEARNED,) and kt.learned_predictors(m) == (kt.LEARNED,)
    assert set(kt.BASELINES) == set(kt.PREDICTORS) - {kt.LEARNED}
    assert kt.make_predictor("dmdc").eigenvalues is None  # answered before the fit too
    for name, cls in kt.PREDICTORS.items():
        p = kt.make_predictor(name, m).fit(traj, [0, 1])
        assert isinstance(p, kt.Predictor) and p.is_learned == (name == kt.LEARNED) == p.has_latents, name
        y_hat, x_hat = p.predict_with_latents(x0, acts)
        assert x_hat.shape == (4, 5, 3) and np.array_equal(x_hat, p.predict(x0, acts)), name
        ev = p.eigenvalues
        if p.has_latents:  # the checkpoint's own model: y_k = K y_{k-1} + B phi_u(u), x_hat = phi_x^-1(y)
            y_ref, x_ref = m.predict(x0, acts)
            assert np.array_equal(y_hat, y_ref) and np.array_equal(x_hat, x_ref)
            np.testing.assert_array_equal(p.encode(x0), m.encode(x0))
            np.testing.assert_array_equal(p.start(x0), m.decode(m.encode(x0)))
            np.testing.assert_allclose(np.sort_complex(ev), np.sort_complex(np.linalg.eigvals(m.K)))
        else:
            assert y_hat is None and p.encode(x0) is None and np.array_equal(p.start(x0), x0), name
            if isinstance(p, AffineLinear):
                np.testing.assert_allclose(np.sort_complex(ev), np.sort_complex(np.linalg.eigvals(p.A)))
            else:
                assert name == "persistence" and ev is None


def test_prediction_report_through_the_protocol_equals_the_numbers_by_hand(affine_ckpts):
    """evaluate_predictions scores every predictor through the protocol: e(k) equal, to the last
    bit, to the rollouts written out here (the learned model's own predict and encode, x_0 held,
    and the affine recursion z' = A z + B u + c); the learned/baseline grouping comes from the
    predictors' declared is_learned."""
    from kippo.algo.metrics import step_errors
    from koopman_tools.verdicts import prediction_verdicts

    m = kt.load(affine_ckpts["stable"])
    traj = kt.collect(m, episodes=4, seed=2, deterministic=False, progress=False)
    rep, fitted = kt.evaluate_predictions(m, traj, h_max=6, predictors=("learned", "persistence", "dmdc"))
    w = rep.windows
    x0, target = w.states[:, 0], w.states[:, 1:]
    y_hat, x_learned = m.predict(x0, w.actions)
    N, H1, d = w.states.shape
    y_true = m.encode(target.reshape(N * (H1 - 1), d)).reshape(N, H1 - 1, -1)
    d_ = fitted["dmdc"]
    z, x_dmdc = np.asarray(x0, np.float64), []
    for k in range(w.actions.shape[1]):
        z = z @ d_.A.T + np.asarray(w.actions[:, k], np.float64) @ d_.B.T + d_.c
        x_dmdc.append(z)
    by_hand = {"learned": x_learned, "persistence": np.repeat(x0[:, None], H1 - 1, axis=1), "dmdc": np.stack(x_dmdc, 1)}
    np.testing.assert_array_equal(rep.step_error["learned"], step_errors(x_learned, target, w.mask))
    np.testing.assert_array_equal(rep.step_error["persistence"], step_errors(by_hand["persistence"], target, w.mask))
    np.testing.assert_allclose(rep.step_error["dmdc"], step_errors(by_hand["dmdc"], target, w.mask), rtol=1e-9)
    np.testing.assert_array_equal(rep.latent_step_error, step_errors(y_hat, y_true, w.mask))
    assert rep.learned == ("learned",) and rep.baselines == ["persistence", "dmdc"] and rep.latent_name == "learned"
    assert "learned (latent space)" in rep.table()
    verdict = prediction_verdicts(rep)[-1].text  # the exact learned model and DMDc: both at float32 resolution
    assert verdict == "The learned model ties with dmdc at H = 6 (all at float32 resolution).", verdict
    # baselines alone: nothing is grouped as learned, and no sentence compares a learned model
    only, _ = kt.evaluate_predictions(m, traj, h_max=6, predictors=("persistence", "dmdc"), fitted=fitted)
    assert only.learned == () and only.latent_step_error is None and only.baselines == ["persistence", "dmdc"]
    np.testing.assert_array_equal(only.step_error["dmdc"], rep.step_error["dmdc"])
    assert not any("learned model" in v.text for v in prediction_verdicts(only))


def test_inspect_groups_spectra_by_the_protocol(affine_ckpts, tmp_path):
    """summary.json's baseline spectra: every fitted predictor that is not the learned model and
    has eigenvalues (DMDc: those of its A; persistence has none), the same numbers as the fit."""
    res, s, html = _inspect(affine_ckpts["stable"], tmp_path, "spectra")
    assert set(s["baseline_spectra"]) == {"dmdc"}
    m = kt.load(affine_ckpts["stable"])
    traj = kt.Trajectories.load(res.files["trajectories"])
    d = kt.make_predictor("dmdc").fit(traj, s["prediction"]["train_episodes"])
    ev = np.array([complex(*z) for z in s["baseline_spectra"]["dmdc"]["eigenvalues"]])
    np.testing.assert_allclose(np.sort_complex(ev), np.sort_complex(d.eigenvalues), atol=1e-12)
    assert s["baseline_spectra"]["dmdc"]["spectral_radius"] == pytest.approx(float(np.abs(d.eigenvalues).max()))
    assert "learned" not in s["headline"]["best_baseline"]  # ranked among the baselines only
    assert m.has_latent_model and "learned (latent space)" in s["prediction"]["table"]


def test_the_audits_rollouts_are_kippo_evals_episodes():
    """One policy from a checkpoint to an action (kippo.agent.policy.FrozenPolicy): the audit's
    side-by-side episodes (koopman_tools.collect, episode i in trial slice i) take the actions
    kippo eval takes one episode at a time, so their returns are eval's (summed in another order:
    1e-12), and the numpy backend (load_policy) agrees with the torch one to float32 rounding."""
    from kippo.agent.evaluate import EVAL_SEED, evaluate
    from kippo.agent.policy import load_policy
    m = kt.load("zoo:Hopper-v4/ppo")
    traj = kt.collect(m, episodes=3, seed=EVAL_SEED, progress=False)
    np.testing.assert_allclose(traj.episode_returns, evaluate("zoo:Hopper-v4/ppo", 3, EVAL_SEED), rtol=1e-12)
    obs = traj.obs_raw[:200]
    torch_actions = m.policy(episodes=len(obs)).act(obs)
    np.testing.assert_allclose(load_policy("zoo:Hopper-v4/ppo").act(obs), torch_actions, atol=1e-5)
    np.testing.assert_array_equal(m.policy().act(obs[:1]), torch_actions[:1])  # a row's slice is a lone row


def test_the_outcome_verdict_says_what_the_seeds_show_and_no_more():
    from koopman_tools.verdicts import outcome_verdict
    none = outcome_verdict("Hopper-v4", {"Hopper-v4": {"rho": 0.46, "rho_ci": [-0.14, 0.85], "seeds": 12}})
    assert "can be told" in none.text and "interval covers 0" in none.text and "not a measure of the policy" in none.text
    neg = outcome_verdict("X-v0", {"X-v0": {"rho": -0.7, "rho_ci": [-0.9, -0.3], "seeds": 12}}).text
    assert "a lower final CTE went with a higher return" in neg
    pos = outcome_verdict("X-v0", {"X-v0": {"rho": 0.7, "rho_ci": [0.3, 0.9], "seeds": 12}}).text
    assert "a higher final CTE went with a higher return" in pos
    few = outcome_verdict("X-v0", {"X-v0": {"rho": 1.0, "rho_ci": [1.0, 1.0], "seeds": 4}}).text
    assert "too few to tell" in few  # 4 seeds: no link claimed however the bootstrap falls
    assert "no link between" in outcome_verdict("kippo/LinearSystem-v0", {}).text
    # the shipped numbers: every environment of docs/results with its seeds
    shipped = outcome_verdict("Walker2d-v4")
    assert shipped.numbers["seeds"] == 12 and "interval covers 0" in shipped.text
