"""The representation's faster arithmetic (--kernels fast, the default) beside the reference
(--kernels reference: the arithmetic before it, bit for bit). Each function here takes `fast` and
computes the same quantity either way; only the rounding differs, and tests/test_losses.py
holds every loss and gradient of a real Hopper minibatch within 1e-5 relative of the reference.

Why each lever (measured one at a time, `kippo bench` prints the kernel costs on its machine):

- tanh as 2 sigmoid(2z) - 1. On AMD EPYC (AVX2) torch's float32 tanh costs 2-3x its sigmoid
  (a 256 x 128 tensor: ~160 us against ~70 us on one Zen 1 core). The 2z is free: the layer's
  GEMM scales its output and bias by alpha = beta = 2 (exact in binary floating point), then
  sigmoid, multiply and subtract run in place. Its error against torch.tanh is absolute, at most
  a few 1e-8 (the ulp of 1 doubled): in ulps of tanh it is small where |tanh| is near 1 and large
  near 0, where tanh(z) ~ z is smaller than that ulp (`kippo bench` measures both over the float32
  range). The backward is torch's tanh_backward on this t, d (1 - t^2), unchanged.
- the weight gradient of a thin first layer (in = the observation's or the action's few
  features) as the transposed product x^T d added back transposed: MKL runs [in, N] x [N, out] at
  2-3x the rate of [out, N] x [N, in] when `in` is 3 or 11.

- --kernels compiled: the same fast arithmetic, the representation's whole forward and backward
  through torch.compile (inductor fuses the ~400 small ops of a minibatch into a few loops, and
  may round the fused ones differently again). It compiles once per process and shape (~35 s
  cold on one core; its caches in ~/.cache/kippo/inductor make a warm start ~5 s), so it pays
  on long runs only, and it does not promise that batched seeds equal separate runs bit for bit.

All of it is torch ops (CPU and CUDA alike); PPO's arithmetic never goes through here.
"""

from __future__ import annotations

import os

import torch

THIN = 16  # a layer with fewer input features than this takes the transposed weight gradient


def linear_tanh(layer, x: torch.Tensor, fast: bool) -> torch.Tensor:
    """tanh(x W^T + b) of a networks.BLinear for x [S, N, in] -> [S, N, out]."""
    if not fast:
        return torch.tanh(layer(x))
    z2 = torch.baddbmm(layer.bias.unsqueeze(1), x, layer.weight.transpose(1, 2), beta=2.0, alpha=2.0)  # 2z
    if z2.requires_grad:  # under autograd (the tests' comparisons): out of place, so sigmoid's saved output stays
        return torch.sigmoid(z2) * 2.0 - 1.0
    return z2.sigmoid_().mul_(2.0).sub_(1.0)


def tanh(z: torch.Tensor, fast: bool) -> torch.Tensor:
    """The tanh linear_tanh applies, on a given pre-activation z (for the error measurements)."""
    return torch.sigmoid(z * 2.0) * 2.0 - 1.0 if fast else torch.tanh(z)


def add_weight_grad_(layer, d: torch.Tensor, x: torch.Tensor, fast: bool) -> None:
    """layer.weight.grad [S, out, in] += d^T x for d = dL/dz [S, N, out], x the input [S, N, in]."""
    w = layer.weight
    if fast and w.shape[2] < THIN:
        w.grad.add_(torch.bmm(x.transpose(1, 2), d).transpose(1, 2))  # [S, in, N] @ [S, N, out], transposed
    else:
        w.grad.baddbmm_(d.transpose(1, 2), x)  # [S, out, N] @ [S, N, in]


_COMPILED: dict = {}


def compiled(fn):
    """torch.compile(fn), once per process, with inductor's caches kept on disk between runs."""
    if fn not in _COMPILED:
        os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "kippo",
                                                                      "inductor"))
        _COMPILED[fn] = torch.compile(fn, dynamic=False)
    return _COMPILED[fn]


def tanh_errors(fast: bool, stride: int = 4096) -> dict:
    """tanh's float32 error against float64's correctly rounded tanh, over every `stride`-th float32
    bit pattern (both signs, all finite values): the largest absolute error, and the largest error
    in units in the last place (ulps of the float32 result) over all of them and where |tanh| >= 1/16.
    Measured, not assumed: `kippo bench` prints it for both kernels."""
    bits = torch.arange(0, 0x7F800000, stride, dtype=torch.int64).to(torch.int32)
    pos = bits.view(torch.float32)
    z = torch.cat([pos, -pos])
    got = tanh(z, fast).double()
    exact = torch.tanh(z.double())
    want = exact.float().double()  # the correctly rounded float32 result
    ulp = (torch.nextafter(want.float(), torch.tensor(float("inf"))).double() - want).abs().clamp_min(2.0 ** -149)
    err_ulps = (got - exact).abs() / ulp
    big = want.abs() >= 1 / 16
    return {"max_abs": float((got - exact).abs().max()), "max_ulps": float(err_ulps.max()),
            "max_ulps_where_abs_ge_1_16": float(err_ulps[big].max()), "points": int(z.numel())}
