"""`kippo inspect CHECKPOINT [--out DIR] [--episodes N] [--h-max H] [--robustness] [--against CKPT] ...`:
kippo.cli finds `inspect_main` through the `kippo.commands` entry point (COMMANDS lists it too). Thin: parse a
dataclass with tyro, call koopman_tools.report.inspect."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Literal, Optional

import torch
import tyro

from kippo.errors import ConfigError
from kippo.config import check_device, check_seed
from kippo.agent.evaluate import EVAL_SEED
from koopman_tools.predictors import BASELINES
from koopman_tools.mpc import DEFAULT_READOUT, MPC_HORIZONS
from koopman_tools.report import CONTROLLERS, inspect
from koopman_tools.robustness import SIGMAS, check_sigmas


@dataclass
class InspectConfig:
    """Audit a checkpoint's latent dynamics: spectrum, multi-step prediction against DMDc/EDMDc
    baselines, latent LQR, the policy's closed loop, optionally Koopman MPC (--controllers mpc) and
    robustness to noise; writes report.html, summary.json, PNGs
    and trajectories.npz."""

    checkpoint: tyro.conf.Positional[str]
    """checkpoint file or run directory"""
    out: Optional[str] = None
    """output directory (default: RUN_DIR/inspect, or CHECKPOINT_inspect next to a loose .pt file)"""
    episodes: int = 10
    """episodes to roll out with the saved policy (episode i resets with seed + i)"""
    h_max: int = 20
    """longest prediction horizon"""
    seed: int = EVAL_SEED
    """env seed of the first episode (episode i resets with seed + i); `kippo eval`'s default, so the
    noise-free returns here are the ones `kippo eval` and the zoo's index give"""
    stochastic: bool = False
    """sample actions instead of taking the policy mean"""
    train_frac: float = 0.7
    """fraction of the episodes (the first ones) the baselines are fitted on"""
    baselines: tuple[str, ...] = ("persistence", "dmdc")
    """baselines to fit and score: persistence, dmdc (affine least squares, numpy), edmdc_rbf, edmdc_poly2
    (pykoopman observables, ridge chosen on validation episodes; importing pykoopman adds 6-35 s), or all.
    DMDc always runs: it is the reference of the spectrum verdict and of the reference LQR"""
    residual_tol: float = 0.1
    """largest relative residual of a mode the held-out data still support"""
    control_episodes: Optional[int] = None
    """episodes for the latent LQR controller and the policy next to it (default: --episodes)"""
    design: Literal["action", "latent"] = "action"
    """LQR on (K, B dphi_u/du) over the action (action) or on (K, B) over phi_u(u) (latent)"""
    q: float = 1.0
    """LQR state weight: Q = q I"""
    r: float = 1.0
    """LQR input weight: R = r I"""
    controllers: tuple[str, ...] = ()
    """controllers to run beside the policy and the LQR: mpc (Koopman MPC, koopman_tools.mpc: the task
    LQR and the MPC at each --mpc-horizons N on the learned model and on every --baselines fit with a
    linear lifted form, OSQP, the env's action box as constraints; --control-episodes episodes each)"""
    mpc_horizons: tuple[int, ...] = MPC_HORIZONS
    """the MPC's horizons N (agent steps)"""
    readout: Literal["lstsq", "decoder"] = DEFAULT_READOUT
    """how the latent MPC reads the observation out of the latent: a least-squares map fitted on the
    training episodes (lstsq) or the decoder's Jacobian at the target (decoder)"""
    device: str = "cpu"
    torch_threads: int = 1
    """intra-op threads for torch (small networks: 1 is fastest)"""
    progress: bool = True
    robustness: bool = False
    """also audit the policy under observation and action noise (koopman_tools.robustness): the
    deterministic return of --episodes episodes per noise size, and the latent model's CTE(--h-max)
    when its encoder sees noisy observations"""
    against: Optional[str] = None
    """a second checkpoint of the same env (e.g. zoo:Hopper-v4/ppo) audited with the same seeds and
    noise draws, side by side and compared (implies --robustness)"""
    noise_sigmas: tuple[float, ...] = SIGMAS
    """noise sizes: observation noise in normalised units, action noise in half-widths of the action
    box (0 is always run)"""
    allow_env_module: tuple[str, ...] = ()
    """Python modules the checkpoint's env id may import (`mod:Env-v0` imports `mod`, i.e. runs
    its code; refused unless named here)"""


def default_out_dir(checkpoint: str) -> str:
    p = os.path.abspath(checkpoint)
    if os.path.isdir(p):
        return os.path.join(p, "inspect")
    parent = os.path.dirname(p)
    if os.path.basename(parent) == "checkpoints":
        return os.path.join(os.path.dirname(parent), "inspect")
    return os.path.splitext(p)[0] + "_inspect"


def inspect_main(argv: list[str]) -> int:
    cfg = tyro.cli(InspectConfig, args=argv, prog="kippo inspect")
    for name in ("episodes", "h_max", "torch_threads") + (("control_episodes",) if cfg.control_episodes is not None
                                                           else ()):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} {getattr(cfg, name)}: must be a positive integer")
    check_seed(cfg.seed)
    check_device(cfg.device)
    if not 0 < cfg.train_frac < 1:  # NaN fails this too
        raise ConfigError(f"--train-frac {cfg.train_frac}: must be in (0, 1)")
    baselines = BASELINES if "all" in cfg.baselines else tuple(dict.fromkeys(cfg.baselines))
    unknown = [b for b in baselines if b not in BASELINES]
    if unknown:
        raise ConfigError(f"--baselines {' '.join(unknown)}: unknown; choose from {', '.join(BASELINES)} or all")
    if not (cfg.residual_tol > 0 and math.isfinite(cfg.residual_tol)):
        raise ConfigError(f"--residual-tol {cfg.residual_tol}: must be > 0")
    if not (math.isfinite(cfg.q) and math.isfinite(cfg.r)) or cfg.q <= 0 or cfg.r <= 0:
        raise ConfigError(f"--q {cfg.q} --r {cfg.r}: LQR weights must be > 0")
    sigmas = check_sigmas(cfg.noise_sigmas)  # bad sizes refused before any checkpoint loads
    unknown = [c for c in cfg.controllers if c not in CONTROLLERS]
    if unknown:
        raise ConfigError(f"--controllers {' '.join(unknown)}: unknown; choose from {', '.join(CONTROLLERS)}")
    if any(N < 1 for N in cfg.mpc_horizons) or not cfg.mpc_horizons:
        raise ConfigError(f"--mpc-horizons {' '.join(map(str, cfg.mpc_horizons))}: each must be an integer >= 1")
    torch.set_num_threads(cfg.torch_threads)
    out = cfg.out or default_out_dir(cfg.checkpoint)
    res = inspect(cfg.checkpoint, out, episodes=cfg.episodes, h_max=cfg.h_max, seed=cfg.seed,
                  deterministic=not cfg.stochastic, train_frac=cfg.train_frac, baselines=baselines,
                  residual_tol=cfg.residual_tol, control_episodes=cfg.control_episodes,
                  design=cfg.design, Q=cfg.q, R=cfg.r, device=cfg.device, progress=cfg.progress,
                  allow_env_module=cfg.allow_env_module, robustness=cfg.robustness, against=cfg.against,
                  noise_sigmas=sigmas, controllers=cfg.controllers, mpc_horizons=cfg.mpc_horizons,
                  readout=cfg.readout)
    print(f"wrote {res.files['html']} and {res.files['summary']}")
    return 0


COMMANDS = {"inspect": inspect_main}
