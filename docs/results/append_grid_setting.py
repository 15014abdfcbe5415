"""Land one `kippo compare` unit in an environment's grid (ENV/grid/grid_runs.csv, grid.csv,
grid.md): a setting (`--algos kippo --latent-dim L --horizon H`) or the grid's baseline (`--algos ppo`).

Why: `kippo grid` rebuilds its tables from runs/, and runs/ does not outlive a machine. When a
grid's last setting is trained on a later machine than its other settings (Walker2d's (48, 10)),
training the setting alone with `kippo compare` (the same TrainConfig: checked with
`kippo.experiments.grid.plan` against `make_config`) costs one setting instead of the baseline
and the setting a `kippo grid` part would retrain beside it. This script puts that unit's rows where
`kippo grid` would have: per seed with the grid's label (`<env> kippo_L<l>_H<h>`, the baseline's
`<env> ppo`), the summary row with its % difference to the grid's baseline (once the grid has one),
and the tables of grid.md rebuilt from grid.csv, with a line per appended unit. A grid can so be
built a unit at a time, each short enough to finish on the machine it started on (a PPO baseline
first or last; a first unit creates ENV/grid/).

    uv run python docs/results/append_grid_setting.py Walker2d-v4 runs/grid_Walker2d-v4_L48_H10
"""

from __future__ import annotations

import os
import sys

from kippo.config import ENV_DEFAULTS
from kippo.experiments.grid import _lead  # the setting columns of kippo grid's own grid.md
from kippo.experiments.runner import pct_diff
from kippo.experiments.tables import RUN_FIELDS, SUMMARY_FIELDS, ewma_cte_markdown, fmt, read_csv, write_csv

HERE = os.path.dirname(os.path.abspath(__file__))


def grid_markdown(env: str, rows: list[dict], seeds: list[int], notes: list[str]) -> str:
    """grid.md as `kippo grid` writes it (the thesis' one-dimensional sweeps), from grid.csv's rows."""
    d = ENV_DEFAULTS[env]
    base = [r for r in rows if r["setting"] == "baseline"]
    by_l = sorted((r for r in rows if r["setting"] != "baseline" and int(r["horizon"]) == d["horizon"]),
                  key=lambda r: int(r["latent_dim"]))
    by_h = sorted((r for r in rows if r["setting"] != "baseline" and int(r["latent_dim"]) == d["latent_dim"]),
                  key=lambda r: int(r["horizon"]))
    md = f"# kippo grid\n\nFinal EWMA and CTE, mean and std over seeds {seeds}; the baseline first.\n\n"
    if notes:
        md += "".join(f"{n}\n" for n in notes) + "\n"
        if len(rows) > len(notes):  # one row per appended unit; the rest came from kippo grid itself
            md += "The other rows: `kippo grid`.\n\n"
    md += "## Latent dimension (Table 4.5), at the default horizon\n\n"
    md += ewma_cte_markdown(base + by_l, ["Latent Dim."], _lead("latent_dim"))
    md += "\n## Prediction horizon (Table 4.6), at the default latent dimension\n\n"
    md += ewma_cte_markdown(base + by_h, ["Pred. Horizon"], _lead("horizon"))
    return md


NOTE = "- appended by `docs/results/append_grid_setting.py`: "


def _with_pct(row: dict, base: dict) -> dict:
    """% differences to the baseline as `kippo grid` computes them (Table 4.3's, of mean and of std)."""
    return {**row, "pct_diff_mean": pct_diff(float(row["final_ewma_mean"]), float(base["final_ewma_mean"])),
            "pct_diff_std": pct_diff(float(row["final_ewma_std"]), float(base["final_ewma_std"]))}


def main(env: str, unit: str, results_dir: str = HERE) -> dict:
    """Returns the appended summary row."""
    grid_dir = os.path.join(results_dir, env, "grid")
    new_sum = read_csv(os.path.join(unit, "compare.csv"))
    new_runs = read_csv(os.path.join(unit, "compare_runs.csv"))
    if len(new_sum) != 1 or new_sum[0]["algo"] not in ("kippo", "ppo") or new_sum[0]["env"] != env:
        raise SystemExit(f"{unit}/compare.csv: expected one KIPPO or PPO row of {env}, found {len(new_sum)} rows "
                         "(a unit is `kippo compare --algos kippo --latent-dim L --horizon H` or `--algos ppo`)")
    row = dict(new_sum[0])
    old = os.path.exists(os.path.join(grid_dir, "grid.csv"))
    summary = read_csv(os.path.join(grid_dir, "grid.csv")) if old else []
    runs = read_csv(os.path.join(grid_dir, "grid_runs.csv")) if old else []
    md_path = os.path.join(grid_dir, "grid.md")
    notes = [ln.rstrip("\n") for ln in open(md_path) if ln.startswith(NOTE)] if os.path.exists(md_path) else []
    base = next((r for r in summary if r["setting"] == "baseline"), None)
    seeds = sorted({int(r["seed"]) for r in runs}) or sorted(int(r["seed"]) for r in new_runs)
    if sorted(int(r["seed"]) for r in new_runs) != seeds:
        raise SystemExit(f"{unit}: seeds {[r['seed'] for r in new_runs]} are not the grid's seeds {seeds}")
    if row["algo"] == "ppo":
        if base is not None:
            raise SystemExit(f"{grid_dir}/grid.csv already has its baseline: nothing appended")
        row.update(setting="baseline", pct_diff_mean="", pct_diff_std="")
        what, base = "PPO (the baseline)", row
        summary = [row] + [_with_pct(r, base) if r["pct_diff_mean"] == "" else r for r in summary]
        runs = [{**r, "label": f"{env} ppo"} for r in new_runs] + runs
    else:
        L, H = int(row["latent_dim"]), int(row["horizon"])
        if any(r["setting"] != "baseline" and (int(r["latent_dim"]), int(r["horizon"])) == (L, H) for r in summary):
            raise SystemExit(f"{grid_dir}/grid.csv already has ({L}, {H}): nothing appended")
        row.update(setting=f"latent={L} H={H}", pct_diff_mean="", pct_diff_std="")
        row = _with_pct(row, base) if base is not None else row
        what = f"({L}, {H})"
        summary.append(row)
        runs += [{**r, "label": f"{env} kippo_L{L}_H{H}"} for r in new_runs]
    os.makedirs(grid_dir, exist_ok=True)
    write_csv(summary, os.path.join(grid_dir, "grid.csv"), SUMMARY_FIELDS)
    write_csv(runs, os.path.join(grid_dir, "grid_runs.csv"), RUN_FIELDS)
    notes.append(f"{NOTE}{what}, trained alone by `kippo compare` (`{unit}`)")
    with open(md_path, "w") as f:
        f.write(grid_markdown(env, summary, seeds, notes))
    print(f"appended {what} to {grid_dir}: {fmt(row['final_ewma_mean'], 1)} ± {fmt(row['final_ewma_std'], 1)}")
    return row


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2])
