"""The representation's step: the one seam between the update (kippo.training.loop.update, which
reads as the algorithm) and the ways the representation's half of each minibatch can run.

Per iteration the update asks three things of it: `begin` (before the epochs; it may draw every
epoch's shuffle up front), `policy_input` (per minibatch: what PPO reads, phi_x(x_t) detached or
the observations, after the representation's gradient where there is one) and `end` (the
iteration's representation-loss sums). `steps_here` says whether this process clips and steps the
representation's optimiser after PPO's gradient (kippo.training.minibatch.clip_and_step), and
`gathers_windows` whether a minibatch's H-step windows are gathered here.

    NoRepresentation   PPO, RPO: the policy reads the observations
    ControlInput       the controls (ppo_encoder, ppo_random_encoder): KIPPO's encoder, no loss
    InProcess          KIPPO, KIRPO: the representation's gradient here, its step after PPO's
    OnSpareCore        the same on the spare core's helper process (kippo.training.spare_core)

All four compute the same numbers for the same seed (tests/test_trainer.py); kippo/algo/reference.py
is what they compute, written for one seed.
"""

from __future__ import annotations

from typing import Optional

import torch

from kippo.terms import TERMS
from kippo.training.minibatch import Batch, control_input, representation_grad, shuffle


class NoRepresentation:
    steps_here = False
    gathers_windows = False

    def begin(self, state, batch: Batch) -> Optional[torch.Tensor]:
        """Before the epochs; every epoch's shuffle [E, S, T] where they are drawn up front, else None."""
        return None

    def policy_input(self, state, mb: Batch, k: int) -> tuple[torch.Tensor, Optional[list]]:
        """What PPO reads on minibatch k [S, M, in], and the encoder's activations where PPO's
        gradient continues into it (the ppo_encoder control), else None."""
        return mb.obs, None

    def end(self, state) -> Optional[torch.Tensor]:
        """The iteration's representation-loss sums [len(TERMS), S], None where there are none."""
        return None


class ControlInput(NoRepresentation):
    """KIPPO's networks without its losses: phi_x(x) frozen at its initial weights, or trained by
    PPO's gradient alone (stepped here)."""

    def __init__(self, state):
        self.steps_here = state.cfg.encoder_learning != "frozen"

    def policy_input(self, state, mb: Batch, k: int) -> tuple[torch.Tensor, Optional[list]]:
        return control_input(state, mb)


class InProcess(NoRepresentation):
    """The representation's gradient on each minibatch's windows, then PPO's on its phi_x(x_t)
    (detached), then both steps, all in this process."""

    steps_here = True
    gathers_windows = True

    def begin(self, state, batch: Batch) -> Optional[torch.Tensor]:
        self.sums = torch.zeros(len(TERMS), state.S, device=state.device)
        return None

    def policy_input(self, state, mb: Batch, k: int) -> tuple[torch.Tensor, Optional[list]]:
        return representation_grad(state, mb.windows, self.sums), None

    def end(self, state) -> Optional[torch.Tensor]:
        return self.sums


class OnSpareCore(NoRepresentation):
    """The representation's half on the spare core's helper (kippo.training.spare_core.SpareCore):
    it gets the windows and every epoch's shuffle up front, writes each minibatch's phi_x(x_t) as
    soon as it has it, clips and steps itself; no --target-kl there, so every epoch runs."""

    def __init__(self, spare):
        self.spare = spare

    def begin(self, state, batch: Batch) -> Optional[torch.Tensor]:
        perms = torch.stack([shuffle(state) for _ in range(state.cfg.update_epochs)])  # [E, S, T]
        self.spare.start(batch.windows, perms, state.opt_km.param_groups[0]["lr"])
        return perms

    def policy_input(self, state, mb: Batch, k: int) -> tuple[torch.Tensor, Optional[list]]:
        return self.spare.phi(k), None

    def end(self, state) -> Optional[torch.Tensor]:
        return self.spare.finish()


def for_training(state, spare=None) -> NoRepresentation:
    """The step for this training: the spare core's when it runs one, else by the algorithm."""
    if state.km is None:
        return NoRepresentation()
    if not state.cfg.learns_representation:
        return ControlInput(state)
    return OnSpareCore(spare) if spare is not None else InProcess()
