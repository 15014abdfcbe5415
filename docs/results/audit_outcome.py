"""The audit against the outcome, per seed (issue 36 item 5): for each KIPPO run directory given,
`kippo inspect`'s numbers (koopman_tools.inspect, all baselines, the default 10 episodes from the
shared eval seed) beside the run's final EWMA return, into docs/results/<ENV>/audit/audit_runs.csv;
make_summary.py's `audit` section holds them, and the CTE of every committed KIPPO seed, against
the returns (rank correlations with bootstrap intervals).

    uv run python docs/results/audit_outcome.py ENV RUN_DIR [RUN_DIR ...]
    uv run python docs/results/audit_outcome.py --into ablation_1m/rec_latent ENV RUN_DIR [RUN_DIR ...]

--into: the CSV's folder under docs/results/<ENV>/ (default audit; an ablation row's runs go into
that row's folder, beside its compare_runs.csv, where make_summary.py's audit table finds them).
Run while the runs' checkpoints exist (they do not outlive a machine; the CSV does). Rows of seeds
already in the CSV are replaced, others kept."""

from __future__ import annotations

import csv
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
FIELDS = ["env", "algo", "seed", "global_step", "final_ewma", "train_cte", "spectral_radius", "n_unstable",
          "n_modes_supported", "n_unstable_modes_supported", "cte20_learned", "cte20_dmdc", "best_dmdc_baseline",
          "cte20_best_dmdc", "cte20_learned_over_best_dmdc", "inspect_return_mean", "run_dir"]
DMDC_FAMILY = ("dmdc", "edmdc_rbf", "edmdc_poly2")


def audit_row(run_dir: str) -> dict:
    import koopman_tools  # late: the audit imports torch, pykoopman and the envs
    from kippo import checkpoint as ckpt_mod  # late: as above
    ck = ckpt_mod.load(run_dir)
    with tempfile.TemporaryDirectory() as out:
        res = koopman_tools.inspect(run_dir, out, baselines=("persistence", *DMDC_FAMILY), progress=False)
    s = res.summary
    h = s["headline"]
    cte = h["cte_20"]
    best = min((b for b in DMDC_FAMILY if b in cte), key=lambda b: cte[b])
    train_cte = ""  # the trainer's CTE at its horizon, last iteration (metrics.csv; an export has none)
    metrics = os.path.join(run_dir, "metrics.csv")
    if os.path.exists(metrics):
        with open(metrics) as f:
            train_cte = list(csv.DictReader(f))[-1]["cte"]
    return {"env": ck["env"]["id"], "algo": ck["algo"], "seed": ck["config"]["seed"], "global_step": ck["global_step"],
            "final_ewma": ck.get("train_state", {}).get("ewma", ""), "train_cte": train_cte, "spectral_radius": h["spectral_radius"],
            "n_unstable": h["n_outside_unit_circle"], "n_modes_supported": h["n_modes_supported"],
            "n_unstable_modes_supported": h["n_unstable_modes_supported"], "cte20_learned": cte["learned"],
            "cte20_dmdc": cte["dmdc"], "best_dmdc_baseline": best, "cte20_best_dmdc": cte[best],
            "cte20_learned_over_best_dmdc": cte["learned"] / cte[best], "inspect_return_mean": h["policy_return_mean"],
            "run_dir": run_dir}


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    into = "audit"
    if argv[0] == "--into":
        into, argv = argv[1], argv[2:]
    env, dirs = argv[0], argv[1:]
    path = os.path.join(HERE, env, into, "audit_runs.csv")
    rows = {}
    if os.path.exists(path):
        with open(path) as f:
            rows = {(r["algo"], int(r["seed"])): r for r in csv.DictReader(f)}
    for d in dirs:
        r = audit_row(d)
        if r["env"] != env:
            raise SystemExit(f"{d} is a {r['env']} run, not {env}")
        rows[(r["algo"], int(r["seed"]))] = r
        print(f"seed {r['seed']}: return {r['final_ewma']:.1f}, radius {r['spectral_radius']:.4f}, "
              f"unstable {r['n_unstable']}, learned / {r['best_dmdc_baseline']} CTE(20) "
              f"{r['cte20_learned_over_best_dmdc']:.3g}", flush=True)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        for key in sorted(rows):
            w.writerow({k: rows[key].get(k, "") for k in FIELDS})
    print("wrote", path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
