"""TrainState <-> checkpoint payloads: `snapshot` and `restore` use the same keys, here only
(the layout is kippo.checkpoint.format's)."""

from __future__ import annotations

import dataclasses

import torch

from kippo.algo.networks import slice_state, stack_states
from kippo.algo.state import TrainState
from kippo.checkpoint.format import FORMAT, FORMAT_VERSION, now, to_tensor_tree, versions
from kippo.config import TRACKING

# ---- TrainState <-> checkpoints: one pair, the same keys both ways ---------------------------

def snapshot_config(state: TrainState, s: int) -> dict:
    """Trial s's config as a single run's (its seed and run directory; written to config.json too)."""
    d = dataclasses.replace(state.cfg, seed=state.seeds[s], seeds=None, run_dir=state.run_dirs[s], resume=None,
                            workers=None, spare_core="auto").to_dict()
    d.pop("allow_env_module", None)  # the user's opt-in of one command: never part of a run
    for name in TRACKING:  # where the numbers are logged to (W&B): one command's choice, not the run's
        d.pop(name, None)
    return d


def snapshot(state: TrainState, s: int) -> dict:
    """Trial s of a training state as a checkpoint payload (what `save` writes)."""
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
        "optim": {"actor_critic": state.opt_ac.state_slice(s),  # torch.nn names and shapes per trial
                  "koopman": state.opt_km.state_slice(s) if km is not None else None},
        "rng": {"torch": state.gens[s].get_state(), "numpy": state.np_rngs[s].bit_generator.state},
        "env_state": envs.env_state(s),
        "train_state": {"next_obs": state.next_obs[s].copy(), "next_done": bool(state.next_done[s]),
                        "ewma": state.ewmas[s].value, "episodes": state.episodes[s],
                        "elapsed_s": state.elapsed(s)},
    })


def restore(state: TrainState, ckpts: list[dict]) -> None:
    """Load one checkpoint per trial (from `snapshot`) into a freshly built state."""
    state.ac.load_state_dict(stack_states([c["model"]["actor_critic"] for c in ckpts]))
    state.opt_ac.load_slices([c["optim"]["actor_critic"] for c in ckpts])
    if state.km is not None:
        state.km.load_state_dict(stack_states([c["model"]["koopman"] for c in ckpts]))
        state.opt_km.load_slices([c["optim"]["koopman"] for c in ckpts])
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
