"""The representation's arithmetic floor on this machine (`kippo bench`'s "floor" section): every
matrix product one KIPPO minibatch computes (forward and hand-written backward, at the trainer's
shapes), each timed as the trainer calls it (torch.bmm, one core), and the tanh's cost per element.

floor = the products' time + the tanh's, per iteration: what the representation's update would
cost if it were nothing but its GEMMs at the rate this CPU runs them at these shapes. Set against
the measured update it says how far from the matmul rate the rest of the update (the small ops,
the elementwise work) keeps it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from kippo.algo import kernels
from kippo.config import TrainConfig
from kippo.envs import check_env_id


@dataclass
class Floor:
    env_id: str
    horizon: int
    gflop: float  # the representation's matrix products per iteration
    gemm_s: float  # their time per iteration at the measured rates
    tanh_elems: int  # hidden activations per iteration
    tanh_ns: dict  # kernels -> ns per element

    @property
    def gemm_rate(self) -> float:  # GFLOP/s
        return self.gflop / self.gemm_s

    def floor_s(self, kernel: str) -> float:
        return self.gemm_s + self.tanh_elems * self.tanh_ns[kernel] * 1e-9


def _mlp(sizes: list[int], rows: int, need_input_grad: bool) -> list[tuple[int, int, int]]:
    """(m, k, n) of C[m, n] = A[m, k] B[k, n] for an MLP's forward, weight and input gradients."""
    out = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        out += [(rows, a, b), (b, rows, a)]  # forward; weight gradient d^T x
        if i > 0 or need_input_grad:
            out.append((rows, b, a))  # input gradient d W
    return out


def minibatch_gemms(obs_dim: int, act_dim: int, cfg: TrainConfig) -> list[tuple[int, int, int]]:
    """Every product of one minibatch of koopman_losses_backward at its default weights (all
    three terms on): encoder and decoder on M (H+1) window states, action encoder on M H actions,
    B on the encoded actions, K over the horizon."""
    M, H, L, La = cfg.minibatch_size, cfg.horizon, cfg.latent_dim, cfg.latent_action_dim
    hid = [cfg.hidden_size] * cfg.hidden_layers
    g = _mlp([obs_dim, *hid, L], M * (H + 1), False)  # encoder
    g += _mlp([L, *hid, obs_dim], M * (H + 1), True)  # decoder (its input gradient feeds the latents)
    g += _mlp([act_dim, *hid, La], M * H, False)  # action encoder
    g += [(M * H, La, L), (L, M * H, La), (M * H, L, La)]  # B v, dB, dv
    g += [(M, L, L)] * H + [(L, M, L), (M, L, L)] * H  # the recursion and its backward
    return g


def _time(f, reps: int) -> float:
    for _ in range(10):
        f()
    t = time.perf_counter()
    for _ in range(reps):
        f()
    return (time.perf_counter() - t) / reps


def measure(env_id: str, reps: int = 200) -> Floor:
    torch.set_num_threads(1)
    env = check_env_id(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    cfg = TrainConfig(env_id=env_id).resolve()
    per_iter = cfg.update_epochs * cfg.num_minibatches
    gemms = minibatch_gemms(obs_dim, act_dim, cfg)
    cache: dict = {}
    for m, k, n in set(gemms):
        a, b = torch.randn(1, m, k), torch.randn(1, k, n)
        cache[(m, k, n)] = _time(lambda: torch.bmm(a, b), reps)
    gemm_s = sum(cache[s] for s in gemms) * per_iter
    gflop = sum(2 * m * k * n for m, k, n in gemms) * per_iter / 1e9
    M, H, hid = cfg.minibatch_size, cfg.horizon, cfg.hidden_size
    elems = cfg.hidden_layers * hid * (2 * M * (H + 1) + M * H) * per_iter
    z = torch.randn(1, M * (H + 1), hid)
    ns = {"reference": _time(lambda: torch.tanh(z), reps) / z.numel() * 1e9,
          "fast": _time(lambda: z.clone().mul_(2.0).sigmoid_().mul_(2.0).sub_(1.0), reps) / z.numel() * 1e9}
    return Floor(env_id, H, gflop, gemm_s, elems, ns)


def report(floors: list[Floor], achieved: dict) -> list[str]:
    """The section's rows; achieved: env_id -> {kernels: the representation's measured seconds per
    iteration (KIPPO's update less PPO's, one core)}."""
    rows = ["### The representation's floor", "",
            "Per iteration (10 epochs x 32 minibatches), one core: the matrix products of the representation's "
            "forward and backward at the trainer's shapes, timed one by one as the trainer calls them (torch.bmm), "
            "and its hidden layers' tanh. Measured: the representation's share of the update (KIPPO's update "
            "less PPO's, both on one core, `--spare-core off`).", "",
            "| env (H) | GFLOP / iteration | GEMM rate at these shapes | GEMMs alone | + tanh: floor (reference / fast) "
            "| measured (reference / fast) | achieved GFLOP/s (reference / fast) |",
            "|---|---:|---:|---:|---:|---:|---:|"]
    for f in floors:
        a = achieved.get(f.env_id, {})
        meas = " / ".join(f"{a[k]:.2f} s" if k in a else "-" for k in ("reference", "fast"))
        rate = " / ".join(f"{f.gflop / a[k]:.1f}" if a.get(k) else "-" for k in ("reference", "fast"))
        rows.append(f"| {f.env_id} ({f.horizon}) | {f.gflop:.1f} | {f.gemm_rate:.1f} GFLOP/s | {f.gemm_s:.2f} s | "
                    f"{f.floor_s('reference'):.2f} / {f.floor_s('fast'):.2f} s | {meas} | {rate} |")
    f0 = floors[0]
    errs = {k: kernels.tanh_errors(k == "fast") for k in ("reference", "fast")}
    rows += ["", "tanh on this core (a [1, M(H+1), 128] float32 tensor), and its error against float64's over "
             f"{errs['fast']['points']:,} float32 values of both signs (`kippo.algo.kernels.tanh_errors`):", "",
             "| kernels | ns / element | max abs error | max ulps where abs(tanh) >= 1/16 | max ulps anywhere |",
             "|---|---:|---:|---:|---:|"]
    for k, what in (("reference", "reference: torch.tanh"), ("fast", "fast: 2 sigmoid(2z) - 1")):
        e = errs[k]
        rows.append(f"| {what} | {f0.tanh_ns[k]:.2f} | {e['max_abs']:.2e} | {e['max_ulps_where_abs_ge_1_16']:.1f} | "
                    f"{e['max_ulps']:.3g} |")
    return rows + [""]
