"""Exports and the shipped agents (kippo/zoo): an export reads like its checkpoint everywhere,
cannot be resumed, and every shipped agent loads and plays what its index says."""

import os

import numpy as np
import pytest

from kippo import checkpoint as ckpt_mod
from kippo import zoo
from kippo.agent import publish
from kippo.cli import main as cli_main
from kippo.errors import ConfigError
from kippo.config import TrainConfig
from kippo.agent.evaluate import evaluate
from kippo.training import train


def test_an_export_reads_like_its_checkpoint_and_refuses_resume(tiny, tmp_path, capsys):
    (res,) = train(tiny())
    out = str(tmp_path / "agent.pt")
    assert cli_main(["export", res.run_dir, "--out", out]) == 0
    full, exp = ckpt_mod.load(res.run_dir), ckpt_mod.load(out)
    assert ckpt_mod.is_export(exp) and not ckpt_mod.is_export(full)
    assert not set(ckpt_mod.RESUME_ONLY) & set(exp)
    assert os.path.getsize(out) < os.path.getsize(res.checkpoint)
    assert exp["export"]["source"] == os.path.abspath(res.checkpoint)
    # the same policy, statistics and latent model
    np.testing.assert_array_equal(evaluate(out, episodes=2), evaluate(res.run_dir, episodes=2))
    import koopman_tools
    a, b = koopman_tools.load(out), koopman_tools.load(res.run_dir)
    np.testing.assert_array_equal(a.K, b.K)
    np.testing.assert_array_equal(a.B, b.B)
    # resuming an export: a clear error before any work, nothing written beside it
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(ConfigError, match="exported checkpoint .* cannot be resumed"):
        train(TrainConfig(resume=[out], progress=False))
    assert sorted(os.listdir(tmp_path)) == before
    capsys.readouterr()
    assert cli_main(["train", "--resume", out]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "cannot be resumed" in err and "Traceback" not in err


def test_unknown_zoo_names_list_what_ships(capsys):
    assert cli_main(["eval", "zoo:NoSuchEnv-v0"]) == 2
    err = capsys.readouterr().err
    assert "no shipped agent 'zoo:NoSuchEnv-v0'" in err and "kippo zoo" in err


AGENTS = zoo.index()


def test_agents_ship_with_an_index(capsys):
    assert AGENTS, "kippo/zoo/index.json lists no agents"
    assert cli_main(["zoo"]) == 0
    listed = capsys.readouterr().out
    for a in AGENTS:
        assert f"zoo:{a['env']}/{a['algo']}" in listed
        assert f"{a['eval']['seed']}-{a['eval']['seed'] + a['eval']['episodes'] - 1}" in listed  # the eval seeds
        assert os.path.getsize(os.path.join(zoo.HERE, a["file"])) == a["bytes"] < 1024 * 1024


@pytest.mark.parametrize("agent", AGENTS, ids=[f"{a['env']}/{a['algo']}" for a in AGENTS])
def test_a_shipped_agent_replays_all_its_indexed_eval_episodes(agent):
    """All the index's episodes, as `kippo eval NAME --episodes N --seed S` plays them now (frozen
    statistics, a fresh env per episode): every return equal to the index's (to its 3 decimals) on
    the platform that wrote it (or one publish.verify_here found exact); on another CPU or library
    version, where a chaotic env's trajectory may round differently, the mean within the spread the
    index recorded."""
    import koopman_tools

    name = f"zoo:{agent['env']}/{agent['algo']}"
    model = koopman_tools.load(name)
    assert model.env_id == agent["env"] and model.algo == agent["algo"]
    assert (model.K is not None) == (agent["algo"] in ("kippo", "kirpo"))
    ev = agent["eval"]
    rets = evaluate(name, episodes=ev["episodes"], seed=ev["seed"])
    assert len(rets) == len(ev["returns"]) == ev["episodes"]
    here = publish.platform()
    if ev.get("platform") == here or here in ev.get("also_exact_on", []):  # recorded, or verified exact here
        assert [round(float(r), 3) for r in rets] == ev["returns"]
        assert round(float(rets.mean()), 3) == ev["mean"] and round(float(rets.std()), 3) == ev["std"]
    else:
        tol = max(3 * ev["std"] / np.sqrt(ev["episodes"]), 0.01 * abs(ev["mean"]), 1.0)
        assert abs(float(rets.mean()) - ev["mean"]) <= tol, (rets, ev)
