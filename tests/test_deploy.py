"""A trained agent outside kippo: the ONNX policy (kippo export --onnx), kippo.load_policy and
kippo.train. Real zoo agents, real envs, real onnxruntime."""

import json
import os
import re
import subprocess
import sys

import gymnasium as gym
import numpy as np
import onnx
import onnxruntime as ort
import pytest

import kippo
from kippo import checkpoint as ckpt_mod
from benchmarks import policy as bench_policy
from kippo.cli import main as cli_main
from kippo.errors import CheckpointError, ConfigError
from kippo.agent.evaluate import evaluate
from kippo.agent.onnx_export import METADATA_KEYS, export_onnx
from kippo.agent.policy import FrozenPolicy

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# a KIPPO and a PPO agent, MuJoCo and Box2D
AGENTS = ["zoo:Hopper-v4/kippo", "zoo:Hopper-v4/ppo", "zoo:LunarLanderContinuous-v3/kippo",
          "zoo:LunarLanderContinuous-v3/ppo"]


def _session(path: str) -> ort.InferenceSession:
    return ort.InferenceSession(path, providers=["CPUExecutionProvider"])


_rollout_observations = bench_policy.rollout_observations  # the benchmark's: the agent's own rollout


@pytest.mark.parametrize("name", AGENTS)
def test_onnx_actions_equal_kippos_policy_on_a_real_rollout(name, tmp_path):
    path = str(tmp_path / "policy.onnx")
    export_onnx(name, path)
    obs = _rollout_observations(name)  # [1000, d], float64 for MuJoCo
    onnx_actions = _session(path).run(["action"], {"obs": obs.astype(np.float32)})[0]
    # kippo eval's policy (torch), one observation at a time, clipped as the env's ClipAction clips
    torch_policy = FrozenPolicy(ckpt_mod.load(name), "torch")
    eval_actions = np.stack([torch_policy.clip(torch_policy(o)) for o in obs])
    numpy_actions = kippo.load_policy(name).predict(obs)[0]  # the batch at once
    assert onnx_actions.shape == eval_actions.shape == (1000, ckpt_mod.load(name)["env"]["act_dim"])
    assert np.abs(onnx_actions - eval_actions).max() <= 1e-5
    assert np.abs(onnx_actions - numpy_actions).max() <= 1e-5
    # the rollout exercises the policy: actions vary, and some reach the box (the clip is in the graph)
    assert onnx_actions.std(0).min() > 1e-3


def test_the_onnx_graph_holds_the_policy_and_nothing_else(tmp_path):
    path = str(tmp_path / "policy.onnx")
    export_onnx("zoo:Hopper-v4/kippo", path)
    m = onnx.load(path)
    assert {n.op_type for n in m.graph.node} == {"Cast", "Sub", "Div", "Clip", "Gemm", "Tanh", "Max", "Min"}
    ckpt = ckpt_mod.load("zoo:Hopper-v4/kippo")
    kept = sum(v.numel() for k, v in ckpt["model"]["koopman"].items() if k.startswith("encoder."))
    kept += sum(v.numel() for k, v in ckpt["model"]["actor_critic"].items() if k.startswith("actor_mean."))
    d, a = ckpt["env"]["obs_dim"], ckpt["env"]["act_dim"]
    # the encoder's and actor's weights, the statistics (mean, scale: 2d), the clips (2), the box (2a)
    assert sum(int(np.prod(t.dims)) for t in m.graph.initializer) == kept + 2 * d + 2 + 2 * a
    names = " ".join(t.name for t in m.graph.initializer)
    assert "decoder" not in names and "critic" not in names and "K" not in names.split()
    meta = {p.key: p.value for p in m.metadata_props}
    assert set(meta) == set(METADATA_KEYS)
    assert meta["env_id"] == "Hopper-v4" and meta["algo"] == "kippo"
    assert json.loads(meta["observation_space"])["shape"] == [d]
    box = json.loads(meta["action_space"])
    assert box["shape"] == [a] and box["low"] == [float(v) for v in ckpt["env"]["action_low"]]
    assert meta["kippo_version"] == ckpt["versions"]["kippo"]
    assert meta["checkpoint_commit"] == ckpt["export"]["commit"] != ""
    # a batch of any size
    sess = _session(path)
    assert sess.run(None, {"obs": np.zeros((5, d), np.float32)})[0].shape == (5, a)


# The same return, to the rounding the arithmetic allows: onnxruntime and torch round the action
# differently (~2e-6), and a long contact-rich episode amplifies that (on Hopper the two
# trajectories separate by 1e-3 after ~50-300 steps). So: the same length, and the return within
# 0.5% (the real difference is ~0.1%; a wrong graph misses by far more: the zoo agents' returns
# under observation noise of 0.1 differ by several percent).
@pytest.mark.parametrize("name,rel", [("zoo:LunarLanderContinuous-v3/kippo", 1e-4), ("zoo:Hopper-v4/kippo", 5e-3),
                                      ("zoo:InvertedPendulum-v4/kippo", 0.0)])
def test_an_onnx_policy_plays_an_episode_with_kippo_evals_return(name, rel, tmp_path):
    path = str(tmp_path / "policy.onnx")
    export_onnx(name, path)
    sess = _session(path)
    env_id = sess.get_modelmeta().custom_metadata_map["env_id"]
    seed = 12345
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    total, steps, done = 0.0, 0, False
    while not done:
        action = sess.run(["action"], {"obs": obs[None].astype(np.float32)})[0][0]
        obs, r, term, trunc, _ = env.step(action)
        total, steps, done = total + float(r), steps + 1, term or trunc
    env.close()
    expected = evaluate(name, episodes=1, seed=seed)[0]  # kippo eval: deterministic, the same seed
    assert abs(total - expected) <= rel * abs(expected), (total, expected)
    assert steps > 100


def _readme_block(marker: str) -> str:
    text = open(os.path.join(ROOT, "docs", "guide", "agents.md")).read()
    m = re.search(rf"<!-- {marker} -->\s*```python\n(.*?)```", text, re.S)
    assert m, f"docs/guide/agents.md has no python block after <!-- {marker} -->"
    return m.group(1)


@pytest.mark.slow
def test_the_readmes_onnx_loop_runs_with_only_onnxruntime_and_gymnasium(tmp_path):
    """The guide's loop (docs/guide/agents.md), as written, in a fresh interpreter; it imports nothing of kippo or torch."""
    assert cli_main(["export", "zoo:LunarLanderContinuous-v3", "--onnx", str(tmp_path / "policy.onnx")]) == 0
    code = _readme_block("onnx-loop")
    imports = set(re.findall(r"^(?:import|from) (\w+)", code, re.M))
    assert imports == {"onnxruntime", "gymnasium"}, imports
    check = code + "\nimport sys\nassert not {'kippo', 'torch'} & set(sys.modules), sorted(sys.modules)\nprint(total)\n"
    out = subprocess.run([sys.executable, "-c", check], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    ret = float(out.stdout.strip().splitlines()[-1])
    assert ret > 100  # the shipped LunarLander agent lands (its index says ~250)


def test_kippo_export_refuses_nothing_to_write_and_a_directory(tmp_path, capsys):
    assert cli_main(["export", "zoo:Hopper-v4"]) == 2
    assert "--onnx FILE.onnx" in capsys.readouterr().err
    assert cli_main(["export", "zoo:Hopper-v4", "--onnx", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    assert not os.listdir(tmp_path)
    assert cli_main(["export", "zoo:Hopper-v4", "--onnx", str(tmp_path / "p.onnx"), "--out",
                     str(tmp_path / "a.pt")]) == 0
    assert ckpt_mod.is_export(ckpt_mod.load(str(tmp_path / "a.pt")))
    assert onnx.load(str(tmp_path / "p.onnx")).graph.output[0].name == "action"


# ---- kippo.load_policy ------------------------------------------------------------------------

def test_load_policy_predicts_one_observation_or_a_batch_with_frozen_statistics():
    policy = kippo.load_policy("zoo:Hopper-v4")
    assert isinstance(policy, FrozenPolicy) and policy.algo == "kippo"
    obs = _rollout_observations("zoo:Hopper-v4", n=50)
    mean_before = policy.obs_mean.copy()
    batch, state = policy.predict(obs)
    assert state is None and batch.shape == (50, 3) and batch.dtype == np.float32
    singles = np.stack([policy.predict(o)[0] for o in obs])
    np.testing.assert_allclose(singles, batch, atol=1e-5)  # one matmul or N: BLAS rounds each its way
    np.testing.assert_array_equal(policy.obs_mean, mean_before)  # predicting never updates the statistics
    np.testing.assert_array_equal(policy.predict(obs)[0], batch)  # deterministic
    # equal to kippo eval's policy (torch), clipped to the box
    torch_policy = FrozenPolicy(ckpt_mod.load("zoo:Hopper-v4"), "torch")
    np.testing.assert_allclose(batch, np.stack([torch_policy.clip(torch_policy(o)) for o in obs]), atol=1e-5)
    assert (np.abs(batch) <= 1.0).all()


def test_load_policy_samples_reproducibly_when_asked():
    obs = _rollout_observations("zoo:Hopper-v4/ppo", n=20)
    a = kippo.load_policy("zoo:Hopper-v4/ppo", seed=3).predict(obs, deterministic=False)[0]
    b = kippo.load_policy("zoo:Hopper-v4/ppo", seed=3).predict(obs, deterministic=False)[0]
    c = kippo.load_policy("zoo:Hopper-v4/ppo", seed=4).predict(obs, deterministic=False)[0]
    mean = kippo.load_policy("zoo:Hopper-v4/ppo").predict(obs)[0]
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3 and np.abs(a - mean).max() > 1e-3


def test_load_policy_refuses_a_wrong_observation_shape():
    policy = kippo.load_policy("zoo:Hopper-v4")
    with pytest.raises(ValueError, match=r"takes \[11\] or \[N, 11\]"):
        policy.predict(np.zeros(12))
    with pytest.raises(CheckpointError, match="zoo"):
        kippo.load_policy("zoo:NoSuchEnv-v0")


def test_importing_kippo_imports_neither_torch_nor_the_trainer():
    code = "import sys, kippo, kippo.errors; assert not {'torch', 'kippo.training'} & set(sys.modules); print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


# ---- kippo.train ------------------------------------------------------------------------------

def test_kippo_train_takes_options_by_name_and_returns_the_runs(tmp_path):
    results = kippo.train(env_id="InvertedPendulum-v4", algo="kippo", total_timesteps=128, num_steps=64,
                          num_minibatches=4, update_epochs=2, progress=False, track_tensorboard=False,
                          hidden_size=32, runs_root=str(tmp_path), seeds=[1, 2])
    assert [r.seed for r in results] == [1, 2]
    for r in results:
        assert r.global_step == 128 and os.path.isfile(r.checkpoint) and r.run_dir.startswith(str(tmp_path))
        assert len(r.history) == 2 and r.cte is not None
    policy = kippo.load_policy(results[1].run_dir)
    assert policy.predict(np.zeros(4))[0].shape == (1,)
    with pytest.raises(ConfigError, match="did you mean 'env_id'"):
        kippo.train(env="Hopper-v4")


@pytest.mark.slow
def test_the_policy_benchmark_measures_every_policy_and_writes_its_section(tmp_path):
    """A benchmark, not a timed test: it runs, and what it writes holds a number per cell."""
    out = tmp_path / "bench.md"
    out.write_text("# b\n")
    body = bench_policy.run(bench_policy.PolicyBenchConfig(agents=["zoo:InvertedPendulum-v4/ppo"], seconds=0.02,
                                                           repeats=1, out=str(out)))
    rows = [r for r in body.splitlines() if r.startswith("| zoo:")]
    assert len(rows) == 2  # batch 1 and 1,000
    assert "<!-- benchmarks.policy: begin -->" in out.read_text()
    for r in rows:
        cells = [c.strip() for c in r.strip("|").split("|")]
        assert float(cells[4].split()[0].replace(",", "")) > 0 and cells[7].endswith("x")


def test_kippo_evals_episode_depends_on_its_seed_only():
    """A reused BipedalWalker env plays its third episode differently from the same seed alone
    (Box2D keeps caches across reset); kippo eval gives each episode a fresh env."""
    together = evaluate("zoo:BipedalWalker-v3/ppo", episodes=3, seed=12345)
    alone = evaluate("zoo:BipedalWalker-v3/ppo", episodes=1, seed=12347)
    assert together[2] == alone[0]


def test_predict_refuses_non_finite_observations_and_names_them():
    """A controller fed NaN actions does something undefined: predict raises, naming the entries
    (and, for a batch, the rows) that are NaN or infinite, and acts on the finite ones otherwise."""
    policy = kippo.load_policy("zoo:Hopper-v4")
    obs = _rollout_observations("zoo:Hopper-v4", n=6)
    with pytest.raises(ValueError, match=r"not finite at entries \[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, \.\.\.\]"):
        policy.predict(np.full(11, np.nan))
    one = obs[0].copy()
    one[4] = np.inf
    with pytest.raises(ValueError, match=r"not finite at entries \[4\]"):
        policy.predict(one)
    batch = obs.copy()
    batch[1, 2] = np.nan
    batch[4, [0, 7]] = -np.inf
    with pytest.raises(ValueError, match=r"2 of 6 observations are not finite .*row 1: entries \[2\]; row 4: "
                                         r"entries \[0, 7\]"):
        policy.predict(batch)
    assert np.isfinite(policy.predict(obs)[0]).all()


def test_the_onnx_graph_on_non_finite_observations_does_what_the_readme_says(tmp_path):
    """The graph cannot raise: the README says what it returns, and this holds it to that."""
    path = str(tmp_path / "policy.onnx")
    export_onnx("zoo:Hopper-v4", path)
    obs = _rollout_observations("zoo:Hopper-v4", n=3).astype(np.float32)
    obs[1, 4] = np.nan
    obs[2, 4] = np.inf
    actions = _session(path).run(["action"], {"obs": obs})[0]
    assert np.isfinite(actions[0]).all()
    assert np.isnan(actions[1]).all()  # NaN in, NaN out: every action entry of that row
    assert np.isfinite(actions[2]).all()  # +-inf is clipped to +-10 by the normalisation's clip
