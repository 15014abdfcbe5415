"""The thesis-reading switches (TrainConfig.km_actions, grad_clip, terminal_target): each does
what it says on a tiny case, and the defaults are the numbers we had (tests/test_golden.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kippo import checkpoint as ckpt_mod
from kippo.errors import ConfigError
from kippo.config import SWITCHES, TrainConfig
from kippo.algo.optim import FlatAdam, clip_grad_norm_joint_
from kippo.algo.rollout import RolloutStorage, build_windows
from kippo.training.minibatch import representation_windows
from kippo.training import train


def test_each_switch_defaults_to_our_reading_and_refuses_other_values():
    cfg = TrainConfig()
    assert (cfg.km_actions, cfg.grad_clip, cfg.terminal_target) == ("applied", "separate", "kept")
    assert SWITCHES == {"km_actions": ("applied", "sampled"), "grad_clip": ("separate", "joint"),
                        "terminal_target": ("kept", "masked")}
    with pytest.raises(ConfigError, match=r"--terminal-target 'dropped': choose one of kept, masked"):
        TrainConfig(terminal_target="dropped").resolve()


def test_terminal_target_masked_drops_the_transition_into_the_terminal_state():
    """T = 4, H = 2, transition 1 ended its episode (x_2 is terminal). m[t, h-1] says whether
    x_{t+h} is a target of the window at t. Kept: x_2 is a target of the windows at 0 (h = 2)
    and 1 (h = 1). Masked (Algorithm 1 line 14, prod_{j<h} (1 - d_{t+j+1})): neither."""
    obs = torch.arange(4.0).reshape(1, 4, 1)
    ended = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    acts = torch.zeros(1, 4, 1)
    kept = build_windows(obs, obs + 1, acts, ended, 2).mask
    masked = build_windows(obs, obs + 1, acts, ended, 2, keep_terminal=False).mask
    assert kept[0].tolist() == [[1, 1], [1, 0], [1, 1], [1, 0]]
    assert masked[0].tolist() == [[1, 0], [0, 0], [1, 1], [1, 0]]


def storage_with_actions_outside_the_box() -> RolloutStorage:
    st = RolloutStorage(1, 4, 2, 1)
    st.obs[:] = np.arange(8, dtype=np.float32).reshape(1, 4, 2)
    st.next_obs[:] = st.obs + 1
    st.actions[0, :, 0] = [-2.5, 0.3, 1.7, -0.2]  # sampled
    st.applied[0, :, 0] = np.clip(st.actions[0, :, 0], -1, 1)  # executed
    return st


@pytest.mark.parametrize("which", ["applied", "sampled"])
def test_km_actions_picks_the_actions_the_representation_learns_from(which):
    st = storage_with_actions_outside_the_box()
    cfg = TrainConfig(km_actions=which, horizon=2, env_id="kippo/LinearSystem-v0").resolve()
    acts = representation_windows(cfg, st, "cpu").acts  # [S, T, H, A]
    want = st.applied if which == "applied" else st.actions
    assert acts[0, :, 0, 0].tolist() == pytest.approx(want[0, :, 0].tolist())  # u_t of each window
    assert acts[0, :3, 1, 0].tolist() == pytest.approx(want[0, 1:, 0].tolist())  # u_{t+1}


def _flat(values_by_trial: list[list[float]]) -> FlatAdam:
    S, n = len(values_by_trial), len(values_by_trial[0])
    opt = FlatAdam(torch.nn.ParameterList([torch.nn.Parameter(torch.zeros(S, n))]), lr=1e-3)
    opt.grad[:, :n] = torch.tensor(values_by_trial)
    return opt


def test_joint_clip_scales_both_networks_by_one_norm_per_trial():
    """Trial 0: actor-critic gradient (3, 0), representation (0, 4): joint norm 5, both scaled
    by 1/5 (clip 1); separately they would be scaled by 1/3 and 1/4. Trial 1: norm 0.5 < 1,
    untouched."""
    ac, km = _flat([[3.0, 0.0], [0.3, 0.0]]), _flat([[0.0, 4.0], [0.0, 0.4]])
    norms = clip_grad_norm_joint_([ac, km], 1.0)
    assert norms.tolist() == pytest.approx([5.0, 0.5])
    assert ac.grad[0, :2].tolist() == pytest.approx([0.6, 0.0], rel=1e-5)
    assert km.grad[0, :2].tolist() == pytest.approx([0.0, 0.8], rel=1e-5)
    assert ac.grad[1, :2].tolist() == pytest.approx([0.3, 0.0]) and km.grad[1, :2].tolist() == pytest.approx([0, 0.4])
    assert float(torch.cat([ac.grad[0], km.grad[0]]).norm()) == pytest.approx(1.0, rel=1e-5)


def _weights(run_dir) -> dict:
    return ckpt_mod.load(str(run_dir))["model"]


def _same(a: dict, b: dict) -> bool:
    return all(torch.equal(a[n][k], b[n][k]) for n in ("actor_critic", "koopman") for k in a[n])


@pytest.mark.slow
def test_joint_clip_equals_separate_when_no_clip_binds_and_differs_when_one_does(tiny, tmp_path):
    """With both limits out of reach the joint path (both steps after both backwards) gives the
    separate path's numbers bit for bit; at CleanRL's 0.5 the clips bind and the runs differ."""
    kw = dict(env_id="kippo/LinearSystem-v0", progress=False)
    loose = dict(max_grad_norm=1e9, koopman_max_grad_norm=1e9)
    train(tiny(**kw, **loose, run_dir=str(tmp_path / "sep"), grad_clip="separate"))
    train(tiny(**kw, **loose, run_dir=str(tmp_path / "joint"), grad_clip="joint"))
    assert _same(_weights(tmp_path / "sep"), _weights(tmp_path / "joint"))
    train(tiny(**kw, run_dir=str(tmp_path / "sep05"), grad_clip="separate"))
    train(tiny(**kw, run_dir=str(tmp_path / "joint05"), grad_clip="joint"))
    assert not _same(_weights(tmp_path / "sep05"), _weights(tmp_path / "joint05"))


@pytest.mark.slow
@pytest.mark.parametrize("switch", [("km_actions", "sampled"), ("terminal_target", "masked")])
def test_a_switch_changes_the_representation_on_hopper(tiny, tmp_path, switch):
    """On Hopper (sampled actions leave the [-1, 1] box often; early episodes end in a few dozen
    steps) each switch moves the learned representation away from the default's."""
    name, value = switch
    train(tiny(env_id="Hopper-v4", run_dir=str(tmp_path / "default")))
    train(tiny(env_id="Hopper-v4", run_dir=str(tmp_path / "switched"), **{name: value}))
    a, b = _weights(tmp_path / "default"), _weights(tmp_path / "switched")
    assert not all(torch.equal(a["koopman"][k], b["koopman"][k]) for k in a["koopman"])
    assert ckpt_mod.load(str(tmp_path / "switched"))["config"][name] == value


@pytest.mark.slow
def test_both_ewma_readings_by_hand_and_ours_is_what_the_trainer_logs(tiny, tmp_path):
    """Eq. 4.1 with alpha = 0.05 read both ways on returns 10, 20, 40: ours (0.05 on the new
    return) 10 -> 10.5 -> 11.975; as printed (0.05 on the past) 10 -> 19.5 -> 38.975."""
    import pandas as pd

    from kippo.experiments.runner import _read_run
    from kippo.algo.metrics import ewma_readings
    from kippo.run.logs import read_metrics
    got = ewma_readings([10.0, 20.0, 40.0])
    assert got["ours"] == pytest.approx(11.975, abs=1e-12)
    assert got["eq41_as_printed"] == pytest.approx(38.975, abs=1e-12)
    assert np.isnan(ewma_readings([])["ours"])
    run = tmp_path / "run"
    train(tiny(run_dir=str(run), algo="ppo", total_timesteps=256))
    ep = pd.read_csv(run / "episodes.csv")
    assert len(ep) > 3
    assert ewma_readings(ep["episodic_return"])["ours"] == pytest.approx(read_metrics(str(run))["ewma_return"].iloc[-1],
                                                                       rel=1e-12)
    r = _read_run(str(run), 1, "read")
    assert r.final_ewma_eq41 == pytest.approx(ewma_readings(ep["episodic_return"])["eq41_as_printed"], rel=1e-12)
