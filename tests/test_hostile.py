"""Hostile inputs (issue 14): what a user who opens other people's checkpoints, or types the
wrong thing, meets. One table of cases across `kippo train`, `eval`, `inspect`, `view`,
`compare`, `sweep` and `koopman_tools.load`; every case must

  - fail (non-zero exit status; for koopman_tools.load: a kippo error),
  - say so in one or two lines that name the problem (the case's `problem` pattern) and the fix,
  - show no traceback,
  - leave every file that existed before unchanged (hashed before and after),
  - and never let a payload run: no marker file appears (crafted pickles and env modules would
    create it), and `import this` never prints the Zen of Python.

The commands run in this process through kippo.cli.main (what the `kippo` script runs), so the
table stays fast; the few things only a real process shows (exit status of the script, an opted-in
module really imported, two trainers at once) are in the tests after the table and in
tests/test_faults.py. The checkpoints are one tiny real training (InvertedPendulum-v4, made once
per module) and files crafted from it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import re
import shutil
import signal
import socket
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
import torch

from conftest import tiny_config

REPO = Path(__file__).resolve().parents[1]
_PRELOADED = set(sys.modules)
EVIL_MODULE = """\
import os
import gymnasium as gym
open(os.environ["KIPPO_TEST_MARKER"], "w").write("evil_mod ran")
gym.register("EvilPendulum-v0", entry_point="gymnasium.envs.mujoco.inverted_pendulum_v4:InvertedPendulumEnv",
             max_episode_steps=1000)
"""
ZEN = "Beautiful is better than ugly"
# a fix is an instruction: one of these verbs (or "--flag") in the message
FIX = re.compile(r"\b(pass|use|choose|give|delete|wait|stop|free|retrain|install|leave|continue|write|"
                 r"do not|must be|evaluate|resume)\b|--[a-z]", re.I)


# ---- fixtures ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """One tiny KIPPO run (2 iterations of 64 steps): every crafted checkpoint starts from it."""
    from kippo.training import train

    root = tmp_path_factory.mktemp("hostile_trained")
    (res,) = train(tiny_config(root))
    return Path(res.run_dir)


@dataclass
class Ctx:
    root: Path  # this case's folder (everything in it is hashed)
    trained: Path  # the shared trained run (hashed too: nothing may touch it)
    marker: Path  # a payload would create this
    holders: list

    def run_copy(self, name: str = "run") -> Path:
        dst = self.root / name
        shutil.copytree(self.trained, dst)
        return dst

    def raw(self) -> dict:
        """The trained checkpoint as plain data, to edit."""
        return torch.load(self.trained / "checkpoints" / "latest.pt", weights_only=True)

    def edited_run(self, edit: Callable[[dict], None], name: str = "run") -> Path:
        """A copy of the trained run whose checkpoint `edit` changed (still weights-only valid)."""
        run = self.run_copy(name)
        ck = self.raw()
        edit(ck)
        torch.save(ck, run / "checkpoints" / "latest.pt")
        return run

    def file(self, name: str, data: bytes) -> Path:
        p = self.root / name
        p.write_bytes(data)
        return p

    def hold(self, directory: Path) -> int:
        """Another process holds `directory` (kippo.run.locking), as a running kippo would; its pid."""
        code = ("import sys, time\nfrom kippo.run.locking import acquire\nacquire(sys.argv[1], 'directory')\n"
                "print('held', flush=True)\ntime.sleep(300)\n")
        p = subprocess.Popen([sys.executable, "-c", code, str(directory)], stdout=subprocess.PIPE, text=True,
                             cwd=REPO)
        self.holders.append(p)
        assert p.stdout.readline().strip() == "held"
        return p.pid


def _evil_module_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("evil_modules")
    (d / "evil_mod.py").write_text(EVIL_MODULE)
    return d


@pytest.fixture(scope="module")
def evil_dir(tmp_path_factory):
    return _evil_module_dir(tmp_path_factory)


# ---- payloads -----------------------------------------------------------------------------------

class _Call:
    """Pickles as a call of `fn(*args)`: what an attacker puts in a .pt file."""

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


def _touch(marker: Path) -> str:
    return f"touch {marker}"


def pickle_ckpt(ctx: Ctx, name: str, payload) -> Path:
    p = ctx.root / name
    torch.save({"format": "kippo-checkpoint", "format_version": 1, "model": payload}, p)
    return p


def legacy_bytes(obj) -> bytes:
    """obj in torch's legacy (pre-1.6, non-zip) format, which torch >= 2.16 refuses unread."""
    buf = io.BytesIO()
    torch.save(obj, buf, _use_new_zipfile_serialization=False)
    return buf.getvalue()


def in_run(ctx: Ctx, data: bytes | None = None, obj=None) -> Path:
    """A copy of the trained run whose latest.pt is replaced by `data` bytes or `obj` (torch.save)."""
    run = ctx.run_copy()
    p = run / "checkpoints" / "latest.pt"
    if obj is not None:
        torch.save(obj, p)
    else:
        p.write_bytes(data)
    return run


def truncated(ctx: Ctx, n: int | None = None) -> bytes:
    b = (ctx.trained / "checkpoints" / "latest.pt").read_bytes()
    return b[: (len(b) // 2 if n is None else n)]


def evil_id(ck: dict, env_id: str = "evil_mod:EvilPendulum-v0", where: str = "both") -> None:
    if where in ("both", "env"):
        ck["env"]["id"] = env_id
    if where in ("both", "config"):
        ck["config"]["env_id"] = env_id


def _drop(path: str) -> Callable[[dict], None]:
    def edit(ck):
        *head, last = path.split(".")
        d = ck
        for k in head:
            d = d[k]
        del d[last]
    return edit


def _set(path: str, value) -> Callable[[dict], None]:
    def edit(ck):
        *head, last = path.split(".")
        d = ck
        for k in head:
            d = d[k]
        d[last] = value
    return edit


def _busy_port() -> tuple[socket.socket, int]:
    """A listening socket on 127.0.0.1:65535 (the last port: nothing above it to move to)."""
    s = socket.socket()
    try:
        s.bind(("127.0.0.1", 65535))
        s.listen()
    except OSError:  # something else already holds it: busy either way
        s.close()
        s = None
    return s, 65535


# ---- commands -------------------------------------------------------------------------------------

def EVAL(path, *extra):
    return ["eval", str(path), "--episodes", "1", *extra]


def INSPECT(ctx, path, *extra):
    return ["inspect", str(path), "--out", str(ctx.root / "inspect_out"), "--episodes", "3", "--no-progress", *extra]


def VIEW(path, *extra):
    return ["view", str(path), "--episodes", "1", "--no-baselines", *extra]


def RESUME(path, *extra):
    return ["train", "--resume", str(path), "--no-progress", *extra]


def TRAIN(ctx, *extra, run_dir=None):
    return ["train", "--run-dir", str(run_dir or ctx.root / "new_run"), "--no-progress", "--no-track-tensorboard",
            "--total-timesteps", "128", "--num-steps", "64", "--num-minibatches", "4", "--update-epochs", "1",
            "--hidden-size", "16", *extra]


def COMPARE(ctx, *extra, out=None, env="InvertedPendulum-v4", seeds=("1",)):
    return ["compare", "--env", env, "--seeds", *seeds, "--steps", "64", "--algos", "ppo",
            "--out", str(out or ctx.root / "cmp"), "--no-progress", "--num-steps", "64", "--num-minibatches", "4",
            "--update-epochs", "1", "--hidden-size", "16", *extra]


def SWEEP(ctx, *extra, out=None, envs=("InvertedPendulum-v4",)):
    return ["sweep", "--envs", *envs, "--seeds", "1", "--num-samples", "1", "--steps", "64", "--no-baseline",
            "--out", str(out or ctx.root / "sw"), "--no-progress", "--num-steps", "64", "--num-minibatches", "4",
            *extra]


def LOAD(path, **kw):
    return ("load", str(path), kw)


def _stale_run(ctx: Ctx) -> Path:
    d = ctx.root / "stale"
    d.mkdir()
    shutil.copy(ctx.trained / "metrics.csv", d / "metrics.csv")
    return d


def _busy_compare_out(ctx: Ctx) -> Path:
    out = ctx.root / "cmp_busy"
    out.mkdir()
    (out / "compare.md").write_text("# results of the other process\n")
    return out


def _space(ctx: Ctx, name: str, text: str) -> Path:
    p = ctx.root / name
    p.write_text(text)
    return p


@dataclass
class Case:
    id: str
    command: str  # for the table in the report: train / eval / inspect / view / compare / sweep / load
    make: Callable[[Ctx], object]  # builds its files in ctx.root; returns argv or LOAD(...)
    problem: str  # regex the message must match (names the problem)
    check: Callable[[Ctx], None] | None = None  # anything else that must hold afterwards


CASES = [
    # -- crafted pickles: code that would run on load
    Case("pickle-os-system", "eval", lambda c: EVAL(pickle_ckpt(c, "e.pt", _Call(os.system, _touch(c.marker)))),
         r"pickled Python code.*posix\.system"),
    Case("pickle-legacy-format", "inspect",
         lambda c: INSPECT(c, c.file("l.pt", pickle.dumps(_Call(os.system, _touch(c.marker)), protocol=2))),
         r"pickled Python code.*posix\.system"),
    Case("pickle-legacy-protocol-4", "load",
         lambda c: LOAD(c.file("l4.pt", pickle.dumps({"w": [_Call(subprocess.Popen, ["touch", str(c.marker)])]},
                                                     protocol=4))), r"pickled Python code.*subprocess\.Popen"),
    Case("legacy-torch-format-numpy", "eval",
         lambda c: EVAL(c.file("ln.pt", legacy_bytes({"w": __import__("numpy").zeros(3)}))),
         r"pickled Python code.*numpy"),
    Case("legacy-torch-format-tensors", "load",
         lambda c: LOAD(c.file("lt.pt", legacy_bytes({"format": "kippo-checkpoint", "w": torch.zeros(2)}))),
         r"legacy non-zip format|format version"),  # torch >= 2.16 refuses it unread; older torch reads it
    Case("pickle-builtins-eval", "view",
         lambda c: VIEW(pickle_ckpt(c, "v.pt", _Call(eval, f"open({str(c.marker)!r}, 'w')"))), r"pickled Python code"),
    Case("pickle-subprocess", "load",
         lambda c: LOAD(pickle_ckpt(c, "s.pt", _Call(subprocess.Popen, ["touch", str(c.marker)]))),
         r"pickled Python code.*Popen"),
    Case("pickle-inside-real-checkpoint", "train",
         lambda c: RESUME(in_run(c, obj={**c.raw(), "versions": _Call(os.system, _touch(c.marker))})),
         r"pickled Python code.*posix\.system"),
    Case("pickle-exec-in-nested-field", "eval",
         lambda c: EVAL(pickle_ckpt(c, "x.pt", {"w": [_Call(exec, f"open({str(c.marker)!r}, 'w')")]})),
         r"pickled Python code"),
    Case("pickled-numpy-object", "eval",
         lambda c: EVAL(pickle_ckpt(c, "n.pt", __import__("numpy").zeros(3))), r"pickled Python code.*numpy"),
    # -- empty, truncated, foreign files
    Case("empty-file", "eval", lambda c: EVAL(c.file("empty.pt", b"")), r"is empty \(0 bytes\)"),
    Case("empty-file", "inspect", lambda c: INSPECT(c, c.file("empty.pt", b"")), r"is empty"),
    Case("empty-latest-in-run", "train", lambda c: RESUME(in_run(c, b"")), r"is empty"),
    Case("empty-file", "load", lambda c: LOAD(c.file("empty.pt", b"")), r"is empty"),
    Case("truncated-half", "eval", lambda c: EVAL(c.file("t.pt", truncated(c))), r"not a readable kippo checkpoint"),
    Case("truncated-half", "view", lambda c: VIEW(c.file("t.pt", truncated(c))), r"not a readable kippo checkpoint"),
    Case("truncated-100-bytes", "load", lambda c: LOAD(c.file("t.pt", truncated(c, 100))), r"not a readable"),
    Case("png-bytes", "inspect", lambda c: INSPECT(c, c.file("img.pt", b"\x89PNG\r\n\x1a\n" + b"\0" * 64)),
         r"not a readable"),
    Case("text-file", "eval", lambda c: EVAL(c.file("notes.pt", b"this is not a checkpoint\n")), r"not a readable"),
    Case("foreign-torch-file", "load", lambda c: LOAD(_torch_file(c, {"weights": torch.zeros(3)})),
         r"not a kippo checkpoint"),
    Case("json-file", "view", lambda c: VIEW(c.file("cfg.pt", json.dumps({"a": 1}).encode())), r"not a readable"),
    Case("dir-without-checkpoint", "eval", lambda c: EVAL(_mkdir(c, "plain")), r"directory without checkpoints"),
    Case("missing-path", "eval", lambda c: EVAL(c.root / "nope.pt"), r"no such checkpoint"),
    # -- format versions and completeness (the one validator)
    Case("version-string-1", "load", lambda c: LOAD(_edited(c, _set("format_version", "1"))),
         r"version '1' \(str\)"),
    Case("version-2", "eval", lambda c: EVAL(_edited(c, _set("format_version", 2))), r"format version 2;"),
    Case("version-true", "eval", lambda c: EVAL(_edited(c, _set("format_version", True))), r"version True \(bool\)"),
    Case("missing-actor-logstd", "eval", lambda c: EVAL(_edited(c, _drop("model.actor_critic.actor_logstd"))),
         r"actor_logstd"),
    Case("missing-obs-norm", "train", lambda c: RESUME(_edited(c, _drop("obs_norm"))), r"obs_norm is missing"),
    Case("missing-train-state", "train", lambda c: RESUME(_edited(c, _drop("train_state"))),
         r"train_state is missing"),
    Case("edited-latent-dim", "eval", lambda c: EVAL(_edited(c, _set("spec.latent_dim", 7))), r"spec\.latent_dim"),
    Case("edited-obs-dim", "inspect", lambda c: INSPECT(c, _edited(c, _set("env.obs_dim", 5))),
         r"obs_norm\.mean has shape"),
    Case("dt-zero", "inspect", lambda c: INSPECT(c, _edited(c, _set("env.dt", 0.0))), r"env\.dt is 0\.0"),
    Case("obs-variance-negative", "eval",
         lambda c: EVAL(_edited(c, lambda ck: ck["obs_norm"].__setitem__("var", -ck["obs_norm"]["var"]))),
         r"negative or non-finite variances"),
    Case("model-is-a-list", "load", lambda c: LOAD(_edited(c, _set("model", [1, 2]))), r"model is a list"),
    Case("rng-state-garbage", "train", lambda c: RESUME(_edited(c, _set("rng.torch", torch.zeros(3, dtype=torch.uint8)))),
         r"rng\.torch"),
    Case("unknown-algo", "eval", lambda c: EVAL(_edited(c, _set("algo", "sac"))), r"algo"),
    # -- env ids that would import (run) a module
    Case("env-module", "eval", lambda c: EVAL(_edited(c, evil_id)), r"would import and run the Python module 'evil_mod'"),
    Case("env-module", "train", lambda c: RESUME(_edited(c, evil_id)), r"module 'evil_mod'"),
    Case("env-module", "inspect", lambda c: INSPECT(c, _edited(c, evil_id)), r"module 'evil_mod'"),
    Case("env-module", "view", lambda c: VIEW(_edited(c, evil_id)), r"module 'evil_mod'"),
    Case("env-module", "load", lambda c: LOAD(_edited(c, evil_id)), r"module 'evil_mod'"),
    Case("env-module-this-zen", "eval", lambda c: EVAL(_edited(c, lambda ck: evil_id(ck, "this:Zen-v0"))),
         r"module 'this'"),
    Case("env-module-only-in-config", "train", lambda c: RESUME(_edited(c, lambda ck: evil_id(ck, where="config"))),
         r"config\.env_id"),
    Case("env-module-other-opt-in", "eval", lambda c: EVAL(_edited(c, evil_id), "--allow-env-module", "other_mod"),
         r"module 'evil_mod'"),
    Case("env-module-other-opt-in", "load",
         lambda c: LOAD(_edited(c, evil_id), allow_env_module=["evil"]), r"module 'evil_mod'"),
    # -- bad training values
    Case("learning-rate-nan", "train", lambda c: TRAIN(c, "--learning-rate", "nan"), r"--learning-rate nan"),
    Case("w-rec-nan", "train", lambda c: TRAIN(c, "--w-rec", "nan"), r"--w-rec nan: must be a finite"),
    Case("w-rec-inf", "train", lambda c: TRAIN(c, "--w-rec", "inf"), r"--w-rec inf"),
    Case("ent-coef-nan", "train", lambda c: TRAIN(c, "--ent-coef", "nan"), r"--ent-coef nan"),
    Case("max-grad-norm-0", "train", lambda c: TRAIN(c, "--max-grad-norm", "0"), r"--max-grad-norm 0\.0: must be > 0"),
    Case("max-grad-norm-negative", "train", lambda c: TRAIN(c, "--max-grad-norm", "-1"), r"--max-grad-norm -1"),
    Case("clip-coef-negative", "train", lambda c: TRAIN(c, "--clip-coef", "-1"), r"--clip-coef -1"),
    Case("seed-negative", "train", lambda c: TRAIN(c, "--seed", "-3"), r"--seed -3: give a non-negative"),
    Case("env-id-missing-module", "train", lambda c: TRAIN(c, "--env-id", "nosuchmod:X-v0"),
         r"cannot import the module 'nosuchmod'"),
    Case("env-id-two-colons", "train", lambda c: TRAIN(c, "--env-id", "a:b:C-v0"), r"not a gymnasium environment id"),
    Case("resume-smaller-budget", "train", lambda c: RESUME(c.run_copy(), "--total-timesteps", "64"),
         r"has already trained 128 steps"),
    Case("resume-an-export", "train",
         lambda c: RESUME(in_run(c, obj=__import__("kippo.checkpoint").checkpoint.export(c.raw()))),
         r"exported checkpoint .* cannot be resumed"),
    Case("resume-loose-file", "train", lambda c: RESUME(_loose(c)), r"not in a run directory's checkpoints/",
         check=lambda c: _nothing_written_into(c.root)),
    Case("stale-metrics-no-checkpoint", "train", lambda c: TRAIN(c, run_dir=_stale_run(c)),
         r"holds metrics\.csv.*stopped before its first checkpoint"),
    Case("existing-checkpoint", "train", lambda c: TRAIN(c, run_dir=c.run_copy()), r"already holds a checkpoint"),
    Case("run-dir-is-a-file", "train", lambda c: TRAIN(c, run_dir=c.file("afile", b"keep me")), r"is a file"),
    Case("concurrent-writer", "train", lambda c: _busy(c, lambda d: TRAIN(c, run_dir=d), _mkdir(c, "busy")),
         r"in use by another kippo process \(pid {pid}"),
    Case("lock-file-is-a-symlink", "train", lambda c: RESUME(_lock_symlink(c)), r"\.kippo\.lock is a symbolic link"),
    Case("env-state-wrong-size", "train",
         lambda c: RESUME(_edited(c, _set("env_state.mujoco_state", torch.zeros(3, dtype=torch.float64)))),
         r"checkpoint does not fit"),
    Case("concurrent-resume", "train", lambda c: _busy(c, RESUME, c.run_copy()),
         r"in use by another kippo process \(pid {pid}"),
    # -- command options
    Case("episodes-0", "eval", lambda c: EVAL(c.trained, "--episodes", "0"), r"--episodes 0"),
    Case("seed-negative", "eval", lambda c: EVAL(c.trained, "--seed", "-1"), r"--seed -1: give a non-negative"),
    Case("device-nonsense", "eval", lambda c: EVAL(c.trained, "--device", "tpu"), r"--device 'tpu': use cpu"),
    Case("device-nonsense", "inspect", lambda c: INSPECT(c, c.trained, "--device", "gpu0"), r"--device 'gpu0'"),
    Case("seed-negative", "view", lambda c: VIEW(c.trained, "--seed", "-5"), r"--seed -5"),
    Case("control-episodes-0", "inspect", lambda c: INSPECT(c, c.trained, "--control-episodes", "0"),
         r"--control-episodes 0"),
    Case("h-max-0", "inspect", lambda c: INSPECT(c, c.trained, "--h-max", "0"), r"--h-max 0"),
    Case("busy-last-port", "view", lambda c: _busy_port_case(c), r"--port 65535: ports 65535\.\.65535 are all busy"),
    Case("host-not-this-machine", "view", lambda c: VIEW(c.trained, "--host", "203.0.113.250"),
         r"--host 203\.0\.113\.250: not an address of this machine"),
    Case("pickled-trajectories", "view",
         lambda c: VIEW(c.trained, "--trajectories", str(_pickled_npz(c))), r"not a saved Trajectories file"),
    Case("env-kwargs-not-the-envs", "eval",
         lambda c: EVAL(_edited(c, _set("env.kwargs", {"xml_file": "/etc/passwd"}))), r"cannot make environment"),
    Case("port-out-of-range", "view", lambda c: VIEW(c.trained, "--port", "70000"), r"--port 70000"),
    # -- experiments
    Case("concurrent-compare", "compare", lambda c: _busy(c, lambda d: COMPARE(c, out=d), _busy_compare_out(c)),
         r"experiment directory .* in use by another kippo process \(pid {pid}"),
    Case("seed-directory-held", "compare", lambda c: _busy(c, lambda d: COMPARE(c, out=c.root / "cmp2"), _seed_dir(c)),
         r"run directory .*s1' is in use by another kippo process \(pid {pid}"),
    Case("learning-rate-nan", "compare", lambda c: COMPARE(c, "--learning-rate", "nan"), r"--learning-rate nan"),
    Case("env-id-missing-module", "compare", lambda c: COMPARE(c, env="nosuchmod:X-v0"),
         r"cannot import the module 'nosuchmod'"),
    Case("duplicate-seeds", "compare", lambda c: COMPARE(c, seeds=("1", "1")), r"seeds must be distinct"),
    Case("concurrent-sweep", "sweep", lambda c: _busy(c, lambda d: SWEEP(c, out=d), _mkdir(c, "sw_busy")),
         r"sweep directory .* in use by another kippo process \(pid {pid}"),
    Case("num-samples-negative", "sweep", lambda c: SWEEP(c, "--num-samples", "-1"), r"--num-samples -1"),
    Case("env-id-missing-module", "sweep", lambda c: SWEEP(c, envs=("nosuchmod:X-v0",)),
         r"cannot import the module 'nosuchmod'"),
    Case("space-yaml-python-tag", "sweep",
         lambda c: SWEEP(c, "--space", str(_space(c, "s.yaml", f"latent_dim: !!python/object/apply:os.system "
                                                                   f"['touch {c.marker}']\n"))),
         r"cannot parse it as YAML"),
    Case("space-empty-file", "sweep", lambda c: SWEEP(c, "--space", str(_space(c, "e.yaml", ""))),
         r"non-empty mapping"),
    Case("space-huge-grid", "sweep",
         lambda c: SWEEP(c, "--space", str(_space(c, "h.yaml", "w_rec: {low: 0, high: 1, step: 1.0e-9}\n"))),
         r"values from low, high and step; at most"),
    Case("space-low-not-a-number", "sweep",
         lambda c: SWEEP(c, "--space", str(_space(c, "n.yaml", "w_rec: {low: abc, high: 1}\n"))), r"must be numbers"),
]


def _torch_file(ctx: Ctx, obj) -> Path:
    p = ctx.root / "foreign.pt"
    torch.save(obj, p)
    return p


def _mkdir(ctx: Ctx, name: str) -> Path:
    d = ctx.root / name
    d.mkdir(exist_ok=True)
    return d


def _edited(ctx: Ctx, edit) -> Path:
    return ctx.edited_run(edit)


def _loose(ctx: Ctx) -> Path:
    """A checkpoint file lying loose in a folder (resuming it would write into its grandparent)."""
    d = _mkdir(ctx, "loose")
    p = d / "model.pt"
    shutil.copy(ctx.trained / "checkpoints" / "latest.pt", p)
    return p


def _lock_symlink(ctx: Ctx) -> Path:
    """A run from elsewhere whose lock file links to a file of the user's (locking must not truncate it)."""
    run = ctx.run_copy()
    precious = ctx.file("precious.txt", b"the user's notes\n")
    (run / ".kippo.lock").unlink()
    (run / ".kippo.lock").symlink_to(precious)
    return run


def _nothing_written_into(folder: Path) -> None:
    made = [n for n in ("config.json", "metrics.csv", "episodes.csv", "checkpoints") if (folder / n).exists()]
    assert not made, f"resume wrote {made} into {folder}"


def _seed_dir(ctx: Ctx) -> Path:
    """The seed directory a compare on cmp2 would train in, with a file of its own."""
    d = ctx.root / "cmp2" / "runs" / "InvertedPendulum-v4" / "ppo" / "s1"
    d.mkdir(parents=True)
    (d / "metrics.csv").write_text("iteration\n1\n")
    return d


def _pickled_npz(ctx: Ctx) -> Path:
    import numpy as np
    p = ctx.root / "traj.npz"
    np.savez(p, obs=np.array([_Call(os.system, _touch(ctx.marker))], dtype=object))
    return p


def _busy(ctx: Ctx, command, directory: Path):
    ctx.pid = ctx.hold(directory)
    return command(directory)


def _busy_port_case(ctx: Ctx):
    s, port = _busy_port()
    ctx.holders.append(s)
    return VIEW(ctx.trained, "--port", str(port))


# ---- the runner -----------------------------------------------------------------------------------

def tree_hashes(*roots: Path) -> dict[str, str]:
    out = {}
    for root in roots:
        for dirpath, _, files in os.walk(root):
            for name in files:
                p = os.path.join(dirpath, name)
                if os.path.islink(p):
                    continue
                with open(p, "rb") as f:
                    out[p] = hashlib.sha256(f.read()).hexdigest()
    return out


class _TooLong(Exception):
    pass


def run_command(spec, capsys) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `kippo ARGV` run in this process (or of koopman_tools.load,
    whose kippo errors count as exit status 2 with the message on stderr). A Python exception
    escaping is a traceback: it fails the case. A command that runs on (a viewer that starts
    serving) is stopped after 120 s and fails the case."""
    from kippo.errors import CheckpointError
    from kippo.cli import main
    from kippo.errors import ConfigError
    from kippo.errors import EnvError

    def too_long(*_):
        raise _TooLong("the command was still running after 120 s: the input was accepted")

    old = signal.signal(signal.SIGALRM, too_long)
    signal.alarm(120)
    try:
        with warnings.catch_warnings(record=True):  # warnings are not the message
            if isinstance(spec, tuple) and spec[0] == "load":
                import koopman_tools
                try:
                    koopman_tools.load(spec[1], **spec[2])
                    rc, msg = 0, ""
                except (CheckpointError, ConfigError, EnvError) as e:
                    rc, msg = 2, f"koopman_tools.load: error: {e}\n"
                sys.stderr.write(msg)
            else:
                try:
                    rc = main(list(spec))
                except SystemExit as e:  # tyro's parse errors
                    rc = e.code if isinstance(e.code, int) else 1
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize("case", CASES, ids=[f"{c.command}:{c.id}" for c in CASES])
def test_hostile_input_is_refused_cleanly(case: Case, trained, evil_dir, tmp_path, capsys, monkeypatch):
    marker = tmp_path / "PAYLOAD_RAN"
    monkeypatch.setenv("KIPPO_TEST_MARKER", str(marker))
    monkeypatch.syspath_prepend(str(evil_dir))  # evil_mod is importable: only kippo's refusal keeps it out
    monkeypatch.chdir(tmp_path)
    ctx = Ctx(root=tmp_path / "case", trained=trained, marker=marker, holders=[])
    ctx.root.mkdir()
    ctx.pid = None
    try:
        spec = case.make(ctx)
        before = tree_hashes(ctx.root, trained)
        rc, out, err = run_command(spec, capsys)
    finally:
        for h in ctx.holders:
            if isinstance(h, subprocess.Popen):
                h.kill()
                h.wait()
            else:
                h.close()
    after = tree_hashes(ctx.root, trained)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    problem = case.problem.replace("{pid}", str(ctx.pid))
    assert rc not in (0, None), f"accepted (exit {rc}); stdout: {out[-500:]!r}"
    assert "Traceback" not in out + err, err[-2000:]
    assert 1 <= len(lines) <= 2, f"{len(lines)} lines on stderr:\n{err}"
    assert re.search(problem, err), f"the message does not name the problem ({problem!r}):\n{err}"
    assert FIX.search(err.split(": error: ", 1)[-1]), f"the message names no fix:\n{err}"
    assert "Re-running" not in err and "weights_only` set to `False" not in err, err
    changed = [p for p, h in before.items() if after.get(p) != h]
    assert not changed, f"files changed or lost: {changed}"
    assert not marker.exists(), "a payload ran: the marker file exists"
    assert ZEN not in out + err, "`import this` ran"
    assert "evil_mod" not in sys.modules
    assert "this" not in sys.modules or "this" in _PRELOADED
    if case.check is not None:
        case.check(ctx)


def test_the_table_covers_every_command_with_at_least_40_cases():
    assert len(CASES) >= 40
    assert {c.command for c in CASES} >= {"train", "eval", "inspect", "view", "compare", "sweep", "load"}


# ---- beside the table: what needs a real process, or checks what was done ----------------------------

def _kippo(*args, env=None, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kippo.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env={**os.environ, **(env or {})}, timeout=timeout)


def test_env_module_refused_by_the_real_command_and_run_only_when_named(trained, evil_dir, tmp_path):
    """The `kippo` process itself: refused (exit 2, one line, nothing imported); with
    --allow-env-module evil_mod the user's opt-in really imports it (the marker appears) and the
    evaluation runs: so the refusal above is kippo's doing, not an accident of sys.path."""
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    ck = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    evil_id(ck)
    torch.save(ck, run / "checkpoints" / "latest.pt")
    marker = tmp_path / "PAYLOAD_RAN"
    env = {"PYTHONPATH": f"{evil_dir}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
           "KIPPO_TEST_MARKER": str(marker)}
    refused = _kippo("eval", run, "--episodes", "1", env=env)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr, refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1 and "--allow-env-module evil_mod" in refused.stderr
    assert not marker.exists()
    allowed = _kippo("eval", run, "--episodes", "1", "--allow-env-module", "evil_mod", env=env)
    assert allowed.returncode == 0, allowed.stderr
    assert marker.exists(), "the opt-in did not import the module"


def test_orphan_temp_files_are_removed_by_the_next_writer(trained, tmp_path):
    """A SIGKILL mid-save leaves checkpoints/.tmp-*.pt; the process that next holds the run
    (here a resume that trains one more iteration) removes them, and only then."""
    from kippo import checkpoint as ckpt_mod
    from kippo.config import TrainConfig
    from kippo.training import train

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    orphan = run / "checkpoints" / ".tmp-killed.pt"
    orphan.write_bytes(b"\0" * 1000)
    assert ckpt_mod.remove_orphan_temps(str(run)) == [] and orphan.exists()  # not held: never touched
    train(TrainConfig(resume=[str(run)], total_timesteps=192, progress=False))
    assert not orphan.exists()
    assert ckpt_mod.load(str(run))["iteration"] == 3


def test_checkpoints_get_the_umask_mode(trained):
    """A checkpoint is as readable as any file the user creates (mkstemp's 0600 is not kept): the
    analysis tools of colleagues read it."""
    mask = os.umask(0)
    os.umask(mask)
    mode = os.stat(trained / "checkpoints" / "latest.pt").st_mode & 0o777
    assert mode == 0o666 & ~mask, oct(mode)


def test_inspect_says_when_the_episodes_are_shorter_than_h_max(trained, tmp_path):
    """An untrained pendulum falls within a few dozen steps: CTE(500) has no window. The headline
    says so and gives the longest horizon that has one, instead of a bare NaN."""
    import math

    from koopman_tools.report import inspect

    res = inspect(str(trained), str(tmp_path / "insp"), episodes=3, h_max=500, progress=False,
                  console=__import__("rich.console").console.Console(file=io.StringIO()))
    h = res.summary["headline"]
    assert math.isnan(h["cte_500"]["learned"])
    assert "CTE(500) is undefined" in h["note"] and "longest horizon with windows is" in h["note"]
    longest = int(h["note"].rsplit(" ", 1)[1])
    assert 1 <= longest < 500 and math.isfinite(h[f"cte_{longest}"]["learned"])


def test_interrupted_summary_reports_the_checkpoint_not_the_partial_iteration(tiny, tmp_path):
    """Ctrl-C mid-iteration: the summary's numbers are those of the checkpoint (the last completed
    iteration), CTE included."""
    from kippo import checkpoint as ckpt_mod
    from kippo.training import train

    calls = {"n": 0}

    def stop(iteration, rows):
        calls["n"] += 1
        if iteration == 2:
            raise KeyboardInterrupt

    (res,) = train(tiny(total_timesteps=64 * 4, checkpoint_every=1), callback=stop)
    ck = ckpt_mod.load(res.run_dir)
    assert res.interrupted and res.global_step == ck["global_step"] == 128
    assert res.final_ewma == ck["train_state"]["ewma"] and res.episodes == ck["train_state"]["episodes"]
    assert res.cte == res.history[-1]["cte"]


def test_view_on_every_interface_warns_and_lists_the_real_addresses(trained):
    """--host 0.0.0.0: a warning that anyone who can reach the machine can connect, and the URLs of
    every interface (what the kernel reports), each of which answers."""
    import urllib.request

    from viz.cli import ViewConfig, build_viewer
    from viz.net import exposure_warning, interface_addresses, listen_urls

    assert exposure_warning("127.0.0.1", 8080) == ""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    v = build_viewer(ViewConfig(checkpoint=str(trained), port=port, host="0.0.0.0", episodes=1, baselines=False))
    try:
        warning = exposure_warning("0.0.0.0", v.port)
        assert "without authentication" in warning and "anyone who can reach this machine" in warning
        urls = listen_urls("0.0.0.0", v.port)
        assert urls[0] == f"http://127.0.0.1:{v.port}" and len(urls) == len(interface_addresses())
        for url in urls:
            with urllib.request.urlopen(url, timeout=10) as r:
                assert r.status == 200, url
    finally:
        v.stop()


def test_kippo_view_on_every_interface_prints_the_warning_and_every_address(trained, tmp_path):
    """The real command: `kippo view --host 0.0.0.0` warns on stderr and prints one URL per
    interface address the kernel reports (not just 127.0.0.1); Ctrl-C stops it cleanly."""
    import time

    from viz.net import interface_addresses

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out, err = tmp_path / "view.out", tmp_path / "view.err"
    with open(out, "w") as fo, open(err, "w") as fe:
        p = subprocess.Popen([sys.executable, "-m", "kippo.cli", "view", str(trained), "--host", "0.0.0.0", "--port",
                              str(port), "--episodes", "1", "--no-baselines"], stdout=fo, stderr=fe, cwd=REPO,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            t0 = time.time()
            while "listening on" not in out.read_text():
                assert p.poll() is None and time.time() - t0 < 180, err.read_text()[-2000:]
                time.sleep(0.1)
            time.sleep(0.2)
        finally:
            p.send_signal(signal.SIGINT)
            rc = p.wait(timeout=60)
    text, warn = out.read_text(), err.read_text()
    assert rc == 0 and "Traceback" not in warn, warn
    assert "without authentication" in warn and "anyone who can reach this machine" in warn
    for addr in interface_addresses():
        assert f"http://{addr}:{port}" in text, text


def test_a_killed_holder_leaves_no_stale_lock_and_clearing_keeps_the_lock(tmp_path):
    """The lock dies with its process, however it dies: while a holder runs, a second acquire is
    refused naming its pid; after SIGKILL the directory is free at once. Within a process the lock
    is re-entrant, and clear_directory empties a held directory but keeps its lock file."""
    from kippo.run import locking

    d = tmp_path / "run"
    code = "import sys, time\nfrom kippo.run.locking import acquire\nacquire(sys.argv[1], 'x')\nprint('held', flush=True)\n" \
           "time.sleep(300)\n"
    holder = subprocess.Popen([sys.executable, "-c", code, str(d)], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(locking.BusyError, match=f"pid {holder.pid}"):
            locking.acquire(str(d), "run directory")
    finally:
        holder.kill()
        holder.wait()
    with locking.hold(d, "run directory"), locking.hold(d, "run directory"):  # free, and re-entrant
        (d / "metrics.csv").write_text("old\n")
        (d / "checkpoints").mkdir()
        locking.clear_directory(str(d))
        assert os.listdir(d) == [locking.LOCK_NAME]
    assert not locking.is_held_here(str(d))
    with pytest.raises(RuntimeError, match="lock it first"):
        locking.clear_directory(str(d))


def test_a_corrupt_latent_history_is_a_value_error_and_a_resume_replaces_it(trained, tmp_path):
    """latent_history.npz truncated (a copy cut short) or pickled: reading it is a ValueError
    (never a BadZipFile trace, never unpickled), and a resume starts the history again from the
    checkpoint's iteration instead of failing."""
    import numpy as np

    from kippo.run import latent_history
    from kippo.config import TrainConfig
    from kippo.training import train

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    path = Path(latent_history.history_path(str(run)))
    full = path.read_bytes()
    path.write_bytes(full[: len(full) // 2])
    with pytest.raises(ValueError, match="latent history"):
        latent_history.read(str(run))
    np.savez(path, format=np.array([_Call(os.system, "true")], dtype=object))
    with pytest.raises(ValueError):
        latent_history.read(str(run))
    train(TrainConfig(resume=[str(run)], total_timesteps=192, progress=False))
    h = latent_history.read(str(run))
    assert h is not None and list(h.iteration) == [3]


def test_pickled_globals_names_the_code_of_every_protocol_and_nothing_in_plain_data(tmp_path):
    """The static scan behind the legacy-format message (torch >= 2.16 no longer looks inside such
    files): every protocol's GLOBAL / STACK_GLOBAL, memoised names, Python 2 names mapped as
    Python 3 reads them, several pickles in a row, and no false alarm on plain data or text."""
    from kippo.checkpoint.io import pickled_globals

    f = tmp_path / "p.pkl"
    for proto in range(pickle.HIGHEST_PROTOCOL + 1):
        obj = {"a": [_Call(os.system, "x")], "b": _Call(subprocess.Popen, ["y"]), "c": _Call(os.system, "z")}
        f.write_bytes(pickle.dumps(obj, protocol=proto))
        assert pickled_globals(str(f)) == [f"{os.system.__module__}.system", "subprocess.Popen"], proto
    f.write_bytes(pickle.dumps(1, protocol=2) + pickle.dumps(_Call(eval, "1"), protocol=2))
    assert pickled_globals(str(f)) == ["builtins.eval"]
    f.write_bytes(pickle.dumps({"x": [1.0, "posix system", b"c"], "y": (None, True)}, protocol=4))
    assert pickled_globals(str(f)) == []
    f.write_bytes(b"cposix\nsystem\n(not a pickle after this")  # starts as a protocol-0 GLOBAL, never ends
    assert pickled_globals(str(f)) == []
    f.write_bytes(legacy_bytes({"w": torch.zeros(2)}))
    assert "torch._utils._rebuild_tensor_v2" in pickled_globals(str(f))  # allowed by weights-only: not called code
