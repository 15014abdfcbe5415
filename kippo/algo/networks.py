"""Networks with a leading trial dimension S: every parameter is [S, ...] and every forward pass
is one batched matmul for all trials (S = 1 for a single run). Each trial's slice of a parameter
has exactly the shape of the torch.nn layer it stands for (Linear weight [out, in]), so a
checkpoint stores one trial's slices and knows nothing of how it was trained.

Shapes: inputs are [S, N, features]; outputs [S, N, features'].
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
from torch import nn

from kippo.algo import kernels

LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class BLinear(nn.Module):
    """S independent Linear layers: weight [S, out, in], bias [S, out].

    Every op here computes each trial's slice with the same arithmetic whatever S is, so batched
    trials equal separate runs bit for bit. bmm keeps that for every shape we use except one
    output column: with S = 1 torch routes [1, N, in] x [1, in, 1] to a matrix-vector kernel that
    rounds differently from the batched one, so a one-output layer (the critic's head) is a
    multiply and a sum over features, which are S-invariant."""

    def __init__(self, num: int, fan_in: int, fan_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num, fan_out, fan_in))
        self.bias = nn.Parameter(torch.zeros(num, fan_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [S, N, in] -> [S, N, out]
        if self.weight.shape[1] == 1:  # [S, N, in] * [S, 1, in] summed over in -> [S, N, 1]
            return (x * self.weight).sum(-1, keepdim=True) + self.bias.unsqueeze(1)
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight.transpose(1, 2))

    @torch.no_grad()
    def init_(self, gens: Sequence[torch.Generator], kind: str, gain: float = 1.0) -> None:
        for s, g in enumerate(gens):
            if kind == "orthogonal":
                nn.init.orthogonal_(self.weight[s], gain=gain, generator=g)
            elif kind == "xavier":
                nn.init.xavier_uniform_(self.weight[s], gain=gain, generator=g)
            else:
                raise ValueError(kind)
        self.bias.zero_()


class BMLP(nn.Module):
    """in -> [hidden] * layers (tanh) -> out (linear)."""

    def __init__(self, num: int, sizes: Sequence[int]):
        super().__init__()
        self.layers = nn.ModuleList(BLinear(num, a, b) for a, b in zip(sizes[:-1], sizes[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mlp_forward(self, x)


def mlp_forward(mlp: BMLP, x: torch.Tensor, fast: bool = False, keep: Optional[list] = None) -> torch.Tensor:
    """The one torch forward of a BMLP, x [S, N, in] -> [S, N, out]: tanh after every layer but the
    last. fast: the hidden layers through kippo.algo.kernels (--kernels fast: the representation's
    update). keep: a list each layer's input is appended to (what a hand-written backward needs).
    (The rollout's numpy copy is kippo.algo.inference.mlp_forward, tested equal.)"""
    last = len(mlp.layers) - 1
    for i, layer in enumerate(mlp.layers):
        if keep is not None:
            keep.append(x)
        x = kernels.linear_tanh(layer, x, fast) if i < last else layer(x)
    return x


def latent_rollout(K: torch.Tensor, B: torch.Tensor, y0: torch.Tensor, v: torch.Tensor) -> list[torch.Tensor]:
    """The one latent rollout y_h = K y_{h-1} + B phi_u(u_{h-1}), h = 1..H, for y0 [S, N, L] and
    v = phi_u(u) [S, N, H, La]: [y_0, y_1, .., y_H], each [S, N, L] (the losses, the checkpoint
    readers' predictions, the viewer and the audit all roll out through here)."""
    S, N, H, _ = v.shape
    bv = torch.bmm(v.reshape(S, N * H, -1), B.transpose(1, 2)).view(S, N, H, -1)  # B phi_u(u_h) for every h at once
    kt = K.transpose(1, 2)
    ys = [y0]
    for h in range(H):  # the only loop: the latent recursion
        ys.append(torch.baddbmm(bv[:, :, h], ys[-1], kt))
    return ys


def mlp_sizes(fan_in: int, hidden: int, layers: int, fan_out: int) -> list[int]:
    return [fan_in] + [hidden] * layers + [fan_out]


class ActorCritic(nn.Module):
    """CleanRL ppo_continuous_action.py Agent for S trials: separate 64-64 tanh actor and critic,
    orthogonal init (gain sqrt 2; actor head 0.01, critic head 1.0), state-independent log-std."""

    def __init__(self, num: int, obs_dim: int, act_dim: int, gens: Optional[Sequence[torch.Generator]] = None,
                 hidden: int = 64):
        super().__init__()
        self.num, self.obs_dim, self.act_dim = num, obs_dim, act_dim
        self.critic = BMLP(num, [obs_dim, hidden, hidden, 1])
        self.actor_mean = BMLP(num, [obs_dim, hidden, hidden, act_dim])
        self.actor_logstd = nn.Parameter(torch.zeros(num, 1, act_dim))
        if gens is not None:
            # CleanRL's order: critic layers, then actor layers
            for mlp, head_gain in ((self.critic, 1.0), (self.actor_mean, 0.01)):
                for i, layer in enumerate(mlp.layers):
                    last = i == len(mlp.layers) - 1
                    layer.init_(gens, "orthogonal", head_gain if last else math.sqrt(2))

    def get_value(self, x: torch.Tensor) -> torch.Tensor:  # [S, N, obs] -> [S, N]
        return self.critic(x).squeeze(-1)

    def dist_params(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.actor_mean(x)
        return mean, self.actor_logstd.expand_as(mean)

    @staticmethod
    def log_prob(action: torch.Tensor, mean: torch.Tensor, logstd: torch.Tensor) -> torch.Tensor:
        """Normal(mean, exp(logstd)).log_prob(action).sum(-1), as torch.distributions computes it."""
        var = torch.exp(2 * logstd)
        return (-((action - mean) ** 2) / (2 * var) - logstd - LOG_SQRT_2PI).sum(-1)

    @staticmethod
    def entropy(logstd: torch.Tensor) -> torch.Tensor:
        return (0.5 + LOG_SQRT_2PI + logstd).sum(-1)


class KoopmanModel(nn.Module):
    """State encoder phi_x, decoder phi_x^-1, action encoder phi_u (tanh MLPs, Xavier-uniform),
    and the linear latent dynamics y' = K y + B phi_u(u) (K orthogonal init, B zeros)."""

    def __init__(self, num: int, obs_dim: int, act_dim: int, latent_dim: int, latent_action_dim: int,
                 hidden_layers: int = 2, hidden_size: int = 128, gens: Optional[Sequence[torch.Generator]] = None):
        super().__init__()
        self.num, self.obs_dim, self.act_dim = num, obs_dim, act_dim
        self.latent_dim, self.latent_action_dim = latent_dim, latent_action_dim
        self.encoder = BMLP(num, mlp_sizes(obs_dim, hidden_size, hidden_layers, latent_dim))
        self.decoder = BMLP(num, mlp_sizes(latent_dim, hidden_size, hidden_layers, obs_dim))
        self.action_encoder = BMLP(num, mlp_sizes(act_dim, hidden_size, hidden_layers, latent_action_dim))
        self.K = nn.Parameter(torch.empty(num, latent_dim, latent_dim))
        self.B = nn.Parameter(torch.zeros(num, latent_dim, latent_action_dim))
        if gens is not None:
            for mlp in (self.encoder, self.decoder, self.action_encoder):
                for layer in mlp.layers:
                    layer.init_(gens, "xavier")
            with torch.no_grad():
                for s, g in enumerate(gens):
                    nn.init.orthogonal_(self.K[s], generator=g)

    def encode(self, x: torch.Tensor) -> torch.Tensor:  # [S, N, obs] -> [S, N, latent]
        return self.encoder(x)

    def decode(self, y: torch.Tensor) -> torch.Tensor:  # [S, N, latent] -> [S, N, obs]
        return self.decoder(y)

    def predict_latent(self, y0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """y0 [S, N, L], actions [S, N, H, A] -> predicted latents y_1..y_H [S, N, H, L]."""
        S, N, H, A = actions.shape
        v = self.action_encoder(actions.reshape(S, N * H, A)).view(S, N, H, -1)  # [S, N, H, La]
        return torch.stack(latent_rollout(self.K, self.B, y0, v)[1:], 2)


def trial_generators(seeds: Sequence[int], device: str = "cpu") -> list[torch.Generator]:
    return [torch.Generator(device=device).manual_seed(int(s)) for s in seeds]


def slice_state(module: nn.Module, s: int) -> dict[str, torch.Tensor]:
    """Trial s's parameters, each with its torch.nn shape (no trial dimension), on the CPU."""
    return {k: v[s].detach().cpu().clone() for k, v in module.state_dict().items()}


def stack_states(states: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([st[k] for st in states]) for k in states[0]}

