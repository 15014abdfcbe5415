"""compare / ablate / grid on a Ray cluster (`--address`, kippo.experiments.ray_cluster), against a
real one started here: `ray start --head` in a process group of its own, with its own temp dir
and ports, so the teardown stops this cluster and nothing else (`ray stop` would stop every Ray
on the machine). What must hold: the same files, bit for bit, as local processes write; a worker
SIGKILLed mid-run is retried and resumes from its checkpoint to the same results; a task that
raises stops the other (which keeps its checkpoint) and the command reports the failure.

The cluster's processes inherit the environment `ray start` gets: the test envs' module on
PYTHONPATH and the env hooks (KIPPO_TEST_*) the envs read. The drivers are real `kippo`
processes.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pytest

from kippo import checkpoint as ckpt_mod
from kippo.cli import main as cli_main
from test_experiments import DIES_ON_STEP, TINY_ARGS
from test_faults import assert_same_run

REPO = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).with_name("ray"))
STEPS = ["--steps", "256", "--no-progress", *TINY_ARGS]  # 4 iterations of 64 steps

HANGS_ONCE = """
import os
import time

import gymnasium as gym

from kippo.envs.linear import LinearSystemEnv


class HangsOnce(LinearSystemEnv):
    # kippo/LinearSystem-v0, except where KIPPO_TEST_PID_DIR is set (the cluster): the first
    # process to begin iteration 2 (its iteration-1 checkpoint saved) writes its pid there and
    # waits to be killed; any later one (the retried task) steps on
    steps = 0

    def step(self, action):
        self.steps += 1
        pid_dir = os.environ.get("KIPPO_TEST_PID_DIR")
        if pid_dir and self.steps == 64 + 1:
            try:
                fd = os.open(os.path.join(pid_dir, "pid"), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pass
            else:
                os.write(fd, str(os.getpid()).encode())
                os.close(fd)
                while True:
                    time.sleep(1)
        return super().step(action)


gym.register("HangsOnce-v0", entry_point=HangsOnce, max_episode_steps=200)
"""


@dataclass
class Cluster:
    address: str
    mods: Path  # the test envs' modules (on the cluster's PYTHONPATH)
    pid_dir: Path  # where HangsOnce writes its pid
    roles: Path  # OneFailsOneRuns' role files


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def with_path(env: dict, path: Path) -> dict:
    return {**env, "PYTHONPATH": os.pathsep.join(filter(None, [str(path), env.get("PYTHONPATH")]))}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    root = tmp_path_factory.mktemp("ray_backend")
    mods, pid_dir, roles = root / "mods", root / "pids", root / "roles"
    for d in (mods, pid_dir, roles):
        d.mkdir()
    (mods / "kippo_ray_env.py").write_text(HANGS_ONCE)
    (mods / "kippo_dies_env.py").write_text(DIES_ON_STEP)
    temp = tempfile.mkdtemp(prefix="kr", dir="/tmp")  # short: Ray's unix socket paths must fit in 107 bytes
    port, client_port, dashboard_port = free_ports(3)
    env = {**with_path(os.environ, mods), "KIPPO_TEST_PID_DIR": str(pid_dir), "KIPPO_TEST_ROLES": str(roles),
           "KIPPO_TEST_FAIL": "raises",
           # how long the raylet waits for its agents, `ray start` for the raylet: their defaults (15 s,
           # 60 s) are too short on a busy machine
           "RAY_agent_register_timeout_ms": "300000", "RAY_raylet_start_wait_time_s": "300"}
    log_path = Path(temp) / "head.log"
    with open(log_path, "w") as log:
        head = subprocess.Popen([RAY, "start", "--head", "--port", str(port), "--num-cpus", "2",
                                 "--include-dashboard=false", "--dashboard-port", str(dashboard_port),
                                 "--ray-client-server-port", str(client_port), "--temp-dir", temp,
                                 "--disable-usage-stats", "--block"],
                                env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 600
        while "will now block" not in log_path.read_text():
            assert head.poll() is None and time.monotonic() < deadline, _startup_logs(log_path, temp)
            time.sleep(0.5)
        yield Cluster(f"127.0.0.1:{port}", mods, pid_dir, roles)
    finally:
        _stop_group(head)
        shutil.rmtree(temp, ignore_errors=True)


def _startup_logs(log_path: Path, temp: str) -> str:
    """What `ray start` said, and the end of the raylet's log (why a node did not come up)."""
    raylet = Path(temp) / "session_latest" / "logs" / "raylet.err"
    tail = raylet.read_text(errors="replace")[-3000:] if raylet.exists() else "(no raylet.err)"
    return f"{log_path.read_text()[-3000:]}\n--- raylet.err:\n{tail}"


def _stop_group(head: subprocess.Popen) -> None:
    """This cluster's processes: `ray start --block` and all it started share its process group."""
    try:
        os.killpg(head.pid, signal.SIGTERM)
        head.wait(timeout=30)
        time.sleep(2)  # its children's own SIGTERM handlers
        os.killpg(head.pid, signal.SIGKILL)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(head.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    head.wait()


def kippo(cluster: Cluster, *args: str, cwd: Path = REPO) -> subprocess.Popen:
    """A `kippo` driver process (its env module importable, for the checks before any work)."""
    return subprocess.Popen([sys.executable, "-m", "kippo.cli", *args], cwd=cwd, env=with_path(os.environ, cluster.mods),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(p: subprocess.Popen, timeout: float = 900) -> tuple[int, str]:
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out + err


def run_dirs(out: Path) -> list[Path]:
    return sorted(out.glob("runs/*/*/s*"))


def assert_same_files(out: Path, ref: Path, allow_env_module=()) -> None:
    """Every run under `ref` has its twin under `out`, equal bit for bit (metrics but their
    timing columns; every tensor and number of the checkpoint)."""
    refs = run_dirs(ref)
    assert refs and [d.relative_to(out) for d in run_dirs(out)] == [d.relative_to(ref) for d in refs]
    for d in refs:
        assert_same_run(out / d.relative_to(ref), d, allow_env_module)


@pytest.mark.ray
@pytest.mark.slow
def test_compare_on_a_ray_cluster_writes_the_files_local_processes_write_and_a_rerun_skips_them(cluster, tmp_path):
    args = ["compare", "--env", "kippo/LinearSystem-v0", "--seeds", "1", "2", "--algos", "ppo", "kippo", *STEPS]
    assert cli_main([*args, "--out", str(tmp_path / "local")]) == 0
    # a relative --out: the tasks, whose working directory is the cluster's, get it made absolute
    code, text = finish(kippo(cluster, *args, "--out", "on_ray", "--jobs", "2", "--address", cluster.address,
                              cwd=tmp_path))
    assert code == 0, text[-4000:]
    out = tmp_path / "on_ray"
    assert_same_files(out, tmp_path / "local")
    assert set(pd.read_csv(out / "compare_runs.csv")["status"]) == {"trained"}
    mtimes = {d: (d / "metrics.csv").stat().st_mtime_ns for d in run_dirs(out)}

    code, text = finish(kippo(cluster, *args, "--out", str(out), "--address", cluster.address))
    assert code == 0, text[-4000:]
    assert set(pd.read_csv(out / "compare_runs.csv")["status"]) == {"skipped"}
    assert {d: (d / "metrics.csv").stat().st_mtime_ns for d in run_dirs(out)} == mtimes


@pytest.mark.ray
@pytest.mark.slow
def test_a_ray_worker_killed_mid_run_is_retried_and_resumes_to_an_uninterrupted_runs_files(cluster, tmp_path,
                                                                                          monkeypatch):
    """Two tasks (one seed each); the first to begin iteration 2 hangs there and is SIGKILLed. Ray
    retries its task, whose run_batch resumes the seed from its iteration-1 checkpoint; one
    command, exit status 0, and every file equals the uninterrupted local run's."""
    monkeypatch.syspath_prepend(str(cluster.mods))
    args = ["compare", "--env", "kippo_ray_env:HangsOnce-v0", "--seeds", "1", "2", "--algos", "kippo",
            "--checkpoint-every", "1", *STEPS]
    assert cli_main([*args, "--out", str(tmp_path / "local")]) == 0  # no KIPPO_TEST_PID_DIR here: nothing hangs
    out = tmp_path / "on_ray"
    driver = kippo(cluster, *args, "--out", str(out), "--jobs", "2", "--address", cluster.address)
    pid_file = cluster.pid_dir / "pid"
    deadline = time.monotonic() + 600
    while not (pid_file.exists() and pid_file.read_text()):
        assert driver.poll() is None and time.monotonic() < deadline, finish(driver)[1][-4000:]
        time.sleep(0.1)
    pid = int(pid_file.read_text())
    # it hangs in iteration 2's first step: its seed's checkpoint is iteration 1's
    assert 1 in [ckpt_mod.load(str(d), allow_env_module=["kippo_ray_env"])["iteration"] for d in run_dirs(out)
                 if (d / "checkpoints" / "latest.pt").exists()]
    os.kill(pid, signal.SIGKILL)
    code, text = finish(driver)
    assert code == 0, text[-4000:]
    assert sorted(pd.read_csv(out / "compare_runs.csv")["status"]) == ["resumed", "trained"]
    assert_same_files(out, tmp_path / "local", ["kippo_ray_env"])


@pytest.mark.ray
@pytest.mark.slow
def test_when_a_ray_task_raises_the_other_is_cancelled_keeps_its_checkpoint_and_the_failure_is_reported(cluster,
                                                                                                         tmp_path):
    """OneFailsOneRuns (tests/test_experiments.py): the task that steps first raises once the other
    has completed iteration 1; the other then waits for its stop, which ray.cancel delivers as
    KeyboardInterrupt: it saves iteration 1 and is not a failure."""
    out = tmp_path / "on_ray"
    code, text = finish(kippo(cluster, "compare", "--env", "kippo_dies_env:OneFailsOneRuns-v0", "--seeds", "1", "2",
                              "--algos", "ppo", "--steps", "192", "--no-progress", *TINY_ARGS, "--out", str(out),
                              "--jobs", "2", "--address", cluster.address))
    assert code == 1, text[-4000:]
    assert "1 job failed:" in text and "RuntimeError: simulated env failure" in text, text[-4000:]
    assert "run the same command again to continue" in text
    iterations = {d.name: ckpt_mod.load(str(d), allow_env_module=["kippo_dies_env"])["iteration"]
                  for d in run_dirs(out) if (d / "checkpoints" / "latest.pt").exists()}
    assert list(iterations.values()) == [1], iterations  # the stopped one, at its last completed iteration


@pytest.mark.ray
@pytest.mark.slow
def test_sweep_on_a_ray_cluster_trains_what_local_processes_train_and_grows_without_repeating(cluster, tmp_path):
    """`kippo sweep --address` (issue 49's path: a sweep on `ray start --head`): every trial's runs
    equal, bit for bit, the same configuration trained here by run_batch; a second command with
    one more trial trains only that one (finished trials are neither repeated nor touched)."""
    import json

    from kippo.experiments.runner import make_config, run_batch
    from kippo.experiments.sweep import read_results

    space = tmp_path / "space.json"
    space.write_text(json.dumps({"latent_dim": [8, 16], "w_pred_latent": {"low": 0.0, "high": 0.5, "step": 0.25}}))
    env = "kippo/LinearSystem-v0"
    args = ["sweep", "--envs", env, "--seeds", "1", "--space", str(space), "--no-baseline", "--out", "sweep",
            "--address", cluster.address, *STEPS]
    code, text = finish(kippo(cluster, *args, "--num-samples", "2", cwd=tmp_path))
    assert code == 0, text[-4000:]
    out = tmp_path / "sweep"
    res = read_results(str(out))
    assert len(res) == 2 and set(res["status"]) == {"ok"}, res
    trials = json.loads((out / "trials.json").read_text())
    overrides = json.loads((out / "sweep.json").read_text())["overrides"]
    for t in trials:
        ref = tmp_path / "local" / t["trial_id"]
        cfg = make_config(env, t["algo"], [1], 256, {**overrides, "spare_core": "off"}, **t["params"])
        run_batch(cfg, str(ref))
        assert_same_run(out / "runs" / t["trial_id"] / env.replace("/", "_") / "s1", ref / "s1")
    mtimes = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/*/s1/metrics.csv")}
    assert len(mtimes) == 2

    code, text = finish(kippo(cluster, *args, "--num-samples", "3", cwd=tmp_path))
    assert code == 0, text[-4000:]
    res = read_results(str(out))
    assert len(res) == 3 and set(res["status"]) == {"ok"} and res["trial_id"].nunique() == 3
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
