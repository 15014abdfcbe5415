"""Adam over one flat, padded buffer per network: the trainer's optimiser.

Why flat: `torch.optim.Adam(fused=True)` runs one kernel, but its Python step (grouping by device
and dtype, per-parameter step counters; `_foreach_add_` has no fused CPU kernel) costs ~0.3 ms,
more than the kernel on these small networks, and the trainer steps two optimisers 320 times per
iteration; zeroing and per-trial clipping cost one op per parameter as well. Here a module's
parameters (and their gradients) are views into one [S, P] buffer, so zeroing, the per-trial
gradient-norm clip and the Adam step are one op each.

Why padded: elementwise CPU kernels run a vectorised main loop and a scalar tail, which round
differently (FMA). With a [S, 3] bias, trial 0's elements fall in the vector loop when S = 4 and
in the tail when S = 1, so a seed's numbers depended on how many trials shared its process. Each
trial's row is padded to a multiple of 16 floats (one AVX-512 vector), so every element takes the
same path whatever S is: batched trials equal separate runs bit for bit. The padding's gradient
is zero, so Adam leaves it at zero.

The update rule is torch's (`torch._fused_adam_`, the kernel torch.optim.Adam(fused=True) calls,
with the same arguments); tests/test_losses.py checks it against torch.optim.Adam bit for bit.
The checkpoint keeps torch.nn names and shapes per trial (`state_slice` / `load_slices`).
"""

from __future__ import annotations

import torch
from torch import nn

ALIGN = 16  # floats per trial row: one AVX-512 register (and two AVX2 ones)


class FlatAdam:
    def __init__(self, module: nn.Module, lr: float, eps: float = 1e-5, betas=(0.9, 0.999)):
        named = list(module.named_parameters())
        S = named[0][1].shape[0]
        self.names = [n for n, _ in named]
        self.shapes = [tuple(p.shape) for _, p in named]
        sizes = [p[0].numel() for _, p in named]
        self.offsets = [sum(sizes[:i]) for i in range(len(sizes))]
        self.sizes = sizes
        P = -(-sum(sizes) // ALIGN) * ALIGN
        dev = named[0][1].device
        self.data = torch.zeros(S, P, device=dev)
        self.grad = torch.zeros(S, P, device=dev)
        self.exp_avg = torch.zeros(S, P, device=dev)
        self.exp_avg_sq = torch.zeros(S, P, device=dev)
        self.step_count = torch.zeros((), dtype=torch.float32, device=dev)
        with torch.no_grad():
            for (_, p), view in zip(named, self._views(self.data)):
                view.copy_(p)
                p.data = view  # the parameter now lives in the flat buffer
            for (_, p), view in zip(named, self._views(self.grad)):
                p.grad = view  # autograd accumulates into it in place
        self.param_groups = [{"lr": lr, "betas": betas, "eps": eps}]

    def share_memory_(self) -> "FlatAdam":
        """Move the buffers (and with them the parameters and gradients, views into them) to
        shared memory, so a forked process updates the very weights this one reads
        (kippo.training.spare_core). Same storages, same values: the arithmetic is unchanged."""
        for t in (self.data, self.grad, self.exp_avg, self.exp_avg_sq, self.step_count):
            t.share_memory_()
        return self

    def _views(self, flat: torch.Tensor) -> list[torch.Tensor]:
        """Per-parameter views [S, *shape] of a flat [S, P] buffer."""
        S = flat.shape[0]
        return [flat[:, o:o + n].view(S, *shape[1:]) for o, n, shape in zip(self.offsets, self.sizes, self.shapes)]

    def zero_grad(self) -> None:
        self.grad.zero_()

    def clip_grad_norm_per_trial_(self, max_norm: float) -> torch.Tensor:
        """torch.nn.utils.clip_grad_norm_ for each trial's gradients; returns the norms [S] before."""
        norms = self.grad.norm(dim=1)
        self.grad.mul_(torch.clamp(max_norm / (norms + 1e-6), max=1.0).unsqueeze(1))
        return norms

    @torch.no_grad()
    def step(self) -> None:
        g = self.param_groups[0]
        beta1, beta2 = g["betas"]
        self.step_count.add_(1)
        torch._fused_adam_([self.data], [self.grad], [self.exp_avg], [self.exp_avg_sq], [], [self.step_count],
                           amsgrad=False, lr=g["lr"], beta1=beta1, beta2=beta2, weight_decay=0.0, eps=g["eps"],
                           maximize=False, grad_scale=None, found_inf=None)

    # ---- per-trial state as the checkpoint stores it (torch.nn names and shapes) -----------------
    def state_slice(self, s: int) -> dict:
        return {"step": float(self.step_count),
                "exp_avg": {n: v[s].detach().cpu().clone() for n, v in zip(self.names, self._views(self.exp_avg))},
                "exp_avg_sq": {n: v[s].detach().cpu().clone()
                               for n, v in zip(self.names, self._views(self.exp_avg_sq))}}

    @torch.no_grad()
    def load_slices(self, slices: list[dict]) -> None:
        """The inverse of `state_slice`, one slice per trial (all at the same step)."""
        self.step_count.fill_(float(slices[0]["step"]))
        if not slices[0]["exp_avg"]:  # saved before the first update
            self.exp_avg.zero_()
            self.exp_avg_sq.zero_()
            return
        for key, flat in (("exp_avg", self.exp_avg), ("exp_avg_sq", self.exp_avg_sq)):
            for n, view in zip(self.names, self._views(flat)):
                view.copy_(torch.stack([sl[key][n] for sl in slices]).to(view.device))


def clip_grad_norm_joint_(opts: list[FlatAdam], max_norm: float) -> torch.Tensor:
    """torch.nn.utils.clip_grad_norm_ over the parameters of several optimisers together, per
    trial: one norm sqrt(sum of every squared gradient) and one scale for all of them, as
    CleanRL's clip over all of its agent's parameters (--grad-clip joint). Returns the norms [S]."""
    norms = torch.stack([o.grad.norm(dim=1) for o in opts]).norm(dim=0)  # [S]
    coef = torch.clamp(max_norm / (norms + 1e-6), max=1.0).unsqueeze(1)
    for o in opts:
        o.grad.mul_(coef)
    return norms
