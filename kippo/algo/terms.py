"""The representation's loss terms, named once (thesis Eq. 3.3-3.6): each term's field of
kippo.algo.losses.KoopmanTerms, its weight in TrainConfig, its metrics.csv column (TensorBoard:
koopman/<metric>), its name in tables and plots, and its name in messages. No imports: the
trainer, the metrics, the experiments and the viewer all read it."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Term:
    """One representation loss term, named once: its KoopmanTerms field, its weight's TrainConfig
    field, its metrics.csv column (TensorBoard: koopman/<metric>), its name in tables and plots."""
    name: str
    weight: str
    metric: str
    label: str
    what: str  # in words, for messages


# thesis Eq. 3.3-3.6 (Table 4.7's ablation switches them off by weight 0); a new term is one entry
# here, its lines in koopman_forward and its gradient in koopman_losses_backward
TERMS = (Term("rec", "w_rec", "rec_loss", "L_rec", "reconstruction loss"),
         Term("pred_latent", "w_pred_latent", "pred_latent_loss", "L_pred-ls", "latent prediction loss"),
         Term("pred_state", "w_pred_state", "pred_state_loss", "L_pred-ss", "state prediction loss"))
