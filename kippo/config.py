"""Training configuration: one dataclass that is also the `kippo train` CLI (tyro), and the
per-environment defaults of the thesis (Tables 4.5/4.6). This module is the one place those
facts live."""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from dataclasses import dataclass
from typing import Annotated, Literal, Optional

import tyro

from kippo.algorithms import ALGO_NAMES, ALGORITHMS, AlgoName
from kippo.errors import ConfigError, first_line  # noqa: F401 - raised and used by config's readers
from kippo.terms import TERMS, WEIGHTS

# Best latent dimension / horizon per environment (thesis Tables 4.5 and 4.6).
ENV_DEFAULTS: dict[str, dict[str, int]] = {
    "InvertedPendulum-v4": {"latent_dim": 32, "horizon": 3},
    "Hopper-v4": {"latent_dim": 48, "horizon": 3},
    "Walker2d-v4": {"latent_dim": 48, "horizon": 1},
    "HalfCheetah-v4": {"latent_dim": 48, "horizon": 10},
    "LunarLanderContinuous-v3": {"latent_dim": 48, "horizon": 5},
    "BipedalWalker-v3": {"latent_dim": 48, "horizon": 3},
}
GENERIC_DEFAULTS = {"latent_dim": 48, "horizon": 3}



def check_device(device: str) -> None:
    """--device: cpu, or a CUDA device torch can see (else one ConfigError line, not torch's trace)."""
    if not isinstance(device, str) or not (device == "cpu" or re.fullmatch(r"cuda(:\d+)?", device)):
        raise ConfigError(f"--device {device!r}: use cpu or cuda[:N]")
    if device.startswith("cuda"):
        import torch  # lazy: torch takes seconds to import, and every command's --help reads this module
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {device}: no CUDA device is visible to torch; use --device cpu")


def check_seed(seed, flag: str = "--seed") -> None:
    """Seeds go to numpy's SeedSequence, which takes non-negative integers only."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{flag} {seed!r}: give a non-negative integer")


_TERM = {t.name: t for t in TERMS}


def _weight_arg(name: str):
    """The command-line entry of a loss weight: its --help from kippo.terms.TERMS."""
    t = _TERM[name]
    return tyro.conf.arg(help=f"{t.symbol}: weight of the {t.what} (0 turns it off)")


@dataclass
class RunArgs:
    """What trains, for how long, and where its run directories and logs go."""

    env_id: str = "InvertedPendulum-v4"
    """gymnasium environment id (any id with a Box action space)"""
    algo: AlgoName = "kippo"
    """ppo / rpo: CleanRL baselines; kippo / kirpo: the same with the Koopman-inspired representation"""
    seed: int = 1
    """seed of a single run (ignored when --seeds is given)"""
    seeds: Optional[list[int]] = None
    """train several trials (one per seed) at once, on every core (see --workers); one run directory each"""
    total_timesteps: Optional[int] = None
    """environment steps per trial (default 1,000,000; with --resume: the saved run's)"""
    run_dir: Optional[str] = None
    """run directory (default: runs/<env>__<algo>__s<seed>__<time>)"""
    runs_root: str = "runs"
    """parent folder of the default run directories"""
    resume: Optional[list[str]] = None
    """continue these run directories from their last checkpoints (one per trial, same config)"""
    allow_env_module: tuple[str, ...] = ()
    """with --resume: Python modules a checkpoint's env id may import (an id `mod:Env-v0` imports
    `mod`, i.e. runs its code; refused unless named here). Never saved in a checkpoint"""
    checkpoint_every: int = 25
    """write a checkpoint every N iterations (and always at the end)"""
    track_tensorboard: bool = True
    """write TensorBoard events next to metrics.csv"""
    progress: bool = True
    """show a progress bar"""


@dataclass
class TrackingArgs:
    """Weights & Biases: where a run's numbers are also logged, not what makes them. One command's
    choice, never saved in a checkpoint or compared on resume (TRACKING below)."""

    track: bool = False
    """log to Weights & Biases, as CleanRL's --track: one W&B run per seed with the run's config, the
    TensorBoard scalars, the episodes and the final summary (wandb is imported only then; without a
    `wandb login`, set WANDB_MODE=offline and `wandb sync` later). Never saved in a checkpoint"""
    wandb_project_name: str = "kippo"
    """with --track: the W&B project"""
    wandb_entity: Optional[str] = None
    """with --track: the W&B entity (team or user; default: the login's)"""
    wandb_tags: tuple[str, ...] = ()
    """with --track: tags of every W&B run"""
    wandb_group: Optional[str] = None
    """with --track: the W&B group of the runs (compare / ablate / grid / sweep set it to the experiment)"""


@dataclass
class ExecutionArgs:
    """How the numbers are computed: device, processes, threads, the representation's arithmetic."""

    device: str = "cpu"
    """torch device: cpu (default) or cuda"""
    torch_threads: int = 1
    """intra-op threads for torch per process (1 measured fastest for these small networks)"""
    workers: Optional[int] = None
    """processes to split --seeds over (default: one per CPU core, at most one per seed); each
    trains its share batched. The numbers of a seed do not depend on it"""
    spare_core: Literal["auto", "on", "off"] = "auto"
    """KIPPO: run the representation's half of each minibatch in a second process on a free core,
    with the same numbers (kippo.training.spare_core). auto (default): on when a core is free for
    each worker (one seed on a 2-core machine), off when the seeds' workers fill the cores"""
    kernels: Literal["fast", "compiled", "reference"] = "fast"
    """the representation's arithmetic (kippo.algo.kernels): fast (default: a faster tanh and thin
    weight gradients, rounding differently in the last bits), compiled (the same through
    torch.compile: ~35 s to compile once, cached on disk; for long runs) or reference (the
    arithmetic before them; a run saved before this option resumes with it)"""


@dataclass
class PPOArgs:
    """PPO: CleanRL ppo_continuous_action.py's defaults (thesis Table 4.2)."""

    learning_rate: float = 3e-4
    """Adam learning rate of the actor-critic (PPO, CleanRL)"""
    num_steps: int = 2048
    """steps per rollout per trial"""
    anneal_lr: bool = True
    """anneal the learning rates linearly to 0 over the run"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 32
    """minibatches per epoch (must divide --num-steps)"""
    update_epochs: int = 10
    """epochs over each rollout"""
    norm_adv: bool = True
    """normalise the advantages per minibatch"""
    clip_coef: float = 0.2
    """PPO's ratio clip (and the value clip)"""
    clip_vloss: bool = True
    """clip the value loss as CleanRL does"""
    ent_coef: float = 0.0
    """entropy bonus coefficient"""
    vf_coef: float = 0.5
    """value loss coefficient"""
    max_grad_norm: float = 0.5
    """gradient-norm clip of the actor-critic (as CleanRL)"""
    target_kl: Optional[float] = None
    """CleanRL's early stop: end an iteration's epochs once the last minibatch's approx_kl exceeds
    this (default off; one trial per process)"""
    rpo_alpha: float = 0.5
    """RPO: the action mean is perturbed by U(-alpha, alpha) in the update (rpo / kirpo only)"""


@dataclass
class RepresentationArgs:
    """KIPPO's representation (thesis Ch. 3; Table 4.4): its networks, loss weights and optimiser."""

    latent_dim: Optional[int] = None
    """latent dimension (default: per-environment, Tables 4.5/4.6; generic 48)"""
    latent_action_dim: Optional[int] = None
    """size of phi_u(u) (default: the latent dimension, so B is latent x latent)"""
    horizon: Optional[int] = None
    """prediction horizon H (default: per-environment; generic 3)"""
    hidden_layers: int = 2
    """hidden layers of the encoder, decoder and action encoder (0: linear maps)"""
    hidden_size: int = 128
    """neurons per layer of the encoder, decoder and action encoder"""
    # the representation's loss weights (thesis Eq. 3.7): one field per term of kippo.terms.TERMS,
    # its default and --help from there (tests/test_trainer.py checks the two lists agree)
    w_rec: Annotated[float, _weight_arg("rec")] = _TERM["rec"].default
    w_pred_latent: Annotated[float, _weight_arg("pred_latent")] = _TERM["pred_latent"].default
    w_pred_state: Annotated[float, _weight_arg("pred_state")] = _TERM["pred_state"].default
    koopman_lr: Optional[float] = None
    """Adam learning rate of the representation (default: learning_rate, annealed the same way)"""
    koopman_max_grad_norm: float = 0.5
    """gradient-norm clip of the representation, separate from the actor-critic's (<=0: off)"""


@dataclass
class ThesisSwitches:
    """Where our defaults read the thesis differently (docs/results/README.md), our default first."""

    km_actions: Literal["applied", "sampled"] = "applied"
    """actions the representation learns from: applied (default: clipped to the action box, what the
    env executed) or sampled (the policy's u_t ~ pi, as Algorithm 1 lines 8 and 12 store them)"""
    grad_clip: Literal["separate", "joint"] = "separate"
    """separate (default): the actor-critic clipped to --max-grad-norm, the representation to
    --koopman-max-grad-norm; joint: one clip to --max-grad-norm over all parameters together, as
    Algorithm 3 lines 19-21 take one step on L_KI + L_PPO and CleanRL clips all its parameters"""
    terminal_target: Literal["kept", "masked"] = "kept"
    """kept (default): the transition into a terminal state is a prediction target; masked: it is
    dropped, as Algorithm 1 line 14's mask, the cumulative product of the done flags d_{t+1}.."""


# the groups in the order their fields come in TrainConfig (and in `kippo train --help`)
GROUPS = (RunArgs, TrackingArgs, ExecutionArgs, PPOArgs, RepresentationArgs, ThesisSwitches)
DEFAULT_TIMESTEPS = 1_000_000
# the sizes every config derives from its fields (TrainConfig's properties): written into a run's
# config.json for its readers, recomputed when one is read
DERIVED = ("batch_size", "minibatch_size", "num_iterations")
# fields that older runs saved and this kippo no longer has, and the value that is what it does now:
# a load drops them (--grad autograd: the gradients by autograd; kippo/algo/reference.py is that
# specification now, and the hand-written gradients are held to it, so such a run resumes with them)
RETIRED = {"grad": "manual"}


@dataclass
class TrainConfig(ThesisSwitches, RepresentationArgs, PPOArgs, ExecutionArgs, TrackingArgs, RunArgs):
    """Train PPO / RPO or KIPPO (PPO with a Koopman-inspired latent model) on a gymnasium env.

    One flat set of options (`kippo train --flag`, `TrainConfig(flag=...)`, `cfg.flag`), written
    in groups: RunArgs, TrackingArgs, ExecutionArgs, PPOArgs, RepresentationArgs, ThesisSwitches."""

    @property
    def batch_size(self) -> int:
        """Transitions per rollout per trial (CleanRL's batch_size: num_envs x num_steps, one env)."""
        return self.num_steps

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def num_iterations(self) -> int:
        """Rollouts of the run (total_timesteps, default 1M, in whole rollouts)."""
        total = self.total_timesteps if self.total_timesteps is not None else DEFAULT_TIMESTEPS
        return total // self.batch_size

    @property
    def uses_koopman(self) -> bool:
        return ALGORITHMS[self.algo].koopman

    @property
    def encoder_learning(self) -> str:
        """How phi_x learns: losses (KIPPO), ppo or frozen (the controls); kippo.algorithms."""
        return ALGORITHMS[self.algo].encoder

    @property
    def learns_representation(self) -> bool:
        """The representation's losses are trained (KIPPO, KIRPO; not PPO, not the controls)."""
        return self.uses_koopman and self.encoder_learning == "losses"

    @property
    def uses_rpo(self) -> bool:
        return ALGORITHMS[self.algo].rpo

    @property
    def trial_seeds(self) -> list[int]:
        return list(self.seeds) if self.seeds else [self.seed]

    def resolve(self) -> "TrainConfig":
        """A new config with the per-environment defaults and derived sizes filled in, validated
        (ConfigError otherwise). The caller's config is left as it was."""
        d = ENV_DEFAULTS.get(self.env_id, GENERIC_DEFAULTS)
        latent = self.latent_dim if self.latent_dim is not None else d["latent_dim"]
        new = dataclasses.replace(
            self, latent_dim=latent,
            horizon=self.horizon if self.horizon is not None else d["horizon"],
            latent_action_dim=self.latent_action_dim if self.latent_action_dim is not None else latent,
            koopman_lr=self.koopman_lr if self.koopman_lr is not None else self.learning_rate,
            total_timesteps=self.total_timesteps if self.total_timesteps is not None else DEFAULT_TIMESTEPS)
        validate(new)
        return new

    def to_dict(self) -> dict:
        """The fields, and the derived sizes for a config.json's readers (from_dict reads it back)."""
        return {**dataclasses.asdict(self), **{name: getattr(self, name) for name in DERIVED}}

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """A config from to_dict's keys (the derived sizes and RETIRED fields are dropped; a run's
        saved config.json goes through `saved_fields` first)."""
        d = {k: v for k, v in d.items() if k not in DERIVED and k not in RETIRED}
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"unknown config keys {sorted(unknown)}; this kippo knows {sorted(names)}")
        return cls(**d)


# what a field meant in runs saved before the field existed (a resume and an experiment's identity
# check read a saved config through saved_fields)
SAVED_BEFORE = {"kernels": "reference"}


def saved_fields(saved: dict) -> dict:
    """A saved config's TrainConfig fields as this kippo reads them: a field added since it was
    saved gets the value it meant then (SAVED_BEFORE); the derived sizes and the retired fields
    (RETIRED) are dropped. A retired field that holds another value than RETIRED's was a choice
    this kippo no longer offers; it is dropped too (see RETIRED for what such a run gets)."""
    return {**SAVED_BEFORE, **{k: v for k, v in saved.items() if k not in DERIVED and k not in RETIRED}}

# every field typed as a Literal: its choices (validate checks them for Python callers; tyro for the CLI)
CHOICES: dict[str, tuple[str, ...]] = {
    name: typing.get_args(hint) for name, hint in typing.get_type_hints(TrainConfig).items()
    if typing.get_origin(hint) is Literal}
# the thesis-reading switches (docs/results/README.md), our default first
SWITCHES = {f.name: CHOICES[f.name] for f in dataclasses.fields(ThesisSwitches)}
# where a run's numbers are logged to, not what makes them: one command's choice, never saved in a
# checkpoint or compared on resume (a resumed run logs to W&B only when its command says --track)
TRACKING = tuple(f.name for f in dataclasses.fields(TrackingArgs))


def validate(cfg: TrainConfig) -> None:
    """Reject bad values before any work starts, with a message that names the fix."""

    def bad(name: str, value, why: str):
        raise ConfigError(f"--{name.replace('_', '-')} {value!r}: {why}")

    if cfg.algo not in ALGO_NAMES:
        bad("algo", cfg.algo, f"choose one of {', '.join(ALGO_NAMES)}")
    for name, choices in CHOICES.items():  # tyro checks the CLI; Python callers too
        if getattr(cfg, name) not in choices:
            bad(name, getattr(cfg, name), f"choose one of {', '.join(choices)}")
    if not isinstance(cfg.env_id, str) or not cfg.env_id:
        bad("env_id", cfg.env_id, "give a gymnasium environment id such as InvertedPendulum-v4")
    for f in dataclasses.fields(cfg):  # NaN passes every `<` test and inf reaches the update: refuse both
        v = getattr(cfg, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            bad(f.name, v, "must be a finite number")
    if cfg.horizon is not None and cfg.horizon < 1:
        bad("horizon", cfg.horizon, "the prediction horizon must be >= 1")
    for name in (*WEIGHTS, "ent_coef", "vf_coef", "rpo_alpha"):
        v = getattr(cfg, name)
        if v < 0:
            bad(name, v, "must be >= 0 (0 turns the term off)")
    if cfg.hidden_layers < 0:
        bad("hidden_layers", cfg.hidden_layers, "must be >= 0 (0: linear encoders and decoder)")
    for name in ("latent_dim", "latent_action_dim", "hidden_size", "num_steps", "num_minibatches",
                 "update_epochs", "total_timesteps", "checkpoint_every", "torch_threads", "workers"):
        v = getattr(cfg, name)
        if v is not None and v < 1:
            bad(name, v, "must be a positive integer")
    for name in ("max_grad_norm", "clip_coef"):
        v = getattr(cfg, name)
        if not v > 0:
            bad(name, v, "must be > 0 (a negative clip reverses the update; 0 stops it)")
    if cfg.learning_rate <= 0:
        bad("learning_rate", cfg.learning_rate, "must be > 0")
    if cfg.koopman_lr is not None and cfg.koopman_lr <= 0:
        bad("koopman_lr", cfg.koopman_lr, "must be > 0")
    if not 0 <= cfg.gamma <= 1:
        bad("gamma", cfg.gamma, "must be in [0, 1]")
    if not 0 <= cfg.gae_lambda <= 1:
        bad("gae_lambda", cfg.gae_lambda, "must be in [0, 1]")
    if cfg.num_steps % cfg.num_minibatches:
        bad("num_minibatches", cfg.num_minibatches,
            f"must divide --num-steps {cfg.num_steps} (minibatches of equal size)")
    if cfg.total_timesteps < cfg.num_steps:
        bad("total_timesteps", cfg.total_timesteps, f"must be at least one rollout (--num-steps {cfg.num_steps})")
    for seed in cfg.trial_seeds:
        check_seed(seed, "--seeds" if cfg.seeds else "--seed")
    if cfg.seeds is not None:
        if len(cfg.seeds) == 0:
            bad("seeds", cfg.seeds, "give at least one seed")
        if len(set(cfg.seeds)) != len(cfg.seeds):
            bad("seeds", cfg.seeds, "seeds must be distinct (each trial gets its own run directory)")
    if cfg.target_kl is not None:
        if not cfg.target_kl > 0:
            bad("target_kl", cfg.target_kl, "must be > 0 (leave it out to turn the early stop off)")
        if len(cfg.trial_seeds) > 1:
            bad("target_kl", cfg.target_kl, "the early stop needs one trial per process (batched trials share "
                "one Adam step count, so one cannot stop alone); train each seed with --seed, without --seeds")
    if cfg.device not in ("cpu",) and not cfg.device.startswith("cuda"):
        bad("device", cfg.device, "use cpu or cuda[:N]")
    if not isinstance(cfg.wandb_project_name, str) or not cfg.wandb_project_name.strip():
        bad("wandb_project_name", cfg.wandb_project_name, "give a W&B project name")
