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

Files: <run_dir>/checkpoints/latest.pt, written atomically (temp file + rename).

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
import os
import pickle
import platform
from typing import TYPE_CHECKING, Optional

import numpy as np
import torch

if TYPE_CHECKING:
    from kippo.state import TrainState

FORMAT = "kippo-checkpoint"
FORMAT_VERSION = 1
CHECKPOINT_NAME = "latest.pt"


class CheckpointError(ValueError):
    """The file is missing, is not a kippo checkpoint, or has another format version."""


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
    """Atomic write: a crash mid-write leaves the previous checkpoint intact."""
    from kippo.atomic import atomic_open
    with atomic_open(path, "wb") as f:
        torch.save(payload, f)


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
        raise CheckpointError(f"no such checkpoint or run directory: {path!r}")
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


def load(path: str, map_location: str = "cpu") -> dict:
    """Load and validate a checkpoint (file or run directory) with weights_only=True."""
    p = resolve_path(path)
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        if "Unsupported global" in str(e):
            glob = str(e).split("Unsupported global:")[1].split(" was not")[0].strip()
            raise CheckpointError(f"{p!r} holds pickled Python objects ({glob}); kippo loads checkpoints with "
                                  "weights_only=True and refuses them, since unpickling can run code. "
                                  "A kippo checkpoint holds only tensors and plain containers.") from None
        raise CheckpointError(f"{p!r} is not a readable kippo checkpoint (UnpicklingError: "
                              f"{str(e).splitlines()[0][:200]}); pass the checkpoints/latest.pt of a kippo run.") from None
    except Exception as e:  # truncated zip, garbage bytes, ...: torch raises many kinds
        raise CheckpointError(f"{p!r} is not a readable kippo checkpoint ({type(e).__name__}: "
                              f"{str(e).splitlines()[0][:200]}). It may be truncated or not a checkpoint at all; "
                              "pass the checkpoints/latest.pt of a kippo run.") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{p!r} is a torch file but not a kippo checkpoint (no format={FORMAT!r} field)")
    v = ckpt.get("format_version")
    if v != FORMAT_VERSION:
        raise CheckpointError(f"{p!r} has checkpoint format version {v}; this kippo reads version "
                              f"{FORMAT_VERSION}. Use the kippo version that wrote it, or retrain.")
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


# ---- TrainState <-> checkpoints: one pair, the same keys both ways ---------------------------

def snapshot_config(state: "TrainState", s: int) -> dict:
    """Trial s's config as a single run's (its seed and run directory; written to config.json too)."""
    import dataclasses
    return dataclasses.replace(state.cfg, seed=state.seeds[s], seeds=None, run_dir=state.run_dirs[s], resume=None,
                               workers=None).to_dict()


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

