"""What a reader builds from a checkpoint: its networks (S = 1, eval mode), its raw env checked
against the saved dimensions, and its frozen observation statistics."""

from __future__ import annotations

from typing import Optional

import numpy as np

from kippo.algo.networks import ActorCritic, KoopmanModel
from kippo.envs import make_raw_env, normalize_obs
from kippo.errors import CheckpointError


def make_env(ckpt: dict, path: str = "checkpoint", render_mode: Optional[str] = None):
    """The checkpoint's raw env (gym.make + FlattenObservation; its id vetted by `load`), checked
    to have the dimensions the checkpoint was trained on."""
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


# ---- building networks from a checkpoint (what koopman_tools uses) --------------------------

def build_models(ckpt: dict, device: str = "cpu", trials: int = 1):
    """(ActorCritic, KoopmanModel | None) for one trial (S = 1), weights loaded, in eval mode.
    trials = n repeats that trial n times along S: n inputs [n, 1, d] then run in one batched call
    that equals n separate S = 1 calls bit for bit (the networks compute each slice of S the same
    whatever S is), e.g. n evaluation episodes stepped side by side."""
    spec, env = ckpt["spec"], ckpt["env"]
    rep = lambda sd: {k: v.unsqueeze(0).expand(trials, *v.shape) for k, v in sd.items()}  # noqa: E731
    ac = ActorCritic(trials, spec["policy_input_dim"], env["act_dim"])
    ac.load_state_dict(rep(ckpt["model"]["actor_critic"]))
    km = None
    if ckpt["model"].get("koopman") is not None:
        km = KoopmanModel(trials, env["obs_dim"], env["act_dim"], spec["latent_dim"], spec["latent_action_dim"],
                          spec["hidden_layers"], spec["hidden_size"])
        km.load_state_dict(rep(ckpt["model"]["koopman"]))
        km.to(device).eval()
    return ac.to(device).eval(), km


def normalize_observation(ckpt: dict, raw: np.ndarray) -> np.ndarray:
    """Apply the checkpoint's frozen observation statistics to raw observations [..., d]."""
    on = ckpt["obs_norm"]
    mean, var = on["mean"].numpy(), on["var"].numpy()
    return normalize_obs(np.asarray(raw, dtype=mean.dtype), mean, var)


def denormalize_observation(ckpt: dict, x_norm: np.ndarray) -> np.ndarray:
    """Inverse of `normalize_observation` (float64), e.g. to show a decoded or predicted state in
    the env's own units. Values the clip cut off cannot be recovered."""
    on = ckpt["obs_norm"]
    mean, var = on["mean"].numpy().astype(np.float64), on["var"].numpy().astype(np.float64)
    return np.asarray(x_norm, dtype=np.float64) * np.sqrt(var + float(on["epsilon"])) + mean
