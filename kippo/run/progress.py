"""The training's progress bar (rich): steps, SPS, the running EWMA of the return and the CTE."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn
from rich.progress import Progress as RichProgress

from kippo.config import TrainConfig


class Progress:
    """rich progress bar: step, SPS, running EWMA (mean over trials), CTE."""

    def __init__(self, cfg: TrainConfig, S: int, start_iteration: int):
        self.p = RichProgress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                              TextColumn("{task.fields[info]}"), TimeRemainingColumn(), transient=False)
        self.p.start()
        self.task = self.p.add_task(f"{cfg.algo} {cfg.env_id} x{S}", total=cfg.num_iterations * cfg.num_steps,
                                    completed=start_iteration * cfg.num_steps, info="")

    def update(self, global_step: int, rows: list[dict], sps: Optional[float] = None) -> None:
        ew = [r["ewma_return"] for r in rows if not math.isnan(r["ewma_return"])]
        sps = rows[0]["sps"] if sps is None else sps
        info = f"SPS {sps:.0f}  EWMA {np.mean(ew):.1f}" if ew else f"SPS {sps:.0f}"
        ctes = [r["cte"] for r in rows if not math.isnan(r["cte"])]
        if ctes:
            info += f"  CTE {np.mean(ctes):.4f}"
        self.p.update(self.task, completed=global_step, info=info)

    def close(self) -> None:
        self.p.stop()
