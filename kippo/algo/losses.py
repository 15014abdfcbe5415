"""The loss maths, per trial ([S] tensors): CleanRL's PPO/RPO loss and the KIPPO representation
losses (thesis Eq. 3.3-3.7). Everything is vectorised over trials, batch and horizon."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch

from kippo.algo import kernels
from kippo.algo.networks import ActorCritic, KoopmanModel, latent_rollout, mlp_forward
from kippo.terms import TERMS, needed


@dataclass
class PPOTerms:
    pg_loss: torch.Tensor  # [S]
    v_loss: torch.Tensor
    entropy: torch.Tensor
    old_approx_kl: torch.Tensor
    approx_kl: torch.Tensor
    clipfrac: torch.Tensor

    def total(self, ent_coef: float, vf_coef: float) -> torch.Tensor:  # [S]
        return self.pg_loss - ent_coef * self.entropy + vf_coef * self.v_loss


# ---- the networks' forward, keeping what a hand-written backward needs ----------------------------

def _mlp_forward(mlp, x: torch.Tensor, fast: bool = False) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """x [S, N, in] -> out [S, N, out] and each layer's input (the activations backward needs).
    fast: the hidden layers through kippo.algo.kernels (--kernels fast; the representation's)."""
    inputs: list[torch.Tensor] = []
    return mlp_forward(mlp, x, fast, keep=inputs), inputs


def _mlp_backward(mlp, inputs: list[torch.Tensor], d_out: torch.Tensor, need_input_grad: bool,
                  fast: bool = False) -> Optional[torch.Tensor]:
    """Accumulate the layers' weight and bias gradients into their .grad for d_out = dL/d(out);
    returns dL/d(input) when asked. A hidden layer's output is tanh(z) = the next layer's input."""
    d = d_out
    for i in range(len(mlp.layers) - 1, -1, -1):
        layer, x = mlp.layers[i], inputs[i]
        if i < len(mlp.layers) - 1:  # d was dL/d tanh(z): dL/dz = d (1 - tanh^2)
            d = torch.ops.aten.tanh_backward(d, inputs[i + 1])
        w = layer.weight  # [S, out, in]
        if w.shape[1] == 1:  # the mul-and-sum head (networks.BLinear)
            layer.weight.grad.add_((d * x).sum(1, keepdim=True))
        else:
            kernels.add_weight_grad_(layer, d, x, fast)
        layer.bias.grad.add_(d.sum(1))
        if i > 0 or need_input_grad:
            d = d * w if w.shape[1] == 1 else torch.bmm(d, w)  # [S, N, out] @ [S, out, in]
    return d if need_input_grad else None


@dataclass
class PPOForward:
    """The forward's intermediates the hand-written gradient needs (ppo_loss_backward)."""
    mean: torch.Tensor  # [S, M, A], with the RPO noise
    logstd: torch.Tensor  # [S, M, A]
    actor_acts: list  # the actor's layer inputs
    critic_acts: list
    newvalue: torch.Tensor  # [S, M]
    ratio: torch.Tensor  # [S, M]
    advantages: torch.Tensor  # [S, M], normalised when norm_adv
    pg_loss1: torch.Tensor
    pg_loss2: torch.Tensor
    v_loss_unclipped: Optional[torch.Tensor]  # [S, M] (clip_vloss only)
    v_loss_clipped: Optional[torch.Tensor]
    v_clipped: Optional[torch.Tensor]


def ppo_forward(ac: ActorCritic, x: torch.Tensor, actions: torch.Tensor, old_logprob: torch.Tensor,
                advantages: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor, *, clip_coef: float,
                norm_adv: bool = True, clip_vloss: bool = True,
                rpo_noise: Optional[torch.Tensor] = None) -> tuple[PPOTerms, PPOForward]:
    """CleanRL ppo_continuous_action.py's minibatch loss for S trials: the one forward both
    gradients use (autograd's through `ppo_loss`, and `ppo_loss_backward`'s by hand).

    x [S, M, in]; actions [S, M, A]; old_logprob, advantages, returns, old_values [S, M].
    rpo_noise [S, M, A] (RPO): U(-alpha, alpha) added to the action mean, in the update only.
    """
    mean, actor_acts = _mlp_forward(ac.actor_mean, x)
    if rpo_noise is not None:
        mean = mean + rpo_noise
    logstd = ac.actor_logstd.expand_as(mean)
    newlogprob = ac.log_prob(actions, mean, logstd)
    entropy = ac.entropy(logstd)
    value_out, critic_acts = _mlp_forward(ac.critic, x)
    newvalue = value_out.squeeze(-1)
    logratio = newlogprob - old_logprob
    ratio = logratio.exp()
    with torch.no_grad():
        old_approx_kl = (-logratio).mean(1)
        approx_kl = ((ratio - 1) - logratio).mean(1)
        clipfrac = ((ratio - 1.0).abs() > clip_coef).float().mean(1)
    if norm_adv:  # per trial, per minibatch (unbiased std, as torch.std)
        advantages = (advantages - advantages.mean(1, keepdim=True)) / (advantages.std(1, keepdim=True) + 1e-8)
    pg_loss1 = -advantages * ratio
    pg_loss2 = -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    pg_loss = torch.max(pg_loss1, pg_loss2).mean(1)
    v_loss_unclipped = v_loss_clipped = v_clipped = None
    if clip_vloss:
        v_loss_unclipped = (newvalue - returns) ** 2
        v_clipped = old_values + torch.clamp(newvalue - old_values, -clip_coef, clip_coef)
        v_loss_clipped = (v_clipped - returns) ** 2
        v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean(1)
    else:
        v_loss = 0.5 * ((newvalue - returns) ** 2).mean(1)
    terms = PPOTerms(pg_loss, v_loss, entropy.mean(1), old_approx_kl, approx_kl, clipfrac)
    return terms, PPOForward(mean, logstd, actor_acts, critic_acts, newvalue, ratio, advantages, pg_loss1, pg_loss2,
                             v_loss_unclipped, v_loss_clipped, v_clipped)


def ppo_loss(ac: ActorCritic, x: torch.Tensor, actions: torch.Tensor, old_logprob: torch.Tensor,
             advantages: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor, *, clip_coef: float,
             norm_adv: bool = True, clip_vloss: bool = True, rpo_noise: Optional[torch.Tensor] = None) -> PPOTerms:
    """`ppo_forward`'s terms, for autograd: the tests hold `ppo_loss_backward` to autograd through it."""
    return ppo_forward(ac, x, actions, old_logprob, advantages, returns, old_values, clip_coef=clip_coef,
                       norm_adv=norm_adv, clip_vloss=clip_vloss, rpo_noise=rpo_noise)[0]


@dataclass
class KoopmanTerms:
    values: dict  # {term name (kippo.terms.TERMS): [S]}; a term not computed (weight 0) is 0
    y0: torch.Tensor  # [S, M, L]: phi_x(x_t) of the window starts (for the policy, detached there)

    def __getitem__(self, name: str) -> torch.Tensor:
        return self.values[name]

    def total(self, weights: dict) -> torch.Tensor:  # [S]: sum over the terms of weight * value, in TERMS order
        out = 0.0
        for t in TERMS:
            out = out + weights[t.name] * self.values[t.name]
        return out


@dataclass
class KoopmanForward:
    """The forward's intermediates the hand-written gradient needs (koopman_losses_backward)."""
    y_enc: torch.Tensor  # [S, M*(H+1), L] encoded window states (or [S, M, L]: the starts only)
    enc_acts: list
    ys: Optional[list]  # y_0 .. y_H, each [S, M, L]
    y_hat: Optional[torch.Tensor]  # [S, M, H, L]
    v: Optional[torch.Tensor]  # [S, M*H, La] encoded actions
    aenc_acts: Optional[list]
    x_dec: torch.Tensor  # [S, M, H+1, d] decoded y_0, y_hat (or [S, M, d]: y_0 only)
    dec_acts: list
    r_rec: torch.Tensor  # [S, M, d] reconstruction residual
    r_state: Optional[torch.Tensor]  # [S, M, H, d]
    r_lat: Optional[torch.Tensor]  # [S, M, H, L]


def koopman_forward(model: KoopmanModel, states: torch.Tensor, acts: torch.Tensor, mask: torch.Tensor,
                    need: Optional[dict] = None, fast: bool = False,
                    encode_actions: Optional[Callable] = None) -> tuple[KoopmanTerms, KoopmanForward]:
    """Thesis Eq. 3.3-3.6 for windows states [S, M, H+1, d], acts [S, M, H, A], mask [S, M, H]: the
    one forward both gradients use (autograd's through `koopman_losses`, and
    `koopman_losses_backward`'s by hand).

    L_rec = mean over batch and features of (phi_x^-1(phi_x(x_t)) - x_t)^2
    L_pred-ls = mean over batch of (1/H) sum_h m_h * mean_features (y_hat_h - phi_x(x_{t+h}))^2
    L_pred-ss = mean over batch of (1/H) sum_h m_h * mean_features (phi_x^-1(y_hat_h) - x_{t+h})^2
    Masked terms count as zero and the batch mean divides by |B| (Algorithm 3, lines 11-16). A
    term whose weight is 0 (need[name] False: kippo.terms.needed) is not computed: it is 0. fast:
    the networks' arithmetic of --kernels fast (kippo.algo.kernels), else the reference's.
    encode_actions: u [S, M*H, A] -> (phi_u(u), its activations), where phi_u runs elsewhere (the
    spare core's split); default: phi_u here.
    """
    need = {t.name: True for t in TERMS} if need is None else need
    need_latent, need_state = need["pred_latent"], need["pred_state"]
    S, M, H1, d = states.shape
    H = H1 - 1
    zero = states.new_zeros(S)
    # the targets phi_x(x_{t+h}) need the encoder on every window state; else on the starts only
    enc_in = states.reshape(S, M * H1, d) if need_latent else states[:, :, 0]
    y_enc, enc_acts = _mlp_forward(model.encoder, enc_in, fast)
    L = y_enc.shape[-1]
    y0 = y_enc.view(S, M, H1, L)[:, :, 0] if need_latent else y_enc  # [S, M, L]
    ys = y_hat = v = aenc_acts = r_state = r_lat = None
    if need_latent or need_state:  # y_h = y_{h-1} K^T + B phi_u(u_{h-1})
        u = acts.reshape(S, M * H, -1)
        v, aenc_acts = encode_actions(u) if encode_actions is not None else _mlp_forward(model.action_encoder, u, fast)
        ys = latent_rollout(model.K, model.B, y0, v.view(S, M, H, -1))  # v: [S, M*H, La]; y_0 .. y_H
        y_hat = torch.stack(ys[1:], 2)  # [S, M, H, L]
    if need_state:  # one decoder pass for the reconstruction and the H predictions
        dec_in = torch.cat([y0.unsqueeze(2), y_hat], 2).view(S, M * H1, L)
        x_dec, dec_acts = _mlp_forward(model.decoder, dec_in, fast)
        x_dec = x_dec.view(S, M, H1, d)
        r_rec = x_dec[:, :, 0] - states[:, :, 0]  # [S, M, d]
        r_state = x_dec[:, :, 1:] - states[:, :, 1:]  # [S, M, H, d]
        pred_state = ((r_state ** 2).mean(-1) * mask).sum(-1).div(H).mean(1)
    else:
        x_dec, dec_acts = _mlp_forward(model.decoder, y0, fast)
        r_rec = x_dec - states[:, :, 0]
        pred_state = zero
    rec = (r_rec ** 2).mean((1, 2))
    pred_latent = zero
    if need_latent:
        y_tgt = y_enc.view(S, M, H1, L)[:, :, 1:]
        r_lat = y_hat - y_tgt  # [S, M, H, L]
        pred_latent = ((r_lat ** 2).mean(-1) * mask).sum(-1).div(H).mean(1)
    return (KoopmanTerms({"rec": rec, "pred_latent": pred_latent, "pred_state": pred_state}, y0),
            KoopmanForward(y_enc, enc_acts, ys, y_hat, v, aenc_acts, x_dec, dec_acts, r_rec, r_state, r_lat))


def koopman_losses(model: KoopmanModel, states: torch.Tensor, acts: torch.Tensor, mask: torch.Tensor,
                   need: Optional[dict] = None, fast: bool = False) -> KoopmanTerms:
    """`koopman_forward`'s terms, for autograd: the tests hold `koopman_losses_backward` to autograd through it."""
    return koopman_forward(model, states, acts, mask, need, fast)[0]


# ---- the representation's losses with hand-written gradients -------------------------------------
#
# The forward is `koopman_forward` / `ppo_forward`; autograd through it (`koopman_losses`, `ppo_loss`)
# is what the tests compare these gradients with, and kippo/algo/reference.py (plain modules,
# autograd, torch.optim.Adam) what the whole update is held to. Why by hand: the representation's update is ~100 MFLOP per minibatch, which
# MKL runs in ~1.4 ms here, but autograd's bookkeeping (a node, saved tensors and an engine step
# for each of ~150 ops, then one AccumulateGrad per parameter) tripled that. Written out, the
# backward is the matmuls and elementwise ops it needs and nothing else, and the gradients go
# straight into the optimiser's flat buffer (the parameters' .grad views).

@torch.no_grad()
def koopman_losses_backward(model: KoopmanModel, states: torch.Tensor, acts: torch.Tensor, mask: torch.Tensor,
                            weights: dict, fast: bool = False,
                            action_encoder=None) -> KoopmanTerms:
    """`koopman_losses` and the gradient of sum_term weights[term] L_term (per trial, summed over
    trials), added to the model's parameters' .grad; weights {term name: weight} (kippo.terms).
    action_encoder: where phi_u's forward and backward run, an object with `forward(u)` -> (phi_u(u),
    activations) and `backward(activations, dL/d phi_u(u))` (the spare core's split,
    kippo.training.spare_core.ActionEncoderPass); default: here, in order.

    states [S, M, H+1, d], acts [S, M, H, A], mask [S, M, H]. Returns the terms, as koopman_losses.
    """
    S, M, H1, d = states.shape
    H = H1 - 1
    L = model.K.shape[-1]
    need = needed(weights)
    need_latent, need_state = need["pred_latent"], need["pred_state"]
    w_rec, w_pred_latent, w_pred_state = weights["rec"], weights["pred_latent"], weights["pred_state"]
    encode = action_encoder.forward if action_encoder is not None else None  # None: koopman_forward's own phi_u
    terms, f = koopman_forward(model, states, acts, mask, need, fast, encode)
    y_enc, enc_acts, ys, y_hat, v, aenc_acts = f.y_enc, f.enc_acts, f.ys, f.y_hat, f.v, f.aenc_acts
    x_dec, dec_acts, r_rec, r_state, r_lat = f.x_dec, f.dec_acts, f.r_rec, f.r_state, f.r_lat
    # ---- backward: dL/d(everything) for L = sum over trials of the weighted terms ----
    d_rec = r_rec * (2.0 * w_rec / (M * d))  # dL/d x_dec[:, :, 0]: d/dr of w mean(r^2)
    if need_state:
        d_xdec = torch.empty_like(x_dec)
        d_xdec[:, :, 0] = d_rec
        d_xdec[:, :, 1:] = r_state * (mask * (2.0 * w_pred_state / (H * M * d))).unsqueeze(-1)
        d_dec_in = _mlp_backward(model.decoder, dec_acts, d_xdec.view(S, M * H1, d), True, fast).view(S, M, H1, L)
        d_y0 = d_dec_in[:, :, 0]
        d_yhat = d_dec_in[:, :, 1:]
    else:
        d_y0 = _mlp_backward(model.decoder, dec_acts, d_rec, True, fast)
        d_yhat = None
    if need_latent:
        d_lat = r_lat * (mask * (2.0 * w_pred_latent / (H * M * L))).unsqueeze(-1)  # dL/d y_hat (and -dL/d target)
        d_yhat = d_lat if d_yhat is None else d_yhat + d_lat
    if d_yhat is not None:  # through the recursion y_h = y_{h-1} K^T + B v_h, last step first
        K = model.K
        d_bv = torch.empty_like(y_hat)
        g = d_yhat[:, :, H - 1]
        for h in range(H - 1, -1, -1):
            d_bv[:, :, h] = g
            K.grad.baddbmm_(g.transpose(1, 2), ys[h])  # dK += g^T y_{h-1}
            g = torch.bmm(g, K) + (d_yhat[:, :, h - 1] if h > 0 else 0.0)
        d_y0 = d_y0 + g
        d_bv = d_bv.view(S, M * H, L)
        model.B.grad.baddbmm_(d_bv.transpose(1, 2), v)
        d_v = torch.bmm(d_bv, model.B)  # dL/d phi_u(u) [S, M*H, La]
        if action_encoder is not None:
            action_encoder.backward(aenc_acts, d_v)
        else:
            _mlp_backward(model.action_encoder, aenc_acts, d_v, False, fast)
    if need_latent:
        d_enc = torch.empty_like(y_enc).view(S, M, H1, L)
        d_enc[:, :, 0] = d_y0
        d_enc[:, :, 1:] = -d_lat
        _mlp_backward(model.encoder, enc_acts, d_enc.view(S, M * H1, L), False, fast)
    else:
        _mlp_backward(model.encoder, enc_acts, d_y0, False, fast)
    return terms


def encoder_forward(model: KoopmanModel, x: torch.Tensor, fast: bool = False) -> tuple[torch.Tensor, list]:
    """phi_x(x) [S, N, L] of observations x [S, N, obs], and the activations `encoder_backward`
    needs: the controls' policy input (kippo.algorithms: ppo_encoder, ppo_random_encoder)."""
    return _mlp_forward(model.encoder, x, fast)


@torch.no_grad()
def encoder_backward(model: KoopmanModel, acts: list, d_y: torch.Tensor, fast: bool = False) -> None:
    """The encoder's weight gradients for dL/d phi_x(x) = d_y [S, N, L], added to their .grad."""
    _mlp_backward(model.encoder, acts, d_y, False, fast)


@torch.no_grad()
def ppo_loss_backward(ac: ActorCritic, x: torch.Tensor, actions: torch.Tensor, old_logprob: torch.Tensor,
                      advantages: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor, *, clip_coef: float,
                      ent_coef: float, vf_coef: float, norm_adv: bool = True, clip_vloss: bool = True,
                      rpo_noise: Optional[torch.Tensor] = None, need_input_grad: bool = False):
    """`ppo_loss` and the gradient of its total (pg - ent_coef entropy + vf_coef v_loss, summed
    over trials) added to the actor-critic's parameters' .grad, written by hand for the same
    reason as `koopman_losses_backward` (the minibatch is 64 rows of 64-wide layers: autograd's
    bookkeeping was most of the cost). Where autograd's subgradient has a choice it is followed:
    torch.max splits the gradient evenly on ties, torch.clamp passes it strictly inside (min, max).
    need_input_grad: returns (terms, dL/dx [S, M, in]) for an input network that PPO trains."""
    S, M, _ = x.shape
    terms, f = ppo_forward(ac, x, actions, old_logprob, advantages, returns, old_values, clip_coef=clip_coef,
                           norm_adv=norm_adv, clip_vloss=clip_vloss, rpo_noise=rpo_noise)
    mean, logstd, ratio, advantages, newvalue = f.mean, f.logstd, f.ratio, f.advantages, f.newvalue
    pg_loss1, pg_loss2 = f.pg_loss1, f.pg_loss2
    v_loss_unclipped, v_loss_clipped, v_clipped = f.v_loss_unclipped, f.v_loss_clipped, f.v_clipped
    actor_acts, critic_acts = f.actor_acts, f.critic_acts
    lo, hi = 1 - clip_coef, 1 + clip_coef
    # ---- backward ----
    first = lambda a, b: torch.where(a > b, 1.0, torch.where(a == b, 0.5, 0.0))  # torch.max's share to a
    inside = lambda t, a, b: ((t > a) & (t < b)).float()  # torch.clamp passes the gradient strictly inside
    w1 = first(pg_loss1, pg_loss2)
    d_ratio = (-advantages / M) * (w1 + (1 - w1) * inside(ratio, lo, hi))
    d_logprob = d_ratio * ratio  # [S, M]: d/d newlogprob (= d/d logratio)
    diff = actions - mean
    var = torch.exp(2 * logstd)
    d_mean = d_logprob.unsqueeze(-1) * diff / var  # [S, M, A]
    d_logstd = (d_logprob.unsqueeze(-1) * (diff * diff / var - 1.0)).sum(1, keepdim=True) - ent_coef  # [S, 1, A]
    if clip_vloss:
        w1 = first(v_loss_unclipped, v_loss_clipped)
        d_value = (vf_coef / M) * (w1 * (newvalue - returns) + (1 - w1) * (v_clipped - returns)
                                   * inside(newvalue - old_values, -clip_coef, clip_coef))
    else:
        d_value = (vf_coef / M) * (newvalue - returns)
    ac.actor_logstd.grad.add_(d_logstd)
    d_x_actor = _mlp_backward(ac.actor_mean, actor_acts, d_mean, need_input_grad)
    d_x_critic = _mlp_backward(ac.critic, critic_acts, d_value.unsqueeze(-1), need_input_grad)
    return (terms, d_x_actor + d_x_critic) if need_input_grad else terms
