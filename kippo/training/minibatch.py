"""One iteration's update data and one minibatch's steps, as plain functions of the TrainState:
the iteration's tensors (`update_batch`, a Batch), its shuffles, a minibatch of it (Batch.rows), the
representation's gradient and step, PPO's gradient and step. kippo.training.loop.update runs
them in order; kippo.training.spare_core runs the representation's half on the spare core."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from kippo.algo import kernels
from kippo.algo.losses import PPOTerms, encoder_backward, encoder_forward, koopman_losses_backward, ppo_loss_backward
from kippo.algo.optim import clip_grad_norm_joint_
from kippo.algo.rollout import HorizonWindows, RolloutStorage, build_windows
from kippo.algo.state import TrainState
from kippo.terms import TERMS, needed, weights_of
from kippo.config import TrainConfig


@dataclass
class Batch:
    """An iteration's rollout as the update reads it, trial first ([S, T, ...]), and a minibatch
    of it (`rows`: the same type, [S, M, ...])."""
    obs: torch.Tensor  # [S, T, obs]
    actions: torch.Tensor  # [S, T, A] the policy's samples (the PPO ratio's)
    logprobs: torch.Tensor  # [S, T]
    advantages: torch.Tensor  # [S, T]
    returns: torch.Tensor  # [S, T]
    values: torch.Tensor  # [S, T]
    rpo_noise: Optional[torch.Tensor]  # RPO: the iteration's [S, epochs, T, A]; a minibatch's [S, M, A]
    windows: Optional[HorizonWindows]  # the representation's (KIPPO); a minibatch's: its rows, or None

    def rows(self, mb: torch.Tensor, epoch: int, start: int, windows: bool = True) -> "Batch":
        """Rows mb [S, M] of each trial (trial s's rows mb[s]); the RPO noise of this epoch's slice.
        windows=False leaves the representation's windows out (the spare core gathers them)."""
        S, M = mb.shape
        ar = torch.arange(S, device=mb.device)[:, None]  # [S, 1]: x[ar, mb] -> [S, M, ...]
        rpo = self.rpo_noise[:, epoch, start:start + M] if self.rpo_noise is not None else None
        return Batch(self.obs[ar, mb], self.actions[ar, mb], self.logprobs[ar, mb], self.advantages[ar, mb],
                     self.returns[ar, mb], self.values[ar, mb], rpo,
                     self.windows.rows(mb, ar) if windows and self.windows is not None else None)


def update_batch(state: TrainState, storage: RolloutStorage, advantages: np.ndarray, returns: np.ndarray) -> Batch:
    cfg, dev, T = state.cfg, state.device, state.cfg.num_steps
    t = lambda a: torch.from_numpy(a).to(dev)
    rpo = None
    if cfg.uses_rpo:  # [S, epochs, T, A]: one draw per trial per iteration
        rpo = torch.stack([torch.empty(cfg.update_epochs, T, state.envs.act_dim).uniform_(
            -cfg.rpo_alpha, cfg.rpo_alpha, generator=g) for g in state.gens]).to(dev)
    windows = representation_windows(cfg, storage, dev) if state.km is not None else None
    return Batch(t(storage.obs), t(storage.actions), t(storage.logprobs), t(advantages), t(returns),
                 t(storage.values), rpo, windows)


def representation_windows(cfg: TrainConfig, storage: RolloutStorage, device) -> HorizonWindows:
    """The representation's H-step windows of this rollout. Its actions are by default those the
    env executed (clipped to the box), --km-actions sampled the policy's; its mask keeps the
    transition into a terminal state unless --terminal-target masked."""
    t = lambda a: torch.from_numpy(a).to(device)
    acts = storage.applied if cfg.km_actions == "applied" else storage.actions
    return build_windows(t(storage.obs), t(storage.next_obs), t(acts), t(storage.ended), cfg.horizon,
                         keep_terminal=cfg.terminal_target == "kept")


def shuffle(state: TrainState) -> torch.Tensor:
    """One epoch's minibatch order, per trial from its own generator: [S, T]."""
    return torch.from_numpy(np.stack([r.permutation(state.cfg.num_steps) for r in state.np_rngs])).to(state.device)


def representation_grad(state: TrainState, w: HorizonWindows, sums: torch.Tensor,
                        action_encoder=None) -> torch.Tensor:
    """The representation's losses on one minibatch's windows and their gradient in opt_km's buffer
    (by hand: kippo.algo.losses; kippo/algo/reference.py is the same by autograd); adds the terms to `sums` [len(TERMS), S]
    and returns phi_x(x_t) of the window starts [S, M, L], detached: the actor-critic's input.
    action_encoder: where phi_u runs (by hand only; the spare core's split,
    kippo.training.spare_core.ActionEncoderPass; default here)."""
    cfg = state.cfg
    weights = weights_of(cfg)  # {term name: weight}
    fast = cfg.kernels != "reference"
    state.opt_km.zero_grad()
    backward = kernels.compiled(koopman_losses_backward) if cfg.kernels == "compiled" else koopman_losses_backward
    kt = backward(state.km, w.states, w.acts, w.mask, weights, fast=fast, action_encoder=action_encoder)
    sums += torch.stack([kt[term.name].detach() for term in TERMS])
    return kt.y0.detach()


def control_input(state: TrainState, mb: Batch) -> tuple[torch.Tensor, Optional[list]]:
    """The controls' policy input phi_x(x) [S, M, L] of the minibatch's observations (no
    representation loss): frozen, detached (and None); ppo, with the encoder's activations, which
    PPO's gradient goes back through (ppo_grad's encoder_acts)."""
    cfg = state.cfg
    fast = cfg.kernels != "reference"
    if cfg.encoder_learning == "frozen":
        with torch.no_grad():
            return encoder_forward(state.km, mb.obs, fast)[0], None
    state.opt_km.zero_grad()
    with torch.no_grad():
        return encoder_forward(state.km, mb.obs, fast)


def ppo_grad(state: TrainState, x: torch.Tensor, mb: Batch, encoder_acts: Optional[list] = None) -> PPOTerms:
    """CleanRL's PPO loss on one minibatch (x [S, M, in]: observations, or phi_x(x)) and its
    gradient in opt_ac's buffer (by hand: kippo.algo.losses.ppo_loss_backward). encoder_acts
    (control ppo_encoder): PPO's gradient continues through the encoder into opt_km's."""
    cfg = state.cfg
    args = (state.ac, x, mb.actions, mb.logprobs, mb.advantages, mb.returns, mb.values)
    kw = dict(clip_coef=cfg.clip_coef, norm_adv=cfg.norm_adv, clip_vloss=cfg.clip_vloss, rpo_noise=mb.rpo_noise)
    state.opt_ac.zero_grad()
    if encoder_acts is None:
        return ppo_loss_backward(*args, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef, **kw)
    pt, d_x = ppo_loss_backward(*args, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef, need_input_grad=True, **kw)
    encoder_backward(state.km, encoder_acts, d_x, cfg.kernels != "reference")
    return pt


def clip_and_step(state: TrainState, representation: bool = True) -> None:
    """The gradient-norm clips, per trial, then the Adam steps: by default the actor-critic to
    --max-grad-norm and the representation to --koopman-max-grad-norm; --grad-clip joint clips
    both together to --max-grad-norm (Algorithm 3 lines 19-21: one step on L_KI + L_PPO).
    representation=False: the actor-critic's only (the spare core steps the representation)."""
    cfg = state.cfg
    km = representation and state.opt_km is not None
    if km and cfg.grad_clip == "joint":
        clip_grad_norm_joint_([state.opt_ac, state.opt_km], cfg.max_grad_norm)
        state.opt_km.step()
    else:
        if km:
            representation_step(state)
        state.opt_ac.clip_grad_norm_per_trial_(cfg.max_grad_norm)
    state.opt_ac.step()


def representation_step(state: TrainState) -> None:
    """The representation's own clip (--koopman-max-grad-norm, per trial) and Adam step."""
    cfg = state.cfg
    if cfg.koopman_max_grad_norm > 0:
        state.opt_km.clip_grad_norm_per_trial_(cfg.koopman_max_grad_norm)
    state.opt_km.step()
