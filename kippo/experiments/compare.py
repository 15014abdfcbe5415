"""`kippo compare`: methods over the same seeds on each environment (thesis Table 4.3 and
Figure 4.2). The first method is the baseline of the % differences."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal, Optional

from kippo.experiments.common import PASS_THROUGH, ExperimentOptions, env_dir, parse, validate_options
from kippo.experiments.runner import ExperimentError, Reporter, make_config, read_batch
from kippo.experiments.tables import METHOD_NAMES, compare_markdown, summary_row, write_outputs

Algo = Literal["ppo", "rpo", "kippo", "kirpo"]


@dataclass
class CompareConfig(ExperimentOptions):
    algos: tuple[Algo, ...] = ("ppo", "kippo")
    """methods, the first is the baseline (e.g. --algos ppo kippo rpo kirpo)"""
    out: str = "runs/compare"
    """output directory: compare.csv / compare.md (Table 4.3), curves.png (Figure 4.2), runs/"""
    report_only: bool = False
    """write the table and figure from the runs as they are now (no training), e.g. for runs still going"""
    at_step: Optional[int] = None
    """with --report-only: read every run at the last iteration at or before this step (same step for all)"""


DESCRIPTION = ("PPO vs KIPPO (vs RPO / KIRPO) over the same seeds: Table 4.3 (mean and std of the final "
               "EWMA, % difference to the first method) and Figure 4.2 (training curves). " + PASS_THROUGH)


def compare(cfg: CompareConfig) -> dict:
    """Train (or continue) every method on every env; write the table and the figure.
    Returns {"rows", "results", "csv", "runs_csv", "md", "png"}."""
    from kippo.experiments.plots import training_curves

    if not cfg.algos:
        raise ExperimentError("give at least one method (--algos)")
    if len(set(cfg.algos)) != len(cfg.algos):
        raise ExperimentError(f"--algos {list(cfg.algos)}: methods must be distinct")
    validate_options(cfg, "compare")
    plan = [(env_id, algo, make_config(env_id, algo, cfg.seeds, cfg.steps, cfg.overrides))
            for env_id in cfg.env for algo in cfg.algos]
    os.makedirs(cfg.out, exist_ok=True)
    results, rows, curves = [], [], {}
    if cfg.report_only:
        results = [read_batch(tc, os.path.join(env_dir(cfg.out, env_id), algo), f"{env_id} {algo}", cfg.at_step)
                   for env_id, algo, tc in plan]
    else:
        with Reporter("kippo compare", len(plan), cfg.progress) as rep:
            results = rep.run_all([(tc, os.path.join(env_dir(cfg.out, env_id), algo), f"{env_id} {algo}")
                                   for env_id, algo, tc in plan], cfg.jobs)
    for env_id in cfg.env:
        batch = [r for r in results if r.env_id == env_id]
        for r in batch:
            rows.append(summary_row(r, "baseline" if r is batch[0] else "", batch[0]))
        curves[env_id] = [(METHOD_NAMES[r.cfg.algo], r.curves()) for r in batch]
    paths = write_outputs(cfg.out, "compare", rows, results, _markdown(cfg, rows))
    paths["png"] = training_curves(curves, os.path.join(cfg.out, "curves.png"))
    return {"rows": rows, "results": results, **paths}


def _markdown(cfg: CompareConfig, rows: list[dict]) -> str:
    steps = rows[0]["steps"] if rows else cfg.steps
    head = (f"# kippo compare\n\nFinal EWMA of the episodic return, mean and std over seeds "
            f"{list(cfg.seeds)} ({steps} steps each); % Diff. is relative to {METHOD_NAMES[cfg.algos[0]]} "
            "(thesis Table 4.3).\n\n")
    return head + compare_markdown(rows, list(cfg.algos)) + "\n![training curves](curves.png)\n"


def main(argv: list[str]) -> int:
    out = compare(parse(CompareConfig, argv, "compare", DESCRIPTION))
    print(f"kippo compare: wrote {out['md']}, {out['csv']}, {out['png']}")
    return 0
