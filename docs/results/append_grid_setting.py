"""Append one setting, trained by `kippo compare --algos kippo --latent-dim L --horizon H`, to an
environment's landed grid (ENV/grid/grid_runs.csv, grid.csv, grid.md).

Why: `kippo grid` rebuilds its tables from runs/, and runs/ does not outlive a machine. When a
grid's last setting is trained on a later machine than its other settings (Walker2d's (48, 10)),
training the setting alone with `kippo compare` (the same TrainConfig: checked with
`kippo.experiments.grid.plan` against `make_config`) costs one setting instead of the baseline
and the setting a `kippo grid` part would retrain beside it. This script puts that unit's rows where
`kippo grid` would have: per seed with the grid's label (`<env> kippo_L<l>_H<h>`), the summary row
with its % difference to the grid's own baseline, and the tables of grid.md rebuilt from grid.csv.

    uv run python docs/results/append_grid_setting.py Walker2d-v4 runs/grid_Walker2d-v4_L48_H10
"""

from __future__ import annotations

import csv
import os
import sys

from kippo.config import ENV_DEFAULTS
from kippo.experiments.runner import pct_diff
from kippo.experiments.tables import RUN_FIELDS, SUMMARY_FIELDS, ewma_cte_markdown, fmt, write_csv

HERE = os.path.dirname(os.path.abspath(__file__))


def read(path: str) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _lead(*names):
    return lambda r: ["–" if r["setting"] == "baseline" else fmt(r[n], 0) for n in names]


def grid_markdown(env: str, rows: list[dict], seeds: list[int], note: str) -> str:
    """grid.md as `kippo grid` writes it (the thesis' one-dimensional sweeps), from grid.csv's rows."""
    d = ENV_DEFAULTS[env]
    base = [r for r in rows if r["setting"] == "baseline"]
    by_l = sorted((r for r in rows if r["setting"] != "baseline" and int(r["horizon"]) == d["horizon"]),
                  key=lambda r: int(r["latent_dim"]))
    by_h = sorted((r for r in rows if r["setting"] != "baseline" and int(r["latent_dim"]) == d["latent_dim"]),
                  key=lambda r: int(r["horizon"]))
    md = f"# kippo grid\n\nFinal EWMA and CTE, mean and std over seeds {seeds}; the baseline first.\n\n{note}\n\n"
    md += "## Latent dimension (Table 4.5), at the default horizon\n\n"
    md += ewma_cte_markdown(base + by_l, ["Latent Dim."], _lead("latent_dim"))
    md += "\n## Prediction horizon (Table 4.6), at the default latent dimension\n\n"
    md += ewma_cte_markdown(base + by_h, ["Pred. Horizon"], _lead("horizon"))
    return md


def main(env: str, unit: str, results_dir: str = HERE) -> dict:
    """Returns the appended summary row."""
    grid_dir = os.path.join(results_dir, env, "grid")
    new_sum = read(os.path.join(unit, "compare.csv"))
    new_runs = read(os.path.join(unit, "compare_runs.csv"))
    if len(new_sum) != 1 or new_sum[0]["algo"] != "kippo" or new_sum[0]["env"] != env:
        raise SystemExit(f"{unit}/compare.csv: expected one KIPPO row of {env}, found {len(new_sum)} rows")
    row = dict(new_sum[0])
    L, H = int(row["latent_dim"]), int(row["horizon"])
    summary, runs = read(os.path.join(grid_dir, "grid.csv")), read(os.path.join(grid_dir, "grid_runs.csv"))
    if any(r["setting"] != "baseline" and (int(r["latent_dim"]), int(r["horizon"])) == (L, H) for r in summary):
        raise SystemExit(f"{grid_dir}/grid.csv already has ({L}, {H}): nothing appended")
    base = next(r for r in summary if r["setting"] == "baseline")
    seeds = sorted(int(r["seed"]) for r in runs if r["algo"] == base["algo"])
    if sorted(int(r["seed"]) for r in new_runs) != seeds:
        raise SystemExit(f"{unit}: seeds {[r['seed'] for r in new_runs]} are not the grid's seeds {seeds}")
    row["setting"] = f"latent={L} H={H}"
    row["pct_diff_mean"] = pct_diff(float(row["final_ewma_mean"]), float(base["final_ewma_mean"]))
    row["pct_diff_std"] = pct_diff(float(row["final_ewma_std"]), float(base["final_ewma_std"]))
    summary.append(row)
    runs += [{**r, "label": f"{env} kippo_L{L}_H{H}"} for r in new_runs]
    write_csv(summary, os.path.join(grid_dir, "grid.csv"), SUMMARY_FIELDS)
    write_csv(runs, os.path.join(grid_dir, "grid_runs.csv"), RUN_FIELDS)
    note = (f"({L}, {H}) was trained alone with `kippo compare --algos kippo --latent-dim {L} --horizon {H}` "
            f"(`{unit}`) and appended by `docs/results/append_grid_setting.py`; the other rows by `kippo grid`.")
    with open(os.path.join(grid_dir, "grid.md"), "w") as f:
        f.write(grid_markdown(env, summary, seeds, note))
    print(f"appended ({L}, {H}) to {grid_dir}: {fmt(row['final_ewma_mean'], 1)} ± {fmt(row['final_ewma_std'], 1)}")
    return row


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2])
