"""Land one unit of units.json: copy a `kippo compare` run directory's report (or a `kippo sweep`
directory's sweep.json, trials.json and results.csv) into docs/results and bring the unit's record
up to date (files, status, wall, result, how it was landed), then rerun make_summary.py so that
README.md's tables include it.

Why: runs/ does not outlive a machine, so a unit is landed as soon as it (or one of its parts)
finishes. A long unit trains in parts on the same --out; each part's report covers only its own
seeds, so the safe order is: read every part's seeds first (`kippo compare ... --seeds <all>
--report-only`), then land. This script refuses what would lose landed work: a report that drops
seeds already landed in the destination, a second landing of a unit marked done, a report of
another environment than the unit's. Everything is checked before a file is copied.

    uv run python docs/results/land_unit.py "LunarLander controls, seeds 1-12: ppo_encoder, ppo_random_encoder" \\
        runs/ctrl_LunarLanderContinuous-v3 --into LunarLanderContinuous-v3/ablation_1m/controls \\
        --wall "46 min (18:37-19:23 on 2 cores, AMD EPYC Zen 2)" --running

`--running`: more parts are to come (the record stays `running`); a later landing of the same unit
appends its wall time to the record's (`a + b`). Without it the unit is `done`.

A sweep lands the files that let the next part continue it on a fresh machine (copy them back into
its --out and grow --num-samples): refused when they are of another sweep than the one landed there
(kippo.experiments.sweep.IDENTITY), or when they lack a finished row landed before.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys

from kippo.experiments.tables import read_csv
from kippo.run.atomic import atomic_open

HERE = os.path.dirname(os.path.abspath(__file__))
REPORT = ("compare.csv", "compare_runs.csv", "compare.md", "curves.png")  # what `kippo compare` writes to --out
REQUIRED = REPORT[:2]
SWEEP = ("sweep.json", "trials.json", "results.csv")  # what `kippo sweep` keeps besides its runs


def result_text(runs: list[dict]) -> str:
    """Per algorithm: the final EWMA's mean ± population std over seeds (as `kippo compare` prints
    it), then each seed's value in seed order."""
    parts = []
    for algo in dict.fromkeys(r["algo"] for r in runs):
        mine = sorted((int(r["seed"]), float(r["final_ewma"])) for r in runs if r["algo"] == algo)
        v = [x for _, x in mine]
        seeds = ", ".join(f"s{s} {x:.1f}" for s, x in mine)
        parts.append(f"{algo} {statistics.fmean(v):.2f} ± {statistics.pstdev(v):.2f} ({len(v)} seeds: {seeds})")
    return "; ".join(parts)


def as_out(run_dir: str) -> str:
    """The run directory as the unit's `--out` reads: relative to the root of the checkout (a
    folder holding `.git`, a worktree's file included) it lies in, else as given. Why: an absolute
    path names one machine's folders; the recorded landing command should read the same on any
    checkout where the unit's command was run."""
    path = os.path.abspath(run_dir)
    root = os.path.dirname(path)
    while root != os.path.dirname(root):
        if os.path.exists(os.path.join(root, ".git")):
            return os.path.relpath(path, root)
        root = os.path.dirname(root)
    return os.path.normpath(run_dir)


def check_compare(rec: dict, run_dir: str, dest: str, into: str) -> str:
    """A `kippo compare` report that loses nothing landed in dest; its result text."""
    missing = [f for f in REQUIRED if not os.path.isfile(os.path.join(run_dir, f))]
    if missing:
        sys.exit(f"land_unit: {run_dir} has no {', '.join(missing)}: give the --out of a finished `kippo compare`, "
                 "or read its runs with the same command and --report-only")
    runs = read_csv(os.path.join(run_dir, "compare_runs.csv"))
    envs = sorted({r["env"] for r in runs})
    if envs != [rec["env"]]:
        sys.exit(f"land_unit: {run_dir}'s runs are of {', '.join(envs) or 'no environment'}, the unit's is {rec['env']}")
    landed_path = os.path.join(dest, "compare_runs.csv")
    if os.path.isfile(landed_path):
        new = {(r["algo"], int(r["seed"])) for r in runs}
        lost = sorted({(r["algo"], int(r["seed"])) for r in read_csv(landed_path)} - new)
        if lost:
            sys.exit(f"land_unit: {run_dir}'s report drops {len(lost)} run(s) already landed in {into}/ "
                     f"({', '.join(f'{a} s{s}' for a, s in lost)}): read every part's seeds first, "
                     "`kippo compare <the unit's flags> --seeds <all its seeds> --out <its --out> --report-only`")
    return result_text(runs)


def check_sweep(rec: dict, run_dir: str, dest: str, into: str) -> str:
    """A `kippo sweep` directory of the sweep landed in dest (if any), with every finished row landed
    there; its result text: trials finished, the baseline and the best trial (final EWMA)."""
    from kippo.experiments.sweep import IDENTITY, read_results  # lazy: pandas, only for a sweep
    missing = [f for f in SWEEP if not os.path.isfile(os.path.join(run_dir, f))]
    if missing:
        sys.exit(f"land_unit: {run_dir} has no {', '.join(missing)}: give the --out of a `kippo sweep`")
    with open(os.path.join(run_dir, "sweep.json")) as f:
        spec = json.load(f)
    if spec.get("envs") != [rec["env"]]:
        sys.exit(f"land_unit: {run_dir} is a sweep of {', '.join(spec.get('envs') or []) or 'no environment'}, "
                 f"the unit's is {rec['env']}")
    if os.path.isfile(os.path.join(dest, "sweep.json")):
        with open(os.path.join(dest, "sweep.json")) as f:
            landed = json.load(f)
        diff = [k for k in IDENTITY if landed.get(k) != spec.get(k)]
        if diff:
            sys.exit(f"land_unit: {run_dir} is another sweep than the one landed in {into}/ (they differ in "
                     f"{', '.join(diff)}); continue that one (copy its files back into the --out) or land elsewhere")
    new = read_results(run_dir)
    ok = new[new["status"] == "ok"] if len(new) else new
    if os.path.isfile(os.path.join(dest, "results.csv")):
        old = read_results(dest)
        had = set(zip(old.loc[old["status"] == "ok", "trial_id"], old.loc[old["status"] == "ok", "env"]))
        lost = sorted(had - set(zip(ok["trial_id"], ok["env"])))
        if lost:
            sys.exit(f"land_unit: {run_dir}'s results.csv lacks {len(lost)} finished row(s) already landed in "
                     f"{into}/ ({', '.join(t for t, _ in lost)}): continue the landed sweep (copy its sweep.json, "
                     "trials.json and results.csv into the --out first), do not start it afresh")
    if not len(ok):
        sys.exit(f"land_unit: {run_dir} has no finished row yet")
    trials, base = ok[ok["kind"] != "baseline"], ok[ok["kind"] == "baseline"]
    with open(os.path.join(run_dir, "trials.json")) as f:
        sampled = len(json.load(f))
    n_err = int((new["status"] != "ok").sum())
    text = f"{len(trials)} trials finished of {sampled} sampled ({n_err} error rows), seeds {' '.join(map(str, spec['seeds']))}"
    if len(base):
        b = base.iloc[0]
        text += f"; baseline {b['algo']} {float(b['final_ewma_mean']):.1f} ± {float(b['final_ewma_std']):.1f}"
    if len(trials):
        t = trials.sort_values("final_ewma_mean").iloc[-1]
        text += (f"; best trial {t['trial_id']} {float(t['final_ewma_mean']):.1f} ± {float(t['final_ewma_std']):.1f}, "
                 f"median trial {float(trials['final_ewma_mean'].median()):.1f}")
    return text


def main(unit: str, run_dir: str, into: str, wall: str, running: bool = False, results_dir: str = HERE,
         summary: bool = True) -> dict:
    """Check everything, then copy the report to results_dir/into and update the unit's record in
    results_dir/units.json; returns the record."""
    units_path = os.path.join(results_dir, "units.json")
    with open(units_path) as f:
        book = json.load(f)
    rec = next((u for u in book["units"] if u["unit"] == unit), None)
    if rec is None:
        near = [u["unit"] for u in book["units"] if u["unit"].split()[0] == unit.split()[0]] if unit.split() else []
        sys.exit(f"land_unit: no unit named {unit!r} in {units_path}; give its `unit` field exactly"
                 + (" (units starting alike: " + "; ".join(near) + ")" if near else ""))
    if rec["status"] == "done":
        sys.exit(f"land_unit: {unit!r} is already done (files {rec['files']!r}); landing it again would "
                 "overwrite what is saved. Edit units.json by hand if it must change.")
    into = into.strip("/")
    if into.split("/")[0] != rec["env"] or ".." in into.split("/"):
        sys.exit(f"land_unit: --into {into!r} must be a folder under {rec['env']}/ (e.g. {rec['env']}/ablation_1m/rec)")
    dest = os.path.join(results_dir, into)
    if os.path.isfile(os.path.join(run_dir, "sweep.json")):
        result, names = check_sweep(rec, run_dir, dest, into), SWEEP
    else:
        result, names = check_compare(rec, run_dir, dest, into), REPORT
    os.makedirs(dest, exist_ok=True)
    for name in names:
        if os.path.isfile(os.path.join(run_dir, name)):
            shutil.copy(os.path.join(run_dir, name), dest)
    rec["wall"] = f"{rec['wall']} + {wall}" if rec["status"] == "running" and rec["wall"] else wall
    rec["status"] = "running" if running else "done"
    rec["files"] = into + "/"
    rec["result"] = result
    how = f'uv run python docs/results/land_unit.py "{unit}" {as_out(run_dir)} --into {into}'
    rec["land"] = [c for c in rec.get("land", []) if c != how] + [how]
    with atomic_open(units_path) as f:  # a landing cut short leaves units.json as it was
        json.dump(book, f, indent=1, ensure_ascii=False)
        f.write("\n")
    if summary:  # the whole of make_summary.py: README tables, outcome links, figures
        subprocess.run([sys.executable, os.path.join(HERE, "make_summary.py")], check=True, stdout=subprocess.DEVNULL)
    return rec


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("unit", help="the unit's `unit` field in units.json, exactly")
    ap.add_argument("run_dir", help="the unit's --out, after its last part (or --report-only over all its seeds); "
                                    "a kippo sweep's --out lands its sweep.json, trials.json and results.csv")
    ap.add_argument("--into", required=True, help="destination under docs/results, e.g. ENV/ablation_1m/rec")
    ap.add_argument("--wall", required=True, help="wall time as logged, with the machine and what ran beside it")
    ap.add_argument("--running", action="store_true", help="more parts are to come: the unit stays `running`")
    a = ap.parse_args()
    r = main(a.unit, a.run_dir, a.into, a.wall, a.running)
    print(f"{r['unit']}: {r['status']}, {r['files']}: {r['result']}")
