"""The training loop: CleanRL's ppo_continuous_action.py, read top to bottom, for S trials at once
(S = 1 for one seed), with KIPPO's representation learned beside the policy.

`train()` prepares the run directories, then either trains the seeds here (`train_group`) or
splits them over worker processes (kippo.workers, one per core by default). `train_group` is the
loop: collect a rollout, compute advantages, update, write the metrics rows, checkpoint. Each step
is a plain function of one TrainState (kippo.state).

Every trial is independent (its own env, weights, Adam state, RNG streams, statistics) and every
op computes a trial's numbers with the same arithmetic whatever S is, so a seed gives the same
numbers bit for bit alone, batched with others, or in another worker process
(tests/test_trainer.py::test_batched_and_split_seeds_equal_separate_runs_bit_for_bit).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import torch

from kippo import checkpoint as ckpt_mod
from kippo.atomic import write_json
from kippo.config import ConfigError, TrainConfig, check_device
from kippo.envs import check_env_id, control_dt
from kippo.inference import NumpyPolicy, draw_action_noise
from kippo.latent_history import HistoryWriter
from kippo.terms import TERMS
from kippo.losses import PPOTerms, koopman_losses, koopman_losses_backward, ppo_loss, ppo_loss_backward
from kippo.metrics import RunWriter, cte, explained_variance, step_errors
from kippo.rollout import RolloutStorage, build_windows, compute_gae
from kippo.optim import clip_grad_norm_joint_
from kippo.state import TrainState, build_state

Callback = Callable[[int, list[dict]], None]
# --grad autograd accumulates into the optimisers' flat buffers (kippo.optim: each .grad is a
# strided view); torch notes that the view's layout is not the one it would allocate: expected
warnings.filterwarnings("ignore", message="grad and param do not obey the gradient layout contract")


class DivergenceError(RuntimeError):
    """A loss became NaN or Inf; the last good checkpoint is kept."""


@dataclass
class TrialResult:
    seed: int
    run_dir: str
    checkpoint: str
    global_step: int
    final_ewma: Optional[float]
    cte: Optional[float]
    episodes: int
    wall_s: float
    sps: float
    interrupted: bool = False
    history: list = field(default_factory=list, repr=False)  # the metrics rows
    memory_mb: float = float("nan")  # proportional set size of the training's processes at its end


# ---------------------------------------------------------------------------------------------
# train(): prepare, then here or on worker processes
# ---------------------------------------------------------------------------------------------

def train(cfg: TrainConfig, callback: Optional[Callback] = None) -> list[TrialResult]:
    """Train and return one TrialResult per seed. `callback(iteration, rows)` runs after each
    iteration with one metrics row per seed (a notebook can plot from it; raising
    KeyboardInterrupt there stops like Ctrl-C).

    Each run directory is locked for the whole training (kippo.locking: one writer per run
    directory; forked workers inherit the lock), and what is in it is checked under the lock."""
    from kippo import locking

    cfg, run_dirs, resume = _prepare(cfg)
    check_env_id(cfg.env_id).close()  # a clear error for unknown ids / discrete actions, before work
    check_device(cfg.device)
    with locking.hold(run_dirs, "run directory"):
        ckpts = _check_run_dirs(cfg, run_dirs, resume)
        workers = n_workers(cfg)
        if workers > 1:
            from kippo.executors.train_workers import train_on_workers
            return train_on_workers(cfg, run_dirs, resume, workers, callback)
        return train_group(cfg, run_dirs, ckpts, callback)


def _check_run_dirs(cfg: TrainConfig, run_dirs: list[str], resume: Optional[list[str]]) -> Optional[list[dict]]:
    """Under the run directories' locks: a fresh run refuses a directory holding a checkpoint or
    the metrics of an earlier run (appending would mix two runs); a resumed one re-reads its
    checkpoints (another process may have written them since `_prepare`). Temp files a killed
    writer left are removed. Returns the checkpoints to resume from."""
    for d in run_dirs:
        ckpt_mod.remove_orphan_temps(d)
    if resume:
        return [ckpt_mod.load(p, allow_env_module=cfg.allow_env_module) for p in resume]
    for d in run_dirs:
        if os.path.exists(ckpt_mod.checkpoint_path(d)):
            raise ConfigError(f"{d!r} already holds a checkpoint; continue it with --resume {d} "
                              "or choose another --run-dir")
        stale = [n for n in ("metrics.csv", "episodes.csv") if _has_rows(os.path.join(d, n))]
        if stale:
            raise ConfigError(f"{d!r} holds {' and '.join(stale)} of a run that stopped before its first checkpoint; "
                              f"delete them (or the directory) to start afresh there, or choose another --run-dir")
    return None


def _has_rows(path: str) -> bool:
    """Whether a CSV file holds more than its header line."""
    try:
        with open(path, "rb") as f:
            return len([ln for ln in f.read(1 << 16).splitlines() if ln.strip()]) > 1
    except FileNotFoundError:
        return False


def n_workers(cfg: TrainConfig) -> int:
    """--workers, or one process per core (at most one per seed)."""
    if cfg.workers is not None:
        return min(cfg.workers, len(cfg.trial_seeds))
    return max(1, min(len(cfg.trial_seeds), cores()))


def _default_run_dir(cfg: TrainConfig, seed: int) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return os.path.join(cfg.runs_root, f"{cfg.env_id.replace('/', '_')}__{cfg.algo}__s{seed}__{stamp}")


_NOT_CONFIG = ("seed", "seeds", "run_dir", "resume", "workers", "allow_env_module")


def _export_refused(d: str) -> ConfigError:
    return ConfigError(f"--resume {d}: an exported checkpoint (no optimiser or RNG state) cannot be resumed; "
                       "resume the run directory it was exported from, or train anew with its options")


def _resume_target(d: str, cfg: TrainConfig) -> tuple[str, str]:
    """kippo.checkpoint.resume_target, except that a loose export is named as what it is."""
    try:
        return ckpt_mod.resume_target(d)
    except ConfigError:
        if os.path.isfile(d) and ckpt_mod.is_export(ckpt_mod.load(d, allow_env_module=cfg.allow_env_module)):
            raise _export_refused(d) from None
        raise


def _prepare(cfg: TrainConfig) -> tuple[TrainConfig, list[str], Optional[list[str]]]:
    """The resolved config, the run directories and (on resume) the checkpoint paths, before any
    work (nothing is written here)."""
    if not cfg.resume:
        new = cfg.resolve()
        seeds = new.trial_seeds
        if new.run_dir is not None:
            run_dirs = [new.run_dir] if len(seeds) == 1 else [f"{new.run_dir.rstrip('/')}/s{s}" for s in seeds]
        else:
            run_dirs = [_default_run_dir(new, s) for s in seeds]
        for d in run_dirs:
            if os.path.exists(d) and not os.path.isdir(d):
                raise ConfigError(f"--run-dir {d!r} is a file, not a directory; choose another --run-dir")
            if os.path.exists(ckpt_mod.checkpoint_path(d)):
                raise ConfigError(f"{d!r} already holds a checkpoint; continue it with --resume {d} "
                                  "or choose another --run-dir")
        return new, run_dirs, None
    targets = [_resume_target(d, cfg) for d in cfg.resume]
    run_dirs, paths = [t[0] for t in targets], [t[1] for t in targets]
    ckpts = [ckpt_mod.load(p, allow_env_module=cfg.allow_env_module) for p in paths]
    saved = [c["config"] for c in ckpts]
    for d, ck in zip(cfg.resume, ckpts):
        if ckpt_mod.is_export(ck):
            raise _export_refused(d)
    base = {k: v for k, v in saved[0].items() if k not in _NOT_CONFIG}
    for d, sv in zip(cfg.resume[1:], saved[1:]):
        if {k: v for k, v in sv.items() if k not in _NOT_CONFIG} != base:
            raise ConfigError(f"--resume: {d!r} was trained with another config than {cfg.resume[0]!r}; "
                              "resume runs of one batch (same config, different seeds) together")
    if len(set(run_dirs)) != len(run_dirs):
        raise ConfigError(f"--resume {' '.join(cfg.resume)}: the same run directory twice; give each run once")
    seeds = [sv["seed"] for sv in saved]
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--resume: the runs {' '.join(cfg.resume)} have the same seed {seeds}; resume them one "
                          "at a time")
    trained = max(int(c["global_step"]) for c in ckpts)
    if cfg.total_timesteps is not None and cfg.total_timesteps < trained:
        raise ConfigError(f"--total-timesteps {cfg.total_timesteps}: {cfg.resume[0]!r} has already trained {trained} "
                          "steps; give a larger budget to continue, or leave it out (the saved run's)")
    fields = {k: v for k, v in saved[0].items() if k != "allow_env_module"}
    new = dataclasses.replace(
        TrainConfig.from_dict(fields), seed=seeds[0], seeds=seeds if len(seeds) > 1 else None,
        total_timesteps=cfg.total_timesteps if cfg.total_timesteps is not None else saved[0]["total_timesteps"],
        device=cfg.device, progress=cfg.progress, torch_threads=cfg.torch_threads, workers=cfg.workers,
        resume=list(cfg.resume), allow_env_module=tuple(cfg.allow_env_module)).resolve()
    return new, run_dirs, paths


# ---------------------------------------------------------------------------------------------
# the loop
# ---------------------------------------------------------------------------------------------

def cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def train_group(cfg: TrainConfig, run_dirs: list[str], ckpts: Optional[list[dict]] = None,
                callback: Optional[Callback] = None) -> list[TrialResult]:
    """Train cfg.trial_seeds batched in this process (cfg resolved; ckpts: resume from these)."""
    torch.set_num_threads(cfg.torch_threads)
    probe = check_env_id(cfg.env_id)
    state = build_state(cfg, run_dirs, control_dt(probe))
    probe.close()
    if ckpts:
        try:
            ckpt_mod.restore(state, ckpts)
        except (RuntimeError, ValueError, KeyError, TypeError, IndexError) as e:
            state.envs.close()
            from kippo.config import first_line
            raise ckpt_mod.CheckpointError(
                f"{run_dirs[0]!r}: its checkpoint does not fit a {cfg.env_id} training ({type(e).__name__}: "
                f"{first_line(e, 150)}); it was edited or made with another env version: retrain") from None
    for s, d in enumerate(run_dirs):
        os.makedirs(os.path.join(d, "checkpoints"), exist_ok=True)
        write_json(os.path.join(d, "config.json"), ckpt_mod.snapshot_config(state, s))
    writers = [RunWriter(d, cfg.track_tensorboard, resume_iteration=state.iteration) for d in run_dirs]
    latent = [HistoryWriter(d, resume_iteration=state.iteration) for d in run_dirs]  # latent_history.npz
    storage = RolloutStorage(state.S, cfg.num_steps, state.envs.obs_dim, state.envs.act_dim)
    policy = NumpyPolicy(state.ac, state.km)
    history: list[list[dict]] = [[] for _ in run_dirs]
    snapshots = [ckpt_mod.snapshot(state, s) for s in range(state.S)] if state.iteration > 0 else None
    snap_cte = list(state.last_cte)  # the CTE of the iteration the snapshots hold (the summary's)
    progress = Progress(cfg, state.S, state.iteration) if cfg.progress else None
    interrupted, completed = False, 0
    try:
        while state.iteration < cfg.num_iterations:
            t0 = time.time()
            lr = anneal_lr(state)
            policy.refresh()
            episodes = collect_rollout(state, storage, policy)
            t_rollout = time.time() - t0
            advantages, returns = compute_gae(storage.rewards, storage.values, storage.dones,
                                              policy.value(state.next_obs), state.next_done, cfg.gamma,
                                              cfg.gae_lambda)
            stats = update(state, storage, advantages, returns)
            state.iteration += 1
            timing = {"sps": cfg.num_steps * state.S / (time.time() - t0), "rollout_s": t_rollout,
                      "update_s": time.time() - t0 - t_rollout, "learning_rate": lr}
            rows = metric_rows(state, storage, returns, episodes, stats, timing)
            Ks = state.km.K.detach().cpu().numpy() if state.km is not None else [None] * state.S
            for s, row in enumerate(rows):
                row.update(latent[s].record(row, Ks[s]))  # + spectral_radius, unstable_eigenvalues (TensorBoard)
                history[s].append(row)
                writers[s].write(row, episodes[s])
            snapshots = [ckpt_mod.snapshot(state, s) for s in range(state.S)]
            snap_cte = list(state.last_cte)
            if state.iteration % cfg.checkpoint_every == 0 or state.iteration == cfg.num_iterations:
                save_checkpoints(state, snapshots, latent)
            completed += 1
            if progress is not None:
                progress.update(state.global_step, rows)
            if callback is not None:
                callback(state.iteration, rows)
    except KeyboardInterrupt:
        interrupted = True
        if snapshots is not None:
            save_checkpoints(state, snapshots, latent)  # the last completed iteration: resumes exactly
    except DivergenceError as e:
        if snapshots is not None:
            save_checkpoints(state, snapshots, latent)
        kept = ("the checkpoint of the last completed iteration is kept" if snapshots is not None
                else "no iteration had completed, so there is no checkpoint")
        raise DivergenceError(f"{e}; {kept}. Lower --learning-rate or the loss weights and retry.") from None
    finally:
        if progress is not None:
            progress.close()
        for w in writers:
            w.close()
        state.envs.close()
    return results(state, snapshots, history, completed, interrupted, snap_cte)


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


@dataclass
class UpdateBatch:
    """An iteration's rollout as the update reads it, [S, T, ...] tensors (trial first)."""
    obs: torch.Tensor  # [S, T, obs]
    actions: torch.Tensor  # [S, T, A] the policy's samples (the PPO ratio's)
    logprobs: torch.Tensor  # [S, T]
    advantages: torch.Tensor  # [S, T]
    returns: torch.Tensor  # [S, T]
    values: torch.Tensor  # [S, T]
    rpo_noise: Optional[torch.Tensor]  # [S, epochs, T, A] (RPO)
    windows: Optional[tuple]  # the representation's: states [S, T, H+1, d], acts [S, T, H, A], mask [S, T, H]


@dataclass
class Minibatch:
    """One minibatch of every trial, gathered from an UpdateBatch: the same fields, [S, M, ...]."""
    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    values: torch.Tensor
    rpo_noise: Optional[torch.Tensor]
    windows: Optional[tuple]


def update_batch(state: TrainState, storage: RolloutStorage, advantages: np.ndarray, returns: np.ndarray) -> UpdateBatch:
    cfg, dev, T = state.cfg, state.device, state.cfg.num_steps
    t = lambda a: torch.from_numpy(a).to(dev)
    rpo = None
    if cfg.uses_rpo:  # [S, epochs, T, A]: one draw per trial per iteration
        rpo = torch.stack([torch.empty(cfg.update_epochs, T, state.envs.act_dim).uniform_(
            -cfg.rpo_alpha, cfg.rpo_alpha, generator=g) for g in state.gens]).to(dev)
    windows = representation_windows(cfg, storage, dev) if state.km is not None else None
    return UpdateBatch(t(storage.obs), t(storage.actions), t(storage.logprobs), t(advantages), t(returns),
                       t(storage.values), rpo, windows)


def gather(batch: UpdateBatch, mb: torch.Tensor, epoch: int, start: int) -> Minibatch:
    """Rows mb [S, M] of each trial (trial s's rows mb[s]); the RPO noise of this epoch's slice."""
    S, M = mb.shape
    ar = torch.arange(S, device=mb.device)[:, None]  # [S, 1]: x[ar, mb] -> [S, M, ...]
    windows = tuple(w[ar, mb] for w in batch.windows) if batch.windows is not None else None
    rpo = batch.rpo_noise[:, epoch, start:start + M] if batch.rpo_noise is not None else None
    return Minibatch(batch.obs[ar, mb], batch.actions[ar, mb], batch.logprobs[ar, mb], batch.advantages[ar, mb],
                     batch.returns[ar, mb], batch.values[ar, mb], rpo, windows)


def update(state: TrainState, storage: RolloutStorage, advantages: np.ndarray, returns: np.ndarray) -> UpdateStats:
    """CleanRL's update epochs over shuffled minibatches, per trial, with the representation's
    losses (thesis Eq. 3.3-3.7) and its own optimiser beside the policy's: on each minibatch the
    representation's gradient, then PPO's on its phi_x(x) (computed before the representation's
    step, with the stop-gradient: PPO never updates the representation), then both steps."""
    cfg, km, S, T = state.cfg, state.km, state.S, state.cfg.num_steps
    batch = update_batch(state, storage, advantages, returns)
    sums = torch.zeros(len(_PPO_SUMMED), S, device=state.device)
    km_sums = torch.zeros(len(_KM_SUMMED), S, device=state.device)
    n_mb = 0
    M = cfg.minibatch_size
    for epoch in range(cfg.update_epochs):
        perm = torch.from_numpy(np.stack([r.permutation(T) for r in state.np_rngs])).to(state.device)  # [S, T]
        for start in range(0, T, M):
            mb = gather(batch, perm[:, start:start + M], epoch, start)
            x = representation_grad(state, mb, km_sums) if km is not None else mb.obs
            pt = ppo_grad(state, x, mb)
            clip_and_step(state)
            sums += torch.stack([pt.clipfrac, pt.pg_loss, pt.v_loss])
            n_mb += 1
        if cfg.target_kl is not None and float(pt.approx_kl[0]) > cfg.target_kl:
            break  # as CleanRL: the policy moved far enough this iteration (one trial, S == 1)
    km_sums = km_sums.cpu().numpy() if km is not None else np.full((len(_KM_SUMMED), S), np.nan)
    means = {k: v / n_mb for k, v in zip(_PPO_SUMMED + _KM_SUMMED, np.concatenate([sums.cpu().numpy(), km_sums]))}
    bad = [(k, s) for k in ("pg_loss", "value_loss", *(_KM_SUMMED if km is not None else ())) for s in range(S)
           if not np.isfinite(means[k][s])]
    if bad:
        _diverged(state, bad)
    last = {k: v.detach().cpu().numpy() for k, v in (("pg_loss", pt.pg_loss), ("value_loss", pt.v_loss),
            ("entropy", pt.entropy), ("old_approx_kl", pt.old_approx_kl), ("approx_kl", pt.approx_kl))}
    if km is not None:
        with torch.inference_mode():
            state.last_cte = rollout_cte(km, *batch.windows)
    return UpdateStats(last, means)


def representation_windows(cfg: TrainConfig, storage: RolloutStorage, device) -> tuple:
    """The representation's H-step windows (states, acts, mask) of this rollout. Its actions are by
    default those the env executed (clipped to the box), --km-actions sampled the policy's; its
    mask keeps the transition into a terminal state unless --terminal-target masked."""
    t = lambda a: torch.from_numpy(a).to(device)
    acts = storage.applied if cfg.km_actions == "applied" else storage.actions
    return build_windows(t(storage.obs), t(storage.next_obs), t(acts), t(storage.ended), cfg.horizon,
                         keep_terminal=cfg.terminal_target == "kept")


def representation_grad(state: TrainState, mb: Minibatch, sums: torch.Tensor) -> torch.Tensor:
    """The representation's losses on one minibatch and their gradient in opt_km's buffer (by hand,
    or with autograd under --grad autograd); adds the terms to `sums` [len(TERMS), S] and returns
    phi_x(x_t) of the window starts [S, M, L], detached: the actor-critic's input."""
    cfg = state.cfg
    weights = [getattr(cfg, term.weight) for term in TERMS]
    state.opt_km.zero_grad()
    if cfg.grad == "manual":
        kt = koopman_losses_backward(state.km, *mb.windows, *weights)
    else:
        kt = koopman_losses(state.km, *mb.windows, need_latent=cfg.w_pred_latent > 0, need_state=cfg.w_pred_state > 0)
        kt.total(*weights).sum().backward()  # trials are independent: the sum's gradient is each one's
    sums += torch.stack([getattr(kt, term.name).detach() for term in TERMS])
    return kt.y0.detach()


def ppo_grad(state: TrainState, x: torch.Tensor, mb: Minibatch) -> PPOTerms:
    """CleanRL's PPO loss on one minibatch (x [S, M, in]: observations, or phi_x(x)) and its
    gradient in opt_ac's buffer (by hand, or with autograd under --grad autograd)."""
    cfg = state.cfg
    args = (state.ac, x, mb.actions, mb.logprobs, mb.advantages, mb.returns, mb.values)
    kw = dict(clip_coef=cfg.clip_coef, norm_adv=cfg.norm_adv, clip_vloss=cfg.clip_vloss, rpo_noise=mb.rpo_noise)
    state.opt_ac.zero_grad()
    if cfg.grad == "manual":
        return ppo_loss_backward(*args, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef, **kw)
    pt = ppo_loss(*args, **kw)
    pt.total(cfg.ent_coef, cfg.vf_coef).sum().backward()
    return PPOTerms(*(v.detach() for v in (pt.pg_loss, pt.v_loss, pt.entropy, pt.old_approx_kl, pt.approx_kl,
                                           pt.clipfrac)))


def clip_and_step(state: TrainState) -> None:
    """The gradient-norm clips, per trial, then the Adam steps: by default the actor-critic to
    --max-grad-norm and the representation to --koopman-max-grad-norm; --grad-clip joint clips
    both together to --max-grad-norm (Algorithm 3 lines 19-21: one step on L_KI + L_PPO)."""
    cfg, opt_km = state.cfg, state.opt_km
    if opt_km is not None and cfg.grad_clip == "joint":
        clip_grad_norm_joint_([state.opt_ac, opt_km], cfg.max_grad_norm)
    else:
        if opt_km is not None and cfg.koopman_max_grad_norm > 0:
            opt_km.clip_grad_norm_per_trial_(cfg.koopman_max_grad_norm)
        state.opt_ac.clip_grad_norm_per_trial_(cfg.max_grad_norm)
    if opt_km is not None:
        opt_km.step()
    state.opt_ac.step()


def rollout_cte(km, states: torch.Tensor, acts: torch.Tensor, mask: torch.Tensor) -> list[float]:
    """CTE (Eq. 4.2) on the normalised observations over this rollout's windows, per trial."""
    S, T, H1, d = states.shape
    y_hat = km.predict_latent(km.encode(states[:, :, 0]), acts)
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


def save_checkpoints(state: TrainState, snapshots: list[dict], latent: list[HistoryWriter]) -> None:
    """Each trial's latent history up to the snapshot's iteration, then its checkpoint: a reader
    that sees a new checkpoint finds the history already reaching it."""
    for s, d in enumerate(state.run_dirs):
        latent[s].save(snapshots[s]["iteration"])
        ckpt_mod.save(snapshots[s], ckpt_mod.checkpoint_path(d))


def results(state: TrainState, snapshots: Optional[list[dict]], history: list[list[dict]], completed: int,
            interrupted: bool, ctes: Optional[list] = None) -> list[TrialResult]:
    """One TrialResult per trial, every number from the last completed iteration (what the
    checkpoint holds), never from an iteration a Ctrl-C cut short."""
    from kippo.workers import memory_mb

    wall = time.time() - state.t_start
    sps = completed * state.cfg.num_steps * state.S / wall if wall > 0 else float("nan")
    mem = memory_mb()
    return [TrialResult(memory_mb=mem, seed=state.seeds[s], run_dir=d, checkpoint=ckpt_mod.checkpoint_path(d),
                        global_step=snapshots[s]["global_step"] if snapshots else 0,
                        final_ewma=snapshots[s]["train_state"]["ewma"] if snapshots else None,
                        cte=(ctes if ctes is not None else state.last_cte)[s], episodes=snapshots[s]["train_state"]["episodes"] if snapshots else 0,
                        wall_s=wall, sps=sps, interrupted=interrupted, history=history[s])
            for s, d in enumerate(state.run_dirs)]


def _diverged(state: TrainState, bad: list[tuple[str, int]]) -> None:
    """A loss was NaN or Inf in this iteration (train_group saves the last completed one)."""
    names = {"pg_loss": "policy loss (pg)", "value_loss": "value loss", **{t.metric: t.what for t in TERMS}}
    which = ", ".join(f"{names[k]} of seed {state.seeds[s]}" for k, s in bad)
    raise DivergenceError(f"non-finite loss in iteration {state.iteration + 1}: {which}")


class Progress:
    """rich progress bar: step, SPS, running EWMA (mean over trials), CTE."""

    def __init__(self, cfg: TrainConfig, S: int, start_iteration: int):
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn
        from rich.progress import Progress as RichProgress
        self.p = RichProgress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                              TextColumn("{task.fields[info]}"), TimeRemainingColumn(), transient=False)
        self.p.start()
        self.task = self.p.add_task(f"{cfg.algo} {cfg.env_id} x{S}", total=cfg.num_iterations * cfg.num_steps,
                                    completed=start_iteration * cfg.num_steps, info="")

    def update(self, global_step: int, rows: list[dict], sps: Optional[float] = None) -> None:
        ew = [r["ewma_return"] for r in rows if not math.isnan(r["ewma_return"])]
        sps = rows[0]["sps"] if sps is None else sps
        info = f"SPS {sps:.0f}  EWMA {np.mean(ew):.1f}" if ew else f"SPS {sps:.0f}"
        ctes = [r["cte"] for r in rows if not math.isnan(r["cte"])]
        if ctes:
            info += f"  CTE {np.mean(ctes):.4f}"
        self.p.update(self.task, completed=global_step, info=info)

    def close(self) -> None:
        self.p.stop()
