"""Fault tests (issue 14), small enough for CI: real `kippo train` processes killed at random
moments, interrupted with SIGINT, run into a full filesystem, or started twice on one run
directory. What must hold: the checkpoint that exists always loads, and resuming from it ends
bit-identical (metrics and every saved tensor) to a run that was never interrupted; a full disk
is a one-line error that keeps the previous checkpoint; a second writer is refused.

The children get SIGINT's default disposition back (preexec_fn): a shell's background job
starts with SIGINT ignored, and Python then never raises KeyboardInterrupt.
"""

from __future__ import annotations

import glob
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from kippo import checkpoint as ckpt_mod
from kippo.config import TrainConfig
from kippo.training import train

REPO = Path(__file__).resolve().parents[1]
N_ITER = 30
STEPS = 64
SMALL = dict(env_id="InvertedPendulum-v4", num_steps=STEPS, num_minibatches=4, update_epochs=1, hidden_size=16,
             latent_dim=8, progress=False, track_tensorboard=False, checkpoint_every=1)
CLI = ["--env-id", "InvertedPendulum-v4", "--num-steps", str(STEPS), "--num-minibatches", "4", "--update-epochs", "1",
       "--hidden-size", "16", "--latent-dim", "8", "--no-progress", "--no-track-tensorboard", "--checkpoint-every", "1"]
TIME_COLS = {"time_s", "sps", "rollout_s", "update_s"}


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The same run never interrupted (in this process)."""
    run = tmp_path_factory.mktemp("faults") / "reference"
    train(TrainConfig(run_dir=str(run), total_timesteps=STEPS * N_ITER, **SMALL))
    return run


def _default_sigint():
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def launch(tmp: Path, name: str, *args) -> subprocess.Popen:
    out = open(tmp / f"{name}.out", "w")
    err = open(tmp / f"{name}.err", "w")
    p = subprocess.Popen([sys.executable, "-m", "kippo.cli", "train", *map(str, args)], stdout=out, stderr=err,
                         cwd=REPO, preexec_fn=_default_sigint)
    p.out_path, p.err_path = tmp / f"{name}.out", tmp / f"{name}.err"
    return p


def wait_for_new_checkpoint(run: Path, proc: subprocess.Popen, after_ns: int = 0, timeout: float = 240) -> bool:
    """Until `proc` writes a checkpoint newer than `after_ns` (True) or exits (False)."""
    latest = run / "checkpoints" / "latest.pt"
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            if latest.stat().st_mtime_ns > after_ns:
                return True
        except FileNotFoundError:
            pass
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    raise AssertionError(f"no checkpoint after {timeout} s: {proc.err_path.read_text()[-2000:]}")


def rows(run: Path) -> list[dict]:
    import csv
    with open(run / "metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIME_COLS} for r in csv.DictReader(f)]


def tensors(ck: dict, prefix: str = "") -> dict:
    """Every tensor and number a checkpoint saves, flattened (times and versions left out)."""
    out = {}
    for k, v in ck.items():
        name = f"{prefix}{k}"
        if name in ("created", "versions", "train_state.elapsed_s", "config"):
            continue
        if isinstance(v, dict):
            out.update(tensors(v, name + "."))
        else:
            out[name] = v
    return out


def assert_same_run(run: Path, ref: Path, allow_env_module=()) -> None:
    assert rows(run) == rows(ref), "metrics differ from the uninterrupted run"
    a, b = (tensors(ckpt_mod.load(str(d), allow_env_module=allow_env_module)) for d in (run, ref))
    assert a.keys() == b.keys()
    for k in a:
        if torch.is_tensor(a[k]):
            assert torch.equal(a[k], b[k]), k
        else:
            assert a[k] == b[k], k


def wait_for_a_write_in_progress(run: Path, proc: subprocess.Popen, timeout: float = 60) -> bool:
    """Until a checkpoint's temp file exists (kippo.run.atomic writes it, then renames it over
    latest.pt): True, or False when `proc` exits or none was seen in time."""
    ckdir = run / "checkpoints"
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            if any(n.startswith(".tmp-") for n in os.listdir(ckdir)):
                return True
        except FileNotFoundError:
            pass
        if proc.poll() is not None:
            return False
        time.sleep(0.0005)  # a write takes milliseconds (fsync): this still sees it
    return False


@pytest.mark.slow
def test_sigkill_at_random_moments_leaves_a_checkpoint_that_loads_and_resumes_bit_identically(reference, tmp_path):
    """SIGKILL a run (one checkpoint per iteration) five times: twice at a random moment after one
    of its checkpoint writes (rollouts, updates and writes all get hit), three times the moment a
    checkpoint's temp file is seen (a write in progress). Each time the checkpoint there loads;
    the resumed run ends equal, bit for bit, to the uninterrupted one; the temp files the killed
    writes left are removed by the resumes."""
    run = tmp_path / "run"
    rng = random.Random(14)
    proc = launch(tmp_path, "first", "--run-dir", run, "--total-timesteps", STEPS * N_ITER, *CLI)
    seen, mtime, mid_write = [], 0, 0
    for round_ in range(5):
        if round_ < 2:
            if not wait_for_new_checkpoint(run, proc, mtime):
                break  # it finished before this kill
            time.sleep(rng.uniform(0.0, 0.12))
        elif not wait_for_a_write_in_progress(run, proc):
            break
        proc.kill()
        proc.wait()
        mid_write += any(n.startswith(".tmp-") for n in os.listdir(run / "checkpoints"))
        ck = ckpt_mod.load(str(run))  # the checkpoint that exists loads, whatever the kill interrupted
        assert not seen or ck["iteration"] >= seen[-1]
        seen.append(int(ck["iteration"]))
        mtime = (run / "checkpoints" / "latest.pt").stat().st_mtime_ns
        proc = launch(tmp_path, f"resume{round_}", "--resume", run, "--no-progress")
    assert proc.wait(timeout=300) == 0, proc.err_path.read_text()[-2000:]
    assert seen, "the run finished before the first kill"
    assert_same_run(run, reference)
    assert not glob.glob(str(run / "checkpoints" / ".tmp-*")) and not glob.glob(str(run / ".tmp-*"))
    print(f"killed {len(seen)} times, at iterations {seen}; {mid_write} kills left a half-written temp file")


@pytest.mark.slow
def test_sigint_then_resume_equals_uninterrupted_and_the_summary_is_the_checkpoints(reference, tmp_path):
    run = tmp_path / "run"
    proc = launch(tmp_path, "sigint", "--run-dir", run, "--total-timesteps", STEPS * N_ITER, *CLI)
    assert wait_for_new_checkpoint(run, proc)
    # held, then interrupted: the run cannot finish between the look and the signal, however busy
    # the machine (the pending SIGINT is handled as soon as it runs again)
    proc.send_signal(signal.SIGSTOP)
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGCONT)
    assert proc.wait(timeout=120) == 130, proc.err_path.read_text()[-2000:]
    out = proc.out_path.read_text()
    assert "interrupted: checkpoints saved" in out and "Traceback" not in proc.err_path.read_text()
    ck = ckpt_mod.load(str(run))
    assert 0 < ck["iteration"] < N_ITER and len(rows(run)) - ck["iteration"] in (0, 1)
    m = re.search(r"│\s*1\s*│\s*(\d+)\s*│\s*(\d+)\s*│\s*([-\d.]+)\s*│", out)
    assert m, out
    assert int(m.group(1)) == ck["global_step"] and int(m.group(2)) == ck["train_state"]["episodes"]
    assert m.group(3) == f"{ck['train_state']['ewma']:.2f}"
    train(TrainConfig(resume=[str(run)], progress=False))
    assert_same_run(run, reference)


FULL_DISK_SCRIPT = r'''
import contextlib, errno, glob, hashlib, io, json, os, shutil, sys
mnt, src, total = sys.argv[1], sys.argv[2], sys.argv[3]
run = os.path.join(mnt, "run")
shutil.copytree(src, run)
latest = os.path.join(run, "checkpoints", "latest.pt")
sha = lambda p: hashlib.sha256(open(p, "rb").read()).hexdigest()
before = sha(latest)
fd = os.open(os.path.join(mnt, "filler"), os.O_WRONLY | os.O_CREAT)
try:
    while True:
        os.write(fd, b"\0" * 65536)
except OSError as e:
    assert e.errno == errno.ENOSPC, e
size = os.fstat(fd).st_size
os.ftruncate(fd, max(0, size - 48 * 1024))  # room for config.json and a metrics row, not for a checkpoint
os.close(fd)
from kippo import checkpoint as ckpt_mod
from kippo.cli import main
err = io.StringIO()
with contextlib.redirect_stderr(err):
    rc = main(["train", "--resume", run, "--total-timesteps", total, "--no-progress"])
kept = sha(latest) == before
iteration = ckpt_mod.load(run)["iteration"]
temps = glob.glob(os.path.join(run, "checkpoints", ".tmp-*"))
os.unlink(os.path.join(mnt, "filler"))
with contextlib.redirect_stderr(io.StringIO()):
    rc2 = main(["train", "--resume", run, "--total-timesteps", total, "--no-progress"])
print(json.dumps({"rc": rc, "stderr": err.getvalue(), "kept": kept, "iteration": iteration, "temps": temps,
                  "rc2": rc2, "iteration2": ckpt_mod.load(run)["iteration"]}))
'''


@pytest.mark.slow
def test_full_disk_is_one_line_and_keeps_the_previous_checkpoint(reference, tmp_path):
    """A 4 MB tmpfs in a user and mount namespace of its own (`unshare -rm`: no root needed where
    unprivileged user namespaces are allowed), filled up to 48 KB: the resumed run's next
    checkpoint does not fit. One line, exit 2, the checkpoint unchanged, no temp file; with space
    again the same command continues."""
    if shutil.which("unshare") is None:
        pytest.skip("no `unshare` here: cannot make a small filesystem without root")
    mnt = tmp_path / "small"
    mnt.mkdir()
    script = tmp_path / "full_disk.py"
    script.write_text(FULL_DISK_SCRIPT)
    src = tmp_path / "src"
    shutil.copytree(reference, src)
    ck = torch.load(src / "checkpoints" / "latest.pt", weights_only=True)
    assert ck["iteration"] == N_ITER
    cmd = ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
           'mount -t tmpfs -o size=4m kippo-full "$1" || exit 77; exec "$2" "$3" "$1" "$4" "$5"', "sh",
           str(mnt), sys.executable, str(script), str(src), str(STEPS * (N_ITER + 2))]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=300)
    if r.returncode == 77 or (r.returncode != 0 and ("unshare" in r.stderr or "mount" in r.stderr)
                              and not r.stdout.strip()):
        pytest.skip(f"cannot mount a small tmpfs here (no root, no user namespaces?): "
                    f"{r.stderr.strip().splitlines()[-1] if r.stderr.strip() else r.returncode}")
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    lines = [ln for ln in res["stderr"].splitlines() if ln.strip()]
    assert res["rc"] == 2 and len(lines) == 1, res["stderr"]
    assert "no space left on the device" in lines[0] and "kept" in lines[0] and "Traceback" not in res["stderr"]
    assert res["kept"] and res["iteration"] == N_ITER and res["temps"] == []
    assert res["rc2"] == 0 and res["iteration2"] == N_ITER + 2, res


@pytest.mark.slow
def test_two_trainers_started_at_once_on_one_run_directory_one_is_refused(tmp_path):
    """Two `kippo train --run-dir D` started together (no checkpoint until the end, so only the
    lock can tell them apart): one exits 2 naming the other's pid; the other's metrics.csv holds
    each iteration once (1, 2, 3, ...), and after its Ctrl-C it matches its checkpoint."""
    run = tmp_path / "run"
    args = ("--run-dir", run, "--total-timesteps", STEPS * 5000, *CLI, "--checkpoint-every", "100000")
    procs = [launch(tmp_path, "a", *args), launch(tmp_path, "b", *args)]
    t0 = time.time()
    while all(p.poll() is None for p in procs):
        assert time.time() - t0 < 240, "neither trainer was refused"
        time.sleep(0.05)
    refused = next(p for p in procs if p.poll() is not None)
    winner = next(p for p in procs if p is not refused)
    err = refused.err_path.read_text()
    assert refused.returncode == 2, err
    assert len(err.strip().splitlines()) == 1 and f"in use by another kippo process (pid {winner.pid}" in err, err
    while not (run / "metrics.csv").exists() or len(rows(run)) < 2:  # the winner trains on
        assert winner.poll() is None, winner.err_path.read_text()[-2000:]
        time.sleep(0.05)
    winner.send_signal(signal.SIGINT)
    assert winner.wait(timeout=120) == 130, winner.err_path.read_text()[-2000:]
    its = [int(r["iteration"]) for r in rows(run)]
    # each iteration once; a Ctrl-C between an iteration's rows and its snapshot leaves one row past
    # the checkpoint, which a resume drops (metrics are written first so none is ever missing)
    assert its == list(range(1, len(its) + 1)) and its[-1] - ckpt_mod.load(str(run))["iteration"] in (0, 1)
