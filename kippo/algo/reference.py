"""KIPPO's update for one seed, written as CleanRL would write it: plain `nn.Module` networks,
autograd and `torch.optim.Adam`. Read this file first; it is the specification. The trainer
(kippo.training.loop.update and what it calls) computes the same numbers for many seeds at once
with hand-written gradients, flat optimiser buffers and fused kernels, and
tests/test_reference.py holds it to this file: from the same weights and the same minibatches,
the same losses, gradients and updated weights (within float32 rounding, measured there).

KIPPO (thesis Ch. 3, Algorithm 3) = CleanRL's PPO whose actor-critic reads the latent
y = phi_x(x) of the normalised observation, plus a representation learned beside it:

    state encoder  phi_x : x -> y                (tanh MLP)
    decoder        phi_x^-1 : y -> x             (tanh MLP)
    action encoder phi_u : u -> v                (tanh MLP)
    latent model   y_{t+1} = K y_t + B phi_u(u_t)   (linear; K, B learned)

On every minibatch: the representation's loss L_KI (Eq. 3.7) and its gradient; PPO's loss on
y = phi_x(x) detached (the stop-gradient: PPO never moves the representation); then one Adam step
for each of the two optimisers, each after its own gradient-norm clip.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers with tanh between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


class Agent(nn.Module):
    """CleanRL's actor-critic (64-64 tanh, state-independent log-std) on the latent y [N, L]."""

    def __init__(self, latent_dim: int, act_dim: int, hidden: int = 64):
        super().__init__()
        self.critic = mlp([latent_dim, hidden, hidden, 1])
        self.actor_mean = mlp([latent_dim, hidden, hidden, act_dim])
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def evaluate(self, y: torch.Tensor, action: torch.Tensor):
        """(log pi(action | y) [N], entropy [N], value [N])."""
        mean = self.actor_mean(y)
        dist = torch.distributions.Normal(mean, self.actor_logstd.expand_as(mean).exp())
        return dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(y).squeeze(-1)


class Representation(nn.Module):
    """phi_x, phi_x^-1, phi_u and the linear latent model (K, B)."""

    def __init__(self, obs_dim: int, act_dim: int, latent_dim: int, latent_action_dim: int, hidden: int, layers: int):
        super().__init__()
        self.encoder = mlp([obs_dim] + [hidden] * layers + [latent_dim])
        self.decoder = mlp([latent_dim] + [hidden] * layers + [obs_dim])
        self.action_encoder = mlp([act_dim] + [hidden] * layers + [latent_action_dim])
        self.K = nn.Parameter(torch.eye(latent_dim))
        self.B = nn.Parameter(torch.zeros(latent_dim, latent_action_dim))


def representation_losses(rep: Representation, states: torch.Tensor, acts: torch.Tensor,
                          mask: torch.Tensor) -> dict[str, torch.Tensor]:
    """The three losses on M windows of H steps: states [M, H+1, d] (x_t .. x_{t+H}), acts
    [M, H, A] (u_t .. u_{t+H-1}), mask [M, H] (0 where the window crossed an episode's end).

        y_0 = phi_x(x_t),  y_h = K y_{h-1} + B phi_u(u_{t+h-1})                      (Eq. 3.3)
        L_rec     = mean_batch mean_features (phi_x^-1(y_0) - x_t)^2                    (Eq. 3.4)
        L_pred-ls = mean_batch 1/H sum_h m_h mean_features (y_h - phi_x(x_{t+h}))^2     (Eq. 3.5)
        L_pred-ss = mean_batch 1/H sum_h m_h mean_features (phi_x^-1(y_h) - x_{t+h})^2  (Eq. 3.6)

    A masked step counts as 0 and the batch mean still divides by M (Algorithm 3, lines 11-16).
    The latent targets phi_x(x_{t+h}) are not detached: L_pred-ls trains the encoder from both
    sides. Also returns y_0, the actor-critic's input."""
    M, H1, d = states.shape
    H = H1 - 1
    y_all = rep.encoder(states)  # [M, H+1, L]
    y0 = y_all[:, 0]
    v = rep.action_encoder(acts)  # [M, H, La]
    preds, y = [], y0
    for h in range(H):
        y = y @ rep.K.T + v[:, h] @ rep.B.T
        preds.append(y)
    y_hat = torch.stack(preds, 1)  # [M, H, L]
    rec = ((rep.decoder(y0) - states[:, 0]) ** 2).mean()
    pred_latent = (((y_hat - y_all[:, 1:]) ** 2).mean(-1) * mask).sum(-1).div(H).mean()
    pred_state = (((rep.decoder(y_hat) - states[:, 1:]) ** 2).mean(-1) * mask).sum(-1).div(H).mean()
    return {"rec": rec, "pred_latent": pred_latent, "pred_state": pred_state, "y0": y0}


@dataclass
class Minibatch:
    """One minibatch of the rollout, one seed: obs [M, d] (normalised), actions [M, A] (the policy's
    samples), logprobs, advantages, returns, values [M]; the representation's windows starting at
    the same steps: states [M, H+1, d], acts [M, H, A] (the applied actions), mask [M, H]."""
    obs: torch.Tensor
    actions: torch.Tensor
    logprobs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    values: torch.Tensor
    states: torch.Tensor
    acts: torch.Tensor
    mask: torch.Tensor


def ppo_loss(agent: Agent, y: torch.Tensor, mb: Minibatch, clip_coef: float, ent_coef: float, vf_coef: float,
             norm_adv: bool = True, clip_vloss: bool = True) -> tuple[torch.Tensor, dict]:
    """CleanRL ppo_continuous_action.py's minibatch loss, on the latent y [M, L]."""
    newlogprob, entropy, newvalue = agent.evaluate(y, mb.actions)
    logratio = newlogprob - mb.logprobs
    ratio = logratio.exp()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
    adv = mb.advantages
    if norm_adv:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg_loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)).mean()
    if clip_vloss:
        v_clipped = mb.values + torch.clamp(newvalue - mb.values, -clip_coef, clip_coef)
        v_loss = 0.5 * torch.max((newvalue - mb.returns) ** 2, (v_clipped - mb.returns) ** 2).mean()
    else:
        v_loss = 0.5 * ((newvalue - mb.returns) ** 2).mean()
    loss = pg_loss - ent_coef * entropy.mean() + vf_coef * v_loss
    return loss, {"pg_loss": pg_loss, "v_loss": v_loss, "entropy": entropy.mean(), "approx_kl": approx_kl}


def minibatch_step(agent: Agent, rep: Representation, opt_ac: torch.optim.Adam, opt_km: torch.optim.Adam,
                   mb: Minibatch, cfg) -> dict:
    """One minibatch of Algorithm 3: the representation's gradient and PPO's (on y detached),
    each network's gradient-norm clip, both Adam steps. `cfg`: a kippo TrainConfig (resolved).
    Returns the losses (before the step)."""
    opt_km.zero_grad()
    terms = representation_losses(rep, mb.states, mb.acts, mb.mask)
    l_ki = cfg.w_rec * terms["rec"] + cfg.w_pred_latent * terms["pred_latent"] + cfg.w_pred_state * terms["pred_state"]
    l_ki.backward()  # Eq. 3.7
    opt_ac.zero_grad()
    loss, ppo = ppo_loss(agent, terms["y0"].detach(), mb, cfg.clip_coef, cfg.ent_coef, cfg.vf_coef, cfg.norm_adv,
                         cfg.clip_vloss)
    loss.backward()
    if cfg.koopman_max_grad_norm > 0:
        nn.utils.clip_grad_norm_(rep.parameters(), cfg.koopman_max_grad_norm)
    nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
    opt_km.step()
    opt_ac.step()
    return {**{k: v.detach() for k, v in terms.items() if k != "y0"}, **{k: v.detach() for k, v in ppo.items()}}


def update(agent: Agent, rep: Representation, opt_ac: torch.optim.Adam, opt_km: torch.optim.Adam,
           minibatches, cfg) -> list[dict]:
    """One iteration's update: `minibatches` yields the Minibatch of each (epoch, start) in the
    order CleanRL visits them (update_epochs passes over a shuffle of the rollout)."""
    return [minibatch_step(agent, rep, opt_ac, opt_km, mb, cfg) for mb in minibatches]


def optimisers(agent: Agent, rep: Representation, cfg) -> tuple[torch.optim.Adam, torch.optim.Adam]:
    """CleanRL's Adam (eps 1e-5) for the actor-critic at --learning-rate, and one for the
    representation at --koopman-lr (default: the same)."""
    return (torch.optim.Adam(agent.parameters(), lr=cfg.learning_rate, eps=1e-5),
            torch.optim.Adam(rep.parameters(), lr=cfg.koopman_lr, eps=1e-5))
