"""`kippo compare`: methods over the same seeds on each environment (thesis Table 4.3 and
Figure 4.2). The first method is the baseline of the % differences."""

from __future__ import annotations

import os
from dataclasses import dataclass

from kippo.algorithms import AlgoName, label
from kippo.experiments.common import (PASS_THROUGH, PlanEntry, ExperimentOptions, experiment_lock, parse, run_plan,
                                      validate_options)
from kippo.experiments.plots import training_curves
from kippo.experiments.runner import ExperimentError, make_config, with_tracking_group
from kippo.experiments.tables import compare_markdown, summary_row, write_outputs


@dataclass
class CompareConfig(ExperimentOptions):
    algos: tuple[AlgoName, ...] = ("ppo", "kippo")
    """methods, the first is the baseline (e.g. --algos ppo kippo rpo kirpo)"""
    out: str = "runs/compare"
    """output directory: compare.csv / compare.md (Table 4.3), curves.png (Figure 4.2), runs/"""


DESCRIPTION = ("PPO vs KIPPO (vs RPO / KIRPO) over the same seeds: Table 4.3 (mean and std of the final "
               "EWMA, % difference to the first method) and Figure 4.2 (training curves). " + PASS_THROUGH)


def compare(cfg: CompareConfig) -> dict:
    """Train (or continue) every method on every env; write the table and the figure.
    Returns {"rows", "results", "csv", "runs_csv", "md", "png"}."""
    if not cfg.algos:
        raise ExperimentError("give at least one method (--algos)")
    if len(set(cfg.algos)) != len(cfg.algos):
        raise ExperimentError(f"--algos {list(cfg.algos)}: methods must be distinct")
    validate_options(cfg, "compare")
    with experiment_lock(cfg):
        overrides = with_tracking_group(cfg.overrides, "compare", cfg.out)
        plan = [PlanEntry(env_id, algo, make_config(env_id, algo, cfg.seeds, cfg.steps, overrides))
                for env_id in cfg.env for algo in cfg.algos]
        done = run_plan("kippo compare", plan, cfg)
        results = [r for _, r, _ in done]
        rows = [summary_row(r, "baseline" if r is base else "", base) for _, r, base in done]
        curves: dict = {}
        for b, r, _ in done:
            curves.setdefault(b.env_id, []).append((label(r.cfg.algo), r.curves()))
        paths = write_outputs(cfg.out, "compare", rows, results, _markdown(cfg, rows))
        paths["png"] = training_curves(curves, os.path.join(cfg.out, "curves.png"))
        return {"rows": rows, "results": results, **paths}


def _markdown(cfg: CompareConfig, rows: list[dict]) -> str:
    steps = rows[0]["steps"] if rows else cfg.steps
    head = (f"# kippo compare\n\nFinal EWMA of the episodic return, mean and std over seeds "
            f"{list(cfg.seeds)} ({steps} steps each); % Diff. is relative to {label(cfg.algos[0])} "
            "(thesis Table 4.3).\n\n")
    return head + compare_markdown(rows, list(cfg.algos)) + "\n![training curves](curves.png)\n"


def main(argv: list[str]) -> int:
    out = compare(parse(CompareConfig, argv, "compare", DESCRIPTION))
    print(f"kippo compare: wrote {out['md']}, {out['csv']}, {out['png']}")
    return 0
