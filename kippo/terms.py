"""The representation's loss terms, named once (thesis Eq. 3.3-3.7). Everything else is derived
from TERMS: TrainConfig's weight options (--w-rec, ...) and their checks, the losses' weights and
metrics (kippo.algo.losses: KoopmanTerms.values is keyed by `name`), the metrics.csv columns
(TensorBoard: koopman/<metric>), the divergence message, the ablation rows (Table 4.7: the
cumulative subsets in this order), the tables' columns, the sweep space's ranges and aliases
(Table 4.8) and the plots' labels, order and contour pairs. No imports: every layer reads it.

A new term is one entry here, its lines in kippo.algo.losses.koopman_forward and its gradient in
koopman_losses_backward; nothing else."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Term:
    name: str  # its key in KoopmanTerms.values and in the weights the losses take
    weight: str  # its weight's TrainConfig field (the CLI's --w-...)
    default: float  # that weight's default (thesis Table A)
    symbol: str  # the thesis' name of the weight (sweep spaces may write it: w1, ...)
    metric: str  # its metrics.csv column (TensorBoard: koopman/<metric>)
    label: str  # its name in tables and plots
    what: str  # in words, for messages and --help
    always: bool = False  # computed at weight 0 too (the reconstruction: phi_x(x) is on its way)
    sweep: tuple[float, float, float] = (0.0, 1.0, 0.05)  # the thesis' search range: low, high, step


TERMS = (Term("rec", "w_rec", 0.75, "w1", "rec_loss", "L_rec", "reconstruction loss", always=True),
         Term("pred_latent", "w_pred_latent", 0.1, "w2", "pred_latent_loss", "L_pred-ls", "latent prediction loss"),
         Term("pred_state", "w_pred_state", 0.5, "w3", "pred_state_loss", "L_pred-ss", "state prediction loss"))

WEIGHTS: tuple[str, ...] = tuple(t.weight for t in TERMS)  # TrainConfig's fields, in TERMS order


def weights_of(cfg) -> dict[str, float]:
    """{term name: its weight} of a TrainConfig (or anything with the weight fields)."""
    return {t.name: float(getattr(cfg, t.weight)) for t in TERMS}


def needed(weights: dict[str, float]) -> dict[str, bool]:
    """{term name: whether the forward computes it}: a term at weight 0 is skipped (it is 0)
    unless it is always computed."""
    return {t.name: t.always or weights[t.name] > 0 for t in TERMS}
