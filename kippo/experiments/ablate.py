"""`kippo ablate`: KIPPO's loss components (thesis Table 4.7). A loss is turned off by setting its
weight to 0; an included loss keeps its weight (TrainConfig's default, or --w-rec / --w-pred-latent
/ --w-pred-state). The baseline (PPO, or RPO for --algo kirpo) is the first row."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from kippo.terms import TERMS, WEIGHTS
from kippo.algorithms import CONTROL_ALGOS, BaselineAlgoName, KoopmanAlgoName, baseline_of, get
from kippo.config import TrainConfig
from kippo.experiments.common import (PASS_THROUGH, PlanEntry, ExperimentOptions, experiment_lock, parse, run_plan,
                                      validate_options)
from kippo.experiments.runner import make_config, with_tracking_group
from kippo.experiments.tables import ewma_cte_markdown, summary_row, write_outputs

# (label, weights included): Table 4.7's rows, the terms added one at a time in TERMS order
# (rec; rec_latent; rec_latent_state: all of them)
SUBSETS = [("_".join(t.name.split("_")[-1] for t in TERMS[:i + 1]), tuple(t.weight for t in TERMS[:i + 1]))
           for i in range(len(TERMS))]
LOSSES = WEIGHTS
LOSS_NAMES = {t.weight: t.label for t in TERMS}


@dataclass
class AblateConfig(ExperimentOptions):
    algo: KoopmanAlgoName = "kippo"
    """the Koopman-inspired method whose losses are ablated"""
    baseline: Optional[BaselineAlgoName] = None
    """the baseline of the first row (default: ppo for kippo, rpo for kirpo)"""
    controls: bool = True
    """also train the controls of kippo.algorithms (KIPPO's networks without its losses: the
    encoder trained by PPO's gradient; the encoder frozen at its initialisation); --no-controls:
    Table 4.7's rows only"""
    out: str = "runs/ablate"
    """output directory: ablate.csv / ablate.md (Table 4.7), runs/"""


DESCRIPTION = ("KIPPO's loss subsets (thesis Table 4.7): reconstruction only; + latent prediction; + state "
               "prediction (all), with final EWMA and CTE over seeds; the baseline first. " + PASS_THROUGH)


def plan(cfg: AblateConfig) -> list[PlanEntry]:
    """One batch per table row, the baseline first per env (setting: the row's label)."""
    base_algo = cfg.baseline or baseline_of(cfg.algo)
    on = {k: cfg.overrides.get(k, getattr(TrainConfig, k)) for k in LOSSES}
    overrides = with_tracking_group(cfg.overrides, "ablate", cfg.out)
    out = []
    for env_id in cfg.env:
        out.append(PlanEntry(env_id, base_algo, make_config(env_id, base_algo, cfg.seeds, cfg.steps, overrides),
                         "baseline"))
        for label, included in SUBSETS:
            weights = {k: (on[k] if k in included else 0.0) for k in LOSSES}
            tc = make_config(env_id, cfg.algo, cfg.seeds, cfg.steps, overrides, **weights)
            out.append(PlanEntry(env_id, f"{cfg.algo}_{label}", tc, " + ".join(LOSS_NAMES[k] for k in included)))
        for algo in (CONTROL_ALGOS if cfg.controls and cfg.algo == "kippo" else ()):
            out.append(PlanEntry(env_id, algo, make_config(env_id, algo, cfg.seeds, cfg.steps, overrides),
                             get(algo).label.lower()))
    return out


def ablate(cfg: AblateConfig) -> dict:
    validate_options(cfg, "ablate")
    with experiment_lock(cfg):
        done = run_plan("kippo ablate", plan(cfg), cfg)
        results = [r for _, r, _ in done]
        rows = [summary_row(r, b.setting, base) for b, r, base in done]
        md = ("# kippo ablate\n\nLoss components of the representation (thesis Table 4.7): ✓ included, – weight 0. "
              f"Final EWMA and CTE, mean and std over seeds {list(cfg.seeds)}; the baseline is the first row.\n\n")

        def marks(r: dict) -> list[str]:
            if r["setting"] == "baseline" or r["algo"] in CONTROL_ALGOS:
                return ["–"] * len(LOSSES)
            return ["✓" if float(r[k]) > 0 else "–" for k in LOSSES]

        md += ewma_cte_markdown(rows, [LOSS_NAMES[k] for k in LOSSES], marks)
        paths = write_outputs(cfg.out, "ablate", rows, results, md)
        return {"rows": rows, "results": results, **paths}


def main(argv: list[str]) -> int:
    out = ablate(parse(AblateConfig, argv, "ablate", DESCRIPTION))
    print(f"kippo ablate: wrote {out['md']}, {out['csv']}")
    return 0
