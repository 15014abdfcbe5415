"""Result tables: one long CSV layout shared by compare / ablate / grid (its columns match
published_results.csv, so `kippo analyze --baseline` reads either), and the Markdown layouts of
the thesis' Tables 4.3, 4.5/4.6 and 4.7."""

from __future__ import annotations

import csv
import math
import os
from typing import Optional

from kippo.terms import TERMS, WEIGHTS
from kippo.algorithms import label as method_name
from kippo.experiments.runner import BatchResult, pct_diff
from kippo.run.atomic import atomic_open

SUMMARY_FIELDS = ["env", "method", "setting", "algo", "latent_dim", "horizon", "hidden_layers", "hidden_size",
                  *WEIGHTS, "final_ewma_mean", "final_ewma_std", "cte_mean",
                  "cte_std", "pct_diff_mean", "pct_diff_std", "seeds", "steps", "wall_s"]
RUN_FIELDS = ["env", "label", "algo", "seed", "final_ewma", "final_ewma_eq41", "cte", "wall_s", "status", "run_dir"]


def summary_row(res: BatchResult, setting: str, baseline: Optional[BatchResult]) -> dict:
    cfg = res.cfg.resolve()
    m, s = res.ewma
    cm, cs = res.cte
    koop = cfg.uses_koopman
    row = {
        "env": res.env_id, "method": method_name(cfg.algo),
        "setting": setting or (f"latent={cfg.latent_dim} H={cfg.horizon}" if koop else ""), "algo": cfg.algo,
        "latent_dim": cfg.latent_dim if koop else "", "horizon": cfg.horizon if koop else "",
        "hidden_layers": cfg.hidden_layers if koop else "", "hidden_size": cfg.hidden_size if koop else "",
        # the loss weights where losses are learned (not the controls, whose weights go unused)
        **{t.weight: getattr(cfg, t.weight) if cfg.learns_representation else "" for t in TERMS},
        "final_ewma_mean": m, "final_ewma_std": s, "cte_mean": cm if koop else "", "cte_std": cs if koop else "",
        "pct_diff_mean": "", "pct_diff_std": "", "seeds": len(res.runs), "steps": cfg.total_timesteps,
        "wall_s": res.wall_s,
    }
    if baseline is not None and baseline is not res:
        bm, bs = baseline.ewma
        row["pct_diff_mean"] = pct_diff(m, bm)
        row["pct_diff_std"] = pct_diff(s, bs)
    return row


def read_csv(path: str) -> list[dict]:
    """The rows of a CSV that write_csv wrote, as dicts of strings."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_csv(rows: list[dict], path: str, fields: list[str]) -> None:
    with atomic_open(path, newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv(r.get(k, "")) for k in fields})


def _csv(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return v


def run_rows(results: list[BatchResult]) -> list[dict]:
    out = []
    for res in results:
        for r in res.runs:
            out.append({"env": res.env_id, "label": res.label, "algo": res.cfg.algo, "seed": r.seed,
                        "final_ewma": r.final_ewma, "final_ewma_eq41": r.final_ewma_eq41, "cte": r.cte, "wall_s": r.wall_s, "status": r.status,
                        "run_dir": r.run_dir})
    return out


def write_outputs(out_dir: str, name: str, rows: list[dict], results: list[BatchResult], md: str) -> dict:
    """<name>.csv (summary), <name>_runs.csv (per seed), <name>.md; returns the paths."""
    paths = {"csv": os.path.join(out_dir, f"{name}.csv"), "runs_csv": os.path.join(out_dir, f"{name}_runs.csv"),
             "md": os.path.join(out_dir, f"{name}.md")}
    write_csv(rows, paths["csv"], SUMMARY_FIELDS)
    write_csv(run_rows(results), paths["runs_csv"], RUN_FIELDS)
    with open(paths["md"], "w") as f:
        f.write(md)
    return paths


def fmt(x, nd: int = 2) -> str:
    if x is None or x == "":
        return "–"
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "–" if math.isnan(x) else f"{x:.{nd}f}"


def markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def compare_markdown(rows: list[dict], algos: list[str]) -> str:
    """Table 4.3: per environment the baseline's mean/std, then per method mean/std and the %
    difference of both to the baseline (the first algo)."""
    base = method_name(algos[0])
    others = [method_name(a) for a in algos[1:]]
    header = ["Environment", f"{base} Mean", f"{base} Std."]
    for o in others:
        header += [f"{o} Mean", f"{o} Std.", f"{o} % Diff. Mean", f"{o} % Diff. Std."]
    body = []
    for env in dict.fromkeys(r["env"] for r in rows):
        by = {r["method"]: r for r in rows if r["env"] == env}
        line = [env, fmt(by[base]["final_ewma_mean"]), fmt(by[base]["final_ewma_std"])]
        for o in others:
            r = by[o]
            line += [fmt(r["final_ewma_mean"]), fmt(r["final_ewma_std"]), fmt(r["pct_diff_mean"]),
                     fmt(r["pct_diff_std"])]
        body.append(line)
    return markdown(header, body)


def ewma_cte_markdown(rows: list[dict], lead: list[str], lead_of) -> str:
    """Tables 4.5-4.7: environment, the setting's columns (lead), EWMA mean/std, CTE mean/std;
    the baseline is the first row of each environment, its setting columns and CTE dashed."""
    header = ["Environment"] + lead + ["EWMA Mean", "EWMA Std.", "CTE Mean", "CTE Std."]
    body = []
    for env in dict.fromkeys(r["env"] for r in rows):
        for i, r in enumerate(x for x in rows if x["env"] == env):
            body.append([env if i == 0 else ""] + lead_of(r) +
                        [fmt(r["final_ewma_mean"]), fmt(r["final_ewma_std"]), fmt(r["cte_mean"], 3),
                         fmt(r["cte_std"], 3)])
    return markdown(header, body)

