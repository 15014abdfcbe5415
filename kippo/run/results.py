"""What a training returns: one TrialResult per seed, every number from the last completed
iteration (what its checkpoint holds)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional


@dataclass
class TrialResult:
    seed: int
    run_dir: str
    checkpoint: str
    global_step: int
    final_ewma: Optional[float]
    cte: Optional[float]
    episodes: int
    wall_s: float
    sps: float
    interrupted: bool = False
    history: list = field(default_factory=list, repr=False)  # the metrics rows
    memory_mb: float = float("nan")  # proportional set size of the training's processes at its end
