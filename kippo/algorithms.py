"""The one table of algorithms. Everything that names an algorithm reads it: the CLI choices
(`--algo`), `TrainConfig.uses_koopman` / `uses_rpo`, the trainer, and the experiments (compare,
ablate, grid, sweep, tables). Adding an algorithm is one entry here (plus its loss in
kippo.algo.losses if it has a new one)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class Algorithm:
    name: str
    label: str  # as the thesis' tables write it
    koopman: bool  # learns the latent model (encoder, decoder, action encoder, K, B) beside the policy
    rpo: bool  # RPO: the action mean is perturbed by U(-alpha, alpha) in the update
    baseline: str  # the method it is compared with (its own name for a baseline)
    description: str
    # how the encoder phi_x, the actor-critic's input, learns (koopman algorithms only): "losses"
    # (the representation losses, PPO's gradient stopped: KIPPO), "ppo" (PPO's gradient through it,
    # no representation loss) or "frozen" (kept at its initialisation, no loss)
    encoder: str = "losses"


ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in (
    Algorithm("ppo", "PPO", koopman=False, rpo=False, baseline="ppo",
              description="CleanRL's ppo_continuous_action.py"),
    Algorithm("rpo", "RPO", koopman=False, rpo=True, baseline="rpo",
              description="CleanRL's rpo_continuous_action.py (PPO with a perturbed action mean)"),
    Algorithm("kippo", "KIPPO", koopman=True, rpo=False, baseline="ppo",
              description="PPO with the Koopman-inspired latent model (thesis Ch. 3)"),
    Algorithm("kirpo", "KIRPO", koopman=True, rpo=True, baseline="rpo",
              description="RPO with the Koopman-inspired latent model"),
    # the controls of what carries KIPPO's gain (docs/results): its networks without its losses
    Algorithm("ppo_encoder", "Architecture alone", koopman=True, rpo=False, baseline="ppo", encoder="ppo",
              description="control: KIPPO's networks, no representation loss; PPO's gradient trains the "
                          "encoder (a PPO whose input network is KIPPO's encoder)"),
    Algorithm("ppo_random_encoder", "Random features", koopman=True, rpo=False, baseline="ppo", encoder="frozen",
              description="control: KIPPO's networks, no representation loss; the encoder frozen at its "
                          "initialisation (PPO on random tanh features)"),
)}

ALGO_NAMES: tuple[str, ...] = tuple(ALGORITHMS)
# the methods that learn the representation's losses (what ablate, grid and sweep vary)
KOOPMAN_ALGOS: tuple[str, ...] = tuple(n for n, a in ALGORITHMS.items() if a.koopman and a.encoder == "losses")
# KIPPO's networks without its losses: the controls
CONTROL_ALGOS: tuple[str, ...] = tuple(n for n, a in ALGORITHMS.items() if a.koopman and a.encoder != "losses")
BASELINE_ALGOS: tuple[str, ...] = tuple(n for n, a in ALGORITHMS.items() if not a.koopman)

# tyro reads the choices from these types (Literal over the table's names)
AlgoName = Literal[ALGO_NAMES]  # type: ignore[valid-type]
KoopmanAlgoName = Literal[KOOPMAN_ALGOS]  # type: ignore[valid-type]
BaselineAlgoName = Literal[BASELINE_ALGOS]  # type: ignore[valid-type]


def get(name: str) -> Algorithm:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise KeyError(f"unknown algorithm {name!r}; kippo knows {', '.join(ALGO_NAMES)}") from None


def label(name: str) -> str:
    return ALGORITHMS[name].label if name in ALGORITHMS else name


def baseline_of(name: str) -> str:
    return get(name).baseline
