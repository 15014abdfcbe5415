"""`kippo grid`: latent dimension and prediction horizon (thesis Tables 4.5 and 4.6). As the
thesis: the latent dimensions at the environment's default horizon, and the horizons at its
default latent dimension (ENV_DEFAULTS); `--full` trains every pair instead. The baseline first."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from kippo.algorithms import BaselineAlgoName, KoopmanAlgoName, baseline_of
from kippo.config import ENV_DEFAULTS, GENERIC_DEFAULTS
from kippo.experiments.common import (PASS_THROUGH, PlanEntry, ExperimentOptions, experiment_lock, parse, run_plan,
                                      validate_options)
from kippo.experiments.runner import CONTROLLED, ExperimentError, make_config, with_tracking_group
from kippo.experiments.tables import ewma_cte_markdown, fmt, summary_row, write_outputs


@dataclass
class GridConfig(ExperimentOptions):
    latent_dims: tuple[int, ...] = (16, 32, 48)
    """latent dimensions (Table 4.5), at the env's default horizon"""
    horizons: tuple[int, ...] = (1, 3, 5, 10)
    """prediction horizons (Table 4.6), at the env's default latent dimension"""
    full: bool = False
    """train the full latent dimension x horizon grid"""
    algo: KoopmanAlgoName = "kippo"
    baseline: Optional[BaselineAlgoName] = None
    """the baseline of the first row (default: ppo for kippo, rpo for kirpo)"""
    out: str = "runs/grid"
    """output directory: grid.csv / grid.md (Tables 4.5, 4.6), runs/"""


DESCRIPTION = ("Latent dimension and prediction horizon (thesis Tables 4.5/4.6): each latent dimension at the "
               "env's default horizon, each horizon at its default latent dimension (--full: every pair); "
               "final EWMA and CTE over seeds, the baseline first. " + PASS_THROUGH)


def pairs(cfg: GridConfig, env_id: str) -> list[tuple[int, int]]:
    d = ENV_DEFAULTS.get(env_id, GENERIC_DEFAULTS)
    if cfg.full:
        out = [(L, H) for L in cfg.latent_dims for H in cfg.horizons]
    else:
        out = [(L, d["horizon"]) for L in cfg.latent_dims] + [(d["latent_dim"], H) for H in cfg.horizons]
    return list(dict.fromkeys(out))


def plan(cfg: GridConfig) -> list[PlanEntry]:
    """The baseline, then one batch per (latent dim, horizon) pair, per env (setting: the pair)."""
    base_algo = cfg.baseline or baseline_of(cfg.algo)
    overrides = with_tracking_group(cfg.overrides, "grid", cfg.out)
    out = []
    for env_id in cfg.env:
        out.append(PlanEntry(env_id, base_algo, make_config(env_id, base_algo, cfg.seeds, cfg.steps, overrides)))
        for L, H in pairs(cfg, env_id):
            tc = make_config(env_id, cfg.algo, cfg.seeds, cfg.steps, overrides, latent_dim=L, horizon=H)
            out.append(PlanEntry(env_id, f"{cfg.algo}_L{L}_H{H}", tc, (L, H)))
    return out


def grid(cfg: GridConfig) -> dict:
    if not cfg.latent_dims or not cfg.horizons:
        raise ExperimentError("give at least one --latent-dims and one --horizons value")
    for name, vals in (("latent-dims", cfg.latent_dims), ("horizons", cfg.horizons)):
        if any(v < 1 for v in vals):
            raise ExperimentError(f"--{name} {list(vals)}: values must be positive integers")
    validate_options(cfg, "grid", CONTROLLED | {"latent_dim", "horizon"},
                     {"latent_dim": "use --latent-dims", "horizon": "use --horizons"})
    with experiment_lock(cfg):
        done = run_plan("kippo grid", plan(cfg), cfg)
        results = [r for _, r, _ in done]
        rows = [summary_row(r, "baseline" if b.setting is None else "", base) for b, r, base in done]
        keys = [(b.env_id, b.setting) for b, _, _ in done]
        md = f"# kippo grid\n\nFinal EWMA and CTE, mean and std over seeds {list(cfg.seeds)}; the baseline first.\n\n"
        if cfg.full:
            md += "## Latent dimension x prediction horizon\n\n"
            md += ewma_cte_markdown(rows, ["Latent Dim.", "Pred. Horizon"], _lead("latent_dim", "horizon"))
        else:
            sel_l, sel_h = [], []
            for row, (env_id, key) in zip(rows, keys):
                d = ENV_DEFAULTS.get(env_id, GENERIC_DEFAULTS)
                if key is None or (key[1] == d["horizon"] and key[0] in cfg.latent_dims):
                    sel_l.append(row)
                if key is None or (key[0] == d["latent_dim"] and key[1] in cfg.horizons):
                    sel_h.append(row)
            md += "## Latent dimension (Table 4.5), at the default horizon\n\n"
            md += ewma_cte_markdown(sel_l, ["Latent Dim."], _lead("latent_dim"))
            md += "\n## Prediction horizon (Table 4.6), at the default latent dimension\n\n"
            md += ewma_cte_markdown(sel_h, ["Pred. Horizon"], _lead("horizon"))
        paths = write_outputs(cfg.out, "grid", rows, results, md)
        return {"rows": rows, "results": results, **paths}


def _lead(*names):
    return lambda r: ["–" if r["setting"] == "baseline" else fmt(r[n], 0) for n in names]


def main(argv: list[str]) -> int:
    out = grid(parse(GridConfig, argv, "grid", DESCRIPTION))
    print(f"kippo grid: wrote {out['md']}, {out['csv']}")
    return 0
