"""The training loop: CleanRL's ppo_continuous_action.py, read top to bottom, for S trials at once
(S = 1 for one seed), with KIPPO's representation learned beside the policy.

`train_group` is the loop: collect a rollout, compute advantages, update, write the metrics rows,
checkpoint. Each step is a plain function of one TrainState (kippo.algo.state), defined below it
in the order the loop calls them; what the training writes, and when (logs, snapshots, the save
on Ctrl-C), is kippo.training.recorder.RunRecorder's. `kippo.training.train` prepares and locks the run directories
(kippo.training.resume checks them), then runs this loop here or on worker processes.

Every trial is independent (its own env, weights, Adam state, RNG streams, statistics) and every
op computes a trial's numbers with the same arithmetic whatever S is, so a seed gives the same
numbers bit for bit alone, batched with others, or in another worker process
(tests/test_trainer.py::test_batched_and_split_seeds_equal_separate_runs_bit_for_bit).
"""

from __future__ import annotations

import time
import warnings
from contextlib import closing, nullcontext
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

from kippo import checkpoint as ckpt_mod
from kippo.algo.inference import NumpyPolicy, draw_action_noise
from kippo.algo.metrics import cte, explained_variance, step_errors
from kippo.algo.rollout import HorizonWindows, RolloutStorage, compute_gae
from kippo.algo.state import TrainState, build_state
from kippo.terms import TERMS
from kippo.config import TrainConfig
from kippo.envs import check_env_id, control_dt
from kippo.errors import CheckpointError, DivergenceError, first_line
from kippo.run.results import TrialResult
from kippo.training import representation
from kippo.training.minibatch import clip_and_step, ppo_grad, shuffle, update_batch
from kippo.training.recorder import RunRecorder
from kippo.training.spare_core import SpareCore

Callback = Callable[[int, list[dict]], None]
# autograd (the tests' comparisons, torch.compile's backward under --kernels compiled) accumulates
# into the optimisers' flat buffers (kippo.algo.optim: each .grad is a strided view); torch notes
# that the view's layout is not the one it would allocate: expected
warnings.filterwarnings("ignore", message="grad and param do not obey the gradient layout contract")


def train_group(cfg: TrainConfig, run_dirs: list[str], ckpts: Optional[list[dict]] = None,
                callback: Optional[Callback] = None) -> list[TrialResult]:
    """Train cfg.trial_seeds batched in this process (cfg resolved; ckpts: resume from these)."""
    torch.set_num_threads(cfg.torch_threads)
    state = start_state(cfg, run_dirs, ckpts)
    # forked before the recorder's writers start their threads; it shares the representation's weights
    spare = SpareCore(state) if cfg.spare_core == "on" and cfg.learns_representation else None
    storage = RolloutStorage(state.S, cfg.num_steps, state.envs.obs_dim, state.envs.act_dim)
    policy = NumpyPolicy(state.ac, state.km)
    rep = representation.for_training(state, spare)  # how the representation's half of each minibatch runs
    with closing(state.envs), spare or nullcontext(), RunRecorder(state) as recorder:
        while state.iteration < cfg.num_iterations:
            t0 = time.time()
            lr = anneal_lr(state)
            policy.refresh()
            episodes = collect_rollout(state, storage, policy)
            t_rollout = time.time() - t0
            advantages, returns = compute_gae(storage.rewards, storage.values, storage.dones,
                                              policy.value(state.next_obs), state.next_done, cfg.gamma,
                                              cfg.gae_lambda)
            stats = update(state, storage, advantages, returns, rep)
            state.iteration += 1
            timing = {"sps": cfg.num_steps * state.S / (time.time() - t0), "rollout_s": t_rollout,
                      "update_s": time.time() - t0 - t_rollout, "learning_rate": lr}
            rows = metric_rows(state, storage, returns, episodes, stats, timing)
            recorder.record(rows, episodes)  # logs, snapshot, checkpoint when due, progress
            if callback is not None:
                callback(state.iteration, rows)
    return recorder.results()


def start_state(cfg: TrainConfig, run_dirs: list[str], ckpts: Optional[list[dict]]) -> TrainState:
    """A fresh TrainState, or one restored from the trials' checkpoints (a clear error if they do
    not fit this training)."""
    probe = check_env_id(cfg.env_id)
    state = build_state(cfg, run_dirs, control_dt(probe))
    probe.close()
    if ckpts:
        try:
            ckpt_mod.restore(state, ckpts)
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as e:
            state.envs.close()
            raise CheckpointError(
                f"{run_dirs[0]!r}: its checkpoint does not fit a {cfg.env_id} training ({type(e).__name__}: "
                f"{first_line(e, 150)}); it was edited or made with another env version: retrain") from None
    return state


def anneal_lr(state: TrainState) -> float:
    """CleanRL's linear annealing, for both optimisers; returns the actor-critic's rate."""
    cfg = state.cfg
    frac = 1.0 - state.iteration / cfg.num_iterations if cfg.anneal_lr else 1.0
    for opt, lr in ((state.opt_ac, cfg.learning_rate), (state.opt_km, cfg.koopman_lr)):
        if opt is not None:
            opt.param_groups[0]["lr"] = frac * lr
    return state.opt_ac.param_groups[0]["lr"]


def collect_rollout(state: TrainState, storage: RolloutStorage, policy: NumpyPolicy) -> list[list[tuple]]:
    """num_steps env steps per trial with the current policy into `storage`. Returns the episodes
    that ended, per trial: (global step, raw return, length)."""
    envs, T = state.envs, state.cfg.num_steps
    noise = draw_action_noise(state.gens, T, envs.act_dim)  # [S, T, A]: one draw per trial per iteration
    episodes: list[list[tuple]] = [[] for _ in range(state.S)]
    step0 = state.global_step
    for t in range(T):
        storage.obs[:, t] = state.next_obs
        storage.dones[:, t] = state.next_done
        action, logprob, value = policy.step(state.next_obs, noise[:, t])
        storage.actions[:, t] = action
        storage.logprobs[:, t] = logprob
        storage.values[:, t] = value
        res = envs.step(action)
        storage.applied[:, t] = res.applied
        storage.rewards[:, t] = res.reward
        storage.next_obs[:, t] = res.final_obs
        storage.ended[:, t] = res.done
        state.next_obs, state.next_done = res.obs, res.done
        for s, ret, length in res.episodes:
            state.ewmas[s].update(ret)
            state.episodes[s] += 1
            episodes[s].append((step0 + t + 1, ret, length))
    return episodes


@dataclass
class UpdateStats:
    last: dict  # the last minibatch's PPO terms, [S] numpy each (logged as CleanRL does)
    means: dict  # clipfrac and the representation losses, mean over the minibatches, [S] numpy


# the per-minibatch terms summed over an iteration (one op per minibatch; a NaN anywhere stays NaN)
_PPO_SUMMED = ("clipfrac", "pg_loss", "value_loss")
_KM_SUMMED = tuple(term.metric for term in TERMS)


def update(state: TrainState, storage: RolloutStorage, advantages: np.ndarray, returns: np.ndarray,
           rep: Optional[representation.NoRepresentation] = None) -> UpdateStats:
    """CleanRL's update epochs over shuffled minibatches, per trial, with the representation's
    losses (thesis Eq. 3.3-3.7) and its own optimiser beside the policy's: on each minibatch the
    representation's gradient, then PPO's on its phi_x(x) (computed before the representation's
    step, with the stop-gradient: PPO never updates the representation), then both steps
    (kippo/algo/reference.py, for one seed). How the representation's half runs (not at all, the
    controls', in this process, on the spare core) is `rep`'s (kippo.training.representation;
    default: in this process)."""
    cfg, km, S, T = state.cfg, state.km, state.S, state.cfg.num_steps
    rep = rep if rep is not None else representation.for_training(state)
    batch = update_batch(state, storage, advantages, returns)
    sums = torch.zeros(len(_PPO_SUMMED), S, device=state.device)
    perms = rep.begin(state, batch)  # every epoch's shuffle [E, S, T] where drawn up front (the spare core)
    n_mb = 0
    M = cfg.minibatch_size
    for epoch in range(cfg.update_epochs):
        perm = perms[epoch] if perms is not None else shuffle(state)  # [S, T]
        for start in range(0, T, M):
            mb = batch.rows(perm[:, start:start + M], epoch, start, windows=rep.gathers_windows)
            x, encoder_acts = rep.policy_input(state, mb, n_mb)  # PPO's input: phi_x(x) detached, or x
            pt = ppo_grad(state, x, mb, encoder_acts)
            clip_and_step(state, representation=rep.steps_here)
            sums += torch.stack([pt.clipfrac, pt.pg_loss, pt.v_loss])
            n_mb += 1
        if cfg.target_kl is not None and float(pt.approx_kl[0]) > cfg.target_kl:
            break  # as CleanRL: the policy moved far enough this iteration (one trial, S == 1)
    km_sums = rep.end(state)
    km_sums = km_sums.cpu().numpy() if km_sums is not None else np.full((len(_KM_SUMMED), S), np.nan)
    means = {k: v / n_mb for k, v in zip(_PPO_SUMMED + _KM_SUMMED, np.concatenate([sums.cpu().numpy(), km_sums]))}
    learns = cfg.learns_representation
    bad = [(k, s) for k in ("pg_loss", "value_loss", *(_KM_SUMMED if learns else ())) for s in range(S)
           if not np.isfinite(means[k][s])]
    if bad:
        _diverged(state, bad)
    last = {k: v.detach().cpu().numpy() for k, v in (("pg_loss", pt.pg_loss), ("value_loss", pt.v_loss),
            ("entropy", pt.entropy), ("old_approx_kl", pt.old_approx_kl), ("approx_kl", pt.approx_kl))}
    if km is not None:
        with torch.inference_mode():
            state.last_cte = rollout_cte(km, batch.windows)
    return UpdateStats(last, means)


def rollout_cte(km, w: HorizonWindows) -> list[float]:
    """CTE (Eq. 4.2) on the normalised observations over this rollout's windows, per trial."""
    states, mask = w.states, w.mask
    S, T, H1, d = states.shape
    y_hat = km.predict_latent(km.encode(states[:, :, 0]), w.acts)
    x_hat = km.decode(y_hat.reshape(S, T * (H1 - 1), -1)).reshape(S, T, H1 - 1, d)  # [S, T, H, d]
    out = []
    for s in range(S):
        e = step_errors(x_hat[s].cpu().numpy(), states[s, :, 1:].cpu().numpy(), mask[s].cpu().numpy())
        out.append(cte(e) if np.all(np.isfinite(e)) else float("nan"))
    return out


def metric_rows(state: TrainState, storage: RolloutStorage, returns: np.ndarray, episodes: list[list[tuple]],
                stats: UpdateStats, timing: dict) -> list[dict]:
    """One metrics.csv row per trial for the iteration just completed."""
    koop = state.km is not None
    nan = float("nan")
    rows = []
    for s in range(state.S):
        eps = episodes[s]
        ewma = state.ewmas[s].value
        rows.append({
            "iteration": state.iteration, "global_step": state.global_step, "time_s": state.elapsed(s), **timing,
            "episodes": len(eps),
            "episodic_return": float(np.mean([e[1] for e in eps])) if eps else nan,
            "episodic_length": float(np.mean([e[2] for e in eps])) if eps else nan,
            "ewma_return": ewma if ewma is not None else nan,
            # as CleanRL, the PPO losses logged are those of the last minibatch
            **{k: float(v[s]) for k, v in stats.last.items()},
            "clipfrac": float(stats.means["clipfrac"][s]),
            "explained_variance": explained_variance(storage.values[s], returns[s]),
            # the representation's losses: mean over the iteration's minibatches (less noisy)
            **{k: float(stats.means[k][s]) if koop else nan
               for k in _KM_SUMMED},
            "cte": state.last_cte[s] if koop else nan,
        })
    return rows


def _diverged(state: TrainState, bad: list[tuple[str, int]]) -> None:
    """A loss was NaN or Inf in this iteration (train_group saves the last completed one)."""
    names = {"pg_loss": "policy loss (pg)", "value_loss": "value loss", **{t.metric: t.what for t in TERMS}}
    which = ", ".join(f"{names[k]} of seed {state.seeds[s]}" for k, s in bad)
    raise DivergenceError(f"non-finite loss in iteration {state.iteration + 1}: {which}")
