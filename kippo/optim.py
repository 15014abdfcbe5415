"""Adam with torch's fused kernel, called directly.

`torch.optim.Adam(fused=True)` runs one kernel for all parameters, but its Python step (grouping
tensors by device and dtype, checks, state bookkeeping) costs ~0.4 ms, more than the kernel on
these small networks, and the trainer steps two optimisers 320 times per iteration. This class
keeps torch's Adam (its state dict, `opt.state[p]` layout and hyperparameters, so checkpoints
and `adam_slice` / `adam_load` are unchanged) and replaces only `step()` with the two calls the
fused path makes: step counters + 1, then `torch._fused_adam_`. Same kernel, same arguments, so
the same numbers (tests/test_losses.py checks it bit for bit against torch.optim.Adam).
"""

from __future__ import annotations

import torch


class FusedAdam(torch.optim.Adam):
    def __init__(self, params, lr: float, eps: float = 1e-5, betas=(0.9, 0.999)):
        super().__init__(params, lr=lr, eps=eps, betas=betas, fused=True)
        if len(self.param_groups) != 1:
            raise ValueError("FusedAdam takes one parameter group")

    @torch.no_grad()
    def step(self, closure=None):  # noqa: D102 - torch.optim.Adam's step, its fused path only
        if closure is not None:
            raise ValueError("FusedAdam.step takes no closure")
        group = self.param_groups[0]
        params = [p for p in group["params"] if p.grad is not None]
        if not params:
            return None
        state = self.state
        for p in params:
            if not state[p]:  # lazy init, as torch.optim.Adam._init_group for fused
                state[p] = {"step": torch.zeros((), dtype=torch.float32, device=p.device),
                            "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                            "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
        steps = [state[p]["step"] for p in params]
        torch._foreach_add_(steps, 1)
        beta1, beta2 = group["betas"]
        torch._fused_adam_(params, [p.grad for p in params], [state[p]["exp_avg"] for p in params],
                           [state[p]["exp_avg_sq"] for p in params], [], steps, amsgrad=False, lr=group["lr"],
                           beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"], eps=group["eps"],
                           maximize=False, grad_scale=None, found_inf=None)
        return None
