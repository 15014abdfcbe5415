"""THE checkpoint format: the contract between the trainer, koopman_tools and viz.

A checkpoint is one trial's state, written with torch.save and read with
torch.load(weights_only=True): only tensors, numbers, strings, lists and dicts, so loading a
checkpoint from elsewhere cannot run code. Layout (FORMAT_VERSION = 1):

    format            "kippo-checkpoint"
    format_version    1
    created, versions {"kippo", "torch", "numpy", "gymnasium", "mujoco", "python"}
    config            TrainConfig as a dict (this trial's seed; `seeds` is None)
    algo              "ppo" | "rpo" | "kippo" | "kirpo"
    env               {"id", "kwargs", "obs_dim", "act_dim", "action_low", "action_high", "dt"}
    iteration, global_step
    obs_norm          {"mean" [d], "var" [d] (float64 for MuJoCo, float32 for float32 obs), "count", "epsilon", "clip"}: the policy sees
                      clip((x - mean) / sqrt(var + epsilon), -clip, clip) as float32
    reward_norm       {"mean", "var", "count", "discounted_return", "epsilon", "clip", "gamma"}
    spec              {"policy_input_dim", "latent_dim", "latent_action_dim", "hidden_layers", "hidden_size"}
    model             {"actor_critic": {name: tensor}, "koopman": {name: tensor} | None}; tensors have
                      torch.nn shapes (Linear weight [out, in]). Koopman: encoder.layers.i.*,
                      decoder.layers.i.*, action_encoder.layers.i.* (tanh between layers, last
                      layer linear), K [latent, latent], B [latent, latent_action];
                      y' = K y + B phi_u(u), acting on the normalised observation.
    optim             {"actor_critic": adam, "koopman": adam | None}, adam = {"step", "exp_avg": {name: t},
                      "exp_avg_sq": {name: t}}
    rng               {"torch": ByteTensor (sampling generator), "numpy": bit-generator state (shuffles)}
    env_state         exact simulator snapshot (MuJoCo mj_getState, linear env) or None (Box2D)
    train_state       {"next_obs" [d] f32, "next_done", "ewma", "episodes", "elapsed_s"}

Files: <run_dir>/checkpoints/latest.pt, written atomically (temp file + rename) by the process
that holds the run directory (kippo.locking); that process also removes the temp files a killed
writer left (`.tmp-*.pt`).

Every reader (kippo eval, kippo train --resume, koopman_tools.load, kippo inspect / view) goes
through `load`, which refuses, with one CheckpointError line naming the fix:
  - anything torch.load(weights_only=True) refuses (pickled globals such as posix.system), empty,
    truncated and foreign files, another format version;
  - a checkpoint that does not have this layout (an export: without the resume-only parts),
    complete and consistent (`validate`);
  - an env id that names a Python module (`mod:Env-v0`: gym.make would import, i.e. run, `mod`),
    unless the caller allows that module by name (`allow_env_module`, the commands'
    --allow-env-module), since a checkpoint from elsewhere must not run code.

Exports (`kippo export RUN --out FILE`, the agents in kippo/zoo/): the same format without what
only resuming needs (`optim`, `rng`, `env_state`, `train_state`), plus

    export            {"created", "source" (the run's checkpoint path), "commit" (git, or "")}

Every reader (eval, inspect, view, koopman_tools.load) takes an export; `--resume` refuses one.
Names: a path, a run directory (-> checkpoints/latest.pt), or `zoo:ENV[/ALGO]` (kippo.zoo).

Beside the checkpoint, <run_dir>/latent_history.npz (kippo.latent_history; numpy .npz, read with
allow_pickle=False): the latent model at every iteration up to the checkpoint's, rewritten
atomically just before each checkpoint. N records (one per iteration, oldest first), L = the
latent dimension (0 for PPO / RPO):

    format            "kippo-latent-history" (0-d str array)
    format_version    1
    iteration         [N] int64
    global_step       [N] int64
    eigenvalues       [N, L] complex64: K's eigenvalues, sorted by |lambda| descending, then Im
                      descending (as koopman_tools.spectrum); not tracked across records
    spectral_radius   [N] float64 (NaN without a latent model)
    unstable          [N] int64: eigenvalues with |lambda| > 1 + 1e-9
    cte               [N] float64: the iteration's CTE (NaN without a latent model)
    ewma              [N] float64: EWMA of the episodic return (NaN before the first episode)

A resume drops the records past the checkpoint's iteration, so no iteration appears twice; a run
resumed from a checkpoint older than the history starts it at the resumed iteration.
"""

from __future__ import annotations

import datetime as _dt
import errno
import glob
import io
import math
import os
import platform
import re
from typing import TYPE_CHECKING, Optional

import numpy as np
import torch

if TYPE_CHECKING:
    from kippo.state import TrainState

FORMAT = "kippo-checkpoint"
FORMAT_VERSION = 1
CHECKPOINT_NAME = "latest.pt"


class CheckpointError(ValueError):
    """The file is missing, is not a kippo checkpoint, has another format version, is incomplete,
    or would run code; the message (one line) says which and what to do."""


class DiskFullError(CheckpointError):
    """No space left while writing a checkpoint; the previous one (if any) is unchanged."""


def versions() -> dict:
    import gymnasium
    out = {"torch": str(torch.__version__), "numpy": np.__version__, "gymnasium": gymnasium.__version__,
           "python": platform.python_version()}
    try:
        import mujoco
        out["mujoco"] = str(mujoco.__version__)
    except ImportError:  # pragma: no cover
        out["mujoco"] = ""
    try:
        from importlib.metadata import version
        out["kippo"] = version("kippo")
    except Exception:  # pragma: no cover
        out["kippo"] = ""
    return out


def now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def to_tensor_tree(x):
    """numpy arrays -> tensors, recursively (weights_only cannot load numpy objects)."""
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x).copy())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {k: to_tensor_tree(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_tensor_tree(v) for v in x]
    return x


def checkpoint_path(run_dir: str) -> str:
    return os.path.join(run_dir, "checkpoints", CHECKPOINT_NAME)


def save(payload: dict, path: str) -> None:
    """Atomic write: a crash mid-write leaves the previous checkpoint intact. The payload is
    serialised in memory first, so a full disk shows as the write's own OSError (ENOSPC), raised
    as DiskFullError, never as torch's "unexpected pos" from inside its zip writer."""
    from kippo.atomic import atomic_open

    buf = io.BytesIO()
    torch.save(payload, buf)
    try:
        with atomic_open(path, "wb") as f:
            f.write(buf.getbuffer())
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        kept = "no checkpoint had been written there yet"
        if os.path.exists(path):
            try:
                kept = f"the previous one there (iteration {torch.load(path, weights_only=True)['iteration']}) is kept"
            except Exception:  # noqa: BLE001 - only for the message
                kept = "the previous one there is kept unchanged"
        raise DiskFullError(f"no space left on the device while writing {path!r} ({len(buf.getbuffer())} bytes); "
                            f"{kept}. Free some space, then continue with kippo train --resume "
                            f"{_owner_dir(path)}") from None
    remove_orphan_temps(_owner_dir(path))


def _owner_dir(checkpoint: str) -> str:
    """<run_dir> of <run_dir>/checkpoints/<file>: the directory whose holder writes the file."""
    return os.path.dirname(os.path.dirname(os.path.abspath(checkpoint)))


def remove_orphan_temps(run_dir: str) -> list[str]:
    """Delete the temp files (`.tmp-*`, kippo.atomic) a killed writer left in a run directory and
    its checkpoints/ folder. Only the process holding the run directory (kippo.locking) does this:
    a temp file there can then be nobody else's write in progress. Returns what was removed."""
    from kippo.locking import is_held_here

    if not is_held_here(run_dir):
        return []
    removed = []
    for pattern in (os.path.join(run_dir, ".tmp-*"), os.path.join(run_dir, "checkpoints", ".tmp-*")):
        for p in glob.glob(pattern):
            try:
                os.unlink(p)
                removed.append(p)
            except (FileNotFoundError, IsADirectoryError):
                pass
    return removed


def resolve_path(path: str) -> str:
    """A checkpoint file, a run directory (-> its checkpoints/latest.pt) or a shipped agent's
    name (`zoo:Hopper-v4`, `zoo:Hopper-v4/ppo`)."""
    from kippo import zoo
    if zoo.is_name(path):
        return zoo.resolve(path)
    if os.path.isdir(path):
        p = checkpoint_path(path)
        if not os.path.exists(p):
            raise CheckpointError(f"{path!r} is a directory without {os.path.join('checkpoints', CHECKPOINT_NAME)}: "
                                  "pass a kippo run directory (runs/...) or a .pt checkpoint file")
        return p
    if not os.path.exists(path):
        raise CheckpointError(f"no such checkpoint or run directory: {path!r}; pass a kippo run directory (runs/...) "
                              "or a .pt checkpoint file")
    return path


def run_dir_of(path: str) -> Optional[str]:
    """The run directory a checkpoint path (file or run directory) belongs to, or None for a file
    outside a run's checkpoints/ or a shipped agent (where no latent_history.npz is to be found)."""
    from kippo import zoo
    if zoo.is_name(path):
        return None
    if os.path.isdir(path):
        return os.path.abspath(path)
    parent = os.path.dirname(os.path.abspath(path))
    return os.path.dirname(parent) if os.path.basename(parent) == "checkpoints" else None


def resume_target(path: str) -> tuple[str, str]:
    """(run directory, checkpoint file) for `kippo train --resume PATH`: a run directory, or a
    checkpoint in a run directory's checkpoints/ folder. Anything else is refused: resuming writes
    config.json, metrics.csv and checkpoints/ into the run directory, which for a loose file would
    be whatever folder lies two levels up."""
    from kippo.config import ConfigError

    if os.path.isdir(path):
        return os.path.abspath(path), resolve_path(path)
    if not os.path.exists(path):
        raise CheckpointError(f"--resume {path!r}: no such run directory or checkpoint")
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.basename(parent) != "checkpoints":
        raise ConfigError(f"--resume {path!r}: not in a run directory's checkpoints/ folder; --resume takes a run "
                          "directory (RUN or RUN/checkpoints/latest.pt); evaluate a loose file with kippo eval")
    return os.path.dirname(parent), path


def _why_unreadable(e: Exception) -> tuple[bool, str]:
    """(whether the file pickles code, detail) for a failed torch.load(weights_only=True), from
    its message but never quoting torch's own advice, which suggests weights_only=False: the one
    thing a user must not do with a file from elsewhere. Every object other than tensors and
    plain values is pickled as a GLOBAL (a callable to import and call), which is what it names."""
    from kippo.config import first_line

    text = str(e)
    m = re.search(r"GLOBAL\s+(\S+)", text)  # "Unsupported global: GLOBAL x" and "unsupported GLOBAL x whose module"
    if m:
        return True, m.group(1).rstrip(".,;:")
    if "eights only" in text or "weights_only" in text:
        m = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\n\n|$)", text, re.S)
        return False, first_line(m.group(1), 120) if m else "refused by torch.load's weights-only reader"
    return False, f"{type(e).__name__}: {first_line(e, 120)}"


def _read(p: str, map_location: str) -> dict:
    if os.path.getsize(p) == 0:
        raise CheckpointError(f"{p!r} is empty (0 bytes), not a checkpoint; pass the checkpoints/latest.pt of a "
                              "kippo run (a killed save never leaves one: look for an earlier copy)")
    try:
        return torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - truncated zip, garbage bytes, pickled code: torch raises many kinds
        code, detail = _why_unreadable(e)
    if code:
        raise CheckpointError(f"{p!r} holds pickled Python code or objects ({detail}), which could run code when "
                              "loaded: refused. A kippo checkpoint holds only tensors and plain values; do not "
                              "load this file with weights_only=False")
    raise CheckpointError(f"{p!r} is not a readable kippo checkpoint ({detail}); it may be truncated or not a "
                          "checkpoint at all: pass the checkpoints/latest.pt of a kippo run")


def load(path: str, map_location: str = "cpu", allow_env_module=()) -> dict:
    """Load, validate (`validate`) and vet (env id) a checkpoint, file or run directory, with
    weights_only=True. `allow_env_module`: module names an env id `mod:Env-v0` may import."""
    p = resolve_path(path)
    ckpt = _read(p, map_location)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{p!r} is a torch file but not a kippo checkpoint (no format={FORMAT!r} field); "
                              "pass the checkpoints/latest.pt of a kippo run")
    v = ckpt.get("format_version")
    if v != FORMAT_VERSION or type(v) is not int:
        what = f"{v!r} ({type(v).__name__})" if type(v) is not int else repr(v)
        raise CheckpointError(f"{p!r} has checkpoint format version {what}; this kippo reads version "
                              f"{FORMAT_VERSION} (int). Use the kippo version that wrote it, or retrain.")
    validate(ckpt, p)
    check_env_ids(ckpt, p, allow_env_module)
    return ckpt


# ---- exports: what reading needs, not resuming -------------------------------------------------

RESUME_ONLY = ("optim", "rng", "env_state", "train_state")


def export(ckpt: dict, source: str = "", commit: str = "") -> dict:
    """The checkpoint without its resume-only parts (a few hundred kB instead of ~1 MB)."""
    out = {k: v for k, v in ckpt.items() if k not in RESUME_ONLY}
    out["export"] = {"created": now(), "source": source, "commit": commit}
    return out


def is_export(ckpt: dict) -> bool:
    return "export" in ckpt


def check_env_ids(ckpt: dict, p: str, allow_env_module=()) -> None:
    """Refuse env ids that would import a module the user did not allow by name."""
    from kippo.envs import env_module

    allow = {allow_env_module} if isinstance(allow_env_module, str) else set(allow_env_module or ())
    for where, env_id in (("env.id", ckpt["env"]["id"]), ("config.env_id", ckpt["config"].get("env_id"))):
        mod = env_module(env_id)
        if mod is not None and mod not in allow:
            raise CheckpointError(f"{p!r}: its {where} {env_id!r} would import and run the Python module {mod!r}; "
                                  f"refused. If you trust that module, pass --allow-env-module {mod} "
                                  f"(Python: allow_env_module=[{mod!r}])")


# ---- the one completeness check every reader gets ------------------------------------------

_NUM = (int, float)
_LAYOUT = {  # field -> type(s); dict values: their own required fields
    "config": dict, "algo": str, "iteration": int, "global_step": int, "env_state": (dict, type(None)),
    "env": {"id": str, "kwargs": dict, "obs_dim": int, "act_dim": int, "action_low": list, "action_high": list,
            "dt": _NUM},
    "obs_norm": {"mean": torch.Tensor, "var": torch.Tensor, "count": _NUM, "epsilon": _NUM, "clip": _NUM},
    "reward_norm": {"mean": _NUM, "var": _NUM, "count": _NUM, "discounted_return": _NUM, "epsilon": _NUM,
                    "clip": _NUM, "gamma": _NUM},
    "spec": {"policy_input_dim": int, "latent_dim": (int, type(None)), "latent_action_dim": (int, type(None)),
             "hidden_layers": int, "hidden_size": int},
    "model": {"actor_critic": dict, "koopman": (dict, type(None))},
    "optim": {"actor_critic": dict, "koopman": (dict, type(None))},
    "rng": {"torch": torch.Tensor, "numpy": dict},
    "train_state": {"next_obs": torch.Tensor, "next_done": bool, "ewma": (int, float, type(None)), "episodes": int,
                    "elapsed_s": _NUM},
}


def validate(ckpt: dict, p: str) -> None:
    """The layout above, complete and consistent (dimensions, algorithm, weights that fit the
    spec, a valid config), or a CheckpointError naming the first field that is not: so no reader
    meets a KeyError or a shape error later."""
    from kippo.algorithms import ALGORITHMS
    from kippo.config import ConfigError, TrainConfig, first_line

    def bad(field: str, why: str):
        raise CheckpointError(f"{p!r} is not a complete kippo checkpoint: {field} {why}; it was edited or written "
                              "by another tool: use the original file or retrain")

    def check(d: dict, layout: dict, prefix: str) -> None:
        for key, want in layout.items():
            name = prefix + key
            if key not in d:
                bad(name, "is missing")
            if isinstance(want, dict):
                if not isinstance(d[key], dict):
                    bad(name, f"is a {type(d[key]).__name__}, not a dict")
                check(d[key], want, name + ".")
            elif not isinstance(d[key], want) or (want is int and isinstance(d[key], bool)):
                bad(name, f"is a {type(d[key]).__name__}")

    exported = is_export(ckpt)
    layout = dict(_LAYOUT)
    if exported:  # an export (kippo export, the zoo) has no resume-only parts, and says where it came from
        layout = {k: v for k, v in layout.items() if k not in RESUME_ONLY}
        layout["export"] = {"created": str, "source": str, "commit": str}
    check(ckpt, layout, "")
    env, spec, cfgd = ckpt["env"], ckpt["spec"], ckpt["config"]
    algo = ckpt["algo"]
    if algo not in ALGORITHMS or cfgd.get("algo") != algo:
        bad("algo", f"is {algo!r} (config.algo {cfgd.get('algo')!r}); kippo knows {', '.join(ALGORITHMS)}")
    if cfgd.get("env_id") != env["id"]:
        bad("config.env_id", f"({cfgd.get('env_id')!r}) differs from env.id ({env['id']!r})")
    _check_config_types(cfgd, bad)
    try:
        TrainConfig.from_dict({k: v for k, v in cfgd.items() if k != "allow_env_module"}).resolve()
    except (ConfigError, TypeError, ValueError) as e:
        bad("config", f"is invalid ({first_line(e, 150)})")
    d, a = env["obs_dim"], env["act_dim"]
    if d < 1 or a < 1:
        bad("env.obs_dim / act_dim", f"are {d} / {a}")
    shaped = [("obs_norm.mean", ckpt["obs_norm"]["mean"]), ("obs_norm.var", ckpt["obs_norm"]["var"])]
    if not exported:
        shaped.append(("train_state.next_obs", ckpt["train_state"]["next_obs"]))
    for name, t in shaped:
        if tuple(t.shape) != (d,):
            bad(name, f"has shape {tuple(t.shape)}, env.obs_dim is {d}")
    for name in ("action_low", "action_high"):
        if len(env[name]) != a or not all(isinstance(x, _NUM) and math.isfinite(x) for x in env[name]):
            bad("env." + name, f"is not {a} finite numbers (env.act_dim)")
    if any(lo > hi for lo, hi in zip(env["action_low"], env["action_high"])):
        bad("env.action_low", "exceeds env.action_high")
    if not (math.isfinite(env["dt"]) and env["dt"] > 0):
        bad("env.dt", f"is {env['dt']!r}; the time between two agent steps is a positive number of seconds")
    on = ckpt["obs_norm"]
    if not (torch.isfinite(on["mean"]).all() and torch.isfinite(on["var"]).all() and (on["var"] >= 0).all()):
        bad("obs_norm", "holds non-finite means or negative or non-finite variances")
    if not all(math.isfinite(on[k]) and on[k] >= 0 for k in ("count", "epsilon", "clip")):
        bad("obs_norm", "has a negative or non-finite count, epsilon or clip")
    koop = ALGORITHMS[algo].koopman
    if (ckpt["model"]["koopman"] is not None) != koop or (
            not exported and (ckpt["optim"]["koopman"] is not None) != koop):
        bad("model.koopman", f"does not match algo {algo!r}")
    if koop:
        for k in ("latent_dim", "latent_action_dim"):
            if spec[k] != cfgd.get(k):
                bad("spec." + k, f"({spec[k]!r}) differs from config.{k} ({cfgd.get(k)!r})")
    want_in = spec["latent_dim"] if koop else d
    if spec["policy_input_dim"] != want_in:
        bad("spec.policy_input_dim", f"is {spec['policy_input_dim']}, expected {want_in}")
    _check_weights(ckpt, bad, koop)
    try:
        build_models(ckpt)
    except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as e:
        bad("model", f"does not fit spec/env ({first_line(e, 150)})")
    kw = env["kwargs"]
    if not all(isinstance(k, str) for k in kw):
        bad("env.kwargs", "has non-string keys")
    if not exported:
        _check_resume_state(ckpt, bad)


def _check_resume_state(ckpt: dict, bad) -> None:
    """What only resuming reads (optim, rng, env_state): consistent with the weights."""
    for part in ("actor_critic", "koopman"):
        weights, adam = ckpt["model"][part], ckpt["optim"][part]
        if weights is None:
            continue
        if not isinstance(adam.get("step"), _NUM):
            bad(f"optim.{part}.step", "is missing")
        for key in ("exp_avg", "exp_avg_sq"):
            st = adam.get(key)
            if not isinstance(st, dict) or (st and (set(st) != set(weights) or any(
                    not torch.is_tensor(st[n]) or st[n].shape != weights[n].shape for n in weights))):
                bad(f"optim.{part}.{key}", "does not match the weights")
    gen = ckpt["rng"]["torch"]
    if gen.dtype != torch.uint8 or gen.numel() != torch.Generator().get_state().numel():
        bad("rng.torch", "is not a torch generator state")
    if ckpt["rng"]["numpy"].get("bit_generator") != "PCG64":
        bad("rng.numpy", "is not a numpy PCG64 state")
    es = ckpt["env_state"]
    if es is not None:
        for k in ("elapsed_steps", "np_random", "raw_obs", "ep_return", "ep_length"):
            if k not in es:
                bad("env_state." + k, "is missing")
        if "mujoco_state" not in es and "linear_state" not in es:
            bad("env_state", "has neither mujoco_state nor linear_state")


def _check_config_types(cfgd: dict, bad) -> None:
    """Each saved TrainConfig field has its field's type (a seed that is text would reach numpy's
    seeding; a learning rate that is a list, the optimiser)."""
    import dataclasses
    import typing

    from kippo.config import TrainConfig

    hints = typing.get_type_hints(TrainConfig, include_extras=False)
    for f in dataclasses.fields(TrainConfig):
        if f.name not in cfgd or f.name == "allow_env_module":
            continue
        v, tp = cfgd[f.name], hints[f.name]
        args = typing.get_args(tp)
        optional = type(None) in args
        base = next((a for a in args if a is not type(None)), tp) if optional else tp
        if v is None and optional:
            continue
        origin = typing.get_origin(base) or base
        if origin is typing.Literal:
            ok = v in typing.get_args(base)
        elif origin in (list, tuple):
            ok = isinstance(v, (list, tuple)) and all(isinstance(x, int) and not isinstance(x, bool) for x in v) \
                if typing.get_args(base)[:1] == (int,) else isinstance(v, (list, tuple))
        elif origin is bool:
            ok = isinstance(v, bool)
        elif origin is int:
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif origin is float:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        elif origin is str:
            ok = isinstance(v, str)
        else:
            ok = True
        if not ok:
            bad(f"config.{f.name}", f"is {v!r}, not a {getattr(base, '__name__', base)}")


MAX_PARAMS = 50_000_000  # per network: far above any kippo model; an edited spec cannot make us allocate more


def _check_weights(ckpt: dict, bad, koop: bool) -> None:
    """Every weight the spec's networks have, with their shapes, and no other: named one by one,
    so a missing `actor_logstd` or an edited dimension reads as such."""
    from kippo.networks import ActorCritic, KoopmanModel

    spec, env = ckpt["spec"], ckpt["env"]
    d, a = env["obs_dim"], env["act_dim"]
    sizes = [spec["policy_input_dim"], spec["hidden_size"], d, a] + ([spec["latent_dim"], spec["latent_action_dim"]]
                                                                    if koop else [])
    if min(sizes) < 1 or spec["hidden_layers"] < 0 or spec["hidden_layers"] > 64:
        bad("spec", f"has impossible sizes {spec}")
    width = max(sizes)
    if width * width * (spec["hidden_layers"] + 4) * 3 > MAX_PARAMS:
        bad("spec", f"describes networks far larger than the file holds ({spec})")
    with torch.device("meta"):  # shapes only: nothing is allocated
        nets = {"actor_critic": ActorCritic(1, spec["policy_input_dim"], a)}
        if koop:
            nets["koopman"] = KoopmanModel(1, d, a, spec["latent_dim"], spec["latent_action_dim"],
                                           spec["hidden_layers"], spec["hidden_size"])
    for part, net in nets.items():
        want = {k: tuple(v.shape[1:]) for k, v in net.state_dict().items()}  # without the trial dimension
        got = ckpt["model"][part]
        for k in sorted(set(want) - set(got)):
            bad(f"model.{part}.{k}", "is missing")
        for k in sorted(set(got) - set(want)):
            bad(f"model.{part}.{k}", "is not a weight of this network")
        for k, shape in want.items():
            t = got[k]
            if not torch.is_tensor(t) or not t.is_floating_point():
                bad(f"model.{part}.{k}", f"is a {type(t).__name__}, not a float tensor")
            if tuple(t.shape) != shape:
                bad(f"model.{part}.{k}", f"has shape {tuple(t.shape)}; the spec gives {shape}")


def make_env(ckpt: dict, path: str = "checkpoint", render_mode: Optional[str] = None):
    """The checkpoint's raw env (gym.make + FlattenObservation; its id vetted by `load`), checked
    to have the dimensions the checkpoint was trained on."""
    from kippo.envs import make_raw_env

    kwargs = dict(ckpt["env"].get("kwargs") or {})
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    env = make_raw_env(ckpt["env"]["id"], kwargs)
    d, a = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    if (d, a) != (ckpt["env"]["obs_dim"], ckpt["env"]["act_dim"]):
        env.close()
        raise CheckpointError(f"{path!r}: environment {ckpt['env']['id']!r} has observation/action dims {d}/{a}, the "
                              f"checkpoint {ckpt['env']['obs_dim']}/{ckpt['env']['act_dim']}; it was trained on "
                              "another version of that env: install that version")
    return env


# ---- TrainState <-> checkpoints: one pair, the same keys both ways ---------------------------

def snapshot_config(state: "TrainState", s: int) -> dict:
    """Trial s's config as a single run's (its seed and run directory; written to config.json too)."""
    import dataclasses
    d = dataclasses.replace(state.cfg, seed=state.seeds[s], seeds=None, run_dir=state.run_dirs[s], resume=None,
                            workers=None).to_dict()
    d.pop("allow_env_module", None)  # the user's opt-in of one command: never part of a run
    return d


def snapshot(state: "TrainState", s: int) -> dict:
    """Trial s of a training state as a checkpoint payload (what `save` writes)."""
    from kippo.networks import slice_state

    cfg, envs, km = state.cfg, state.envs, state.km
    return to_tensor_tree({
        "format": FORMAT, "format_version": FORMAT_VERSION, "created": now(), "versions": versions(),
        "config": snapshot_config(state, s), "algo": cfg.algo,
        "env": {"id": cfg.env_id, "kwargs": {}, "obs_dim": envs.obs_dim, "act_dim": envs.act_dim,
                "action_low": envs.action_low.tolist(), "action_high": envs.action_high.tolist(), "dt": state.dt},
        "iteration": state.iteration, "global_step": state.global_step,
        **envs.norm_state(s),
        "spec": {"policy_input_dim": state.policy_input_dim, "latent_dim": cfg.latent_dim if km is not None else None,
                 "latent_action_dim": cfg.latent_action_dim if km is not None else None,
                 "hidden_layers": cfg.hidden_layers, "hidden_size": cfg.hidden_size},
        "model": {"actor_critic": slice_state(state.ac, s), "koopman": slice_state(km, s) if km is not None else None},
        "optim": {"actor_critic": adam_slice(state.opt_ac, state.ac, s),
                  "koopman": adam_slice(state.opt_km, km, s) if km is not None else None},
        "rng": {"torch": state.gens[s].get_state(), "numpy": state.np_rngs[s].bit_generator.state},
        "env_state": envs.env_state(s),
        "train_state": {"next_obs": state.next_obs[s].copy(), "next_done": bool(state.next_done[s]),
                        "ewma": state.ewmas[s].value, "episodes": state.episodes[s],
                        "elapsed_s": state.elapsed(s)},
    })


def restore(state: "TrainState", ckpts: list[dict]) -> None:
    """Load one checkpoint per trial (from `snapshot`) into a freshly built state."""
    from kippo.networks import stack_states

    state.ac.load_state_dict(stack_states([c["model"]["actor_critic"] for c in ckpts]))
    adam_load(state.opt_ac, state.ac, [c["optim"]["actor_critic"] for c in ckpts])
    if state.km is not None:
        state.km.load_state_dict(stack_states([c["model"]["koopman"] for c in ckpts]))
        adam_load(state.opt_km, state.km, [c["optim"]["koopman"] for c in ckpts])
    envs = state.envs
    for s, c in enumerate(ckpts):
        state.gens[s].set_state(c["rng"]["torch"])
        state.np_rngs[s].bit_generator.state = c["rng"]["numpy"]
        envs.load_norm_state(s, c)
        env_state = c["env_state"]
        if env_state is not None:
            env_state = {k: (v.numpy() if torch.is_tensor(v) else v) for k, v in env_state.items()}
        envs.load_env_state(s, env_state, reseed=state.seeds[s] + 7919 * c["iteration"])
        ts = c["train_state"]
        if env_state is not None:
            state.next_obs[s] = ts["next_obs"].numpy()
            state.next_done[s] = bool(ts["next_done"])
        else:  # no simulator snapshot (Box2D): a fresh episode, normalised with the saved statistics
            state.next_obs[s] = envs.normalize(envs.raw_obs)[s]
            state.next_done[s] = False
        state.ewmas[s].value = ts["ewma"]
        state.episodes[s] = ts["episodes"]
        state.elapsed0[s] = ts["elapsed_s"]
    state.iteration = int(ckpts[0]["iteration"])


# ---- optimiser state <-> per-trial slices ---------------------------------------------------

def adam_slice(opt, module: torch.nn.Module, s: int) -> dict:
    """Trial s's Adam state {"step", "exp_avg": {name: t}, "exp_avg_sq": {name: t}} (torch.nn names
    and shapes), from the trainer's kippo.optim.FlatAdam."""
    return opt.state_slice(s)


def adam_load(opt, module: torch.nn.Module, slices: list[dict]) -> None:
    """The inverse of `adam_slice`: one slice per trial into the stacked optimiser."""
    opt.load_slices(slices)


# ---- building networks from a checkpoint (what koopman_tools uses) --------------------------

def build_models(ckpt: dict, device: str = "cpu"):
    """(ActorCritic, KoopmanModel | None) for one trial (S = 1), weights loaded, in eval mode."""
    from kippo.networks import ActorCritic, KoopmanModel

    spec, env = ckpt["spec"], ckpt["env"]
    ac = ActorCritic(1, spec["policy_input_dim"], env["act_dim"])
    ac.load_state_dict({k: v.unsqueeze(0) for k, v in ckpt["model"]["actor_critic"].items()})
    km = None
    if ckpt["model"].get("koopman") is not None:
        km = KoopmanModel(1, env["obs_dim"], env["act_dim"], spec["latent_dim"], spec["latent_action_dim"],
                          spec["hidden_layers"], spec["hidden_size"])
        km.load_state_dict({k: v.unsqueeze(0) for k, v in ckpt["model"]["koopman"].items()})
        km.to(device).eval()
    return ac.to(device).eval(), km


def normalize_observation(ckpt: dict, raw: np.ndarray) -> np.ndarray:
    """Apply the checkpoint's frozen observation statistics to raw observations [..., d]."""
    from kippo.envs import normalize_obs
    on = ckpt["obs_norm"]
    mean, var = on["mean"].numpy(), on["var"].numpy()
    return normalize_obs(np.asarray(raw, dtype=mean.dtype), mean, var)


def denormalize_observation(ckpt: dict, x_norm: np.ndarray) -> np.ndarray:
    """Inverse of `normalize_observation` (float64), e.g. to show a decoded or predicted state in
    the env's own units. Values the clip cut off cannot be recovered."""
    on = ckpt["obs_norm"]
    mean, var = on["mean"].numpy().astype(np.float64), on["var"].numpy().astype(np.float64)
    return np.asarray(x_norm, dtype=np.float64) * np.sqrt(var + float(on["epsilon"])) + mean

