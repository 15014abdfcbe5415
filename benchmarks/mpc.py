"""Benchmark of the Koopman MPC (koopman_tools.mpc; not a test): the time of one control step
(the learned model's re-linearisation, the condensing and the OSQP solve) at horizon N, on one
core, for each shipped agent with an MPC target, beside the env's control period, for the latent
MPC and the affine DMDc's. Written into its own section of docs/benchmarks.md.

    uv run python -m benchmarks mpc [--horizons 20 40] [--steps 300]

States: the agent's own deterministic episode (seed 12345), one MPC step per state in order, so
the warm start sees what it sees in the closed loop.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass

import numpy as np
import torch

import koopman_tools as kt
from benchmarks.report import command, machine, parse, write_section
from koopman_tools.mpc import MPCController, linear_form, task_cost
from koopman_tools.predictors import fit_predictors
from koopman_tools.trajectories import collect

AGENTS = ("zoo:InvertedPendulum-v4", "zoo:LunarLanderContinuous-v3", "zoo:Hopper-v4")


@dataclass
class MPCBenchConfig:
    """Time one Koopman MPC step per shipped agent."""

    horizons: tuple[int, ...] = (20, 40)
    steps: int = 300
    """MPC steps timed per agent, model and horizon"""
    out: str = "docs/benchmarks.md"
    """where to write the report ('' to skip)"""


def main(argv: list[str]) -> int:
    cfg = parse(MPCBenchConfig, argv, "mpc")
    torch.set_num_threads(1)
    rows = []
    for name in AGENTS:
        m = kt.load(name)
        traj = collect(m, 4, 12345, True, progress=False)
        fitted = fit_predictors(["learned", "dmdc"], m, traj, [0, 1, 2])
        cost = task_cost(m)
        x_t = m.normalize(cost.x_target[None])[0]
        states = traj.obs_raw[: cfg.steps]
        for pred in ("learned", "dmdc"):
            form = linear_form(pred, m, fitted[pred], traj, [0, 1, 2], [3], x_t)
            for N in cfg.horizons:
                ctrl = MPCController(m, form, N, cost)
                for x in states[:5]:  # warm-up (first OSQP setup), not timed
                    ctrl.action(x[None], [0])
                ctrl.mpc.stats.solve_ms.clear()
                t = time.perf_counter()
                for x in states:
                    ctrl.action(x[None], [0])
                wall = (time.perf_counter() - t) / len(states) * 1e3
                st = ctrl.mpc.stats.to_dict()
                rows.append((m.env_id, pred, form.A.shape[0], m.act_dim, N, st["solve_ms_median"], st["solve_ms_p95"],
                             wall, m.dt * 1e3, ctrl.mpc.stats.failed))
    parts = ["## Koopman MPC: one control step", "",
             f"Written by `{command('mpc', cfg)}` on {time.strftime('%Y-%m-%d %H:%M')} ({machine()}; "
             f"{os.cpu_count()} cores, one torch thread, Python {platform.python_version()}). Per shipped agent "
             f"and model, {cfg.steps} MPC steps over its own deterministic episode: the step's time (learned: "
             "the action encoder's re-linearisation + condensing + OSQP; DMDc: OSQP on the QP condensed once), "
             "median and 95th percentile, and the whole `action` call per step (lift included) beside the env's "
             "control period. The learned model's QP changes at every step (phi_u re-linearised), so OSQP "
             "refactorises its KKT matrix at every solve: profiled, that is most of the learned model's time at N = 40 "
             "(120 variables for Hopper); the baselines' QP is condensed and factorised once.", "",
             "| env | model | lifted dim | actions | N | step median (ms) | step p95 (ms) | action call (ms) | "
             "control period (ms) | period / p95 | failed |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for env, pred, nz, m_, N, med, p95, wall, period, failed in rows:
        parts.append(f"| {env} | {pred} | {nz} | {m_} | {N} | {med:.3f} | {p95:.3f} | {wall:.3f} | {period:.0f} | "
                     f"{period / p95:.1f}x | {failed} |")
    parts.append("")
    section = "\n".join(parts)
    if cfg.out:
        write_section(cfg.out, "benchmarks.mpc", section)
    print(section)
    return 0
