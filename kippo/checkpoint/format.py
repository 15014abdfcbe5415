"""THE checkpoint format: the contract between the trainer, koopman_tools and viz.

A checkpoint is one trial's state, written with torch.save and read with
torch.load(weights_only=True): only tensors, numbers, strings, lists and dicts, so loading a
checkpoint from elsewhere cannot run code. Layout (FORMAT_VERSION = 1):

    format            "kippo-checkpoint"
    format_version    1
    created, versions {"kippo", "torch", "numpy", "gymnasium", "mujoco", "python"}
    config            TrainConfig.to_dict(): its fields (this trial's seed; `seeds` is None) and the
                      sizes derived from them (batch_size, minibatch_size, num_iterations; dropped
                      on reading, with the fields older runs saved that kippo has retired: grad)
    algo              a name of kippo.algorithms: "ppo" | "rpo" | "kippo" | "kirpo", or a control
                      ("ppo_encoder", "ppo_random_encoder": KIPPO's model, untrained but phi_x)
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
that holds the run directory (kippo.run.locking); that process also removes the temp files a killed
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

Beside the checkpoint, <run_dir>/latent_history.npz: its format is documented in
kippo.run.latent_history.

Modules: format (this layout, its version, versions/export), paths (where a checkpoint lives,
names and run directories), io (save/load), validate (the completeness check), snapshot (TrainState
<-> checkpoint, one pair), models (networks and env from a checkpoint, for readers).
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import subprocess
from importlib.metadata import PackageNotFoundError, version

import gymnasium
import mujoco
import numpy as np
import torch

from kippo.errors import CheckpointError, DiskFullError  # noqa: F401 - the format's errors, named here too

FORMAT = "kippo-checkpoint"
FORMAT_VERSION = 1
CHECKPOINT_NAME = "latest.pt"


def versions() -> dict:
    """The versions a checkpoint was written with (a reader can say why an old run differs)."""
    try:
        kippo_version = version("kippo")
    except PackageNotFoundError:  # pragma: no cover - run from a source tree that is not installed
        kippo_version = ""
    return {"torch": str(torch.__version__), "numpy": np.__version__, "gymnasium": gymnasium.__version__,
            "python": platform.python_version(), "mujoco": str(mujoco.__version__), "kippo": kippo_version}


def git_commit() -> str:
    """The short commit of kippo's source tree, or "" outside a git checkout (an installed wheel)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(os.path.abspath(__file__)), timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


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


# ---- exports: what reading needs, not resuming -------------------------------------------------

RESUME_ONLY = ("optim", "rng", "env_state", "train_state")


def export(ckpt: dict, source: str = "", commit: str = "") -> dict:
    """The checkpoint without its resume-only parts (a few hundred kB instead of ~1 MB)."""
    out = {k: v for k, v in ckpt.items() if k not in RESUME_ONLY}
    out["export"] = {"created": now(), "source": source, "commit": commit}
    return out


def is_export(ckpt: dict) -> bool:
    return "export" in ckpt
