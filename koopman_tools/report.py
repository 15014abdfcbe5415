"""`inspect`: one call that audits a checkpoint end to end and writes what a person reads
(report.html, self-contained with its PNGs inlined), what a program reads (summary.json, every
number) and what the viewer replays (trajectories.npz). Each stage is a public function of this
package; this module only sequences them, times them and writes the files."""

from __future__ import annotations

import base64
import html
import json
import math
import os
import time
from dataclasses import dataclass, field
from typing import Literal, Optional, Sequence

import numpy as np

from koopman_tools.baselines import BASELINES
from koopman_tools.control import BaselineLQRController, NotStabilisableError, lqr, run_controller
from koopman_tools.loading import NoLatentModelError, load
from koopman_tools.prediction import LEARNED, evaluate_predictions, plot_errors
from koopman_tools.spectrum import plot_spectrum, spectrum
from koopman_tools.trajectories import collect, latent_pca


REFERENCE_CONTROL_BASELINE = "edmdc_identity"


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


def _plot_pca(traj, path: str) -> Optional[str]:
    if traj.latents is None or len(traj) < 3:
        return None
    from matplotlib.figure import Figure  # object API: never switches a notebook's pyplot backend

    p = latent_pca(traj.latents, n=3)
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    for e in range(traj.n_episodes):
        r = traj.episode == e
        axes[0].plot(p.coords[r, 0], p.coords[r, 1] if p.coords.shape[1] > 1 else 0 * p.coords[r, 0], lw=0.8, alpha=0.8)
    axes[0].set(xlabel="PC1", ylabel="PC2", title="latent trajectories y_t = φx(x_t), first two principal axes")
    axes[1].bar(np.arange(1, len(p.explained_variance_ratio) + 1), p.explained_variance_ratio)
    axes[1].set(xlabel="principal axis", ylabel="explained variance ratio", title="latent variance")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _plot_control(reps: dict, path: str) -> str:
    from matplotlib.figure import Figure  # object API: never switches a notebook's pyplot backend

    fig = Figure(figsize=(7, 3.5))
    ax = fig.subplots()
    first = next(iter(reps.values()))
    for j, (label, rep) in enumerate([*reps.items(), ("trained policy", None)]):
        norms = first.policy_obs_norms if rep is None else rep.controller_obs_norms
        for i, n in enumerate(norms[:3]):
            ax.plot(n, color=f"C{j}", alpha=0.8, label=label if i == 0 else None)
    ax.set(xlabel="step", ylabel="|x_raw − x_target|", title="distance to the target state (first episodes)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def inspect(path: str, out_dir: str, episodes: int = 10, h_max: int = 20, seed: int = 0,
            deterministic: bool = True, train_frac: float = 0.7, baselines: Sequence[str] = BASELINES,
            control_episodes: Optional[int] = None, design: Literal["action", "latent"] = "action",
            Q=None, R=None, device: str = "cpu", progress: bool = True, console=None) -> InspectResult:
    """Load -> roll out -> spectrum -> prediction errors (learned vs baselines) -> latent LQR ->
    report. A PPO checkpoint gets "no latent model" for the spectrum and LQR sections while the
    baselines still run. `control_episodes` defaults to `episodes`."""
    from rich.console import Console

    console = console or Console(stderr=True)
    os.makedirs(out_dir, exist_ok=True)
    timer, files = _Timer(), {}
    f = lambda name: os.path.join(out_dir, name)  # noqa: E731

    with timer("load"):
        model = load(path, device)
    console.print(f"[bold]kippo inspect[/bold] {model.path}: {model.name}")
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
                     "control_episodes": control_episodes or episodes},
    }

    with timer("rollout"):
        traj = collect(model, episodes, seed, deterministic, progress=progress)
        files["trajectories"] = traj.save(f("trajectories.npz"))
    clipped = float(np.mean(np.any(traj.actions != traj.policy_actions, axis=-1)))
    summary["rollout"] = {"episodes": traj.n_episodes, "transitions": len(traj), "returns": traj.episode_returns,
                          "return_mean": float(traj.episode_returns.mean()), "return_std": float(traj.episode_returns.std()),
                          "lengths": traj.episode_lengths, "clipped_action_fraction": clipped}

    with timer("spectrum"):
        try:
            spec = spectrum(model)
            summary["spectrum"] = spec.to_dict()
        except NoLatentModelError as e:
            spec, summary["spectrum"] = None, {"no_latent_model": str(e)}

    if any(b != "persistence" for b in baselines):
        with timer("import pykoopman"):  # ~10 s: pykoopman imports lightning (and torch._dynamo)
            import pykoopman  # noqa: F401
    with timer("prediction"):
        pred, fitted = evaluate_predictions(model, traj, h_max, train_frac, baselines, seed=seed)
        summary["prediction"] = pred.to_dict()
        files["errors_png"] = plot_errors(pred, f("prediction_errors.png"), model.name)
        summary["baseline_spectra"] = {n: {"spectral_radius": float(np.abs(b.eigenvalues).max()),
                                           "eigenvalues": b.eigenvalues.astype(complex)}
                                       for n, b in fitted.items() if hasattr(b, "eigenvalues")}
    with timer("spectrum"):
        if spec is not None:
            others = {"DMDc": fitted["dmdc"].eigenvalues} if "dmdc" in fitted else None
            files["spectrum_png"] = plot_spectrum(spec, f("spectrum.png"), f"eigenvalues of K ({model.env_id})", others)
        if traj.latents is not None:
            files["pca_png"] = _plot_pca(traj, f("latent_pca.png"))

    with timer("control"):
        n_ctrl = control_episodes or episodes
        reps = {}  # label -> ControllerReport, for the plot
        try:
            reps["latent LQR"] = run_controller(model, n_ctrl, seed, Q, R, design=design)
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
                                             policy_report=reps.get("latent LQR"))
                summary["control_baseline"] = {"baseline": REFERENCE_CONTROL_BASELINE, **reps[label].to_dict()}
            except NotStabilisableError as e:
                summary["control_baseline"] = {"baseline": REFERENCE_CONTROL_BASELINE, "not_stabilisable": str(e)}
        if reps:
            files["control_png"] = _plot_control(reps, f("control.png"))

    summary["headline"] = _headline(summary)
    with timer("report"):
        files["summary"] = f("summary.json")
        summary["timings_s"] = dict(timer.t)
        files["html"] = f("report.html")
        _write_html(files["html"], summary, files)
        summary["files"] = {k: os.path.basename(v) for k, v in files.items() if v}
    summary["timings_s"] = dict(timer.t)
    with open(files["summary"], "w") as fh:
        json.dump(jsonable(summary), fh, indent=1)
    _print_headline(console, summary)
    return InspectResult(summary=summary, out_dir=out_dir, files=files, timings=dict(timer.t))


def _headline(s: dict) -> dict:
    h = {"policy_return_mean": s["rollout"]["return_mean"]}
    sp = s["spectrum"]
    if "spectral_radius" in sp:
        h["spectral_radius"] = sp["spectral_radius"]
        h["n_outside_unit_circle"] = sp["n_outside_unit_circle"]
    p = s["prediction"]
    H = len(p["horizons"])
    ctes = {k: float(v[-1]) for k, v in p["cte"].items()}
    h[f"cte_{H}"] = ctes
    finite = {k: v for k, v in ctes.items() if k != LEARNED and math.isfinite(v)}
    if finite:
        h["best_baseline"] = min(finite, key=finite.get)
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


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, (float, np.floating)):
        return "NaN" if not math.isfinite(v) else f"{v:.4g}"
    return html.escape(str(v))


def _img(path: Optional[str], alt: str) -> str:
    if not path or not os.path.exists(path):
        return ""
    with open(path, "rb") as fh:
        data = base64.b64encode(fh.read()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _table(rows: dict, first: str = "") -> str:
    if not rows:
        return ""
    cols = list(next(iter(rows.values())).keys())
    head = "".join(f"<th>{html.escape(c)}</th>" for c in [first] + cols)
    body = "".join("<tr><th>" + html.escape(str(k)) + "</th>" + "".join(f"<td>{_fmt(r.get(c))}</td>" for c in cols)
                   + "</tr>" for k, r in rows.items())
    return f"<table><tr>{head}</tr>{body}</table>"


def _write_html(path: str, s: dict, files: dict) -> None:
    ck, ro, sp, pr, co, h = s["checkpoint"], s["rollout"], s["spectrum"], s["prediction"], s["control"], s["headline"]
    parts = [f"<h1>kippo inspect: {html.escape(ck['env_id'])} / {html.escape(ck['algo'])}</h1>",
             f"<p class=meta>{html.escape(ck['path'])} · step {ck['global_step']} · created {_fmt(ck['created'])} · "
             f"dt {ck['dt']:.4g} s · obs {ck['obs_dim']} · act {ck['act_dim']} · latent {_fmt(ck['latent_dim'])}</p>",
             "<h2>Headline</h2>", _table({k: {"value": v if not isinstance(v, dict) else
                                                 ", ".join(f"{a}: {_fmt(b)}" for a, b in v.items())}
                                             for k, v in h.items()}),
             "<h2>Trained policy</h2>",
             f"<p>{ro['episodes']} episodes ({'deterministic' if s['settings']['deterministic'] else 'sampled'}, "
             f"seeds {s['settings']['seed']}…): return {ro['return_mean']:.4g} ± {ro['return_std']:.3g}, "
             f"{ro['transitions']} transitions, clipped actions {100 * ro['clipped_action_fraction']:.1f}%.</p>",
             "<h2>Spectrum of K</h2>"]
    if "no_latent_model" in sp:
        parts.append(f"<p class=warn>No latent model: {html.escape(sp['no_latent_model'])}</p>")
    else:
        parts.append(f"<p>spectral radius {sp['spectral_radius']:.5g}; {sp['n_outside_unit_circle']} of "
                     f"{len(sp['magnitude'])} eigenvalues outside the unit circle "
                     f"({'stable' if sp['stable'] else 'unstable'} latent dynamics).</p>")
        dmdc = s.get("baseline_spectra", {}).get("dmdc")
        if not sp["stable"] and dmdc is not None:
            parts.append(f"<p>DMDc, fitted on the observations themselves, has spectral radius "
                         f"{dmdc['spectral_radius']:.5g}. "
                         + ("When it is above 1 too, the system looks unstable without control under this "
                            "policy's data (an inverted pendulum is), and K's unstable modes are the system's. "
                            "They are not a defect of the model.</p>" if dmdc["spectral_radius"] > 1 else
                            "The data look stable to a linear fit, so K's unstable modes are the model's own. "
                            "Its long-horizon predictions will diverge (see the errors below).</p>"))
        parts.append(_img(files.get("spectrum_png"), "spectrum"))
        top = {f"λ{i + 1}": {"Re λ": sp["eigenvalues_real"][i], "Im λ": sp["eigenvalues_imag"][i],
                             "|λ|": sp["magnitude"][i], "f (Hz)": sp["frequency_hz"][i],
                             "ζ": sp["damping_ratio"][i]} for i in range(min(10, len(sp["magnitude"])))}
        parts.append(_table(top, "largest |λ|"))
        parts.append(_img(files.get("pca_png"), "latent PCA"))
    parts += ["<h2>Multi-step prediction</h2>",
              f"<p>Baselines fitted on episodes {pr['train_episodes']}, everything scored on the windows of episodes "
              f"{pr['test_episodes']} (normalised observations; windows never cross an episode end). "
              "e(k) = mean |x̂_k − x_k|; CTE(H) from kippo.metrics (thesis Eq. 4.2).</p>",
              "".join(f"<p class=warn>{html.escape(n)}</p>" for n in pr["notes"]),
              _img(files.get("errors_png"), "prediction errors"), _table(pr["table"], "model")]
    parts.append("<h2>Latent LQR</h2>")
    rows = {}
    if "no_latent_model" in co:
        parts.append(f"<p class=warn>No latent model: {html.escape(co['no_latent_model'])}</p>")
    elif "not_stabilisable" in co:
        parts.append(f"<p class=warn>Not stabilisable: {html.escape(co['not_stabilisable'])}</p>")
    else:
        lq = co["lqr"]
        what = ("LQR on (K, B·∂φu/∂u at u = 0) over the action" if co["design"] == "action" else
                "LQR on (K, B) over φu(u), action by least squares through ∂φu/∂u")
        parts.append(f"<p>{what}, regulating y to φx(x*) with x* the zero raw state; Q diagonal "
                     f"{_fmt(float(np.mean(lq['Q_diag'])))}, R diagonal {_fmt(float(np.mean(lq['R_diag'])))} (means); "
                     f"controllability rank {lq['controllability_rank']} of {lq['n']}, stabilisable {lq['stabilisable']}; "
                     f"closed-loop spectral radius {lq['closed_loop_spectral_radius']:.4g} "
                     f"(open loop {lq['open_loop_spectral_radius']:.4g}).</p>")
        rows["latent LQR"] = co
    kb = co.get("lqr_K_B", {})
    if "closed_loop_spectral_radius" in kb:
        parts.append(f"<p>dlqr on (K, B) itself: controllability rank {kb['controllability_rank']} of {kb['n']}, "
                     f"closed-loop spectral radius {kb['closed_loop_spectral_radius']:.4g}, |G| {kb['gain_norm']:.4g}.</p>")
    elif "not_stabilisable" in kb:
        parts.append(f"<p class=warn>dlqr on (K, B): {html.escape(kb['not_stabilisable'])}</p>")
    cb = s.get("control_baseline")
    if cb:
        parts.append(f"<p>Reference: the same regulation with an LQR on the {html.escape(cb['baseline'])} fit "
                     "(a linear model of the normalised observation, fitted on the training episodes)"
                     + (f" — not stabilisable: {html.escape(cb['not_stabilisable'])}" if "not_stabilisable" in cb else "")
                     + ".</p>")
        if "controller_return" in cb:
            rows[f"LQR on {cb['baseline']}"] = cb
    if rows:
        any_rep = next(iter(rows.values()))
        table = {k: {"return mean": r["controller_return"]["mean"], "return std": r["controller_return"]["std"],
                     "length mean": r["controller_length"]["mean"]} for k, r in rows.items()}
        table["trained policy"] = {"return mean": any_rep["policy_return"]["mean"],
                                   "return std": any_rep["policy_return"]["std"],
                                   "length mean": any_rep["policy_length"]["mean"]}
        parts.append(_table(table, f"{any_rep['episodes']} episodes, seeds {any_rep['seed']}…"))
        parts.append(_img(files.get("control_png"), "control"))
    parts += ["<h2>Timings</h2>", _table({k: {"seconds": v} for k, v in s["timings_s"].items()}, "stage"),
              "<p class=meta>Every number is in summary.json; the rollout is in trajectories.npz.</p>"]
    css = ("body{font-family:system-ui,sans-serif;max-width:1150px;margin:2em auto;color:#222}"
           "table{border-collapse:collapse;margin:1em 0;font-size:0.9em}td,th{border:1px solid #ccc;padding:3px 8px;"
           "text-align:right}th{background:#f3f3f3}.warn{color:#a40}.meta{color:#666;font-size:0.9em}img{max-width:100%}")
    with open(path, "w") as fh:
        fh.write(f"<!doctype html><html><head><meta charset='utf-8'><title>kippo inspect</title><style>{css}</style>"
                 f"</head><body>{''.join(parts)}</body></html>")


def _print_headline(console, s: dict) -> None:
    from rich.table import Table

    t = Table(title="kippo inspect: headline")
    t.add_column("figure")
    t.add_column("value")
    for k, v in s["headline"].items():
        t.add_row(k, ", ".join(f"{a}: {_fmt(b)}" for a, b in v.items()) if isinstance(v, dict) else _fmt(v))
    for k, v in s["timings_s"].items():
        t.add_row(f"time: {k}", f"{v:.2f} s")
    console.print(t)
