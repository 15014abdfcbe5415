"""kippo.experiments: the Section 4.3 analysis on synthetic sweeps with a known structure, tiny
real compare / sweep runs that continue instead of repeating, resume of an interrupted batch,
and clear errors for bad input."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pandas as pd
import pytest

from kippo.run.logs import read_metrics

from kippo import checkpoint as ckpt_mod
from kippo.cli import main as cli_main
from kippo.experiments import runner as runner_mod
from kippo.experiments.ablate import AblateConfig
from kippo.experiments.ablate import plan as ablate_plan
from kippo.experiments.analysis import (AnalyzeConfig, analyze, baseline_table, importance, load_sweep,
                                        standardise)
from kippo.experiments.compare import CompareConfig, compare
from kippo.experiments.grid import GridConfig, grid, pairs
from kippo.experiments.runner import ExperimentError, make_config, run_batch
from kippo.experiments.space import THESIS_SPACE, load_space, normalise, sample, trial_id
from kippo.experiments.sweep import SweepConfig, read_results, result_columns, run_trial_env, sweep
from kippo.training import train

TINY = dict(num_steps=64, num_minibatches=4, update_epochs=2, hidden_size=32, track_tensorboard=False)
TINY_ARGS = ["--num-steps", "64", "--num-minibatches", "4", "--update-epochs", "2", "--hidden-size", "32",
             "--no-track-tensorboard"]
ENV = "InvertedPendulum-v4"


# ---------------------------------------------------------------- analysis on synthetic sweeps

def synthetic_sweep(path, space: dict, n: int, z_mean, z_std, envs=None, seed=0):
    """A results.csv as `kippo sweep` writes it, whose standardised metrics are z_mean(params) and
    z_std(params) (plus a little noise) on every env; the baseline rows are the sweep's own."""
    envs = envs or {"EnvA-v0": (100.0, 10.0), "EnvB-v1": (2000.0, 300.0)}
    space = normalise(space)
    rng = np.random.default_rng(seed)
    rows = [{"trial_id": trial_id("ppo", {}), "kind": "baseline", "algo": "ppo", "env": e, "status": "ok",
             "final_ewma_mean": mu, "final_ewma_std": sd} for e, (mu, sd) in envs.items()]
    for p in sample(space, n, seed):
        for e, (mu, sd) in envs.items():
            zm = z_mean(p) + 0.02 * rng.normal()
            zs = z_std(p) + 0.02 * rng.normal()
            rows.append({"trial_id": trial_id("kippo", p), "kind": "trial", "algo": "kippo", "env": e,
                         "status": "ok", **p, "final_ewma_mean": mu + zm * sd, "final_ewma_std": zs * sd})
    os.makedirs(path, exist_ok=True)
    pd.DataFrame(rows, columns=result_columns(list(space))).to_csv(os.path.join(path, "results.csv"), index=False)
    return str(path)


def test_analysis_finds_the_hyperparameter_each_metric_depends_on_and_writes_the_plots(tmp_path):
    space = {"latent_dim": [16, 32, 48, 64], "horizon": [1, 3, 5, 10], "w_rec": {"low": 0, "high": 1, "step": 0.05}}
    d = synthetic_sweep(tmp_path / "sweep", space, 48,
                        z_mean=lambda p: (p["latent_dim"] - 40) / 16,  # the mean depends on the latent dim only
                        z_std=lambda p: 0.4 + 0.15 * p["horizon"])      # the std on the horizon only
    out = analyze(AnalyzeConfig(sweep_dir=d, n_estimators=100, claim_reps=20, progress=False))
    imp = out["importance"]
    assert imp["z_mean"].idxmax() == "latent_dim" and imp["z_mean"]["latent_dim"] > 0.8
    assert imp["z_std"].idxmax() == "horizon" and imp["z_std"]["horizon"] > 0.8
    # the standardisation: z_mean = (mean - mu_b) / sigma_b, z_std = std / sigma_b, averaged over envs
    s = out["standardized_df"]
    row = s.iloc[0]
    assert row["z_mean"] == pytest.approx((row["latent_dim"] - 40) / 16, abs=0.1)
    assert row["z_std"] == pytest.approx(0.4 + 0.15 * row["horizon"], abs=0.1)
    expected = {"importance.png", "box_latent_dim.png", "box_horizon.png", "box_w_rec.png",
                "contour_w_rec__latent_dim.png", "contour_w_rec__horizon.png", "contour_latent_dim__horizon.png",
                "analysis.md", "standardized.csv", "importance.csv", "claims.csv"}
    written = set(os.listdir(out["out"]))
    assert expected <= written, expected - written
    for name in expected:
        assert os.path.getsize(os.path.join(out["out"], name)) > 0
    md = open(out["md"]).read()
    assert "latent_dim" in md and "![importance](importance.png)" in md
    # the claims: the Mean rises with the latent dim, so 16 is worse and 32 (Mean -0.5) does not beat the baseline
    c = pd.read_csv(out["claims"]).set_index(["claim", "env"])
    assert c.loc[("latent_16_worse", "all"), "verdict"] == "supports"
    assert c.loc[("latent_32_beats", "all"), "verdict"] == "contradicts"
    assert c.loc[("depth_flat", "EnvA-v0"), "verdict"] == "cannot tell"  # the sweep does not vary the layers
    assert "## The thesis' Section 4.3 claims, one by one" in md and "**contradicts**" in md
    # the selection: the best trial (latent 64) and the command that reruns it on fresh seeds
    best = s.sort_values("z_mean").iloc[-1]
    assert best["latent_dim"] == 64
    line = next(x for x in md.splitlines() if x.startswith(f"- `{best['trial_id']}`"))
    assert (f"kippo compare --env EnvA-v0 EnvB-v1 --algos ppo kippo --seeds 101 102 103 104 --out "
            f"runs/fresh_{best['trial_id']} " in line and "--latent-dim 64" in line and f"--horizon {best['horizon']}" in line)


def test_importance_finds_an_interacting_pair(tmp_path):
    space = {"w_rec": {"low": 0, "high": 1, "step": 0.05}, "w_pred_latent": {"low": 0, "high": 1, "step": 0.05},
             "w_pred_state": {"low": 0, "high": 1, "step": 0.05}, "hidden_layers": [1, 2, 3]}
    d = synthetic_sweep(tmp_path / "sweep", space, 120,
                        z_mean=lambda p: 3 * (p["w_rec"] - 0.5) * (p["w_pred_latent"] - 0.5) * 4,  # a pure interaction
                        z_std=lambda p: 1.0)
    df, params = load_sweep(d)
    base, _ = baseline_table(df, AnalyzeConfig(sweep_dir=d))
    imp = importance(standardise(df, params, base), params, n_estimators=100)
    top2 = set(imp["z_mean"].sort_values(ascending=False).index[:2])
    assert top2 == {"w_rec", "w_pred_latent"}, imp


def test_baseline_from_a_published_results_like_csv(tmp_path):
    envs = {"LunarLanderContinuous-v3": (100.0, 10.0), "Hopper-v4": (1000.0, 100.0)}
    d = synthetic_sweep(tmp_path / "sweep", {"horizon": [1, 3, 5]}, 3, lambda p: 0.0, lambda p: 1.0, envs=envs)
    csv = os.path.join(os.path.dirname(os.path.dirname(__file__)), "docs", "results", "published_results.csv")
    df, _ = load_sweep(d)
    base, notes = baseline_table(df, AnalyzeConfig(sweep_dir=d, baseline=str(csv)))
    # Gymnasium 0.29's -v2 stands for 1.x's -v3; of two PPO rows, the "baseline" setting is used
    assert base == {"LunarLanderContinuous-v3": (208.38, 11.59), "Hopper-v4": (2315.43, 226.87)}
    base, _ = baseline_table(df, AnalyzeConfig(sweep_dir=d, baseline=str(csv), baseline_source="cleanrl_docs_ppo"))
    assert base == {"Hopper-v4": (2382.86, 271.74)}


# ---------------------------------------------------------------- tiny real runs

@pytest.mark.slow
def test_tiny_compare_writes_table_and_plot_and_a_rerun_trains_nothing(tmp_path, capsys):
    out = tmp_path / "cmp"
    code = cli_main(["compare", "--env", ENV, "--seeds", "1", "2", "--algos", "ppo", "kippo", "--steps", "128",
                     "--out", str(out), "--no-progress"] + TINY_ARGS)
    assert code == 0
    for name in ("compare.csv", "compare.md", "compare_runs.csv", "curves.png"):
        assert os.path.getsize(out / name) > 0, name
    table = pd.read_csv(out / "compare.csv")
    assert list(table["method"]) == ["PPO", "KIPPO"] and (table["seeds"] == 2).all() and (table["steps"] == 128).all()
    runs = pd.read_csv(out / "compare_runs.csv")
    assert len(runs) == 4 and set(runs["status"]) == {"trained"}
    # Table 4.3's % differences, from the per-seed final EWMAs
    k = runs[runs["algo"] == "kippo"]["final_ewma"].to_numpy()
    p = runs[runs["algo"] == "ppo"]["final_ewma"].to_numpy()
    kippo = table.iloc[1]
    assert kippo["final_ewma_mean"] == pytest.approx(k.mean(), rel=1e-4)
    assert kippo["final_ewma_std"] == pytest.approx(k.std(), rel=1e-4)
    assert kippo["pct_diff_mean"] == pytest.approx(100 * (k.mean() - p.mean()) / abs(p.mean()), rel=1e-3)
    assert "| Environment | PPO Mean | PPO Std. | KIPPO Mean | KIPPO Std. | KIPPO % Diff. Mean" in \
        (out / "compare.md").read_text()
    for r in runs["run_dir"]:  # every method trained the same seeds, each run to the end
        assert ckpt_mod.load(r)["iteration"] == 2
    mtimes = {r: os.path.getmtime(os.path.join(r, "metrics.csv")) for r in runs["run_dir"]}

    again = compare(CompareConfig(env=(ENV,), seeds=(1, 2), algos=("ppo", "kippo"), steps=128, out=str(out),
                                  progress=False, overrides=dict(TINY)))
    assert [r.status for b in again["results"] for r in b.runs] == ["skipped"] * 4
    assert {r: os.path.getmtime(os.path.join(r, "metrics.csv")) for r in runs["run_dir"]} == mtimes
    assert pd.read_csv(out / "compare.csv")["final_ewma_mean"].tolist() == pytest.approx(
        table["final_ewma_mean"].tolist())

    # --report-only reads the runs as they are, here at the first iteration (64 steps): no training
    early = compare(CompareConfig(env=(ENV,), seeds=(1, 2), algos=("ppo", "kippo"), out=str(out), progress=False,
                                  overrides=dict(TINY), report_only=True, at_step=64))
    assert [r.status for b in early["results"] for r in b.runs] == ["read"] * 4
    assert pd.read_csv(out / "compare.csv")["steps"].tolist() == [64, 64]
    first = [float(read_metrics(r).ewma_return.iloc[0]) for r in runs["run_dir"][runs["algo"] == "kippo"]]
    assert pd.read_csv(out / "compare.csv")["final_ewma_mean"].iloc[1] == pytest.approx(np.mean(first), rel=1e-4)
    assert {r: os.path.getmtime(os.path.join(r, "metrics.csv")) for r in runs["run_dir"]} == mtimes


@pytest.mark.slow
def test_a_grid_part_lands_with_report_only_while_refusing_runs_it_lacks_or_that_differ(tmp_path):
    out = str(tmp_path / "grid")
    # InvertedPendulum's default is (32, 3): this part trains the baseline, (8, 3) and (32, 3)
    part = dict(env=(ENV,), seeds=(1,), steps=128, horizons=(3,), out=out, progress=False, overrides=dict(TINY))
    first = grid(GridConfig(latent_dims=(8,), **part))
    assert [r.status for b in first["results"] for r in b.runs] == ["trained"] * 3
    metrics = [os.path.join(r.run_dir, "metrics.csv") for b in first["results"] for r in b.runs]
    mtimes = [os.path.getmtime(m) for m in metrics]
    # a setting not trained yet (16, 3) is refused by name, before any table is written over
    table = (tmp_path / "grid" / "grid.csv").read_text()
    with pytest.raises(ExperimentError, match=r"kippo_L16_H3.*holds no run yet"):
        grid(GridConfig(latent_dims=(8, 16), report_only=True, **part))
    assert (tmp_path / "grid" / "grid.csv").read_text() == table
    # the runs read under another setting than they ran with are refused, not mixed into a row
    with pytest.raises(ExperimentError, match="hidden_size=32 \\(planned 64\\)"):
        grid(GridConfig(latent_dims=(8,), report_only=True, **{**part, "overrides": {**TINY, "hidden_size": 64}}))
    again = grid(GridConfig(latent_dims=(8,), report_only=True, **part))
    assert [r.status for b in again["results"] for r in b.runs] == ["read"] * 3
    assert [r["final_ewma_mean"] for r in again["rows"]] == pytest.approx([r["final_ewma_mean"] for r in first["rows"]])
    assert [os.path.getmtime(m) for m in metrics] == mtimes


@pytest.mark.slow
def test_an_interrupted_batch_resumes_and_a_changed_plan_is_refused(tmp_path, monkeypatch):
    cfg = make_config(ENV, "kippo", [1, 2], 192, TINY)  # 3 iterations

    def stop_after_two(iteration, _rows):
        if iteration == 2:
            raise KeyboardInterrupt

    base = str(tmp_path / "batch")
    with pytest.raises(KeyboardInterrupt):
        run_batch(cfg, base, callback=stop_after_two)
    assert ckpt_mod.load(os.path.join(base, "s1"))["iteration"] == 2
    # a --jobs share (workers=1: trained in its job's process) resumes there too, not on a worker
    # per core beside the other jobs' (which ran --jobs 2 as 4 processes on 2 cores)
    seen = []
    monkeypatch.setattr(runner_mod, "train", lambda job, callback=None: seen.append(job.workers) or
                        train(job, callback=callback))
    res = run_batch(dataclasses.replace(cfg, workers=1), base)
    assert seen == [1]
    assert [r.status for r in res.runs] == ["resumed", "resumed"]
    for r in res.runs:
        assert ckpt_mod.load(r.run_dir)["iteration"] == 3
        assert len(pd.read_csv(os.path.join(r.run_dir, "metrics.csv"))) == 3
    assert [r.status for r in run_batch(cfg, base).runs] == ["skipped", "skipped"]
    with pytest.raises(ExperimentError, match="latent_dim"):
        run_batch(make_config(ENV, "kippo", [1, 2], 192, {**TINY, "latent_dim": 8}), base)


@pytest.mark.ray
@pytest.mark.slow
def test_tiny_sweep_on_local_ray_then_a_rerun_skips_both_trials(tmp_path):
    space = tmp_path / "space.json"
    space.write_text(json.dumps({"latent_dim": [8, 16], "w_pred_latent": {"low": 0.0, "high": 0.5, "step": 0.25}}))
    out = tmp_path / "sweep"
    cfg = SweepConfig(envs=(ENV,), seeds=(1,), num_samples=2, space=str(space), steps=64, out=str(out),
                      baseline=False, num_cpus=2, progress=False, overrides=dict(TINY))
    first = sweep(cfg)
    assert first["todo"] == 2 and first["rows"] == 2 and first["trained"] == 2
    res = read_results(str(out))
    assert len(res) == 2 and set(res["status"]) == {"ok"} and set(res["env"]) == {ENV}
    assert np.isfinite(res["final_ewma_mean"]).all() and np.isfinite(res["cte_mean"]).all()
    trials = json.loads((out / "trials.json").read_text())
    assert {t["trial_id"] for t in trials} == set(res["trial_id"])
    assert [t["params"] for t in trials] == sample(load_space(str(space)), 2, 0)  # deterministic in --seed
    run_files = {p: os.path.getmtime(p) for p in (str(x) for x in out.glob("runs/*/*/s1/metrics.csv"))}
    assert len(run_files) == 2
    results_before = (out / "results.csv").read_text()

    second = sweep(cfg)
    assert second["todo"] == 0 and second["rows"] == 0 and second["trained"] == 0
    assert (out / "results.csv").read_text() == results_before
    assert {p: os.path.getmtime(p) for p in run_files} == run_files


DIES_ON_STEP = """
import os
import signal
import time

import gymnasium as gym
import numpy as np


def wait_for(condition, what: str, timeout: float = 300.0) -> None:
    # a condition on the file system, polled: the event itself, never a guess at how long it takes
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError("test env: waited %.0f s for %s" % (timeout, what))
        time.sleep(0.01)


def fail(how: str) -> None:
    if how == "dies":
        os._exit(3)  # the process dies outright: no Python exception (as a segfault or the OOM killer)
    raise RuntimeError("simulated env failure")


class DiesOnStep(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (1,), np.float32)
    dt = 0.05
    how = "dies"

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        barrier = os.environ.get("KIPPO_TEST_BARRIER")
        if barrier:  # fail together: no stop request may pre-empt this failure, and both must arrive
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # process-wide: any thread may take the signal
            open(os.path.join(barrier, str(os.getpid())), "w").close()
            wait_for(lambda: len(os.listdir(barrier)) >= 2, "both failing jobs")
        fail(self.how)

gym.register("DiesOnStep-v0", entry_point=DiesOnStep, max_episode_steps=10)


class RaisesOnStep(DiesOnStep):
    how = "raises"

gym.register("RaisesOnStep-v0", entry_point=RaisesOnStep, max_episode_steps=10)


STEPS = 0  # this process's env steps


class OneFailsOneRuns(DiesOnStep):
    # the process that steps first fails once the other has completed iteration 1; the other then
    # waits for its stop request (SIGINT: a KeyboardInterrupt raised in here)
    def step(self, action):
        global STEPS
        roles = os.environ["KIPPO_TEST_ROLES"]
        STEPS += 1
        if STEPS == 1:
            try:
                os.close(os.open(os.path.join(roles, "failer"), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                wait_for(lambda: os.path.exists(os.path.join(roles, "ran")), "the other job's iteration 1")
                fail(os.environ["KIPPO_TEST_FAIL"])
            except FileExistsError:
                pass
        if STEPS == 64 + 1:  # iteration 1 (64 steps) is complete: its snapshot is what a stop saves
            open(os.path.join(roles, "ran"), "w").close()
            wait_for(lambda: False, "the stop request")
        return np.zeros(2, np.float32), 0.0, False, False, {}

gym.register("OneFailsOneRuns-v0", entry_point=OneFailsOneRuns, max_episode_steps=10)
"""


@pytest.mark.ray
@pytest.mark.slow
def test_a_ray_worker_that_dies_is_recorded_as_failed_and_the_sweep_goes_on(tmp_path, monkeypatch):
    mod_dir = tmp_path / "mods"
    mod_dir.mkdir()
    (mod_dir / "kippo_dies_env.py").write_text(DIES_ON_STEP)
    monkeypatch.syspath_prepend(str(mod_dir))  # the driver probes the env (makes it, never steps it)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(mod_dir), os.environ.get("PYTHONPATH")])))
    dies = "kippo_dies_env:DiesOnStep-v0"
    space, out = tmp_path / "space.json", tmp_path / "sweep"
    space.write_text(json.dumps({"latent_dim": [8, 16]}))
    cfg = SweepConfig(envs=(ENV, dies), seeds=(1,), num_samples=2, space=str(space), steps=64, out=str(out),
                      baseline=False, num_cpus=2, progress=False, overrides=dict(TINY))
    first = sweep(cfg)
    assert first["todo"] == 4 and first["rows"] == 4
    res = read_results(str(out))
    ok, failed = res[res["env"] == ENV], res[res["env"] == dies]
    assert len(ok) == 2 and set(ok["status"]) == {"ok"} and np.isfinite(ok["final_ewma_mean"]).all()
    assert len(failed) == 2 and set(failed["status"]) == {"failed"}
    assert all(e.startswith("Ray trial failed: The actor died") and "Worker exit type: SYSTEM_ERROR" in e
               for e in failed["error"]), list(failed["error"])
    second = sweep(cfg)  # failed rows run again (a worker death may be the machine's, not the trial's)
    assert second["todo"] == 2 and second["rows"] == 2
    assert len(pd.read_csv(out / "results.csv")) == 6  # appended; read_results keeps the last per (trial, env)
    assert set(read_results(str(out))["status"]) == {"ok", "failed"}


@pytest.mark.slow
def test_jobs_split_the_seeds_over_processes_with_the_same_numbers(tmp_path):
    """--jobs 2 trains seeds [1, 2] and [3] of every method in two processes; the runs equal the
    one-process batch exactly (batched trials == separate runs) and a re-run with --jobs 1 trains nothing."""
    from kippo.run.procs import split as split_seeds  # what --jobs and --workers split the seeds with
    assert split_seeds([1, 2, 3, 4], 2) == [[1, 2], [3, 4]] and split_seeds([1, 2, 3], 2) == [[1, 2], [3]]
    assert split_seeds([7], 4) == [[7]]
    kw = dict(env=(ENV,), seeds=(1, 2, 3), algos=("ppo", "kippo"), steps=128, progress=False, overrides=dict(TINY))
    one = compare(CompareConfig(out=str(tmp_path / "one"), **kw))
    two = compare(CompareConfig(out=str(tmp_path / "two"), jobs=2, **kw))
    a, b = pd.read_csv(one["runs_csv"]), pd.read_csv(two["runs_csv"])
    assert list(b["seed"]) == [1, 2, 3, 1, 2, 3] and set(b["status"]) == {"trained"}
    # bit for bit: a seed's arithmetic does not depend on the trials beside it or the process
    np.testing.assert_array_equal(b["final_ewma"], a["final_ewma"])
    np.testing.assert_array_equal(b["cte"], a["cte"])
    for r in b["run_dir"]:
        assert ckpt_mod.load(r)["config"]["seeds"] is None  # each seed's run is a run of its own
    again = compare(CompareConfig(out=str(tmp_path / "two"), **kw))
    assert [r.status for res in again["results"] for r in res.runs] == ["skipped"] * 6


@pytest.mark.slow
@pytest.mark.parametrize("how", ["raises", "dies"])
def test_jobs_keep_every_finished_run_and_report_every_failure(tmp_path, monkeypatch, how):
    """Both jobs finish their share of the good batch, then both fail in the next one: the good
    batch is kept whole and the error lists both failures (job, batch, seed, error). No timing:
    each failing env blocks SIGINT (a stop request cannot pre-empt it) and fails only once both
    failing envs have arrived, which each job reaches only after its good seed finished."""
    from kippo.experiments.jobs import JobsFailed
    from kippo.experiments.local import run_parallel
    from kippo.experiments.reporter import Reporter
    mod_dir = tmp_path / "mods"
    mod_dir.mkdir()
    (mod_dir / "kippo_dies_env.py").write_text(DIES_ON_STEP)
    monkeypatch.syspath_prepend(str(mod_dir))  # spawned jobs start with the parent's sys.path
    (tmp_path / "barrier").mkdir()
    monkeypatch.setenv("KIPPO_TEST_BARRIER", str(tmp_path / "barrier"))  # ... and its environment
    good = make_config(ENV, "ppo", [1, 2], 128, dict(TINY))
    failing = make_config(f"kippo_dies_env:{'RaisesOnStep' if how == 'raises' else 'DiesOnStep'}-v0", "ppo", [1, 2],
                          128, dict(TINY))
    error = "RuntimeError: simulated env failure" if how == "raises" else "died with exit code 3"
    with Reporter("t", 2, False) as rep, pytest.raises(JobsFailed) as e:
        run_parallel(rep, [(good, str(tmp_path / "good"), "good"), (failing, str(tmp_path / "bad"), "bad")], 2)
    for s in (1, 2):
        assert ckpt_mod.load(str(tmp_path / "good" / f"s{s}"))["iteration"] == 2
    assert sorted(e.value.failures) == [(0, "bad", [1], error), (1, "bad", [2], error)]
    msg = str(e.value)
    assert msg.startswith("2 jobs failed:") and f"job 0 (bad, seeds [1]): {error}" in msg
    assert "run the same command again to continue" in msg
    if how == "raises":  # the job's own traceback comes along, for the CLI to print
        assert all("simulated env failure" in t and "Traceback" in t for t in e.value.traces)


@pytest.mark.slow
@pytest.mark.parametrize("how", ["raises", "dies"])
def test_when_one_job_fails_the_other_stops_at_once_and_keeps_its_checkpoint(tmp_path, monkeypatch, how):
    """One seed's env fails while the other job is mid-run: that job is stopped at once, as
    Ctrl-C stops it (its run keeps the checkpoint of its last completed iteration, resumable),
    and only the real failure is reported. No timing: the env that steps first fails, but only
    after the other has finished iteration 1 and signalled it; the other then blocks until the
    stop request arrives (a KeyboardInterrupt inside its step)."""
    from kippo.experiments.jobs import JobsFailed
    from kippo.experiments.local import run_parallel
    from kippo.experiments.reporter import Reporter
    mod_dir = tmp_path / "mods"
    mod_dir.mkdir()
    (mod_dir / "kippo_dies_env.py").write_text(DIES_ON_STEP)
    monkeypatch.syspath_prepend(str(mod_dir))
    (tmp_path / "roles").mkdir()
    monkeypatch.setenv("KIPPO_TEST_ROLES", str(tmp_path / "roles"))
    monkeypatch.setenv("KIPPO_TEST_FAIL", how)
    cfg = make_config("kippo_dies_env:OneFailsOneRuns-v0", "ppo", [1, 2], 64 * 3, dict(TINY))
    with Reporter("t", 1, False) as rep, pytest.raises(JobsFailed) as e:
        run_parallel(rep, [(cfg, str(tmp_path / "b"), "b")], 2)
    error = "RuntimeError: simulated env failure" if how == "raises" else "died with exit code 3"
    [(job, label, seeds, err)] = e.value.failures  # the stopped job is not a failure
    assert (label, err) == ("b", error) and seeds == [job + 1]
    failer, runner = seeds[0], 3 - seeds[0]
    ckpt = ckpt_mod.load(str(tmp_path / "b" / f"s{runner}"), allow_env_module=["kippo_dies_env"])
    assert ckpt["iteration"] == 1  # its last completed iteration
    assert len(read_metrics(str(tmp_path / "b" / f"s{runner}"))) == 1
    assert not (tmp_path / "b" / f"s{failer}" / "checkpoints" / "latest.pt").exists()  # failed in iteration 1
    assert str(e.value).startswith("1 job failed:")


def test_a_crashing_trial_is_recorded_with_its_error(tmp_path, monkeypatch):
    import kippo.experiments.sweep as sweep_mod

    def boom(*a, **k):
        raise RuntimeError("simulated crash")

    monkeypatch.setattr(sweep_mod, "run_batch", boom)  # the trial's training, as the sweep calls it
    spec = {"param_names": ["latent_dim"], "seeds": [1], "steps": 64, "overrides": dict(TINY),
            "sweep_dir": str(tmp_path)}
    row, _ = run_trial_env(spec, {"trial_id": "t1", "kind": "trial", "algo": "kippo", "params": {"latent_dim": 8}},
                           ENV)
    assert row["status"] == "error" and "simulated crash" in row["error"] and row["latent_dim"] == 8


# ---------------------------------------------------------------- plans and search spaces

def test_plans_of_ablate_and_grid_follow_the_thesis():
    batches = ablate_plan(AblateConfig(env=(ENV,), seeds=(1, 2), steps=128, overrides=dict(TINY)))
    assert [b.label for b in batches] == ["ppo", "kippo_rec", "kippo_rec_latent", "kippo_rec_latent_state",
                                          "ppo_encoder", "ppo_random_encoder"]
    weights = [(b.cfg.w_rec, b.cfg.w_pred_latent, b.cfg.w_pred_state) for b in batches[1:4]]
    assert weights == [(0.75, 0.0, 0.0), (0.75, 0.1, 0.0), (0.75, 0.1, 0.5)]
    assert [b.cfg.encoder_learning for b in batches[1:]] == ["losses"] * 3 + ["ppo", "frozen"]
    no_controls = ablate_plan(AblateConfig(env=(ENV,), seeds=(1, 2), steps=128, overrides=dict(TINY), controls=False))
    assert [b.label for b in no_controls] == [b.label for b in batches[:4]]
    # InvertedPendulum's defaults are latent 32, horizon 3 (Tables 4.5/4.6): its pair is trained once
    g = GridConfig(env=(ENV,), latent_dims=(16, 32, 48), horizons=(1, 3, 5, 10))
    assert pairs(g, ENV) == [(16, 3), (32, 3), (48, 3), (32, 1), (32, 5), (32, 10)]
    g.full = True
    assert len(pairs(g, ENV)) == 12


def test_thesis_space_and_a_deterministic_sampler():
    space = normalise(THESIS_SPACE)
    assert space["w_rec"]["choice"] == [round(0.05 * i, 10) for i in range(21)]
    assert space["hidden_size"]["choice"] == [64, 128, 192, 256]
    a, b = sample(space, 5, seed=3), sample(space, 12, seed=3)
    assert b[:5] == a and len({json.dumps(p, sort_keys=True) for p in b}) == 12
    assert sample(space, 5, seed=4) != a
    assert trial_id("kippo", a[0]) == trial_id("kippo", dict(reversed(list(a[0].items()))))
    assert trial_id("kippo", a[0]) != trial_id("kirpo", a[0])


# ---------------------------------------------------------------- bad input

def test_unknown_hyperparameter_in_a_search_space_is_a_clear_error_before_any_work(tmp_path, capsys):
    bad = tmp_path / "space.yaml"
    bad.write_text("latent_dim: [16, 32]\nlatnet_dim: [8]\n")
    out = tmp_path / "sweep"
    with pytest.raises(ExperimentError) as e:
        sweep(SweepConfig(envs=(ENV,), space=str(bad), out=str(out), progress=False))
    msg = str(e.value)
    assert "latnet_dim" in msg and "known:" in msg and "latent_dim" in msg and "w_pred_state" in msg
    assert not out.exists()  # nothing was started
    assert cli_main(["sweep", "--envs", ENV, "--space", str(bad), "--out", str(out)]) == 2
    assert "unknown hyperparameter" in capsys.readouterr().err


def test_empty_or_missing_sweep_directory_is_a_clear_error(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ExperimentError, match="holds no results.csv"):
        analyze(AnalyzeConfig(sweep_dir=str(empty), progress=False))
    (empty / "results.csv").write_text(",".join(result_columns(["horizon"])) + "\n")
    with pytest.raises(ExperimentError, match="no results rows"):
        analyze(AnalyzeConfig(sweep_dir=str(empty), progress=False))
    assert cli_main(["analyze", str(tmp_path / "missing")]) == 2
    assert "is not a directory" in capsys.readouterr().err


def test_options_an_experiment_sets_itself_are_refused(tmp_path, capsys):
    with pytest.raises(ExperimentError, match="--algo: set by kippo compare"):
        compare(CompareConfig(env=(ENV,), out=str(tmp_path / "c"), overrides={"algo": "ppo"}, progress=False))
    assert cli_main(["grid", "--env", ENV, "--out", str(tmp_path / "g"), "--latent-dim", "8"]) == 2
    assert "use --latent-dims" in capsys.readouterr().err
    assert cli_main(["compare", "--env", "CartPole-v1", "--out", str(tmp_path / "c")]) == 2
    assert "Box action space" in capsys.readouterr().err
    assert cli_main(["grid", "--env", ENV, "--out", str(tmp_path / "g"), "--at-step", "64"]) == 2
    assert "add --report-only" in capsys.readouterr().err


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_address_with_no_cluster_fails_fast_with_the_fix(tmp_path):
    """`--address` where no Ray cluster listens: a one-line error of kippo's, naming the address
    and the fix, within seconds (the test fails past 60 s: a hang check, not a speed test), before
    any run directory is made. Ray alone would retry the address for minutes."""
    import subprocess
    import sys
    port = _free_port()
    out = tmp_path / "exp"
    proc = subprocess.run([sys.executable, "-m", "kippo.cli", "compare", "--env", "InvertedPendulum-v4", "--seeds", "1",
                           "--algos", "ppo", "--steps", "2048", "--out", str(out), "--address", f"127.0.0.1:{port}"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert f"--address 127.0.0.1:{port}: nothing is listening there" in proc.stderr
    assert "ray start --head" in proc.stderr and "drop --address" in proc.stderr
    assert not out.exists()


def test_ray_addresses_are_checked_before_any_work(tmp_path, monkeypatch):
    from kippo.errors import ConfigError
    from kippo.experiments.sweep import SweepConfig, check_inputs
    from kippo.run import cluster
    port = _free_port()
    with pytest.raises(ConfigError, match="nothing is listening"):
        check_inputs(SweepConfig(envs=("InvertedPendulum-v4",), address=f"ray://127.0.0.1:{port}",
                                 out=str(tmp_path / "sweep")))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(cluster, "RAY_CURRENT_CLUSTER", str(tmp_path / "none"))
    with pytest.raises(ConfigError, match="no Ray cluster was started on this machine"):
        cluster.check_ray_address("auto")
    with pytest.raises(ConfigError, match="not a Ray address"):
        cluster.check_ray_address("localhost")
    import socket
    with socket.socket() as s:  # something listening: accepted (Ray's own errors take over from here)
        s.bind(("127.0.0.1", 0))
        s.listen()
        cluster.check_ray_address(f"127.0.0.1:{s.getsockname()[1]}")
