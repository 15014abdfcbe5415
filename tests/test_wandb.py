"""`--track` (Weights & Biases), with the real wandb in its offline mode (no network): tiny real
trainings, then the local W&B runs read back from their transaction logs (run-<id>.wandb, read
here with wandb's own protobuf records) and held against metrics.csv, episodes.csv and
config.json; one W&B run per seed (also batched, on workers, and in an experiment), grouped;
a resumed run continues its W&B run; without --track wandb is never imported; and --track
without a key or offline mode fails before any work with a message that names the fix."""

from __future__ import annotations

import glob
import json
import math
import os
import struct
import subprocess
import sys

import pandas as pd
import pytest

from kippo import checkpoint as ckpt_mod
from kippo.cli import main as cli_main
from kippo.errors import ConfigError
from kippo.experiments.sweep import SweepConfig, plan_trials, run_trial_env
from kippo.run import tracking
from kippo.run.logs import TB_TAGS, read_metrics

ENV = "InvertedPendulum-v4"
TINY = ["--num-steps", "64", "--num-minibatches", "4", "--update-epochs", "1", "--hidden-size", "16",
        "--no-track-tensorboard", "--no-progress"]


# ---------------------------------------------------------------- reading an offline W&B run

def _records(path: str):
    """The protobuf records of a W&B transaction log: a 7-byte header (":W&B", magic, version),
    then LevelDB's log format (32 KiB blocks; each chunk: crc32c, length, type full/first/middle/last)."""
    from wandb.proto import wandb_internal_pb2 as pb  # lazy: the test's reader; wandb is what is tested
    data = open(path, "rb").read()
    assert data[:4] == b":W&B", f"{path}: not a W&B transaction log"
    block, head, pos, buf = 32 * 1024, 7, 7, b""
    while pos + head <= len(data):
        if block - pos % block < head:  # a block's tail too short for a chunk header is padding
            pos += block - pos % block
            continue
        _crc, length, kind = struct.unpack("<IHB", data[pos:pos + head])
        chunk, pos = data[pos + head:pos + head + length], pos + head + length
        if kind == 0:
            continue
        buf = chunk if kind in (1, 2) else buf + chunk
        if kind in (1, 4):
            rec = pb.Record()
            rec.ParseFromString(buf)
            yield rec


def _item_key(item) -> str:
    return item.key or ".".join(item.nested_key)


def read_run(path: str) -> dict:
    """One offline run: id, name, project, group, tags, config, history rows, summary, exit code."""
    out = {"history": [], "summary": {}, "config": {}, "exit_code": None}
    for rec in _records(path):
        kind = rec.WhichOneof("record_type")
        if kind == "run":
            r = rec.run
            out.update(id=r.run_id, name=r.display_name, project=r.project, group=r.run_group, tags=list(r.tags))
            out["config"].update({_item_key(i): json.loads(i.value_json) for i in r.config.update})
        elif kind == "config":
            out["config"].update({_item_key(i): json.loads(i.value_json) for i in rec.config.update})
        elif kind == "history":
            out["history"].append({_item_key(i): json.loads(i.value_json) for i in rec.history.item})
        elif kind == "summary":
            out["summary"].update({_item_key(i): json.loads(i.value_json) for i in rec.summary.update})
        elif kind == "exit":
            out["exit_code"] = rec.exit.exit_code
    out["config"].pop("_wandb", None)
    return out


def offline_runs(root) -> list[dict]:
    """Every offline run under root (each a dict of read_run), oldest first."""
    paths = sorted(glob.glob(os.path.join(str(root), "**", "offline-run-*", "run-*.wandb"), recursive=True),
                   key=lambda p: os.path.basename(os.path.dirname(p)))
    return [dict(read_run(p), path=p) for p in paths]


@pytest.fixture
def offline(monkeypatch, tmp_path):
    """W&B offline and quiet, its own settings and caches in tmp_path, a fresh wandb session (wandb
    reads its environment once per session: a test's variables would not reach the next)."""
    for k in ("WANDB_DIR", "WANDB_API_KEY", "WANDB_IDENTITY_TOKEN_FILE", "WANDB_PROJECT", "WANDB_ENTITY"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    for k, d in (("WANDB_CONFIG_DIR", "config"), ("WANDB_CACHE_DIR", "cache"), ("WANDB_DATA_DIR", "data")):
        monkeypatch.setenv(k, str(tmp_path / "wandb-home" / d))
    _teardown_wandb()
    yield
    _teardown_wandb()


def _teardown_wandb() -> None:
    if sys.modules.get("wandb") is not None:
        sys.modules["wandb"].teardown()


def assert_run_matches_files(run: dict, run_dir: str) -> None:
    """The W&B run holds the run's config.json, metrics.csv's rows under TensorBoard's tags at the
    same global_step, every episode of episodes.csv, and the final summary."""
    with open(os.path.join(run_dir, "config.json")) as f:
        assert run["config"] == json.load(f)
    metrics = read_metrics(run_dir)
    rows = [h for h in run["history"] if "losses/value_loss" in h]  # an iteration's row (episodes have their own)
    assert [h["global_step"] for h in rows] == list(metrics["global_step"])
    for h, (_, m) in zip(rows, metrics.iterrows()):
        for k, tag in TB_TAGS.items():
            if k not in metrics.columns:
                continue
            if math.isnan(m[k]):
                assert tag not in h, (tag, m["global_step"])  # as TensorBoard: a NaN is not logged
            else:
                assert h[tag] == pytest.approx(m[k], rel=1e-12, abs=1e-300), (tag, m["global_step"])
    episodes = pd.read_csv(os.path.join(run_dir, "episodes.csv"))
    logged = [h for h in run["history"] if "charts/episodic_return" in h]
    assert [h["global_step"] for h in logged] == list(episodes["global_step"])
    assert [h["charts/episodic_return"] for h in logged] == pytest.approx(list(episodes["episodic_return"]), rel=1e-5)
    assert [h["charts/episodic_length"] for h in logged] == list(episodes["episodic_length"])
    last = metrics.iloc[-1]
    s = run["summary"]
    assert s["final/checkpoint"] == os.path.abspath(ckpt_mod.checkpoint_path(run_dir))
    assert s["final/global_step"] == last["global_step"] and s["final/episodes"] == len(episodes)
    assert s["final/ewma_return"] == pytest.approx(last["ewma_return"], rel=1e-12)
    assert s["final/interrupted"] is False and run["exit_code"] == 0


# ---------------------------------------------------------------- kippo train --track

@pytest.mark.slow
def test_train_track_logs_config_metrics_episodes_and_summary_and_a_resume_continues_the_run(tmp_path, offline):
    run_dir = str(tmp_path / "run")
    args = ["train", "--env-id", ENV, "--run-dir", run_dir, "--track", "--wandb-project-name", "proj",
            "--wandb-tags", "tiny", "ci", *TINY]
    assert cli_main([*args, "--total-timesteps", "128"]) == 0
    (run,) = offline_runs(os.path.join(run_dir, "wandb"))  # by default next to the run's other logs
    assert run["id"] == open(os.path.join(run_dir, tracking.WANDB_ID_FILE)).read().strip()
    assert (run["name"], run["project"], run["tags"], run["group"]) == ("run", "proj", ["tiny", "ci"], "")
    assert (run["config"]["env_id"], run["config"]["algo"], run["config"]["seed"]) == (ENV, "kippo", 1)
    assert run["config"]["learning_rate"] == 3e-4 and "track" not in run["config"]
    assert {"charts/SPS", "charts/learning_rate", "losses/policy_loss", "koopman/cte",
            "koopman/spectral_radius"} <= set(run["history"][-1])
    assert run["summary"]["final/cte"] == pytest.approx(read_metrics(run_dir)["cte"].iloc[-1], rel=1e-12)
    assert_run_matches_files(run, run_dir)

    assert cli_main(["train", "--resume", run_dir, "--total-timesteps", "192", "--no-progress", "--track",
                     "--wandb-project-name", "proj"]) == 0
    first, second = offline_runs(os.path.join(run_dir, "wandb"))
    assert second["id"] == first["id"]  # resume="allow" with the kept id: `wandb sync` continues that run
    steps = [h["global_step"] for h in second["history"] if "losses/value_loss" in h]
    assert steps == [192]  # the third iteration only: the first two are the first run's
    assert second["summary"]["final/global_step"] == 192 and second["exit_code"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("workers", [1, 2])
def test_seeds_get_one_wandb_run_each_in_one_group(tmp_path, offline, workers):
    """--seeds 1 2: batched in one process (several W&B runs at once) or on forked workers."""
    root = tmp_path / "runs"
    assert cli_main(["train", "--env-id", ENV, "--seeds", "1", "2", "--workers", str(workers), "--runs-root",
                     str(root), "--total-timesteps", "128", "--track", "--wandb-group", "g", *TINY]) == 0
    runs = offline_runs(root)
    assert sorted(r["config"]["seed"] for r in runs) == [1, 2] and len({r["id"] for r in runs}) == 2
    for r in runs:
        run_dir = r["config"]["run_dir"]
        assert r["group"] == "g" and r["name"] == os.path.basename(run_dir)
        assert r["name"].startswith(f"{ENV}__kippo__s{r['config']['seed']}__")  # CleanRL's run name
        assert_run_matches_files(r, run_dir)


@pytest.mark.slow
def test_compare_track_logs_one_run_per_seed_grouped_by_the_experiment(tmp_path, offline):
    out = tmp_path / "cmp"
    args = ["compare", "--env", ENV, "--seeds", "1", "2", "--algos", "ppo", "kippo", "--steps", "128",
            "--out", str(out), "--jobs", "1", "--track", *TINY]
    assert cli_main(args) == 0
    runs = offline_runs(out)
    assert sorted(r["name"] for r in runs) == sorted(f"{ENV}__{a}__s{s}" for a in ("ppo", "kippo") for s in (1, 2))
    assert {r["group"] for r in runs} == {"compare-cmp"}
    for r in runs:
        assert_run_matches_files(r, r["config"]["run_dir"])
    assert cli_main(args) == 0  # finished: skipped, so no W&B run is opened again
    assert len(offline_runs(out)) == 4


@pytest.mark.slow
def test_sweep_track_logs_each_trial_s_seeds_grouped_by_the_sweep_and_does_not_change_the_sweep(tmp_path, offline):
    """A trial on one env (as its Ray worker runs it, here without Ray); --track added when a
    sweep is continued leaves it the same sweep."""
    space = tmp_path / "space.json"
    space.write_text(json.dumps({"latent_dim": [8]}))
    d = str(tmp_path / "sw")
    tiny = dict(num_steps=64, num_minibatches=4, update_epochs=1, hidden_size=16, track_tensorboard=False)
    opts = dict(envs=(ENV,), seeds=(1, 2), num_samples=1, space=str(space), steps=64, out=d, baseline=False,
                progress=False)
    plan_trials(SweepConfig(**opts, overrides=tiny), d)
    spec, (trial,) = plan_trials(SweepConfig(**opts, overrides={**tiny, "track": True}), d)  # not refused
    assert spec["tracking"] == {"track": True, "wandb_group": "sweep-sw"} and spec["overrides"] == tiny
    row, _ = run_trial_env(spec, trial, ENV)
    assert row["status"] == "ok", row["error"]
    runs = offline_runs(d)
    assert sorted(r["name"] for r in runs) == [f"{trial['trial_id']}__{ENV}__s{s}" for s in (1, 2)]
    assert {r["group"] for r in runs} == {"sweep-sw"} and {r["config"]["latent_dim"] for r in runs} == {8}


# ---------------------------------------------------------------- without --track; bad input

@pytest.mark.slow
def test_without_track_wandb_is_never_imported(tmp_path):
    code = ("import sys\nfrom kippo.cli import main\n"
            f"assert main(['train', '--env-id', {ENV!r}, '--run-dir', sys.argv[1], '--total-timesteps', '64', "
            f"*{TINY!r}]) == 0\n"
            "assert 'wandb' not in sys.modules, 'wandb was imported without --track'\n")
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert os.path.exists(tmp_path / "run" / "metrics.csv") and not os.path.exists(tmp_path / "run" / "wandb")


def _no_credentials(monkeypatch, tmp_path) -> None:
    for k in ("WANDB_MODE", "WANDB_API_KEY", "WANDB_IDENTITY_TOKEN_FILE", "WANDB_DISABLED", "WANDB_BASE_URL"):
        monkeypatch.delenv(k, raising=False)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("NETRC", str(home / "netrc"))
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(home / "wandb-config"))
    monkeypatch.chdir(tmp_path)  # no ./wandb/settings of a `wandb offline` here
    _teardown_wandb()


@pytest.mark.parametrize("command", ["train", "compare"])
def test_track_without_a_key_or_offline_mode_fails_before_any_work(tmp_path, monkeypatch, capsys, command):
    _no_credentials(monkeypatch, tmp_path)
    out = tmp_path / "out"
    args = (["train", "--env-id", ENV, "--run-dir", str(out)] if command == "train" else
            ["compare", "--env", ENV, "--seeds", "1", "--steps", "128", "--out", str(out)])
    try:
        assert cli_main([*args, "--track", *TINY]) == 2
    finally:
        _teardown_wandb()
    err = capsys.readouterr().err
    assert f"kippo {command}: error: --track: no W&B API key" in err
    assert "`wandb login`" in err and "WANDB_MODE=offline" in err
    assert not out.exists()  # nothing started


def test_track_without_wandb_installed_names_the_fix(monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` raises ImportError
    with pytest.raises(ConfigError, match=r"--track: wandb is not installed; install it \(`uv sync`"):
        tracking.check(True)
    tracking.check(False)  # without --track nothing is asked of wandb


def test_run_names_follow_the_run_directory():
    assert tracking.run_name("/x/runs/Hopper-v4__ppo__s3__20250101-000000") == "Hopper-v4__ppo__s3__20250101-000000"
    assert tracking.run_name("/x/cmp/runs/Hopper-v4/kippo/s3") == "Hopper-v4__kippo__s3"  # an experiment's seed
