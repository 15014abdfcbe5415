"""End-to-end trainer behaviour: short runs on every environment, determinism, resume ==
uninterrupted, batched seeds == separate runs, checkpoints, and clear errors."""

import csv
import dataclasses
import os
import signal

import numpy as np
import pytest
import torch

from kippo import checkpoint as ckpt_mod
from kippo.run import latent_history
from kippo.cli import main as cli_main
from kippo.errors import ConfigError
from kippo.errors import EnvError
from kippo.agent.evaluate import evaluate
from kippo.errors import DivergenceError
from kippo.training import train

TIME_COLS = {"time_s", "sps", "rollout_s", "update_s"}


def rows(run_dir):
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLS} for r in csv.DictReader(f)]


def as_floats(rs):
    return np.array([[float(v) if v != "" else np.nan for v in r.values()] for r in rs])


SIX = ["InvertedPendulum-v4", "Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "LunarLanderContinuous-v3",
       "BipedalWalker-v3"]


@pytest.mark.slow
@pytest.mark.parametrize("env_id", SIX)
def test_short_kippo_run_on_each_environment(tiny, env_id):
    (res,) = train(tiny(env_id=env_id))
    rs = rows(res.run_dir)
    assert len(rs) == 2
    vals = as_floats(rs)
    keys = list(rs[0])
    for k in ("pg_loss", "value_loss", "rec_loss", "pred_latent_loss", "pred_state_loss", "cte"):
        assert np.isfinite(vals[:, keys.index(k)]).all(), k
    ck = ckpt_mod.load(res.run_dir)
    assert ck["env"]["id"] == env_id and ck["global_step"] == 128
    latent = ck["config"]["latent_dim"]
    assert tuple(ck["model"]["koopman"]["K"].shape) == (latent, latent)


def test_latent_history_has_every_iteration_and_tensorboard_the_spectrum(tiny):
    """latent_history.npz: one record per iteration up to the checkpoint, whose K it matches; the
    CTE and EWMA are metrics.csv's; TensorBoard gets koopman/spectral_radius and
    koopman/unstable_eigenvalues. A PPO run records no eigenvalues."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (res,) = train(tiny(total_timesteps=64 * 3, checkpoint_every=2, track_tensorboard=True))
    h = latent_history.read(res.run_dir)
    ck = ckpt_mod.load(res.run_dir)
    assert list(h.iteration) == [1, 2, 3] and list(h.global_step) == [64, 128, 192] and ck["iteration"] == 3
    lam = np.linalg.eigvals(ck["model"]["koopman"]["K"].double().numpy())
    assert h.eigenvalues.shape == (3, ck["config"]["latent_dim"]) and h.eigenvalues.dtype == np.complex64
    np.testing.assert_allclose(np.sort_complex(h.eigenvalues[-1]), np.sort_complex(lam), atol=1e-6)
    np.testing.assert_allclose(h.spectral_radius[-1], np.abs(lam).max(), rtol=1e-12)
    assert h.unstable[-1] == int((np.abs(lam) > 1 + 1e-9).sum())
    assert not np.array_equal(h.eigenvalues[0], h.eigenvalues[-1])  # K learned between the records
    m = as_floats(rows(res.run_dir))
    keys = list(rows(res.run_dir)[0])
    np.testing.assert_array_equal(h.cte, m[:, keys.index("cte")])
    np.testing.assert_array_equal(h.ewma, m[:, keys.index("ewma_return")])
    ea = EventAccumulator(os.path.join(res.run_dir, "tb"))
    ea.Reload()
    radius = ea.Scalars("koopman/spectral_radius")
    assert [e.step for e in radius] == [64, 128, 192]
    np.testing.assert_allclose([e.value for e in radius], h.spectral_radius, rtol=1e-6)
    assert [e.value for e in ea.Scalars("koopman/unstable_eigenvalues")] == list(h.unstable.astype(float))

    (ppo,) = train(tiny(run_dir=res.run_dir + "_ppo", algo="ppo"))
    hp = latent_history.read(ppo.run_dir)
    assert list(hp.iteration) == [1, 2] and hp.eigenvalues.shape == (2, 0) and np.isnan(hp.spectral_radius).all()


def test_any_box_action_env_trains_with_generic_defaults(tiny):
    (res,) = train(tiny(env_id="Pendulum-v1"))
    ck = ckpt_mod.load(res.run_dir)
    assert ck["config"]["latent_dim"] == 48 and ck["config"]["horizon"] == 3


def test_same_seed_twice_gives_identical_metrics(tiny, tmp_path):
    a = train(tiny(run_dir=str(tmp_path / "a"), algo="kirpo"))[0]
    b = train(tiny(run_dir=str(tmp_path / "b"), algo="kirpo"))[0]
    c = train(tiny(run_dir=str(tmp_path / "c"), algo="kirpo", seed=2))[0]
    assert rows(a.run_dir) == rows(b.run_dir)
    assert rows(a.run_dir) != rows(c.run_dir)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["kippo", "ppo"])
def test_interrupt_then_resume_equals_uninterrupted(tiny, tmp_path, algo):
    kw = dict(algo=algo, total_timesteps=64 * 4)
    full = train(tiny(run_dir=str(tmp_path / "full"), **kw))[0]

    def stop_after_two(iteration, _rows):
        if iteration == 2:
            raise KeyboardInterrupt  # what Ctrl-C does mid-run

    part = train(tiny(run_dir=str(tmp_path / "part"), **kw), callback=stop_after_two)[0]
    assert part.interrupted and ckpt_mod.load(part.run_dir)["iteration"] == 2
    assert len(rows(part.run_dir)) == 2
    # a crash between the latent history's write and the checkpoint's leaves records past the
    # checkpoint: give the interrupted run such records (with other values), the resume must drop them
    h = latent_history.read(full.run_dir)
    assert list(latent_history.read(part.run_dir).iteration) == [1, 2]
    h.ewma[h.iteration > 2] = -999.0
    latent_history.write(part.run_dir, h)
    cfg = tiny(run_dir=None, total_timesteps=None)  # None: the saved run's budget
    cfg.resume = [part.run_dir]
    resumed = train(cfg)[0]
    assert resumed.global_step == 64 * 4
    assert rows(part.run_dir) == rows(full.run_dir)
    hp, hf = latent_history.read(part.run_dir), latent_history.read(full.run_dir)
    assert list(hp.iteration) == list(hf.iteration) == [1, 2, 3, 4]
    for f in dataclasses.fields(hf):
        np.testing.assert_array_equal(getattr(hp, f.name), getattr(hf, f.name), err_msg=f.name)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "kippo"])
def test_batched_and_split_seeds_equal_separate_runs_bit_for_bit(tiny, tmp_path, algo):
    """A seed's numbers do not depend on how many trials share its process or how the seeds are
    split over worker processes: every metric and every weight is bit-identical, over a Hopper
    run long enough (10 iterations) for float-rounding differences to grow into visible ones."""
    kw = dict(env_id="Hopper-v4", algo=algo, num_steps=256, num_minibatches=4, update_epochs=2,
              total_timesteps=256 * 10, latent_dim=16, horizon=3)
    batched = train(tiny(run_dir=str(tmp_path / "batch"), seeds=[1, 2, 3], workers=1, **kw))
    split = train(tiny(run_dir=str(tmp_path / "split"), seeds=[1, 2, 3], workers=2, **kw))
    assert [r.seed for r in batched] == [r.seed for r in split] == [1, 2, 3]
    for seed, b, p in ((1, batched[0], split[0]), (3, batched[2], split[2])):
        alone = train(tiny(run_dir=str(tmp_path / f"alone{seed}"), seed=seed, **kw))[0]
        ra, rb, rp = rows(alone.run_dir), rows(b.run_dir), rows(p.run_dir)
        assert len(ra) == 10 and ra == rb == rp, f"seed {seed} differs"
        ka, kb, kp = (ckpt_mod.load(r.run_dir) for r in (alone, b, p))
        for part in ("actor_critic", "koopman"):
            if ka["model"][part] is None:
                continue
            for name, t in ka["model"][part].items():
                assert torch.equal(kb["model"][part][name], t) and torch.equal(kp["model"][part][name], t), name
        assert kb["config"]["seed"] == seed and kb["config"]["seeds"] is None
        ha, hb, hp = (latent_history.read(r.run_dir) for r in (alone, b, p))  # one history per run dir
        assert list(ha.iteration) == list(range(1, 11))
        for f in dataclasses.fields(ha):
            a = getattr(ha, f.name)
            np.testing.assert_array_equal(getattr(hb, f.name), a, err_msg=f.name)
            np.testing.assert_array_equal(getattr(hp, f.name), a, err_msg=f.name)
    assert rows(batched[0].run_dir) != rows(batched[1].run_dir)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["kippo", "ppo"])
def test_target_kl_stops_the_epochs_as_cleanrl(tiny, tmp_path, algo):
    """approx_kl of the last minibatch is > 0 once the policy has moved: a tiny target stops
    after the first epoch (== update_epochs 1), a huge one never stops (== no target)."""
    kw = dict(algo=algo, update_epochs=3, total_timesteps=64 * 3)
    one = train(tiny(run_dir=str(tmp_path / "one"), **{**kw, "update_epochs": 1}))[0]
    tiny_kl = train(tiny(run_dir=str(tmp_path / "tiny"), target_kl=1e-12, **kw))[0]
    off = train(tiny(run_dir=str(tmp_path / "off"), **kw))[0]
    huge = train(tiny(run_dir=str(tmp_path / "huge"), target_kl=1e9, **kw))[0]
    drop = lambda rs: [{k: v for k, v in r.items() if k != "clipfrac"} for r in rs]  # a mean over the minibatches run
    assert rows(tiny_kl.run_dir) == rows(one.run_dir)
    assert rows(huge.run_dir) == rows(off.run_dir)
    assert drop(rows(tiny_kl.run_dir)) != drop(rows(off.run_dir))


@pytest.mark.slow
def test_kippo_learns_the_linear_system(tiny):
    """On x' = A x + B u the latent model can be exact: the state prediction loss must fall a lot."""
    (res,) = train(tiny(env_id="kippo/LinearSystem-v0", total_timesteps=256 * 10, num_steps=256,
                        num_minibatches=4, update_epochs=10, latent_dim=8, hidden_size=64,
                        koopman_lr=1e-3))
    pss = [float(r["pred_state_loss"]) for r in res.history]
    assert pss[-1] < pss[0] / 10, pss


def test_ppo_does_not_touch_the_representation_when_its_losses_are_off(tiny):
    cfg = tiny(w_rec=0.0, w_pred_latent=0.0, w_pred_state=0.0)
    (res,) = train(cfg)
    ck = ckpt_mod.load(res.run_dir)
    cfg0 = tiny(run_dir=res.run_dir + "_init", total_timesteps=64, w_rec=0.0, w_pred_latent=0.0, w_pred_state=0.0,
                update_epochs=1)
    # the same seed's initial weights: an untrained model built the way the trainer builds it
    from kippo.algo.networks import KoopmanModel, trial_generators
    cfg0 = cfg0.resolve()
    gens = trial_generators([1])
    km0 = KoopmanModel(1, 4, 1, cfg0.latent_dim, cfg0.latent_action_dim, cfg0.hidden_layers, cfg0.hidden_size, gens)
    for name, t in ck["model"]["koopman"].items():
        torch.testing.assert_close(t, km0.state_dict()[name][0], rtol=0, atol=0)
    # while the actor-critic did learn
    assert ck["optim"]["actor_critic"]["step"] > 0


def test_checkpoint_round_trip_and_frozen_eval(tiny):
    (res,) = train(tiny())
    ck = ckpt_mod.load(res.checkpoint)
    assert ck["format_version"] == ckpt_mod.FORMAT_VERSION
    ac, km = ckpt_mod.build_models(ck)
    x = torch.zeros(1, 3, 4)
    with torch.no_grad():
        y = km.encode(x)
        assert y.shape == (1, 3, ck["config"]["latent_dim"]) and ac.get_value(y).shape == (1, 3)
    r1 = evaluate(res.run_dir, episodes=2, seed=5)
    r2 = evaluate(res.run_dir, episodes=2, seed=5)
    np.testing.assert_array_equal(r1, r2)
    assert cli_main(["eval", res.run_dir, "--episodes", "1"]) == 0


def test_corrupt_and_foreign_checkpoints_give_clear_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"this is not a checkpoint")
    with pytest.raises(ckpt_mod.CheckpointError, match="not a readable kippo checkpoint"):
        ckpt_mod.load(str(bad))
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(ckpt_mod.CheckpointError, match="not a kippo checkpoint"):
        ckpt_mod.load(str(foreign))
    old = tmp_path / "old.pt"
    torch.save({"format": "kippo-checkpoint", "format_version": 0}, old)
    with pytest.raises(ckpt_mod.CheckpointError, match="format version 0"):
        ckpt_mod.load(str(old))
    with pytest.raises(ckpt_mod.CheckpointError, match="no such checkpoint"):
        ckpt_mod.load(str(tmp_path / "missing"))


def test_checkpoint_refuses_pickled_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned > /dev/null",))

    p = tmp_path / "evil.pt"
    torch.save({"format": "kippo-checkpoint", "format_version": 1, "x": Evil()}, p)
    with pytest.raises(ckpt_mod.CheckpointError):
        ckpt_mod.load(str(p))


@pytest.mark.parametrize("args, message", [
    (["--horizon", "0"], "horizon"),
    (["--w-rec", "-0.5"], "w-rec"),
    (["--num-minibatches", "7"], "num-minibatches"),
    (["--target-kl", "0"], "target-kl"),
    (["--target-kl", "0.01", "--seeds", "1", "2"], "one trial per process"),
    (["--env-id", "CartPole-v1"], "Box action space"),
    (["--env-id", "NoSuchEnv-v0"], "unknown or unavailable environment"),
])
def test_bad_config_stops_before_work_with_a_clear_error(tmp_path, capsys, args, message):
    run_dir = tmp_path / "never"
    code = cli_main(["train", "--run-dir", str(run_dir), "--no-progress", "--total-timesteps", "2048"] + args)
    assert code == 2
    assert message in capsys.readouterr().err
    assert not (run_dir / "checkpoints").exists()


def test_nan_loss_stops_with_the_loss_named_and_keeps_the_last_checkpoint(tiny, monkeypatch):
    import kippo.training.minibatch as minibatch_mod
    real = minibatch_mod.koopman_losses_backward
    calls = {"n": 0}

    def poisoned(*a, **k):
        out = real(*a, **k)
        calls["n"] += 1
        if calls["n"] > 8:  # iteration 1 has 2 epochs x 4 minibatches
            out.values["pred_state"] = out["pred_state"] * float("nan")
        return out

    monkeypatch.setattr(minibatch_mod, "koopman_losses_backward", poisoned)
    cfg = tiny(total_timesteps=64 * 3)
    with pytest.raises(DivergenceError, match="state prediction loss of seed 1"):
        train(cfg)
    ck = ckpt_mod.load(cfg.run_dir)
    assert ck["iteration"] == 1
    assert all(torch.isfinite(t).all() for t in ck["model"]["koopman"].values())


def test_existing_run_dir_is_not_overwritten(tiny):
    cfg = tiny()
    train(cfg)
    with pytest.raises(ConfigError, match="--resume"):
        train(tiny())


@pytest.mark.parametrize("kernels, weights, split", [
    ("fast", {}, True), ("reference", {}, True),
    ("fast", {"w_pred_state": 0.0}, True),  # Table 4.7's rec + latent row: phi_u still needed
    ("fast", {"w_pred_latent": 0.0, "w_pred_state": 0.0}, False),  # rec alone: no phi_u to split off
])
def test_spare_core_gives_the_same_numbers_bit_for_bit(tiny, tmp_path, kernels, weights, split):
    """--spare-core on (the representation's half of each minibatch in a forked helper that
    shares its weights, the action encoder in this process) trains exactly as the in-process
    update: every metric and every weight of a Hopper run, the representation's Adam state too."""
    from kippo.training import spare_core
    kw = dict(env_id="Hopper-v4", num_steps=256, num_minibatches=4, update_epochs=2, total_timesteps=256 * 3,
              latent_dim=16, horizon=3, kernels=kernels, **weights)
    assert spare_core.splits_action_encoder(tiny(**kw)) is split
    on = train(tiny(run_dir=str(tmp_path / "on"), spare_core="on", **kw))[0]
    off = train(tiny(run_dir=str(tmp_path / "off"), spare_core="off", **kw))[0]
    assert len(rows(on.run_dir)) == 3 and rows(on.run_dir) == rows(off.run_dir)
    k_on, k_off = ckpt_mod.load(on.run_dir), ckpt_mod.load(off.run_dir)
    for part in ("actor_critic", "koopman"):
        for name, t in k_off["model"][part].items():
            assert torch.equal(k_on["model"][part][name], t), name
    for name, t in k_off["optim"]["koopman"]["exp_avg_sq"].items():
        assert torch.equal(k_on["optim"]["koopman"]["exp_avg_sq"][name], t), name
    assert k_on["config"]["spare_core"] == "auto"  # an execution choice, not part of the run


def test_spare_core_is_on_where_a_core_is_free_and_refused_where_it_cannot_be_exact(tiny, monkeypatch):
    from kippo.errors import ConfigError
    from kippo.training import spare_core
    monkeypatch.setattr(spare_core, "cores", lambda: 2)
    assert spare_core.resolve(tiny(), workers=1) == "on"
    assert spare_core.resolve(tiny(), workers=2) == "off"  # the seeds' workers fill the cores
    assert spare_core.resolve(tiny(spare_core="on"), workers=2) == "on"
    assert spare_core.resolve(tiny(algo="ppo"), workers=1) == "off"
    assert spare_core.resolve(tiny(grad_clip="joint"), workers=1) == "off"
    for bad, word in ((dict(grad_clip="joint"), "--grad-clip joint"), (dict(target_kl=0.02), "--target-kl"),
                      (dict(algo="ppo"), "learns no representation")):
        with pytest.raises(ConfigError, match=word):
            spare_core.resolve(tiny(spare_core="on", **bad), workers=1)


def test_spare_core_survives_waits_that_time_out(tiny, tmp_path, monkeypatch):
    """On a loaded machine a wait for the helper times out and checks on it; the helper may have
    ended its iteration by then. That check must keep the helper's "done" for finish(), not eat
    it (finish() would wait for it forever). Every wait here checks, late, after it got its
    semaphore, so the last one sees the "done" first; the run ends with the same numbers."""
    import time

    from kippo.training import spare_core

    def late_wait(self, sem):
        sem.acquire()
        time.sleep(0.05)  # the helper steps and reports its iteration done meanwhile
        self._check()
    kw = dict(env_id="Hopper-v4", num_steps=64, num_minibatches=2, update_epochs=2, total_timesteps=64 * 2,
              latent_dim=8, horizon=2)
    off = train(tiny(run_dir=str(tmp_path / "off"), spare_core="off", **kw))[0]
    monkeypatch.setattr(spare_core.SpareCore, "_wait", late_wait)

    def hung(*_):
        raise TimeoutError("the trainer waited two minutes for a helper that had ended its iteration")
    before = signal.signal(signal.SIGALRM, hung)
    signal.alarm(120)
    try:
        on = train(tiny(run_dir=str(tmp_path / "on"), spare_core="on", **kw))[0]
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, before)
    assert rows(on.run_dir) == rows(off.run_dir)


def test_spare_core_failure_is_reported_not_hung(tiny, tmp_path, monkeypatch):
    """The helper's exception reaches the trainer as the exception it raised (the supervisor's
    last word), caused by one that says where it happened, with the helper's traceback; a helper
    that dies is an error that says how."""
    import os

    from kippo.training import spare_core

    def broken(*a, **k):
        raise ValueError("broken on purpose")
    monkeypatch.setattr(spare_core, "representation_grad", broken)  # the forked helper inherits it
    with pytest.raises(ValueError, match="broken on purpose") as e:
        train(tiny(spare_core="on"))
    assert isinstance(e.value.__cause__, RuntimeError)
    assert "representation's process" in str(e.value.__cause__) and "in broken" in str(e.value.__cause__)

    monkeypatch.setattr(spare_core, "representation_grad", lambda *a, **k: os._exit(3))
    with pytest.raises(RuntimeError, match="representation's process .* exit code 3"):
        train(tiny(spare_core="on", run_dir=str(tmp_path / "died")))


@pytest.mark.parametrize("algo", ["ppo_encoder", "ppo_random_encoder"])
def test_the_controls_train_kippos_networks_without_its_losses(tiny, algo):
    """The controls of what carries KIPPO's gain: the representation's losses are neither
    computed nor logged; the random-features encoder stays at its initialisation, the
    architecture control's encoder (only) moves; the actor-critic learns on phi_x(x)."""
    from kippo.algo.networks import KoopmanModel, trial_generators
    cfg = tiny(algo=algo)
    (res,) = train(cfg)
    ck = ckpt_mod.load(res.run_dir)
    r = cfg.resolve()
    km0 = KoopmanModel(1, 4, 1, r.latent_dim, r.latent_action_dim, r.hidden_layers, r.hidden_size, trial_generators([1]))
    for name, t in ck["model"]["koopman"].items():
        same = torch.equal(t, km0.state_dict()[name][0])
        assert same == (algo == "ppo_random_encoder" or not name.startswith("encoder.")), name
    assert ck["optim"]["actor_critic"]["step"] > 0
    assert all(np.isnan(float(row["rec_loss"])) for row in res.history)
    assert np.isfinite(res.cte)  # the (untrained) model's prediction error is still measured


def test_train_config_has_one_weight_field_per_loss_term_with_its_default():
    """The weights are written out in TrainConfig (grep finds --w-rec's field); the terms table
    (kippo.terms.TERMS) and the config name the same weights, in the same order, with the same defaults."""
    import dataclasses

    from kippo.config import TrainConfig
    from kippo.terms import TERMS
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    weights = [n for n in fields if n.startswith("w_")]
    assert weights == [t.weight for t in TERMS]
    assert [fields[t.weight].default for t in TERMS] == [t.default for t in TERMS]


def test_train_config_is_written_in_groups_with_derived_sizes_as_properties():
    """TrainConfig is its groups' fields, each once, in the groups' order (`kippo train --help`'s);
    the sizes it derives are properties, written into a config.json for its readers and dropped
    when one is read; an older run's config (without --kernels, with the retired --grad, with the
    sizes) reads as the config it meant."""
    import dataclasses

    from kippo.config import DERIVED, GROUPS, RETIRED, TrainConfig, saved_fields
    from kippo.errors import ConfigError
    names = [f.name for f in dataclasses.fields(TrainConfig)]
    assert names == [f.name for g in GROUPS for f in dataclasses.fields(g)]
    assert len(set(names)) == len(names) and not set(DERIVED) & set(names)
    cfg = TrainConfig(env_id="Hopper-v4", num_steps=64, num_minibatches=4, total_timesteps=640)
    assert (cfg.batch_size, cfg.minibatch_size, cfg.num_iterations) == (64, 16, 10)
    assert TrainConfig().num_iterations == 1_000_000 // 2048  # the default budget before resolve()
    d = cfg.resolve().to_dict()
    assert [d[k] for k in DERIVED] == [64, 16, 10]
    assert TrainConfig.from_dict(d) == cfg.resolve()
    old = {k: v for k, v in d.items() if k != "kernels"} | {"grad": "autograd"}
    assert set(RETIRED) == {"grad"}
    assert TrainConfig.from_dict(saved_fields(old)) == dataclasses.replace(cfg.resolve(), kernels="reference")
    with pytest.raises(ConfigError, match="unknown config keys"):
        TrainConfig.from_dict({**d, "w_recc": 1.0})
