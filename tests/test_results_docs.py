"""The generated sections of docs/results/README.md and README.md (the six-row summary, the
statistics, the EWMA readings, the subsets, the grids, the selection effect, the switches, the
units of units.json) are what docs/results/make_summary.py writes from the committed per-seed CSVs
and units.json: a landed run whose make_summary.py was not rerun, or a hand edit between the
markers, fails here."""

import importlib.util
import json
import os
import shutil

import pytest

from kippo.experiments.tables import read_csv
from kippo.run.sections import read_section, write_section

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _load(name):
    """One of docs/results' scripts, as a module (they are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "docs", "results", f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


MOD = _load("make_summary")


@pytest.mark.parametrize("key", list(MOD.SECTIONS), ids=lambda k: f"{os.path.relpath(k[0], ROOT)}:{k[1]}")
def test_generated_section_is_current(key):
    path, name = key
    assert read_section(path, name) == MOD.SECTIONS[key]().strip(), (
        f"{os.path.relpath(path, ROOT)}'s section {name!r} is not what make_summary.py writes from the "
        "committed CSVs now: run `uv run python docs/results/make_summary.py` and commit the result")


def test_the_reports_outcome_links_are_current():
    """koopman_tools/outcome_links.json (what `kippo inspect` says about CTE and return) is what
    make_summary.py computes from the committed seeds now."""
    import json
    with open(MOD.OUTCOME_LINKS) as f:
        assert json.load(f) == MOD.outcome_links(), "rerun `uv run python docs/results/make_summary.py`"


def test_read_section_mirrors_write_section(tmp_path):
    # what the check above reads is what make_summary wrote; the text around a section is kept
    p = str(tmp_path / "README.md")
    with open(p, "w", encoding="utf-8") as f:
        f.write("# title\n\nbefore\n")
    assert read_section(p, "stats") is None
    write_section(p, "stats", "\n| a | b |\n|---|---|\n")
    write_section(p, "other", "x")
    assert read_section(p, "stats") == "| a | b |\n|---|---|"
    write_section(p, "stats", "| c |")
    assert read_section(p, "stats") == "| c |" and read_section(p, "other") == "x"
    assert open(p, encoding="utf-8").read().startswith("# title\n\nbefore\n")


def test_grid_table_keeps_the_thesis_settings_not_run_yet(monkeypatch):
    # a grid landed part-way (here Hopper's with two of its six settings) still lists the thesis' other
    # four rows, marked as not run, so that the table says what is missing
    real = MOD.grid_settings
    monkeypatch.setattr(MOD, "grid_settings", lambda env: {k: v for k, v in real(env).items()
                                                           if k in ((16, 3), (48, 3))} if env == "Hopper-v4" else {})
    monkeypatch.setattr(MOD, "grid_baseline", lambda env: {})
    rows = [r.split(" | ") for r in MOD.grid_table().splitlines() if r.startswith("| Hopper-v4")]
    assert [r[1] for r in rows] == ["16, 3", "32, 3", "48, 3 (selected)", "48, 1", "48, 5", "48, 10"]
    assert [r[1] for r in rows if r[3] == "not run yet"] == ["32, 3", "48, 1", "48, 5", "48, 10"]
    assert rows[-1][7] == "1789.5 ± 132.2"  # the thesis' (48, 10), Table 4.6 (after the two P columns)
    assert rows[0][3] != "not run yet" and rows[0][2] == "1-4"


def _write(path, fields, rows):
    import csv
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)


def test_append_grid_setting_puts_a_compare_unit_where_kippo_grid_would(tmp_path):
    # a landed grid of Walker2d (baseline 1000 ± 100, (16, 1)) and a `kippo compare` unit of (48, 10)
    from kippo.experiments.tables import RUN_FIELDS, SUMMARY_FIELDS
    app = _load("append_grid_setting")
    grid = tmp_path / "res" / "Walker2d-v4" / "grid"
    grid.mkdir(parents=True)
    unit = tmp_path / "unit"
    unit.mkdir()
    koop = dict(env="Walker2d-v4", method="KIPPO", algo="kippo", hidden_layers=2, hidden_size=128, w_rec=0.75,
                w_pred_latent=0.1, w_pred_state=0.5, seeds=2, steps=999424)
    _write(grid / "grid.csv", SUMMARY_FIELDS, [
        dict(env="Walker2d-v4", method="PPO", setting="baseline", algo="ppo", final_ewma_mean=1000,
             final_ewma_std=100, seeds=2, steps=999424, wall_s=1),
        dict(koop, setting="latent=16 H=1", latent_dim=16, horizon=1, final_ewma_mean=800, final_ewma_std=50,
             cte_mean=0.1, cte_std=0.01, pct_diff_mean=-20, pct_diff_std=-50, wall_s=2)])
    _write(grid / "grid_runs.csv", RUN_FIELDS, [
        dict(env="Walker2d-v4", label="Walker2d-v4 ppo", algo="ppo", seed=s, final_ewma=v, status="read")
        for s, v in ((1, 900), (2, 1100))] + [
        dict(env="Walker2d-v4", label="Walker2d-v4 kippo_L16_H1", algo="kippo", seed=s, final_ewma=v, status="read")
        for s, v in ((1, 750), (2, 850))])
    _write(unit / "compare.csv", SUMMARY_FIELDS, [
        dict(koop, setting="baseline", latent_dim=48, horizon=10, final_ewma_mean=1200, final_ewma_std=150,
             cte_mean=0.2, cte_std=0.02, wall_s=3)])
    _write(unit / "compare_runs.csv", RUN_FIELDS, [
        dict(env="Walker2d-v4", label="Walker2d-v4 kippo", algo="kippo", seed=s, final_ewma=v, status="read")
        for s, v in ((1, 1050), (2, 1350))])
    row = app.main("Walker2d-v4", str(unit), str(tmp_path / "res"))
    # % differences as kippo grid computes them against its baseline: 100 (1200 - 1000) / 1000, 100 (150 - 100) / 100
    assert row["setting"] == "latent=48 H=10" and row["pct_diff_mean"] == 20.0 and row["pct_diff_std"] == 50.0
    runs = read_csv(str(grid / "grid_runs.csv"))
    assert [(r["label"], r["seed"], r["final_ewma"]) for r in runs[4:]] == [
        ("Walker2d-v4 kippo_L48_H10", "1", "1050"), ("Walker2d-v4 kippo_L48_H10", "2", "1350")]
    assert len(read_csv(str(grid / "grid.csv"))) == 3
    md = open(grid / "grid.md").read()
    assert "|  | 10 | 1200.00 | 150.00 | 0.200 | 0.020 |" in md.split("Prediction horizon")[1]
    assert "|  | 16 | 800.00 | 50.00 |" in md.split("Prediction horizon")[0]
    with pytest.raises(SystemExit, match="already has"):  # a second append would count the unit twice
        app.main("Walker2d-v4", str(unit), str(tmp_path / "res"))
    _write(unit / "compare_runs.csv", RUN_FIELDS, [dict(env="Walker2d-v4", algo="kippo", seed=5, final_ewma=1)])
    _write(grid / "grid.csv", SUMMARY_FIELDS, read_csv(str(grid / "grid.csv"))[:2])
    with pytest.raises(SystemExit, match="not the grid's seeds"):
        app.main("Walker2d-v4", str(unit), str(tmp_path / "res"))


def test_append_grid_setting_builds_a_grid_a_unit_at_a_time(tmp_path):
    # no ENV/grid yet: a setting first (no baseline, so no % difference), then the PPO baseline, which
    # goes first and gives the setting its % difference; a second baseline is refused
    from kippo.experiments.tables import RUN_FIELDS, SUMMARY_FIELDS
    app = _load("append_grid_setting")
    res = tmp_path / "res"
    koop = dict(env="BipedalWalker-v3", method="KIPPO", algo="kippo", setting="baseline", latent_dim=16, horizon=3,
                final_ewma_mean=220, final_ewma_std=10, cte_mean=0.1, cte_std=0.01, seeds=2)
    ppo = dict(env="BipedalWalker-v3", method="PPO", algo="ppo", setting="baseline", final_ewma_mean=200,
               final_ewma_std=20, seeds=2)
    for name, row, vals in (("k", koop, (210, 230)), ("p", ppo, (180, 220))):
        (tmp_path / name).mkdir()
        _write(tmp_path / name / "compare.csv", SUMMARY_FIELDS, [row])
        _write(tmp_path / name / "compare_runs.csv", RUN_FIELDS, [
            dict(env="BipedalWalker-v3", label=f"BipedalWalker-v3 {row['algo']}", algo=row["algo"], seed=s,
                 final_ewma=v) for s, v in zip((1, 2), vals)])
    first = app.main("BipedalWalker-v3", str(tmp_path / "k"), str(res))
    assert first["setting"] == "latent=16 H=3" and first["pct_diff_mean"] == ""
    app.main("BipedalWalker-v3", str(tmp_path / "p"), str(res))
    grid = res / "BipedalWalker-v3" / "grid"
    summary = read_csv(str(grid / "grid.csv"))
    assert [r["setting"] for r in summary] == ["baseline", "latent=16 H=3"]
    assert float(summary[1]["pct_diff_mean"]) == 10.0 and float(summary[1]["pct_diff_std"]) == -50.0
    assert [r["label"] for r in read_csv(str(grid / "grid_runs.csv"))] == (
        ["BipedalWalker-v3 ppo"] * 2 + ["BipedalWalker-v3 kippo_L16_H3"] * 2)
    md = open(grid / "grid.md").read()
    assert md.count(app.NOTE) == 2 and "(16, 3), trained alone" in md and "PPO (the baseline), trained alone" in md
    with pytest.raises(SystemExit, match="already has its baseline"):
        app.main("BipedalWalker-v3", str(tmp_path / "p"), str(res))


# the units of training work behind docs/results: docs/results/units.json, rendered by make_summary.py into
# docs/results/README.md's "What is done and what continues" (`units` section)
def test_units_json_records_are_complete():
    import re

    units = MOD.units()
    assert units
    names = [u["unit"] for u in units]
    assert len(set(names)) == len(names), "two units.json records share a name"
    for u in units:
        missing = [f for f in MOD.UNIT_FIELDS if f not in u]
        assert not missing, f"{u.get('unit')!r} lacks {missing}"
        assert u["status"] in MOD.UNIT_STATUSES, f"{u['unit']!r}: status {u['status']!r}"
        assert u["env"] in MOD.ENVS, f"{u['unit']!r}: env {u['env']!r}"
        for f in MOD.UNIT_FIELDS:
            if f != "command":
                assert isinstance(u[f], str), f"{u['unit']!r}: {f} is not a string"
        for f in ("command", "land"):
            cmds = u.get(f, [])
            assert isinstance(cmds, list) and all(isinstance(c, str) and c for c in cmds), f"{u['unit']!r}: {f}"
        assert all(c.startswith("kippo ") for c in u["command"]), f"{u['unit']!r}: a command that is not kippo's"
        assert u["command"] or u["status"] == "lost", f"{u['unit']!r} has no command"
        for f in ("commit", "resumed_at"):
            assert re.fullmatch(r"([0-9a-f]{7,40})?", u.get(f, "")), f"{u['unit']!r}: {f} {u.get(f)!r}"
        if u["status"] == "done":
            assert u["commit"] and u["wall"] and u["files"], f"done unit {u['unit']!r} lacks commit, wall or files"


def test_units_section_is_what_units_json_renders():
    section = read_section(MOD.RESULTS_README, "units")
    assert section == MOD.units_table().strip(), (
        "docs/results/README.md's units table is not what make_summary.py renders from units.json: edit "
        "units.json, not the table, and run `uv run python docs/results/make_summary.py`")
    rows = [r for r in section.splitlines() if r.startswith("| ")][1:]
    assert len(rows) == len(MOD.units())
    assert not any("--env" in r for r in rows), "commands belong in units.json (and the list below the table)"
    assert "| unit | status | command | commit |" not in open(MOD.RESULTS_README, encoding="utf-8").read()


def test_units_table_escapes_pipes(monkeypatch):
    monkeypatch.setattr(MOD, "units", lambda: [dict(unit="a | b", env="Hopper-v4", item="x", command=["kippo train"],
                                                    commit="", wall="", status="planned", files="", result="",
                                                    notes="")])
    row = MOD.units_table().splitlines()[2]
    assert row == "| a \\| b | Hopper-v4 | x | planned | – | – | – |"


def test_done_units_files_exist():
    for u in MOD.units():
        if u["status"] != "done":
            continue
        path = os.path.join(ROOT, "docs", "results", u["files"])
        assert os.path.isdir(path), f"{u['unit']!r}: docs/results/{u['files']} does not exist"
        assert {"compare_runs.csv", "grid_runs.csv", "results.csv"} & set(os.listdir(path)), (
            f"{u['unit']!r}: docs/results/{u['files']} has no compare_runs.csv, grid_runs.csv or (a sweep's) results.csv")


def test_land_unit_lands_a_unit_in_parts_and_refuses_what_would_lose_landed_work(tmp_path):
    # a planned unit of two parts on the same --out: part 1 lands as running; a report of part 2's
    # seeds alone would drop part 1's from the destination and is refused; the report over all
    # seeds lands it done, with both parts' wall times; a done unit, another environment's report
    # and an unknown unit are refused before anything is copied
    from kippo.experiments.tables import RUN_FIELDS, SUMMARY_FIELDS
    land = _load("land_unit")
    res, out = tmp_path / "res", tmp_path / "out"
    res.mkdir()
    out.mkdir()
    unit = "LunarLander controls, seeds 1-4"
    (res / "units.json").write_text(json.dumps({"about": "", "units": [dict(
        unit=unit, env="LunarLanderContinuous-v3", item="controls", command=[], commit="9b11015", wall="",
        status="planned", files="", result="", notes="")]}))

    def report(seeds, env="LunarLanderContinuous-v3"):
        runs = [dict(env=env, algo=a, seed=s, final_ewma=v + s) for a, v in (("ppo_encoder", 200), ("ppo_random_encoder", 100))
                for s in seeds]
        _write(out / "compare_runs.csv", RUN_FIELDS, runs)
        _write(out / "compare.csv", SUMMARY_FIELDS, [dict(env=env, algo="ppo_encoder")])

    into = "LunarLanderContinuous-v3/ablation_1m/controls"
    report([1, 2])
    rec = land.main(unit, str(out), into, "10 min", running=True, results_dir=str(res), summary=False)
    assert (rec["status"], rec["wall"], rec["files"]) == ("running", "10 min", into + "/")
    # mean ± population std of 201, 202: 201.50 ± 0.50
    assert rec["result"] == ("ppo_encoder 201.50 ± 0.50 (2 seeds: s1 201.0, s2 202.0); "
                             "ppo_random_encoder 101.50 ± 0.50 (2 seeds: s1 101.0, s2 102.0)")
    report([3, 4])
    with pytest.raises(SystemExit, match=r"drops 4 run\(s\) already landed .*ppo_encoder s1"):
        land.main(unit, str(out), into, "11 min", results_dir=str(res), summary=False)
    assert len(read_csv(str(res / into / "compare_runs.csv"))) == 4  # part 1's rows are still there
    report([1, 2, 3, 4])
    rec = land.main(unit, str(out), into, "11 min", results_dir=str(res), summary=False)
    assert (rec["status"], rec["wall"]) == ("done", "10 min + 11 min")
    assert len(rec["land"]) == 1 and "--into " + into in rec["land"][0]
    assert f'"{unit}" {out} --into' in rec["land"][0]  # tmp_path is in no checkout: the path as given
    (tmp_path / ".git").write_text("gitdir: elsewhere")  # a worktree's .git is a file
    assert land.as_out(str(out)) == "out" and land.as_out(str(out / "runs" / "x")) == os.path.join("out", "runs", "x")
    assert json.loads((res / "units.json").read_text())["units"][0] == rec
    assert len(read_csv(str(res / into / "compare_runs.csv"))) == 8
    with pytest.raises(SystemExit, match="already done"):
        land.main(unit, str(out), into, "1 min", results_dir=str(res), summary=False)
    with pytest.raises(SystemExit, match="no unit named"):
        land.main("LunarLander control", str(out), into, "1 min", results_dir=str(res), summary=False)
    rec = json.loads((res / "units.json").read_text())
    rec["units"][0]["status"] = "running"
    (res / "units.json").write_text(json.dumps(rec))
    report([1, 2, 3, 4], env="Hopper-v4")
    with pytest.raises(SystemExit, match="runs are of Hopper-v4, the unit's is LunarLanderContinuous-v3"):
        land.main(unit, str(out), into, "1 min", results_dir=str(res), summary=False)
    report([1, 2, 3, 4])
    with pytest.raises(SystemExit, match="must be a folder under LunarLanderContinuous-v3/"):
        land.main(unit, str(out), "Hopper-v4/ablation_1m/controls", "1 min", results_dir=str(res), summary=False)


def test_land_unit_lands_a_sweep_in_parts_and_refuses_another_sweep_or_a_fresh_start(tmp_path):
    # a sweep of two parts: part 1 (baseline + 2 trials) lands as running; a results.csv that lacks a
    # landed row (the sweep started afresh), another sweep (its sampler seed) and another env are
    # refused before anything is copied; part 2 (2 more trials) lands done with both wall times
    from kippo.experiments.sweep import ResultsFile, result_columns
    land = _load("land_unit")
    res, out = tmp_path / "res", tmp_path / "out"
    res.mkdir()
    unit, env, into = "IP sweep", "InvertedPendulum-v4", "InvertedPendulum-v4/sweep"
    (res / "units.json").write_text(json.dumps({"about": "", "units": [dict(
        unit=unit, env=env, item="sweep", command=[], commit="", wall="", status="planned", files="", result="",
        notes="")]}))

    def sweep_dir(trials, seed=0, sweep_env=env):
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir()
        spec = {"algo": "kippo", "baseline_algo": "ppo", "seeds": [1, 2], "steps": None, "overrides": {},
                "space": {"horizon": {"choice": [1, 3]}}, "seed": seed, "envs": [sweep_env], "param_names": ["horizon"]}
        (out / "sweep.json").write_text(json.dumps(spec))
        (out / "trials.json").write_text(json.dumps([{"trial_id": t} for t, _ in trials]))
        f = ResultsFile(str(out / "results.csv"), result_columns(["horizon"]))
        f.append({"trial_id": "base", "kind": "baseline", "algo": "ppo", "env": sweep_env, "status": "ok",
                  "final_ewma_mean": 900.0, "final_ewma_std": 40.0})
        for t, m in trials:
            f.append({"trial_id": t, "kind": "trial", "algo": "kippo", "env": sweep_env, "status": "ok", "horizon": 3,
                      "final_ewma_mean": m, "final_ewma_std": 5.0})

    sweep_dir([("t1", 950.0), ("t2", 990.0)])
    rec = land.main(unit, str(out), into, "80 min", running=True, results_dir=str(res), summary=False)
    assert (rec["status"], rec["files"]) == ("running", into + "/")
    assert rec["result"] == ("2 trials finished of 2 sampled (0 error rows), seeds 1 2; baseline ppo 900.0 ± 40.0; "
                             "best trial t2 990.0 ± 5.0, median trial 970.0")
    assert sorted(os.listdir(res / into)) == ["results.csv", "sweep.json", "trials.json"]
    landed = (res / into / "results.csv").read_text()
    sweep_dir([("t3", 960.0), ("t4", 970.0)])  # started afresh: t1 and t2 are gone
    with pytest.raises(SystemExit, match=r"lacks 2 finished row\(s\) already landed .*\(t1, t2\)"):
        land.main(unit, str(out), into, "1 min", results_dir=str(res), summary=False)
    sweep_dir([("t1", 950.0), ("t2", 990.0), ("t3", 960.0)], seed=1)
    with pytest.raises(SystemExit, match="another sweep than the one landed .* seed"):
        land.main(unit, str(out), into, "1 min", results_dir=str(res), summary=False)
    sweep_dir([("t1", 950.0)], sweep_env="Hopper-v4")
    with pytest.raises(SystemExit, match="a sweep of Hopper-v4, the unit's is InvertedPendulum-v4"):
        land.main(unit, str(out), into, "1 min", results_dir=str(res), summary=False)
    assert (res / into / "results.csv").read_text() == landed  # nothing refused was copied
    sweep_dir([("t1", 950.0), ("t2", 990.0), ("t3", 960.0), ("t4", 970.0)])
    rec = land.main(unit, str(out), into, "75 min", results_dir=str(res), summary=False)
    assert (rec["status"], rec["wall"]) == ("done", "80 min + 75 min")
    assert rec["result"].startswith("4 trials finished of 4 sampled")


def test_grid_table_p_columns_are_the_stats_of_the_landed_seeds():
    """P(> the grid's PPO) and P(> selected) of a landed setting are kippo.experiments.stats'
    compare_methods on the seeds the table lists (Hopper's (16, 3) against its grid PPO and (48, 3))."""
    import numpy as np

    from kippo.experiments.stats import compare_methods
    grid, base = MOD.grid_settings("Hopper-v4"), MOD.grid_baseline("Hopper-v4")
    v = lambda runs: np.array([float(r["final_ewma"]) for r in runs.values()])  # noqa: E731
    row = next(r.split(" | ") for r in MOD.grid_table().splitlines() if r.startswith("| Hopper-v4 | 16, 3 |"))
    for cell, ref in ((row[5], base), (row[6], grid[(48, 3)])):
        st = compare_methods(v(grid[(16, 3)]), v(ref), seed=0)
        assert cell == f"{st['p_a_gt_b']:.2f} [{st['p_a_gt_b_ci'][0]:.2f}, {st['p_a_gt_b_ci'][1]:.2f}]"
