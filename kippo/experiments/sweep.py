"""`kippo sweep`: the hyperparameter search of thesis Section 4.3 on Ray Tune.

Each trial is one configuration from the search space (Table 4.8 unless --space) trained with
every seed on every environment (one batch per env); it writes one row per env to
SWEEP_DIR/results.csv as it finishes. The sweep directory holds

    sweep.json     what defines the sweep (space, sampler seed, method, seeds, steps, overrides)
    trials.json    the sampled trials, in order (a trial id = a hash of its method and hyperparameters)
    results.csv    one row per trial and env: status, error, hyperparameters, mean and std of the
                   final EWMA, CTE, wall time. Appended line by line by the driver only. status: ok;
                   error (the trial raised: its message is in `error`); failed (its Ray worker died)
    runs/<trial>/<env>/s<seed>/   the runs (checkpoints, metrics.csv)
    tune/          Ray Tune's own logs;  ray_session -> the Ray session's logs (local Ray)
    sweep.log      one line per finished row

Re-running the same command continues: rows already in results.csv are not repeated (errors
neither, unless --retry-errors; failed ones are), and runs interrupted mid-trial resume from
their checkpoints.
--num-samples can grow; the sampler is deterministic in --seed, so the first trials stay the same.
By default the baseline (PPO, or RPO for kirpo) is trained on each env with the same seeds and
steps, as one more trial (kind "baseline"), for `kippo analyze`.

Local Ray is embedded (`ray.init(address="local")`); --address runs the same sweep on an existing
cluster, whose nodes need this kippo installed and SWEEP_DIR on a shared filesystem (the runs are
written by the workers, results.csv by the driver).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import os
import re
import time
import warnings
from dataclasses import dataclass, field
from typing import Annotated, Optional

import pandas as pd
import tyro
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from kippo.algorithms import KoopmanAlgoName, baseline_of
from kippo.config import TRACKING
from kippo.experiments.common import probe_envs
from kippo.run.cluster import check_ray_address
from kippo.experiments.runner import (CONTROLLED, ExperimentError, check_overrides, make_config, overrides_from_argv,
                                      run_batch, with_tracking_group)
from kippo.experiments.space import load_space, sample, trial_id
from kippo.run import locking, tracking
from kippo.run.atomic import write_json

SIX_ENVS = ("InvertedPendulum-v4", "Hopper-v4", "Walker2d-v4", "HalfCheetah-v4", "LunarLanderContinuous-v3",
            "BipedalWalker-v3")
RESULT_METRICS = ["final_ewma_mean", "final_ewma_std", "cte_mean", "cte_std", "wall_s"]
# identity of a sweep: a directory holds one sweep; these must match to continue it (not "tracking":
# --track and the W&B options, which may change between the commands that continue a sweep)
IDENTITY = ("algo", "baseline_algo", "seeds", "steps", "overrides", "space", "seed")


@dataclass
class SweepConfig:
    envs: tuple[str, ...] = SIX_ENVS
    """environments of every trial (default: the thesis' six)"""
    seeds: tuple[int, ...] = (1, 2, 3, 4)
    """seeds of every trial on every env (batched in one process per env)"""
    num_samples: int = 300
    """trials sampled from the space (the thesis: 300); may grow when continuing a sweep"""
    seed: int = 0
    """seed of the trial sampler (deterministic: the same seed samples the same trials)"""
    space: Optional[str] = None
    """search space as a JSON / YAML file (default: thesis Table 4.8)"""
    algo: KoopmanAlgoName = "kippo"
    baseline: bool = True
    """also train the baseline (ppo; rpo for kirpo) on each env with the same seeds and steps"""
    steps: Optional[int] = None
    """environment steps per run (default: kippo train's 1,000,000)"""
    out: str = "runs/sweep"
    """the sweep directory (re-run with the same one to continue)"""
    address: Optional[str] = None
    """address of an existing Ray cluster (default: an embedded local Ray)"""
    num_cpus: Optional[int] = None
    """CPUs of the local Ray (default: all of this machine's)"""
    cpus_per_trial: float = 1.0
    """CPUs Ray reserves per trial (a trial trains its seeds in one process, --torch-threads 1)"""
    retry_errors: bool = False
    """run again the (trial, env) pairs recorded with an error (failed ones always run again)"""
    progress: bool = True
    """show progress (rich)"""
    overrides: Annotated[dict, tyro.conf.Suppress] = field(default_factory=dict)
    """TrainConfig fields for every run (from the command line: any `kippo train` option)"""


DESCRIPTION = ("Hyperparameter sweep on Ray Tune (thesis Table 4.8 / Section 4.3): each trial trains the "
               "seeds on every env; one row per trial and env in SWEEP_DIR/results.csv; re-run to continue. "
               "Any other `kippo train` option (e.g. --num-steps 64) is passed to every run.")


# ---------------------------------------------------------------- the sweep directory

def results_path(sweep_dir: str) -> str:
    return os.path.join(sweep_dir, "results.csv")


def result_columns(param_names: list[str]) -> list[str]:
    return (["trial_id", "kind", "algo", "env", "status"] + list(param_names) + RESULT_METRICS +
            ["seeds", "steps", "finished_at", "error"])


class ResultsFile:
    """results.csv, appended one whole line per write (O_APPEND) and fsynced; the header first."""

    def __init__(self, path: str, columns: list[str]):
        self.path, self.columns = path, columns
        if os.path.exists(path) and os.path.getsize(path) > 0:
            with open(path, newline="") as f:
                header = next(csv.reader(f), [])
            if header != columns:
                raise ExperimentError(f"{path!r} has columns {header}, this sweep writes {columns}; "
                                      "use another --out directory")
        else:
            self._write(columns)

    def _write(self, values: list) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, buf.getvalue().encode())
            os.fsync(fd)
        finally:
            os.close(fd)

    def append(self, row: dict) -> None:
        self._write([_cell(row.get(c, "")) for c in self.columns])


def _cell(v):
    if isinstance(v, float):
        return "" if v != v else f"{v:.6g}"
    if isinstance(v, str):
        return " ".join(v.split())  # one line per row
    return v


def read_results(sweep_dir: str):
    """results.csv as a DataFrame, the last row per (trial, env) (an empty one if none)."""
    path = results_path(sweep_dir)
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return pd.DataFrame()
    df = pd.read_csv(path, on_bad_lines="skip", dtype={"trial_id": str, "error": str})
    df = df[df["status"].isin(["ok", "error", "failed"])] if "status" in df else df.iloc[0:0]
    return df.drop_duplicates(["trial_id", "env"], keep="last").reset_index(drop=True)


def _read_json(path: str):
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def _write_json(path: str, obj) -> None:
    write_json(path, obj)


def check_inputs(cfg: SweepConfig) -> dict:
    """The checks that need no sweep directory (run before it is created or locked); the space."""
    if cfg.num_samples < 0:
        raise ExperimentError(f"--num-samples {cfg.num_samples}: must be >= 0")
    if not cfg.envs:
        raise ExperimentError("give at least one environment (--envs)")
    if not cfg.seeds or len(set(cfg.seeds)) != len(cfg.seeds):
        raise ExperimentError(f"--seeds {list(cfg.seeds)}: give distinct seeds")
    if cfg.address is not None:
        check_ray_address(cfg.address)  # seconds, not Ray's minutes of retries
    space = load_space(cfg.space)
    check_overrides(cfg.overrides, "sweep", CONTROLLED | set(space),
                    {k: "a hyperparameter of the search space (set it there)" for k in space})
    tracking.check(bool(cfg.overrides.get("track")))
    if not cfg.cpus_per_trial > 0 or (cfg.num_cpus is not None and cfg.num_cpus < 1):
        raise ExperimentError(f"--cpus-per-trial {cfg.cpus_per_trial} --num-cpus {cfg.num_cpus}: give positive "
                              "numbers")
    probe_envs(cfg.envs)
    return space


def plan_trials(cfg: SweepConfig, sweep_dir: str) -> tuple[dict, list[dict]]:
    """Validate everything, write sweep.json / trials.json, return (spec, trials). No training."""
    space = check_inputs(cfg)
    baseline_algo = baseline_of(cfg.algo)
    overrides = with_tracking_group(cfg.overrides, "sweep", sweep_dir)
    spec = {"algo": cfg.algo, "baseline_algo": baseline_algo, "seeds": [int(s) for s in cfg.seeds],
            "steps": cfg.steps, "space": space, "seed": cfg.seed,
            "overrides": _jsonable({k: v for k, v in overrides.items() if k not in TRACKING}),
            "tracking": _jsonable({k: v for k, v in overrides.items() if k in TRACKING}),
            "envs": list(dict.fromkeys(cfg.envs)), "sweep_dir": sweep_dir, "param_names": list(space)}
    stored = _read_json(os.path.join(sweep_dir, "sweep.json"))
    if stored is not None:
        diff = [k for k in IDENTITY if stored.get(k) != spec[k]]
        if diff:
            what = "; ".join(f"{k}: stored {stored.get(k)!r}, now {spec[k]!r}" for k in diff)
            raise ExperimentError(f"{sweep_dir!r} holds another sweep ({what}). Continue it with the same "
                                  "options, or choose another --out directory")
    trials = _read_json(os.path.join(sweep_dir, "trials.json")) or []
    if len(trials) < cfg.num_samples:  # extend: the sampler's sequence after the stored trials
        have = {t["trial_id"] for t in trials}
        for p in sample(space, cfg.num_samples, cfg.seed):
            tid = trial_id(cfg.algo, p)
            if tid not in have and len(trials) < cfg.num_samples:
                trials.append({"trial_id": tid, "kind": "trial", "algo": cfg.algo, "params": p})
                have.add(tid)
    selected = trials[:cfg.num_samples]
    if cfg.baseline:
        selected = [{"trial_id": trial_id(baseline_algo, {}), "kind": "baseline", "algo": baseline_algo,
                     "params": {}}] + selected
    for t in selected:  # every run's config is valid before any work starts
        for env_id in spec["envs"]:
            try:
                make_config(env_id, t["algo"], spec["seeds"], spec["steps"], run_overrides(spec), **t["params"])
            except ExperimentError:
                raise
            except ValueError as e:
                raise ExperimentError(f"trial {t['trial_id']} {t['params']}: {e}") from None
    os.makedirs(sweep_dir, exist_ok=True)
    _write_json(os.path.join(sweep_dir, "sweep.json"), spec)
    _write_json(os.path.join(sweep_dir, "trials.json"), trials)
    return spec, selected


def run_overrides(spec: dict) -> dict:
    """The TrainConfig overrides of every run of the sweep: the sweep's, and this command's W&B options."""
    return {**spec["overrides"], **spec.get("tracking", {})}


def _jsonable(d: dict) -> dict:
    return json.loads(json.dumps(d))


# ---------------------------------------------------------------- one trial (runs on a Ray worker)

def run_trial_env(spec: dict, trial: dict, env_id: str) -> tuple[dict, bool]:
    """Train (or continue, or skip) one trial on one env; the results row and whether anything
    trained. Any exception becomes a row with status "error"; KeyboardInterrupt propagates."""
    row = {"trial_id": trial["trial_id"], "kind": trial["kind"], "algo": trial["algo"], "env": env_id,
           **{p: trial["params"].get(p, "") for p in spec["param_names"]},
           "seeds": " ".join(str(s) for s in spec["seeds"]), "steps": spec["steps"] or ""}
    t0 = time.time()
    trained = True
    try:
        tc = make_config(env_id, trial["algo"], spec["seeds"], spec["steps"], run_overrides(spec), **trial["params"])
        if tc.spare_core == "auto":  # a Tune trial has one CPU: no second process forked inside Ray's worker
            tc = dataclasses.replace(tc, spare_core="off")
        res = run_batch(tc, os.path.join(spec["sweep_dir"], "runs", trial["trial_id"], env_id.replace("/", "_")))
        (m, s), (cm, cs) = res.ewma, res.cte
        row.update(status="ok", error="", final_ewma_mean=m, final_ewma_std=s, cte_mean=cm, cte_std=cs,
                   wall_s=res.wall_s, steps=res.cfg.resolve().total_timesteps)
        trained = res.trained
    except Exception as e:  # noqa: BLE001 - a crashing trial is recorded and the sweep goes on
        row.update(status="error", error=f"{type(e).__name__}: {e}"[:1000], wall_s=time.time() - t0)
    row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    return row, trained


def trainable(config: dict) -> None:
    """The Ray Tune function trainable: one report (one results row) per env."""
    from ray import tune  # lazy: Ray (seconds to import) only when a sweep runs
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    spec, trial = config["spec"], config["trial"]
    for env_id in trial["envs"]:
        row, trained = run_trial_env(spec, trial, env_id)
        tune.report({"row_json": json.dumps(row), "trained": int(trained)})


# ---------------------------------------------------------------- the driver

def sweep(cfg: SweepConfig) -> dict:
    """Run (or continue) the sweep. Returns {"sweep_dir", "results", "trials", "todo", "rows",
    "trained"}: rows = rows written now, trained = those for which some training ran."""
    sweep_dir = os.path.abspath(cfg.out)
    check_inputs(cfg)
    with locking.hold(sweep_dir, "sweep directory"):  # one driver per sweep directory
        return _sweep_held(cfg, sweep_dir)


def _sweep_held(cfg: SweepConfig, sweep_dir: str) -> dict:
    spec, trials = plan_trials(cfg, sweep_dir)
    results = ResultsFile(results_path(sweep_dir), result_columns(spec["param_names"]))
    done_df = read_results(sweep_dir)
    done = set()
    if len(done_df):
        keep = done_df[done_df["status"].isin(["ok"] if cfg.retry_errors else ["ok", "error"])]
        done = set(zip(keep["trial_id"].astype(str), keep["env"]))
    todo = []
    for t in trials:
        envs = [e for e in spec["envs"] if (t["trial_id"], e) not in done]
        if envs:
            todo.append({**t, "envs": envs})
    n_rows = sum(len(t["envs"]) for t in todo)
    summary = {"sweep_dir": sweep_dir, "results": results.path, "trials": len(trials), "todo": n_rows,
               "rows": 0, "trained": 0}
    console = Console()
    if cfg.progress:
        n_trials = sum(t["kind"] == "trial" for t in trials)
        console.print(f"kippo sweep {sweep_dir}: {n_trials} trials{' + the baseline' if cfg.baseline else ''} "
                      f"x {len(spec['envs'])} envs, "
                      f"{n_rows} (trial, env) to run, {len(trials) * len(spec['envs']) - n_rows} done")
    if not todo:
        return summary
    _log(sweep_dir, f"start: {n_rows} rows to run")
    with _Progress(cfg.progress, n_rows, console) as prog:
        def on_row(row: dict, trained: bool) -> None:
            results.append(row)
            summary["rows"] += 1
            summary["trained"] += int(trained)
            _log(sweep_dir, f"{row['trial_id']} {row['env']} {row['status']} "
                            f"ewma {row.get('final_ewma_mean', '')} {row.get('error', '')}".rstrip())
            prog.row(row)

        _run_tune(cfg, spec, todo, sweep_dir, on_row)
    _log(sweep_dir, f"end: {summary['rows']} rows written")
    return summary


def _run_tune(cfg: SweepConfig, spec: dict, todo: list[dict], sweep_dir: str, on_row) -> None:
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # Tune's status tables off (verbose=0); rich instead
    if cfg.address is None:
        # local workers run this very interpreter: no `uv run` runtime env (it would package the cwd)
        os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
    import ray  # lazy: Ray (seconds to import) only when a sweep runs
    from ray import tune  # lazy: Ray (seconds to import) only when a sweep runs

    started = False
    if not ray.is_initialized():
        if cfg.address is None:
            # a trial whose worker died is recorded with Ray's cause of death ("The actor died ...
            # Worker exit type: SYSTEM_ERROR"); Ray waits 1 s for that cause by default, which a busy
            # machine can miss (the error then reads "actor unavailable"): wait up to 30 s
            ray.init(address="local", num_cpus=cfg.num_cpus or os.cpu_count(), include_dashboard=False,
                     log_to_driver=False, logging_level=logging.WARNING, object_store_memory=128 * 1024 ** 2,
                     _system_config={"timeout_ms_task_wait_for_death_info": 30_000})
            _link_session_logs(sweep_dir)
        else:
            ray.init(address=cfg.address, log_to_driver=False, logging_level=logging.WARNING)
        started = True

    recorder = _recorder_class()(spec, on_row)
    cpus = ray.cluster_resources().get("CPU", 1)
    tuner = tune.Tuner(
        tune.with_resources(trainable, {"cpu": cfg.cpus_per_trial}),
        param_space={"spec": spec, "trial": tune.grid_search(todo)},
        tune_config=tune.TuneConfig(max_concurrent_trials=max(1, int(cpus // max(cfg.cpus_per_trial, 1e-9))),
                                    trial_name_creator=_trial_name, trial_dirname_creator=_trial_name),
        run_config=tune.RunConfig(storage_path=os.path.join(sweep_dir, "tune"),
                                  name=time.strftime("sweep-%Y%m%d-%H%M%S"), verbose=0, callbacks=[recorder],
                                  failure_config=tune.FailureConfig(max_failures=0)),
    )
    try:
        tuner.fit()
    finally:
        if started:
            ray.shutdown()


_RECORDER = None


def _recorder_class():
    """The Tune callback that turns each report into a results row (made on first use: ray is
    imported only by a sweep). Tune pickles its callbacks (tuner.pkl, for Tuner.restore, which
    kippo does not use); the driver-side writers (files, rich progress) stay out of the pickle."""
    global _RECORDER
    if _RECORDER is not None:
        return _RECORDER
    from ray import tune  # lazy: Ray (seconds to import) only when a sweep runs

    class Recorder(tune.Callback):
        def __init__(self, spec: dict, on_row):
            self.spec, self.on_row, self.reported = spec, on_row, set()

        def __getstate__(self):
            return {"spec": self.spec, "on_row": None, "reported": set()}

        def on_trial_result(self, iteration, trials, trial, result, **info):
            if "row_json" not in result or self.on_row is None:
                return
            row = json.loads(result["row_json"])
            self.reported.add((row["trial_id"], row["env"]))
            self.on_row(row, bool(result.get("trained", 1)))

        def on_trial_error(self, iteration, trials, trial, **info):  # the worker died (not an exception)
            if self.on_row is None:
                return
            t, spec = trial.config["trial"], self.spec
            msg = _error_summary(trial)
            for env_id in t["envs"]:
                if (t["trial_id"], env_id) not in self.reported:
                    self.reported.add((t["trial_id"], env_id))
                    self.on_row({"trial_id": t["trial_id"], "kind": t["kind"], "algo": t["algo"], "env": env_id,
                                 **{p: t["params"].get(p, "") for p in spec["param_names"]}, "status": "failed",
                                 "error": f"Ray trial failed: {msg}"[:1000],
                                 "seeds": " ".join(str(s) for s in spec["seeds"]),
                                 "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S")}, True)

    _RECORDER = Recorder
    return Recorder


def _error_summary(trial) -> str:
    """One line from Tune's error.txt of a failed trial (its last failure): the exception, and the
    worker's exit detail when it died. Read locally: the callback can run before Tune syncs the
    file to its storage."""
    text = ""
    for read in (lambda: open(trial.error_file).read(), lambda: str(trial.get_error() or "")):
        try:
            text = read()
        except Exception:  # noqa: BLE001 - no error file yet: fall back
            continue
        if text.strip():
            break
    block = re.split(r"^Failure # \d+.*$", text, flags=re.M)[-1]
    lines = [ln.strip() for ln in block.splitlines() if ln.strip()]
    if not lines:
        return "worker failed (no error text)"
    head = next((ln for ln in reversed(lines) if re.match(r"^[\w.]+(Error|Exception)\b", ln)), lines[0])
    exit_line = next((ln for ln in lines if "Worker exit type" in ln), "")
    exit_detail = exit_line[exit_line.find("Worker exit type"):].split(" Some common causes")[0] if exit_line else ""
    return " ".join(x for x in (head, exit_detail) if x)


def _trial_name(trial) -> str:
    return trial.config["trial"]["trial_id"]


def _link_session_logs(sweep_dir: str) -> None:
    try:
        from ray._private.worker import _global_node  # lazy: Ray, as above
        link = os.path.join(sweep_dir, "ray_session")
        if os.path.islink(link):
            os.unlink(link)
        os.symlink(_global_node.get_session_dir_path(), link)
    except Exception:  # noqa: BLE001 - only a convenience
        pass


def _log(sweep_dir: str, line: str) -> None:
    with open(os.path.join(sweep_dir, "sweep.log"), "a") as f:
        f.write(time.strftime("%Y-%m-%d %H:%M:%S ") + line + "\n")


class _Progress:
    def __init__(self, enabled: bool, total: int, console):
        self.enabled, self.total, self.console, self.p = enabled, total, console, None

    def __enter__(self):
        if self.enabled:
            self.p = Progress(TextColumn("[bold]kippo sweep"), BarColumn(), MofNCompleteColumn(),
                              TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=self.console)
            self.p.start()
            self.task = self.p.add_task("rows", total=self.total, info="starting Ray")
        return self

    def row(self, row: dict) -> None:
        if self.p is None:
            return
        ew = row.get("final_ewma_mean", "")
        what = f"EWMA {ew:.2f}" if isinstance(ew, float) else row.get("error", "")
        self.console.print(escape(f"{row['kind']} {row['trial_id']} {row['env']}: {row['status']} {what}"))
        self.p.update(self.task, advance=1, info=f"last: {row['trial_id']} {row['env']}")

    def __exit__(self, *exc):
        if self.p is not None:
            self.p.stop()


def main(argv: list[str]) -> int:
    cfg, rest = tyro.cli(SweepConfig, args=argv, prog="kippo sweep", description=DESCRIPTION,
                         return_unknown_args=True)
    cfg.overrides = overrides_from_argv(rest, "sweep")
    summary = sweep(cfg)
    left = summary["todo"] - summary["rows"]
    print(f"kippo sweep: {summary['rows']} rows written to {summary['results']}" +
          (f"; {left} left: run the same command again to continue" if left else ""))
    return 0 if summary["rows"] == summary["todo"] else 1
