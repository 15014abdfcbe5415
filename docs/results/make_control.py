"""Land `kippo inspect --controllers mpc` runs of the shipped agents in docs/results/control/ and
rebuild the tables of docs/results/control.md from them (its `control: begin/end` section; the
reading around it is written by hand).

    uv run python docs/results/make_control.py [INSPECT_OUT_DIR ...]

Each INSPECT_OUT_DIR is an inspect output (its summary.json, closed_loop.png); what control.md
needs of it is kept as control/<env>_<algo>.json (+ its closed-loop figure): the checkpoint, the
settings, the rollout, the MPC rows and the policy's closed loop. Without arguments the tables
are rebuilt from what control/ already holds.
"""

from __future__ import annotations

import json
import os
import shutil
import sys

from kippo.run.sections import write_section

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "control")
ENVS = ("InvertedPendulum-v4", "LunarLanderContinuous-v3", "Hopper-v4")
KEEP = ("checkpoint", "settings", "rollout", "mpc", "closed_loop", "timings_s")


def land(inspect_dir: str) -> str:
    with open(os.path.join(inspect_dir, "summary.json")) as f:
        s = json.load(f)
    ck = s["checkpoint"]
    name = f"{ck['env_id']}_{ck['algo']}"
    keep = {k: s[k] for k in KEEP if k in s}
    keep["checkpoint"] = {k: ck[k] for k in ("path", "env_id", "algo", "global_step", "latent_dim", "obs_dim",
                                             "act_dim", "dt") if k in ck}
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, name + ".json"), "w") as f:
        json.dump(keep, f, indent=1)
        f.write("\n")
    png = os.path.join(inspect_dir, "closed_loop.png")
    if os.path.exists(png):
        shutil.copy(png, os.path.join(OUT, name + "_closed_loop.png"))
    return name


def _f(v, nd=1) -> str:
    return "–" if v is None or v == "–" else f"{v:.{nd}f}"


def _ci(r) -> str:
    lo, hi = r["return_ci"]
    return f"{r['return_mean']:.1f} [{lo:.1f}, {hi:.1f}]"


def table(env: str) -> list[str]:
    """One env: rows per controller, the KIPPO agent's fits beside the PPO agent's."""
    runs = {}
    for algo in ("kippo", "ppo"):
        p = os.path.join(OUT, f"{env}_{algo}.json")
        if os.path.exists(p):
            with open(p) as f:
                runs[algo] = json.load(f)
    if not runs:
        return []
    any_run = next(iter(runs.values()))
    mp = any_run["mpc"]
    c = mp["cost"]
    lines = [f"### {env}", "",
             f"Target: {c['note']} (q = {c['q']} on the normalised observation, r = {c['r']}); "
             f"{mp['episodes']} episodes per controller, seeds {mp['seed']}..{mp['seed'] + mp['episodes'] - 1}; the "
             f"baselines fitted on the first 70 % of {any_run['settings']['episodes']} deterministic episodes of that "
             "agent's policy. Return: mean [95 % bootstrap interval]; solve: median / p95 ms "
             "(beside training on 2 cores: the clean numbers are docs/benchmarks.md's); box: fraction of steps "
             "with an action on the box; failed: OSQP solves not solved.", ""]
    if "kippo" in runs and runs["kippo"]["mpc"].get("readouts"):
        ro = runs["kippo"]["mpc"]["readouts"]
        lines += ["Latent read-out's held-out RMSE (normalised units): " +
                  ", ".join(f"{k} {v['rmse']:.2g}" for k, v in ro.items()) +
                  f"; the MPC used {runs['kippo']['mpc']['readout']}.", ""]
    lines += ["CTE(10) columns: each model's 10-step prediction error (Eq. 4.2, normalised units) on the episodes "
              "that row's controller drove, with the fits made on the policy's episodes.", "",
              "| agent | controller | return | length | box | solve (ms) | failed | CTE(10) learned | CTE(10) DMDc |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for algo, run in runs.items():
        ck = run["checkpoint"]
        who = f"{algo.upper()} s1 ({ck['global_step']:,} steps)"
        for r in run["mpc"]["controllers"]:
            if "error" in r:
                lines.append(f"| {who} | {r['label']} | {r['error'][:80]} | | | | | | |")
                continue
            solve = (f"{r['solve_ms_median']:.2f} / {r['solve_ms_p95']:.2f}" if "solve_ms_median" in r else "–")
            box = _f(r.get("constraint_active_fraction"), 2) if "constraint_active_fraction" in r else "–"
            err = r.get("model_cte_on_its_episodes", {})
            lines.append(f"| {who} | {r['label']} | {_ci(r)} | {r['length_mean']:.0f} | {box} | {solve} | "
                         f"{r.get('failed_solves', '–')} | {_f(err.get('learned'), 3)} | {_f(err.get('dmdc'), 3)} |")
    cl = runs.get("kippo", {}).get("closed_loop")
    if cl:
        lines += ["", f"The KIPPO policy's closed loop in the latent space ({cl['steps']} steps of "
                      f"{len(cl['episodes'])} episodes): Jacobian radius median {cl['radius_median']:.3f} "
                      f"(5-95 %: {cl['radius_p5']:.3f}-{cl['radius_p95']:.3f}), contracting at "
                      f"{100 * cl['contracting_fraction']:.0f} % of the steps; action clipped at "
                      f"{100 * cl['saturated_fraction']:.0f} % of the steps, at the others radius "
                      f"{cl['radius_median_unclipped']:.3f}, contracting at "
                      f"{100 * cl['contracting_fraction_unclipped']:.0f} %; DMD of the policy's latents: radius "
                      f"{cl['dmd_spectral_radius']:.3f}; K alone {cl['open_loop_spectral_radius']:.3f}. "
                      f"Figure: [control/{env}_kippo_closed_loop.png](control/{env}_kippo_closed_loop.png)."]
    return lines + [""]


def _load(env: str, algo: str):
    p = os.path.join(OUT, f"{env}_{algo}.json")
    if not os.path.exists(p):
        return None
    with open(p) as f:
        return json.load(f)


def _best(rows, pred=None, mpc=True, exclude=None):
    """The best row (by mean return) of the MPC (or LQR) rows of predictor `pred` (or of every
    predictor but `exclude`)."""
    ok = [r for r in rows if "error" not in r and r["predictor"] != "policy"
          and (isinstance(r["N"], int) if mpc else r["N"] == "inf")
          and (pred is None or r["predictor"] == pred) and (exclude is None or r["predictor"] != exclude)]
    return max(ok, key=lambda r: r["return_mean"]) if ok else None


def overview() -> list[str]:
    """Per env: the KIPPO policy, its latent LQR, its best latent MPC, the best baseline MPC on the
    KIPPO agent's data and on the PPO agent's (the regression's answer on the same kind of data)."""
    lines = ["| env | KIPPO policy | latent LQR | best latent MPC | best DMDc/EDMDc MPC (KIPPO's data) | "
             "PPO policy | best DMDc/EDMDc MPC (PPO's data) |", "|---|---|---|---|---|---|---|"]
    cell = lambda r, with_n=True: "–" if r is None else (  # noqa: E731
        _ci(r) + (f" ({r['label'].split(' on ')[0].replace('MPC ', '')}" +
                  (f", {r['predictor']})" if r["predictor"] != "learned" else ")") if with_n else ""))
    for env in ENVS:
        k, p = _load(env, "kippo"), _load(env, "ppo")
        if k is None:
            continue
        kr = k["mpc"]["controllers"]
        pr = p["mpc"]["controllers"] if p else []
        lines.append(f"| {env} | {cell(kr[0], False)} | {cell(_best(kr, 'learned', mpc=False), False)} | "
                     f"{cell(_best(kr, 'learned'))} | {cell(_best(kr, exclude='learned'))} | "
                     f"{cell(pr[0], False) if pr else '–'} | {cell(_best(pr, exclude='learned')) if pr else '–'} |")
    return lines + [""]


def main(argv: list[str]) -> int:
    for d in argv:
        print("landed", land(d))
    body = ["## Per environment, the best of each kind", ""] + overview() + ["## Every controller", ""]
    for env in ENVS:
        body += table(env)
    path = os.path.join(HERE, "control.md")
    if not os.path.exists(path):
        with open(path, "w") as f:
            f.write("# The learned model at work: Koopman MPC\n\n<!-- control: begin -->\n<!-- control: end -->\n")
    write_section(path, "control", "\n".join(body))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
