"""The training loop: CleanRL's ppo_continuous_action.py, read top to bottom, for S trials at once
(S = 1 for one seed), with KIPPO's representation learned beside the policy.

Every trial is independent: its own env and seed, initial weights, Adam state (Adam is
elementwise, so one optimiser over stacked [S, ...] parameters is S optimisers), minibatch
shuffles, advantage normalisation, gradient-norm clipping, RNG streams, normalisation statistics
and episode bookkeeping. Batching changes the speed, never the numbers.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import torch

from kippo import checkpoint as ckpt_mod
from kippo.config import ConfigError, TrainConfig
from kippo.envs import NORM_EPS, OBS_CLIP, REWARD_CLIP, TrialEnvs, check_env_id, control_dt
from kippo.losses import clip_grad_norm_per_trial_, koopman_losses, ppo_loss
from kippo.metrics import EWMA, RunWriter, cte, explained_variance, step_errors
from kippo.networks import ActorCritic, KoopmanModel, slice_state, stack_states, trial_generators
from kippo.rollout import RolloutStorage, build_windows, compute_gae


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


def _default_run_dir(cfg: TrainConfig, seed: int) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return os.path.join(cfg.runs_root, f"{cfg.env_id.replace('/', '_')}__{cfg.algo}__s{seed}__{stamp}")


def _prepare(cfg: TrainConfig) -> tuple[TrainConfig, list[str], list[Optional[dict]]]:
    """Resolve the config, run directories and (on resume) the checkpoints, before any work."""
    if cfg.resume:
        ckpts = [ckpt_mod.load(d) for d in cfg.resume]
        saved = [c["config"] for c in ckpts]
        base = {k: v for k, v in saved[0].items() if k not in ("seed", "seeds", "run_dir", "resume")}
        for d, sv in zip(cfg.resume, saved[1:]):
            other = {k: v for k, v in sv.items() if k not in ("seed", "seeds", "run_dir", "resume")}
            if other != base:
                raise ConfigError(f"--resume: {d!r} was trained with another config than {cfg.resume[0]!r}; "
                                  "resume runs of one batch (same config, different seeds) together")
        new = TrainConfig.from_dict(saved[0])
        if cfg.total_timesteps is not None:
            new.total_timesteps = cfg.total_timesteps
        new.seeds = [c["config"]["seed"] for c in ckpts] if len(ckpts) > 1 else None
        new.seed = ckpts[0]["config"]["seed"]
        new.device, new.progress, new.torch_threads = cfg.device, cfg.progress, cfg.torch_threads
        new.resume = list(cfg.resume)
        new.resolve()
        return new, [os.path.abspath(os.path.dirname(os.path.dirname(ckpt_mod.resolve_path(d))))
                     for d in cfg.resume], ckpts
    cfg.resolve()
    seeds = cfg.trial_seeds
    if cfg.run_dir is not None:
        run_dirs = [cfg.run_dir] if len(seeds) == 1 else [f"{cfg.run_dir.rstrip('/')}/s{s}" for s in seeds]
    else:
        run_dirs = [_default_run_dir(cfg, s) for s in seeds]
    for d in run_dirs:
        if os.path.exists(ckpt_mod.checkpoint_path(d)):
            raise ConfigError(f"{d!r} already holds a checkpoint; continue it with --resume {d} "
                              "or choose another --run-dir")
    return cfg, run_dirs, [None] * len(seeds)


def train(cfg: TrainConfig, callback: Optional[Callable[[int, list[dict]], None]] = None) -> list[TrialResult]:
    """Train and return one TrialResult per seed. `callback(iteration, rows)` runs after each
    iteration (a notebook can plot from it; raising KeyboardInterrupt there stops like Ctrl-C)."""
    cfg, run_dirs, resumed = _prepare(cfg)
    probe = check_env_id(cfg.env_id)  # clear error for unknown ids / discrete actions, before work
    dt = control_dt(probe)
    probe.close()
    seeds = cfg.trial_seeds
    S, T, H = len(seeds), cfg.num_steps, cfg.horizon
    device = torch.device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is visible to torch; use --device cpu")
    torch.set_num_threads(cfg.torch_threads)

    # ---- envs, networks, optimisers (per-trial seeding, as CleanRL seeds one run) ----
    envs = TrialEnvs(cfg.env_id, S, cfg.gamma)
    obs_dim, act_dim = envs.obs_dim, envs.act_dim
    gens = trial_generators(seeds)  # init, then action sampling and RPO noise (CPU streams)
    np_rngs = [np.random.default_rng(s) for s in seeds]  # minibatch shuffles
    km = None
    if cfg.uses_koopman:
        km = KoopmanModel(S, obs_dim, act_dim, cfg.latent_dim, cfg.latent_action_dim, cfg.hidden_layers,
                          cfg.hidden_size, gens).to(device)
    policy_in = cfg.latent_dim if km is not None else obs_dim
    ac = ActorCritic(S, policy_in, act_dim, gens).to(device)
    # fused Adam: one kernel for all parameters (the same update rule, far fewer ops per step)
    opt_ac = torch.optim.Adam(ac.parameters(), lr=cfg.learning_rate, eps=1e-5, fused=True)
    opt_km = torch.optim.Adam(km.parameters(), lr=cfg.koopman_lr, eps=1e-5, fused=True) if km is not None else None

    next_obs = envs.reset(seeds)
    next_done = np.zeros(S, dtype=bool)
    ewmas = [EWMA() for _ in range(S)]
    n_episodes = [0] * S
    start_iteration, elapsed0 = 1, [0.0] * S
    if resumed[0] is not None:
        ac.load_state_dict(stack_states([c["model"]["actor_critic"] for c in resumed]))
        ckpt_mod.adam_load(opt_ac, ac, [c["optim"]["actor_critic"] for c in resumed])
        if km is not None:
            km.load_state_dict(stack_states([c["model"]["koopman"] for c in resumed]))
            ckpt_mod.adam_load(opt_km, km, [c["optim"]["koopman"] for c in resumed])
        for s, c in enumerate(resumed):
            gens[s].set_state(c["rng"]["torch"])
            np_rngs[s].bit_generator.state = c["rng"]["numpy"]
            on, rn = c["obs_norm"], c["reward_norm"]
            envs.load_stats_state(s, {"obs_mean": on["mean"].numpy(), "obs_var": on["var"].numpy(),
                                      "obs_count": on["count"], "ret_mean": rn["mean"], "ret_var": rn["var"],
                                      "ret_count": rn["count"], "discounted_return": rn["discounted_return"]})
            env_state = c["env_state"]
            if env_state is not None:
                env_state = {k: (v.numpy() if torch.is_tensor(v) else v) for k, v in env_state.items()}
            envs.load_env_state(s, env_state, reseed=seeds[s] + 7919 * c["iteration"])
            ts = c["train_state"]
            if env_state is not None:
                next_obs[s] = ts["next_obs"].numpy()
                next_done[s] = bool(ts["next_done"])
            else:  # fresh episode: normalise its reset obs with the saved statistics
                next_obs[s] = envs.normalize(envs.raw_obs)[s]
                next_done[s] = False
            ewmas[s].value = ts["ewma"]
            n_episodes[s] = ts["episodes"]
            elapsed0[s] = ts["elapsed_s"]
        start_iteration = resumed[0]["iteration"] + 1

    for d, s in zip(run_dirs, seeds):
        os.makedirs(os.path.join(d, "checkpoints"), exist_ok=True)
        trial_cfg = dataclasses.replace(cfg, seed=s, seeds=None, run_dir=d, resume=None)
        _write_json(os.path.join(d, "config.json"), trial_cfg.to_dict())
    writers = [RunWriter(d, cfg.track_tensorboard, resume_iteration=start_iteration - 1) for d in run_dirs]

    storage = RolloutStorage(S, T, obs_dim, act_dim)
    ac_params, km_params = list(ac.parameters()), list(km.parameters()) if km is not None else []
    ar = torch.arange(S, device=device)[:, None]
    history: list[list[dict]] = [[] for _ in range(S)]
    weights = (cfg.w_rec, cfg.w_pred_latent, cfg.w_pred_state)
    last_cte: list[Optional[float]] = [None] * S
    global_step = (start_iteration - 1) * T

    def payload(s: int, iteration: int) -> dict:
        env_state = envs.env_state(s)
        trial_cfg = dataclasses.replace(cfg, seed=seeds[s], seeds=None, run_dir=run_dirs[s], resume=None)
        return ckpt_mod.to_tensor_tree({
            "format": ckpt_mod.FORMAT, "format_version": ckpt_mod.FORMAT_VERSION, "created": ckpt_mod.now(),
            "versions": ckpt_mod.versions(), "config": trial_cfg.to_dict(), "algo": cfg.algo,
            "env": {"id": cfg.env_id, "kwargs": {}, "obs_dim": obs_dim, "act_dim": act_dim,
                    "action_low": envs.action_low.tolist(), "action_high": envs.action_high.tolist(), "dt": dt},
            "iteration": iteration, "global_step": iteration * T,
            "obs_norm": {"mean": envs.obs_rms.mean[s], "var": envs.obs_rms.var[s],
                         "count": float(envs.obs_rms.count[s]), "epsilon": NORM_EPS, "clip": OBS_CLIP},
            "reward_norm": {"mean": float(envs.ret_rms.mean[s]), "var": float(envs.ret_rms.var[s]),
                            "count": float(envs.ret_rms.count[s]), "discounted_return": float(envs.discounted[s]),
                            "epsilon": NORM_EPS, "clip": REWARD_CLIP, "gamma": cfg.gamma},
            "spec": {"policy_input_dim": policy_in, "latent_dim": cfg.latent_dim if km is not None else None,
                     "latent_action_dim": cfg.latent_action_dim if km is not None else None,
                     "hidden_layers": cfg.hidden_layers, "hidden_size": cfg.hidden_size},
            "model": {"actor_critic": slice_state(ac, s), "koopman": slice_state(km, s) if km is not None else None},
            "optim": {"actor_critic": ckpt_mod.adam_slice(opt_ac, ac, s),
                      "koopman": ckpt_mod.adam_slice(opt_km, km, s) if km is not None else None},
            "rng": {"torch": gens[s].get_state(), "numpy": np_rngs[s].bit_generator.state},
            "env_state": env_state,
            "train_state": {"next_obs": next_obs[s].copy(), "next_done": bool(next_done[s]),
                            "ewma": ewmas[s].value, "episodes": n_episodes[s],
                            "elapsed_s": elapsed0[s] + (time.time() - t_start)},
        })

    def save_all(snapshots: list[dict]) -> None:
        for s in range(S):
            ckpt_mod.save(snapshots[s], ckpt_mod.checkpoint_path(run_dirs[s]))

    t_start = time.time()
    snapshots = [payload(s, start_iteration - 1) for s in range(S)] if start_iteration > 1 else None
    progress = _Progress(cfg, S, start_iteration) if cfg.progress else None
    interrupted = False
    completed = 0
    try:
        for iteration in range(start_iteration, cfg.num_iterations + 1):
            it_start = time.time()
            if cfg.anneal_lr:
                frac = 1.0 - (iteration - 1.0) / cfg.num_iterations
                for g in opt_ac.param_groups:
                    g["lr"] = frac * cfg.learning_rate
                if opt_km is not None:
                    for g in opt_km.param_groups:
                        g["lr"] = frac * cfg.koopman_lr
            lr_now = opt_ac.param_groups[0]["lr"]

            # ---------------- rollout ----------------
            it_episodes: list[list[tuple[int, float, int]]] = [[] for _ in range(S)]
            with torch.inference_mode():
                for step in range(T):
                    global_step += 1
                    storage.obs[:, step] = next_obs
                    storage.dones[:, step] = next_done
                    x = torch.from_numpy(next_obs).to(device).unsqueeze(1)  # [S, 1, obs]
                    y = km.encode(x) if km is not None else x
                    mean, logstd = ac.dist_params(y)
                    noise = torch.stack([torch.randn(1, act_dim, generator=g) for g in gens]).to(device)
                    action = mean + logstd.exp() * noise
                    storage.logprobs[:, step] = ac.log_prob(action, mean, logstd)[:, 0].cpu().numpy()
                    storage.values[:, step] = ac.get_value(y)[:, 0].cpu().numpy()
                    a = action[:, 0].cpu().numpy()
                    storage.actions[:, step] = a
                    storage.applied[:, step] = np.clip(a, envs.action_low, envs.action_high)
                    res = envs.step(a)
                    storage.rewards[:, step] = res.reward
                    storage.next_obs[:, step] = res.final_obs
                    storage.ended[:, step] = res.done
                    next_obs, next_done = res.obs, res.done
                    for s, ret, length in res.episodes:
                        ewmas[s].update(ret)
                        n_episodes[s] += 1
                        it_episodes[s].append((global_step, ret, length))
                x = torch.from_numpy(next_obs).to(device).unsqueeze(1)
                next_value = ac.get_value(km.encode(x) if km is not None else x)[:, 0].cpu().numpy()
            t_rollout = time.time() - it_start
            advantages, returns = compute_gae(storage.rewards, storage.values, storage.dones, next_value,
                                              next_done, cfg.gamma, cfg.gae_lambda)

            # ---------------- update ----------------
            t = lambda a: torch.from_numpy(a).to(device)
            b_obs, b_actions, b_logprobs = t(storage.obs), t(storage.actions), t(storage.logprobs)
            b_adv, b_returns, b_values = t(advantages), t(returns), t(storage.values)
            if km is not None:
                # the representation learns the dynamics of the actions the env executed (clipped)
                w_states, w_acts, w_mask = build_windows(b_obs, t(storage.next_obs), t(storage.applied),
                                                         t(storage.ended), H)
            sums = {k: torch.zeros(S, device=device) for k in ("cf", "rec", "pls", "pss")}
            n_mb = 0
            for epoch in range(cfg.update_epochs):
                perms = torch.from_numpy(np.stack([r.permutation(T) for r in np_rngs])).to(device)  # [S, T]
                for start in range(0, T, cfg.minibatch_size):
                    mb = perms[:, start:start + cfg.minibatch_size]  # [S, M]
                    if km is not None:
                        kt = koopman_losses(km, w_states[ar, mb], w_acts[ar, mb], w_mask[ar, mb],
                                            need_latent=cfg.w_pred_latent > 0, need_state=cfg.w_pred_state > 0)
                        x_mb = kt.y0.detach()  # stop-gradient: PPO never updates the representation
                    else:
                        x_mb = b_obs[ar, mb]
                    rpo_noise = None
                    if cfg.uses_rpo:
                        rpo_noise = torch.stack([torch.empty(mb.shape[1], act_dim).uniform_(
                            -cfg.rpo_alpha, cfg.rpo_alpha, generator=g) for g in gens]).to(device)
                    pt = ppo_loss(ac, x_mb, b_actions[ar, mb], b_logprobs[ar, mb], b_adv[ar, mb], b_returns[ar, mb],
                                  b_values[ar, mb], clip_coef=cfg.clip_coef, norm_adv=cfg.norm_adv,
                                  clip_vloss=cfg.clip_vloss, rpo_noise=rpo_noise)
                    loss_ppo = pt.total(cfg.ent_coef, cfg.vf_coef)  # [S]
                    parts = [pt.pg_loss, pt.v_loss]
                    if km is not None:
                        loss_ki = kt.total(*weights)
                        parts += [kt.rec, kt.pred_latent, kt.pred_state]
                        loss = (loss_ppo + loss_ki).sum()
                    else:
                        loss = loss_ppo.sum()
                    stacked = torch.stack(parts)
                    if not bool(torch.isfinite(stacked).all()):
                        _diverged(stacked, km is not None, seeds, global_step, snapshots, save_all)
                    opt_ac.zero_grad()
                    if opt_km is not None:
                        opt_km.zero_grad()
                    loss.backward()
                    clip_grad_norm_per_trial_(ac_params, cfg.max_grad_norm)
                    opt_ac.step()
                    if opt_km is not None:
                        if cfg.koopman_max_grad_norm > 0:
                            clip_grad_norm_per_trial_(km_params, cfg.koopman_max_grad_norm)
                        opt_km.step()
                    with torch.no_grad():
                        sums["cf"] += pt.clipfrac
                        if km is not None:
                            sums["rec"] += kt.rec; sums["pls"] += kt.pred_latent; sums["pss"] += kt.pred_state
                    n_mb += 1
                if cfg.target_kl is not None and float(pt.approx_kl[0]) > cfg.target_kl:
                    break  # as CleanRL: the policy moved far enough this iteration (one trial, S == 1)

            t_update = time.time() - it_start - t_rollout
            # ---------------- metrics ----------------
            last = {k: v.detach().cpu().numpy() for k, v in (("pg", pt.pg_loss), ("v", pt.v_loss),
                    ("ent", pt.entropy), ("okl", pt.old_approx_kl), ("kl", pt.approx_kl))}
            if km is not None:
                with torch.inference_mode():
                    ctes = _rollout_cte(km, w_states, w_acts, w_mask)
                last_cte = ctes
            mean_cf = (sums["cf"] / n_mb).cpu().numpy()
            it_time = time.time() - it_start
            rows = []
            for s in range(S):
                eps = it_episodes[s]
                row = {
                    "iteration": iteration, "global_step": global_step, "time_s": elapsed0[s] + time.time() - t_start,
                    "sps": T * S / it_time, "rollout_s": t_rollout, "update_s": t_update, "learning_rate": lr_now, "episodes": len(eps),
                    "episodic_return": float(np.mean([e[1] for e in eps])) if eps else float("nan"),
                    "episodic_length": float(np.mean([e[2] for e in eps])) if eps else float("nan"),
                    "ewma_return": ewmas[s].value if ewmas[s].value is not None else float("nan"),
                    # as CleanRL, the losses logged are those of the last minibatch
                    "pg_loss": float(last["pg"][s]), "value_loss": float(last["v"][s]),
                    "entropy": float(last["ent"][s]), "old_approx_kl": float(last["okl"][s]),
                    "approx_kl": float(last["kl"][s]), "clipfrac": float(mean_cf[s]),
                    "explained_variance": explained_variance(storage.values[s], returns[s]),
                    # the representation's losses: mean over the iteration's minibatches (less noisy)
                    "rec_loss": float(sums["rec"][s] / n_mb) if km is not None else float("nan"),
                    "pred_latent_loss": float(sums["pls"][s] / n_mb) if km is not None else float("nan"),
                    "pred_state_loss": float(sums["pss"][s] / n_mb) if km is not None else float("nan"),
                    "cte": last_cte[s] if km is not None else float("nan"),
                }
                rows.append(row)
                history[s].append(row)
                writers[s].write(row, eps)
            snapshots = [payload(s, iteration) for s in range(S)]
            if iteration % cfg.checkpoint_every == 0 or iteration == cfg.num_iterations:
                save_all(snapshots)
            if progress is not None:
                progress.update(iteration, global_step, rows)
            completed += 1
            if callback is not None:
                callback(iteration, rows)
    except KeyboardInterrupt:
        interrupted = True
        if snapshots is not None:
            save_all(snapshots)  # the state at the last completed iteration: resumes exactly
    finally:
        if progress is not None:
            progress.close()
        for w in writers:
            w.close()
        envs.close()

    wall = time.time() - t_start
    results = []
    for s in range(S):
        results.append(TrialResult(
            seed=seeds[s], run_dir=run_dirs[s], checkpoint=ckpt_mod.checkpoint_path(run_dirs[s]),
            global_step=snapshots[s]["global_step"] if snapshots else 0, final_ewma=ewmas[s].value,
            cte=last_cte[s], episodes=n_episodes[s], wall_s=wall,
            sps=completed * T * S / wall if wall > 0 else float("nan"), interrupted=interrupted,
            history=history[s]))
    return results


def _rollout_cte(km: KoopmanModel, states: torch.Tensor, acts: torch.Tensor, mask: torch.Tensor) -> list[float]:
    """CTE (Eq. 4.2) on the normalised observations over this rollout's windows, per trial."""
    S, T, H1, d = states.shape
    y_hat = km.predict_latent(km.encode(states[:, :, 0]), acts)
    x_hat = km.decode(y_hat.reshape(S, T * (H1 - 1), -1)).reshape(S, T, H1 - 1, d)
    out = []
    for s in range(S):
        e = step_errors(x_hat[s].cpu().numpy(), states[s, :, 1:].cpu().numpy(), mask[s].cpu().numpy())
        out.append(cte(e) if np.all(np.isfinite(e)) else float("nan"))
    return out


def _diverged(stacked: torch.Tensor, koopman: bool, seeds, global_step: int, snapshots, save_all) -> None:
    names = ["policy loss (pg)", "value loss"] + (["reconstruction loss", "latent prediction loss",
                                                   "state prediction loss"] if koopman else [])
    bad = (~torch.isfinite(stacked)).nonzero().tolist()
    which = ", ".join(f"{names[i]} of seed {seeds[s]}" for i, s in bad)
    kept = "the checkpoint of the last completed iteration is kept" if snapshots else \
        "no iteration had completed, so there is no checkpoint"
    if snapshots:
        save_all(snapshots)
    raise DivergenceError(f"non-finite loss at global step {global_step}: {which}; {kept}. "
                          "Lower --learning-rate or the loss weights and retry.")


def _write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
    os.replace(tmp, path)


class _Progress:
    """rich progress bar: step, SPS, running EWMA (mean over trials)."""

    def __init__(self, cfg: TrainConfig, S: int, start_iteration: int):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
        self.p = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                          TextColumn("{task.fields[info]}"), TimeRemainingColumn(), transient=False)
        self.p.start()
        total = cfg.num_iterations * cfg.num_steps
        self.task = self.p.add_task(f"{cfg.algo} {cfg.env_id} x{S}", total=total,
                                    completed=(start_iteration - 1) * cfg.num_steps, info="")

    def update(self, iteration: int, global_step: int, rows: list[dict]) -> None:
        ew = [r["ewma_return"] for r in rows if not math.isnan(r["ewma_return"])]
        info = f"SPS {rows[0]['sps']:.0f}  EWMA {np.mean(ew):.1f}" if ew else f"SPS {rows[0]['sps']:.0f}"
        if not math.isnan(rows[0]["cte"]):
            info += f"  CTE {np.mean([r['cte'] for r in rows]):.4f}"
        self.p.update(self.task, completed=global_step, info=info)

    def close(self) -> None:
        self.p.stop()
