"""The rollout's forward pass in numpy, fed the weights once per iteration.

At batch 1 a torch op costs several microseconds of dispatch, more than the arithmetic; one
policy step is ~30 ops (encoder, actor, critic, sampling, log-prob), which made the policy cost
more than a Hopper physics step. The same float32 arithmetic in numpy costs a fraction of that.
The weights do not change during a rollout, so they are copied (transposed, contiguous) once per
iteration. Each trial's slice is computed by the same calls whatever the number of trials S
(stacked matmuls are one BLAS call per slice; a one-output head is a multiply and a sum), so
batched trials still equal separate runs bit for bit.

The actions agree with the torch forward to float32 rounding (not bit for bit: another BLAS);
the update recomputes log-probabilities and values with torch anyway, as CleanRL's batched
update recomputes what its rollout computed one step at a time.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from kippo.algo.networks import BMLP, LOG_SQRT_2PI, ActorCritic, KoopmanModel


def mlp_weights(mlp: BMLP) -> list[tuple[np.ndarray, np.ndarray, bool]]:
    """(W^T [S, in, out] or the head's row [S, 1, in], b [S, 1, out], is_head_of_one) per layer:
    the weights as mlp_forward reads them (also kippo.agent.policy's, once, at load)."""
    out = []
    for layer in mlp.layers:
        w = layer.weight.detach().cpu().numpy()  # [S, out, in]
        b = layer.bias.detach().cpu().numpy()[:, None, :].copy()  # [S, 1, out]
        if w.shape[1] == 1:
            out.append((w.copy(), b, True))  # [S, 1, in]
        else:
            out.append((np.ascontiguousarray(w.transpose(0, 2, 1)), b, False))
    return out


def _tanh(x: np.ndarray) -> np.ndarray:
    """tanh with each trial's slice through the same SIMD path whatever S is: one call when a
    slice is whole vectors (16 floats), else one call per trial."""
    if x[0].size % 16 == 0:
        return np.tanh(x)
    return np.stack([np.tanh(row) for row in x])


def mlp_forward(layers, x: np.ndarray) -> np.ndarray:
    """x [S, N, in] -> [S, N, out]: tanh between layers, the last layer linear."""
    last = len(layers) - 1
    for i, (w, b, head) in enumerate(layers):
        x = (x * w).sum(-1, keepdims=True) + b if head else np.matmul(x, w) + b
        if i < last:
            x = _tanh(x)
    return x


class NumpyPolicy:
    """Sampling from the policy (and, for KIPPO, its encoder) for S trials, one step at a time."""

    def __init__(self, ac: ActorCritic, km: Optional[KoopmanModel]):
        self.ac, self.km = ac, km
        self.refresh()

    def refresh(self) -> None:
        """Copy the current weights (call once per iteration, after the update)."""
        self.encoder = mlp_weights(self.km.encoder) if self.km is not None else None
        self.actor = mlp_weights(self.ac.actor_mean)
        self.critic = mlp_weights(self.ac.critic)
        logstd = self.ac.actor_logstd.detach().cpu().numpy()[:, 0]  # [S, A]
        self.logstd = logstd
        # exp per trial: a SIMD loop and its scalar tail round differently, and which elements
        # fall in the tail depends on S
        self.std = np.stack([np.exp(row) for row in logstd])
        self.var = np.stack([np.exp(2 * row) for row in logstd])

    def features(self, obs: np.ndarray) -> np.ndarray:
        """[S, d] normalised observations -> the policy's input [S, 1, in] (phi_x(x) for KIPPO)."""
        x = obs[:, None, :]
        return mlp_forward(self.encoder, x) if self.encoder is not None else x

    def value(self, obs: np.ndarray) -> np.ndarray:  # [S, d] -> [S]
        return mlp_forward(self.critic, self.features(obs))[:, 0, 0]

    def step(self, obs: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """obs [S, d], noise [S, A] standard normal -> action [S, A], log-prob [S], value [S]."""
        y = self.features(obs)
        mean = mlp_forward(self.actor, y)[:, 0]
        action = mean + self.std * noise
        # Normal(mean, std).log_prob(action).sum(-1), as ActorCritic.log_prob computes it
        logprob = (-((action - mean) ** 2) / (2 * self.var) - self.logstd - np.float32(LOG_SQRT_2PI)).sum(-1)
        value = mlp_forward(self.critic, y)[:, 0, 0]
        return action, logprob, value


def draw_action_noise(gens: list[torch.Generator], steps: int, act_dim: int) -> np.ndarray:
    """One iteration's standard-normal action noise, one draw per trial: [S, T, A] float32."""
    return torch.stack([torch.randn(steps, act_dim, generator=g) for g in gens]).numpy()
