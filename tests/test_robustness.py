"""koopman_tools.robustness on the shipped zoo agents (real envs, real weights), in checks a person
can redo by hand: sigma 0 is `kippo eval` bit for bit, the noise is reproducible and reaches the
policy with the size the docstring says, the CTE column exists only where there is a latent
model, bad input is refused before any work, and `kippo inspect --robustness` writes the numbers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import koopman_tools as kt
import kippo.cli
from kippo import checkpoint as ckpt_mod
from kippo.errors import ConfigError
from kippo.agent.evaluate import EVAL_SEED, evaluate
from kippo.zoo import resolve
from koopman_tools import robustness as rb
from koopman_tools.report_templates import fmt

LANDER = "zoo:LunarLanderContinuous-v3/kippo"
LANDER_PPO = "zoo:LunarLanderContinuous-v3/ppo"


def _without_wall(a: dict) -> dict:
    return {k: v for k, v in a.items() if k != "wall_s"}


@pytest.fixture(scope="module")
def capped(tmp_path_factory):
    """Copies of the lander pair with 60-step episodes (gym.make's cap): inspect end to end in seconds."""
    root = tmp_path_factory.mktemp("capped")
    out = {}
    for name in (LANDER, LANDER_PPO):
        ck = ckpt_mod.load(resolve(name))
        ck["env"]["kwargs"] = {"max_episode_steps": 60}
        out[name] = str(root / f"{ck['algo']}.pt")
        ckpt_mod.save(ck, out[name])
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["zoo:Hopper-v4/kippo", LANDER_PPO])
def test_sigma_zero_is_kippo_eval_bit_for_bit(name):
    """Hopper is chaotic (a 1e-7 change of one action moves a return by tens): only the same
    arithmetic as kippo.agent.evaluate gives the same numbers."""
    a = rb.audit(name, sigmas=(0.0,), episodes=2, seed=12345)
    want = evaluate(name, episodes=2, seed=12345)
    assert a["obs"][0]["returns"] == want.tolist() and a["action"][0]["returns"] == want.tolist()
    assert a["obs"][0]["mean"] == pytest.approx(want.mean()) and a["obs"][0]["retained"] == 1.0


@pytest.mark.slow
def test_the_audit_is_reproducible_and_its_seed_matters():
    kw = dict(sigmas=(0.0, 0.3), episodes=2, h_max=5, max_steps=40)
    a, b = rb.audit(LANDER, seed=3, **kw), rb.audit(LANDER, seed=3, **kw)
    assert _without_wall(a) == _without_wall(b)
    c = rb.audit(LANDER, seed=4, **kw)
    assert c["obs"][1]["returns"] != a["obs"][1]["returns"]
    assert a["sigmas"] == [0.0, 0.3] and len(a["obs"]) == len(a["action"]) == 2


def test_action_noise_is_sigma_times_the_half_width_times_the_episodes_stream():
    """InvertedPendulum's box is [-3, 3]: h = 3. Step 0 of an episode sees the same observation
    with and without noise, so the difference of the policy's outputs is the noise itself."""
    model = kt.load("zoo:InvertedPendulum-v4/kippo")
    assert rb.action_half_width(model).tolist() == [3.0]
    clean = rb.noisy_rollout(model, "action", 0.0, episodes=2, seed=7, max_steps=5)
    noisy = rb.noisy_rollout(model, "action", 0.1, episodes=2, seed=7, max_steps=5)
    for i in range(2):
        z = rb.noise_rng(7, "action", i).standard_normal(1)
        np.testing.assert_allclose(noisy[i]["policy_actions"][0] - clean[i]["policy_actions"][0], 0.1 * 3 * z,
                                   rtol=1e-5, atol=1e-6)
        assert np.array_equal(noisy[i]["obs_raw"][0], clean[i]["obs_raw"][0])


def test_observation_noise_reaches_the_networks():
    """Step 0's action under observation noise is the S = 1 networks on x_n + sigma z by hand."""
    model = kt.load(LANDER)
    sigma, seed = 0.5, 11
    clean = rb.noisy_rollout(model, "obs", 0.0, episodes=1, seed=seed, max_steps=3)
    noisy = rb.noisy_rollout(model, "obs", sigma, episodes=1, seed=seed, max_steps=3)
    x = model.normalize(noisy[0]["obs_raw"][0])
    x = np.clip(x + sigma * rb.noise_rng(seed, "obs", 0).standard_normal(x.shape), -10, 10).astype(np.float32)
    ac, km = ckpt_mod.build_models(model.ckpt)
    with torch.no_grad():
        want = ac.dist_params(km.encode(torch.from_numpy(x).view(1, 1, -1)))[0].view(-1).numpy()
    assert np.array_equal(noisy[0]["policy_actions"][0], want)
    assert not np.array_equal(noisy[0]["policy_actions"][0], clean[0]["policy_actions"][0])


def test_perturbed_observations_stay_in_the_clip_range():
    x = np.array([9.9, -9.9, 0.0], dtype=np.float32)
    y = rb.perturb_observation(x, 1.0, np.array([5.0, -5.0, 0.5]))
    assert y.dtype == np.float32 and y.tolist() == [10.0, -10.0, 0.5]
    assert rb.perturb_observation(x, 0.0, np.ones(3)) is x


@pytest.mark.slow
def test_cte_is_none_for_ppo_and_grows_with_encoder_noise_for_kippo():
    kw = dict(sigmas=(0.0, 1.0), episodes=2, seed=0, h_max=5, max_steps=60)
    ppo, kip = rb.audit(LANDER_PPO, **kw), rb.audit(LANDER, **kw)
    assert all(r["cte"] is None and r["cte_per_episode"] is None for r in ppo["obs"] + ppo["action"])
    c0, c1 = (r["cte"] for r in kip["obs"])
    assert math.isfinite(c0) and c1 > 2 * c0  # sigma 1 is the training-time std of every input
    assert len(kip["obs"][0]["cte_per_episode"]) == 2 and all(r["cte"] is None for r in kip["action"])


def test_compare_pairs_episodes_and_names_a_winner_only_outside_the_interval():
    a = {"label": "A", "env_id": "E", "sigmas": [0.0, 0.1], "episodes": 4, "seed": 0,
         "obs": [{"sigma": 0.0, "returns": [10.0, 10.0, 10.0, 10.0], "retained": 1.0},
                 {"sigma": 0.1, "returns": [9.0, 9.0, 9.0, 9.0], "retained": 0.9}]}
    a["action"] = a["obs"]
    b = {**a, "label": "B", "obs": [{"sigma": 0.0, "returns": [10.0, 10.0, 10.0, 10.0], "retained": 1.0},
                                    {"sigma": 0.1, "returns": [5.0, 6.0, 5.0, 6.0], "retained": 0.55}]}
    b["action"] = b["obs"]
    c = rb.compare(a, b)
    row = c["obs"][1]
    assert row["difference"] == pytest.approx(0.35) and row["ci"][0] > 0 and row["verdict"] == "A"
    assert "A degrades more gracefully than B" in rb.verdict_text(c, "obs", 0.1)
    assert rb.compare(a, a)["obs"][1]["verdict"] is None
    with pytest.raises(ValueError, match="do not pair"):
        rb.compare(a, {**b, "seed": 1})


def test_bad_sigmas_and_mismatched_against_are_refused_before_any_work(tmp_path, capsys, capped):
    assert rb.check_sigmas([0.3, 0.1, 0.1]) == (0.0, 0.1, 0.3)
    for bad in ([-0.1], [float("nan")], [float("inf")]):
        with pytest.raises(ConfigError, match="--noise-sigmas"):
            rb.check_sigmas(bad)
    out = tmp_path / "out"
    rc = kippo.cli.main(["inspect", LANDER, "--robustness", "--noise-sigmas", "0.1", "-0.1", "--out", str(out)])
    assert rc == 2 and "--noise-sigmas -0.1" in capsys.readouterr().err and not out.exists()
    rc = kippo.cli.main(["inspect", "zoo:Hopper-v4/kippo", "--against", "zoo:Walker2d-v4/ppo", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "--against" in err and "Walker2d-v4" in err and "Hopper-v4" in err and not out.exists()
    with pytest.raises(ConfigError, match="kwargs"):  # same env id, another episode cap: another task
        kt.inspect(capped[LANDER], str(out), against=LANDER_PPO, progress=False)
    assert not out.exists()


@pytest.mark.slow
def test_inspect_robustness_writes_the_table_the_plot_and_the_numbers(capped, tmp_path):
    out = tmp_path / "inspect"
    rc = kippo.cli.main(["inspect", capped[LANDER], "--against", capped[LANDER_PPO], "--episodes", "3", "--h-max", "5",
                         "--noise-sigmas", "0", "0.3", "--out", str(out), "--no-progress"])
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    r = s["robustness"]
    assert [a["label"] for a in r["agents"]] == ["kippo", "ppo"] and r["sigmas"] == [0.0, 0.3]
    kip, ppo = r["agents"]
    assert kip["obs"][0]["returns"] == evaluate(capped[LANDER], episodes=3, seed=EVAL_SEED).tolist()
    assert kip["obs"][1]["cte"] > 0 and ppo["obs"][1]["cte"] is None
    assert r["comparison"]["obs"][1]["sigma"] == 0.3 and len(r["comparison"]["action"]) == 2
    assert (out / "robustness.png").stat().st_size > 1000 and s["files"]["robustness_png"] == "robustness.png"
    html = (out / "report.html").read_text()
    assert "id=robustness" in html and "kippo · obs · σ 0.3" in html and "ppo · action · σ 0.3" in html
    assert fmt(kip["obs"][1]["mean"]) in html
    assert fmt(ppo["action"][1]["mean"]) in html
    assert "robustness" in s["timings_s"]
