"""`inspect`: one call that audits a checkpoint end to end and writes what a person reads
(report.html, self-contained with its PNGs inlined), what a program reads (summary.json, every
number) and what the viewer replays (trajectories.npz). Each stage is a public function of this
package; this module only sequences them, times them and writes the files."""

from __future__ import annotations

import html
import json
import math
import os
import time
from dataclasses import dataclass, field
from typing import Literal, Optional, Sequence

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from kippo.agent.evaluate import EVAL_SEED
from koopman_tools.closed_loop import plot_closed_loop, policy_closed_loop
from koopman_tools.closed_loop import verdict_text as closed_loop_verdict
from koopman_tools.control import BaselineLQRController, NotStabilisableError, lqr, run_controller
from koopman_tools.figures import plot_control, plot_pca
from koopman_tools.loading import NoLatentModelError, load
from koopman_tools.mpc import DEFAULT_READOUT, MPC_HORIZONS, closed_loop_control
from koopman_tools.modes import RESIDUAL_TOL, latent_modes, linear_modes, match_modes
from koopman_tools.prediction import evaluate_predictions, plot_errors
from koopman_tools.predictors import BASELINES, DEFAULT_BASELINES, NEEDS_PYKOOPMAN, _pykoopman, learned_predictors
from koopman_tools.report_templates import fmt, write_html
from koopman_tools.robustness import SIGMAS, audit, check_pair, check_sigmas, compare, plot_robustness
from koopman_tools.spectrum import plot_spectrum, spectrum
from koopman_tools.trajectories import collect
from koopman_tools.verdicts import Verdict, control_verdicts, outcome_verdict, prediction_verdicts, stability_verdicts

REFERENCE_CONTROL_BASELINE = "dmdc"


def jsonable(x):
    """numpy / complex / NaN -> plain JSON: arrays to lists, complex to [re, im], NaN/inf to null."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, complex):
        return [jsonable(x.real), jsonable(x.imag)]
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


@dataclass
class InspectResult:
    summary: dict
    out_dir: str
    files: dict  # kind -> path
    timings: dict = field(default_factory=dict)  # stage -> seconds


class _Timer:
    def __init__(self):
        self.t: dict[str, float] = {}

    def __call__(self, stage: str):
        timer = self

        class _Stage:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                timer.t[stage] = timer.t.get(stage, 0.0) + time.perf_counter() - self.t0
        return _Stage()


def _esc_console(text: str) -> str:
    return escape(str(text))


CONTROLLERS = ("mpc",)
"""what `controllers` may name beside the LQR that always runs."""


def inspect(path: str, out_dir: str, episodes: int = 10, h_max: int = 20, seed: int = EVAL_SEED,
            deterministic: bool = True, train_frac: float = 0.7, baselines: Sequence[str] = DEFAULT_BASELINES,
            control_episodes: Optional[int] = None, design: Literal["action", "latent"] = "action",
            Q=None, R=None, device: str = "cpu", progress: bool = True, console=None,
            residual_tol: float = RESIDUAL_TOL, allow_env_module=(), robustness: bool = False,
            against: Optional[str] = None, noise_sigmas: Sequence[float] = SIGMAS,
            controllers: Sequence[str] = (), mpc_horizons: Sequence[int] = MPC_HORIZONS,
            readout: str = DEFAULT_READOUT) -> InspectResult:
    """Load -> roll out -> prediction errors (learned vs baselines, one predictor interface) ->
    spectrum and per-mode evidence (K and the affine DMDc) -> latent LQR -> verdicts -> report.
    A PPO checkpoint gets "no latent model" for the spectrum and LQR sections while the
    baselines still run. `baselines`: names of koopman_tools.predictors.BASELINES (default
    persistence and DMDc; the EDMDc ones import pykoopman). `control_episodes` defaults to
    `episodes`. robustness=True adds the noise audit (koopman_tools.robustness: `episodes`
    episodes per noise size in `noise_sigmas`, seeds from `seed`, CTE(h_max)); `against` (a second
    checkpoint of the same env, e.g. its PPO counterpart; implies robustness) is audited with the
    same seeds and noise draws and compared. controllers=("mpc",) adds Koopman MPC
    (koopman_tools.mpc: the task LQR and the MPC at each N of `mpc_horizons` on the learned model
    and every fitted baseline with a linear lifted form, beside the policy, on `control_episodes`
    episodes); a latent model always gets its policy's closed-loop spectrum (koopman_tools.closed_loop)."""
    unknown = [b for b in baselines if b not in BASELINES]
    if any(c not in CONTROLLERS for c in controllers):
        raise ValueError(f"unknown controller(s) {[c for c in controllers if c not in CONTROLLERS]}; choose from "
                         f"{', '.join(CONTROLLERS)}")
    if "mpc" in controllers and any(int(N) != N or N < 1 for N in mpc_horizons):
        raise ValueError(f"MPC horizons {list(mpc_horizons)}: each must be an integer >= 1")
    if unknown:
        raise ValueError(f"unknown baseline(s) {unknown}; choose from {', '.join(BASELINES)}")
    robustness = robustness or against is not None
    sigmas = check_sigmas(noise_sigmas) if robustness else ()
    console = console or Console(stderr=True)
    timer, files = _Timer(), {}
    f = lambda name: os.path.join(out_dir, name)  # noqa: E731

    with timer("load"):
        model = load(path, device, allow_env_module=allow_env_module)
        other = None if against is None else load(against, device, allow_env_module=allow_env_module)
    if other is not None:
        check_pair(model, other)
    os.makedirs(out_dir, exist_ok=True)  # after the checkpoint passed: a refused one leaves nothing behind
    console.print(f"[bold]kippo inspect[/bold] {_esc_console(model.path)}: {_esc_console(model.name)}")
    summary: dict = {
        "checkpoint": {"path": model.path, "env_id": model.env_id, "env_kwargs": model.env_kwargs, "algo": model.algo,
                       "global_step": model.ckpt.get("global_step"), "iteration": model.ckpt.get("iteration"),
                       "created": model.ckpt.get("created"), "versions": model.ckpt.get("versions"),
                       "dt": model.dt, "obs_dim": model.obs_dim, "act_dim": model.act_dim,
                       "latent_dim": model.latent_dim, "latent_action_dim": model.latent_action_dim,
                       "has_latent_model": model.has_latent_model, "spec": model.ckpt.get("spec"),
                       "config": model.config},
        "settings": {"episodes": episodes, "h_max": h_max, "seed": seed, "deterministic": deterministic,
                     "train_frac": train_frac, "baselines": list(baselines), "design": design,
                     "control_episodes": episodes if control_episodes is None else control_episodes, "residual_tol": residual_tol,
                     "robustness": robustness, "against": against, "noise_sigmas": list(sigmas),
                     "controllers": list(controllers), "mpc_horizons": [int(N) for N in mpc_horizons],
                     "readout": readout},
    }

    with timer("rollout"):
        traj = collect(model, episodes, seed, deterministic, progress=progress)
        files["trajectories"] = traj.save(f("trajectories.npz"))
    clipped = float(np.mean(np.any(traj.actions != traj.policy_actions, axis=-1)))
    summary["rollout"] = {"episodes": traj.n_episodes, "transitions": len(traj), "returns": traj.episode_returns,
                          "return_mean": float(traj.episode_returns.mean()), "return_std": float(traj.episode_returns.std()),
                          "lengths": traj.episode_lengths, "clipped_action_fraction": clipped}

    if any(b in NEEDS_PYKOOPMAN for b in baselines):
        with timer("import pykoopman"):  # 20-35 s: pykoopman imports lightning and pydmd
            _pykoopman()
    names = learned_predictors(model) + tuple(baselines)
    if "dmdc" not in names:  # the spectrum's reference and the reference controller need it
        names = names + ("dmdc",)
    with timer("prediction"):
        pred, fitted = evaluate_predictions(model, traj, h_max, train_frac, names, seed=seed)
        summary["prediction"] = pred.to_dict()
        summary["baseline_spectra"] = {n: {"spectral_radius": float(np.abs(p.eigenvalues).max()),
                                           "eigenvalues": p.eigenvalues.astype(complex)}
                                       for n, p in fitted.items() if not p.is_learned and p.eigenvalues is not None}

    test = pred.test_episodes
    verdicts = []
    with timer("spectrum and modes"):
        if traj.rows(test).sum() < 2:  # e.g. a lander that crashed at once: no held-out transition pair
            test = list(range(traj.n_episodes))
            summary["prediction"]["notes"].append(
                "the test episodes hold fewer than 2 transitions: the mode evidence uses every episode, the "
                "training ones included")
        summary["mode_evidence_episodes"] = test
        dmdc_modes = linear_modes(fitted["dmdc"], traj, test, model.dt, residual_tol=residual_tol)
        summary["dmdc_modes"] = dmdc_modes.to_dict()
        try:
            spec = spectrum(model)
            summary["spectrum"] = spec.to_dict()
        except NoLatentModelError as e:
            spec, summary["spectrum"] = None, {"no_latent_model": str(e)}
        modes = match = None
        if spec is not None:
            modes = latent_modes(model, traj, test, residual_tol=residual_tol)
            match = match_modes(modes, dmdc_modes)
            summary["modes"] = modes.to_dict()
            summary["mode_match"] = match.to_dict()
            verdicts += stability_verdicts(spec, modes, dmdc_modes, summary["baseline_spectra"]["dmdc"]["spectral_radius"])
    verdicts += prediction_verdicts(pred)
    if model.has_latent_model:
        verdicts.append(outcome_verdict(model.env_id))

    with timer("control"):
        n_ctrl = episodes if control_episodes is None else control_episodes
        reps = {}  # label -> ControllerReport, for the plot
        try:
            reps["latent LQR"] = run_controller(model, n_ctrl, seed, Q, R, design=design, policy_trajectories=traj)
            summary["control"] = reps["latent LQR"].to_dict()
        except NoLatentModelError as e:
            summary["control"] = {"no_latent_model": str(e)}
        except NotStabilisableError as e:
            summary["control"] = {"not_stabilisable": str(e)}
        if model.has_latent_model:  # the plain dlqr on (K, B), whatever the controller's design
            try:
                summary["control"]["lqr_K_B"] = lqr(model, Q=Q, R=R).to_dict()
            except NotStabilisableError as e:
                summary["control"]["lqr_K_B"] = {"not_stabilisable": str(e)}
        ref = fitted.get(REFERENCE_CONTROL_BASELINE)
        if ref is not None:  # a linear state-space reference; runs for PPO checkpoints too
            label = f"LQR on {REFERENCE_CONTROL_BASELINE}"
            try:
                reps[label] = run_controller(model, n_ctrl, seed, controller=BaselineLQRController(model, ref, Q, R),
                                             policy_report=reps.get("latent LQR"), policy_trajectories=traj)
                summary["control_baseline"] = {"baseline": REFERENCE_CONTROL_BASELINE, **reps[label].to_dict()}
            except NotStabilisableError as e:
                summary["control_baseline"] = {"baseline": REFERENCE_CONTROL_BASELINE, "not_stabilisable": str(e)}
    verdicts += control_verdicts(summary["control"], summary.get("control_baseline"))
    if "mpc" in controllers:
        with timer("mpc"):
            try:
                summary["mpc"] = closed_loop_control(model, traj, fitted, pred.train_episodes, test, n_ctrl, seed,
                                                     mpc_horizons, readout=readout, replay_episodes=2)
                rep = summary["mpc"].pop("replay")
                if rep:  # `kippo view CHECKPOINT --trajectories mpc_replay.npz`: the MPCs' episodes beside the policy's
                    files["mpc_replay"] = rep["trajectories"].save(f("mpc_replay.npz"))
                    summary["mpc"]["replay"] = {"file": "mpc_replay.npz", "drivers": ["policy"] + rep["labels"]}
            except ValueError as e:  # no target for this env, a model refused: said in the report
                summary["mpc"] = {"error": str(e)}
    cl = None
    if model.has_latent_model:
        with timer("closed loop"):
            cl = policy_closed_loop(model, traj)
            cl["verdict"] = closed_loop_verdict(cl)
            summary["closed_loop"] = {k: v for k, v in cl.items() if k != "radius"}  # per step: the figure only
            verdicts.append(Verdict("control", cl["verdict"], ["closed-loop figure"],
                                    {"radius_median": cl["radius_median"], "dmd_spectral_radius": cl["dmd_spectral_radius"],
                                     "contracting_fraction": cl["contracting_fraction"]}))
    if robustness:
        with timer("robustness"):
            summary["robustness"] = _robustness(model, other, sigmas, episodes, seed, h_max, progress,
                                                summary["rollout"]["returns"] if deterministic else None)
    summary["verdicts"] = [v.to_dict() for v in verdicts]

    with timer("plots"):
        files["errors_png"] = plot_errors(pred, f("prediction_errors.png"), model.name)
        if spec is not None:
            sup = np.array([modes.supported[_nearest(modes.eigenvalues, lam)] for lam in spec.eigenvalues])
            files["spectrum_png"] = plot_spectrum(
                spec, f("spectrum.png"), f"eigenvalues of K ({model.env_id})", {"affine DMDc": dmdc_modes.eigenvalues},
                supported=sup, others_supported={"affine DMDc": dmdc_modes.supported})
        if traj.latents is not None:
            files["pca_png"] = plot_pca(traj, f("latent_pca.png"))
        if reps:
            files["control_png"] = plot_control(reps, model.normalize, f("control.png"))
        if cl is not None:
            files["closed_loop_png"] = plot_closed_loop(cl, f("closed_loop.png"),
                                                        f"{model.env_id}: the policy's closed loop in the latent space")
        if robustness:
            files["robustness_png"] = plot_robustness(summary["robustness"]["agents"], f("robustness.png"),
                                                      f"{model.env_id}: return and latent CTE under noise")

    summary["headline"] = _headline(summary, pred)
    with timer("report"):
        files["summary"] = f("summary.json")
        summary["timings_s"] = dict(timer.t)
        files["html"] = f("report.html")
        write_html(files["html"], summary, files)
        summary["files"] = {k: os.path.basename(v) for k, v in files.items() if v}
    summary["timings_s"] = dict(timer.t)
    with open(files["summary"], "w") as fh:
        json.dump(jsonable(summary), fh, indent=1)
    _print_headline(console, summary)
    return InspectResult(summary=summary, out_dir=out_dir, files=files, timings=dict(timer.t))


def _robustness(model, other, sigmas, episodes: int, seed: int, h_max: int, progress: bool, rollout_returns) -> dict:
    """The audit of the checkpoint (and of `other`, with the same seeds and noise, compared), and
    how far the rollout above (one network call on a batch of episodes, which rounds differently)
    is from the audit's sigma = 0 returns (eval's computation): float32 rounding alone."""
    labels = [model.algo, other.algo if other is not None else None]
    if labels[0] == labels[1]:
        labels[1] += " (against)"
    agents = [audit(model, sigmas, episodes, seed, h_max, label=labels[0], progress=progress)]
    if other is not None:
        agents.append(audit(other, sigmas, episodes, seed, h_max, label=labels[1], progress=progress))
    clean = np.asarray(agents[0]["obs"][0]["returns"])
    return {"sigmas": list(sigmas), "episodes": episodes, "seed": seed, "h_max": h_max, "agents": agents,
            "comparison": compare(agents[0], agents[1], seed) if other is not None else None,
            "rollout_minus_sigma0_abs_mean": None if rollout_returns is None else
            float(np.mean(np.abs(np.asarray(rollout_returns) - clean)))}


def _nearest(values: np.ndarray, v: complex) -> int:
    return int(np.argmin(np.abs(values - v)))


def _headline(s: dict, pred) -> dict:
    h = {"policy_return_mean": s["rollout"]["return_mean"]}
    sp = s["spectrum"]
    if "spectral_radius" in sp:
        h["spectral_radius"] = sp["spectral_radius"]
        h["n_outside_unit_circle"] = sp["n_outside_unit_circle"]
        m = s["modes"]
        h["n_modes_supported"] = m["n_supported"]
        h["n_unstable_modes_supported"] = m["n_unstable_supported"]
    h["dmdc_spectral_radius"] = s["baseline_spectra"]["dmdc"]["spectral_radius"]
    p = s["prediction"]
    H = len(p["horizons"])
    h[f"cte_{H}"] = {k: float(v[-1]) for k, v in p["cte"].items()}
    first = next(iter(p["cte"].values()), [])
    if len(first) and not np.isfinite(first[-1]):  # no test window reaches H: say so, and give the longest that does
        finite = [i for i, v in enumerate(first) if np.isfinite(v)]
        note = (f"CTE({H}) is undefined: no held-out episode is longer than {H} steps (--h-max {H}); "
                + (f"the longest horizon with windows is {finite[-1] + 1}" if finite else "no horizon has windows"))
        h["note"] = note
        if finite:
            Hv = finite[-1] + 1
            h[f"cte_{Hv}"] = {k: float(v[Hv - 1]) for k, v in p["cte"].items()}
    groups = pred.ranking(pred.baselines)
    if groups:
        best = groups[0]
        h["best_baseline"] = best[0] if len(best) == 1 else "tie at float32 resolution: " + ", ".join(best)
    c = s["control"]
    if "controller_return" in c:
        h["lqr_return_mean"] = c["controller_return"]["mean"]
        h["policy_return_mean_same_seeds"] = c["policy_return"]["mean"]
        h["closed_loop_spectral_radius"] = c["lqr"]["closed_loop_spectral_radius"]
    cb = s.get("control_baseline") or {}
    if "controller_return" in cb:
        h[f"lqr_{cb['baseline']}_return_mean"] = cb["controller_return"]["mean"]
        h.setdefault("policy_return_mean_same_seeds", cb["policy_return"]["mean"])
    return h


def _print_headline(console, s: dict) -> None:
    t = Table(title="kippo inspect: headline")
    t.add_column("figure")
    t.add_column("value")
    for k, v in s["headline"].items():
        t.add_row(_esc_console(k), _esc_console(html.unescape(fmt(v))))
    for k, v in s["timings_s"].items():
        t.add_row(f"time: {k}", f"{v:.2f} s")
    console.print(t)
    for v in s.get("verdicts", []):
        console.print("• " + _esc_console(v["text"]) + " [dim]\\[" + _esc_console("; ".join(v["cites"])) + "][/dim]")
