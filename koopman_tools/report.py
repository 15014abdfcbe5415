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

from koopman_tools.control import BaselineLQRController, NotStabilisableError, lqr, run_controller
from koopman_tools.figures import plot_control, plot_pca
from koopman_tools.loading import NoLatentModelError, load
from koopman_tools.modes import RESIDUAL_TOL, latent_modes, linear_modes, match_modes
from koopman_tools.prediction import FLOOR_TIE, evaluate_predictions, plot_errors
from koopman_tools.predictors import BASELINES, DEFAULT_BASELINES, LEARNED, NEEDS_PYKOOPMAN, _pykoopman
from koopman_tools.spectrum import plot_spectrum, spectrum
from koopman_tools.trajectories import collect
from koopman_tools.verdicts import (FIG_CONTROL, FIG_ERRORS, FIG_SPECTRUM, TAB_CONTROL, TAB_DMDC_MODES, TAB_MODES,
                                    TAB_PREDICTION, control_verdicts, prediction_verdicts, stability_verdicts)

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
    from rich.markup import escape
    return escape(str(text))


def inspect(path: str, out_dir: str, episodes: int = 10, h_max: int = 20, seed: int = 0,
            deterministic: bool = True, train_frac: float = 0.7, baselines: Sequence[str] = DEFAULT_BASELINES,
            control_episodes: Optional[int] = None, design: Literal["action", "latent"] = "action",
            Q=None, R=None, device: str = "cpu", progress: bool = True, console=None,
            residual_tol: float = RESIDUAL_TOL, allow_env_module=()) -> InspectResult:
    """Load -> roll out -> prediction errors (learned vs baselines, one predictor interface) ->
    spectrum and per-mode evidence (K and the affine DMDc) -> latent LQR -> verdicts -> report.
    A PPO checkpoint gets "no latent model" for the spectrum and LQR sections while the
    baselines still run. `baselines`: names of koopman_tools.predictors.BASELINES (default
    persistence and DMDc; the EDMDc ones import pykoopman). `control_episodes` defaults to
    `episodes`."""
    from rich.console import Console

    unknown = [b for b in baselines if b not in BASELINES]
    if unknown:
        raise ValueError(f"unknown baseline(s) {unknown}; choose from {', '.join(BASELINES)}")
    console = console or Console(stderr=True)
    timer, files = _Timer(), {}
    f = lambda name: os.path.join(out_dir, name)  # noqa: E731

    with timer("load"):
        model = load(path, device, allow_env_module=allow_env_module)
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
                     "control_episodes": episodes if control_episodes is None else control_episodes, "residual_tol": residual_tol},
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
    names = ((LEARNED,) if model.has_latent_model else ()) + tuple(baselines)
    if "dmdc" not in names:  # the spectrum's reference and the reference controller need it
        names = names + ("dmdc",)
    with timer("prediction"):
        pred, fitted = evaluate_predictions(model, traj, h_max, train_frac, names, seed=seed)
        summary["prediction"] = pred.to_dict()
        summary["baseline_spectra"] = {n: {"spectral_radius": float(np.abs(p.eigenvalues).max()),
                                           "eigenvalues": p.eigenvalues.astype(complex)}
                                       for n, p in fitted.items() if n != LEARNED and hasattr(p, "eigenvalues")}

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

    summary["headline"] = _headline(summary, pred)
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
    baselines = [n for n in pred.step_error if n != LEARNED]
    groups = pred.ranking(baselines)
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


def _fmt(v) -> str:
    """Any value -> HTML-safe text: numbers formatted, everything else escaped (values come from a
    checkpoint or config and may hold anything)."""
    if v is None:
        return "–"
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (float, np.floating)):
        return "NaN" if math.isnan(v) else ("inf" if math.isinf(v) else f"{v:.4g}")
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, dict):
        return ", ".join(f"{_fmt(a)}: {_fmt(b)}" for a, b in v.items())
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt(x) for x in v)
    return html.escape(str(v))


def _img(path: Optional[str], alt: str) -> str:
    if not path or not os.path.exists(path):
        return ""
    with open(path, "rb") as fh:
        data = base64.b64encode(fh.read()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _table(rows: dict, first: str = "", row_class=None, cell=None) -> str:
    """rows: {row name: {column: value}}; every name and value escaped by _fmt."""
    if not rows:
        return ""
    cols = list(dict.fromkeys(c for r in rows.values() for c in r))
    cell = cell or (lambda k, c, v: _fmt(v))
    head = "".join(f"<th>{_fmt(c)}</th>" for c in [first] + cols)
    body = "".join(f"<tr{' class=' + row_class(k) if row_class and row_class(k) else ''}><th>{_fmt(k)}</th>"
                   + "".join(f"<td>{cell(k, c, r.get(c))}</td>" for c in cols) + "</tr>" for k, r in rows.items())
    return f"<table><tr>{head}</tr>{body}</table>"


_ANCHORS = {FIG_SPECTRUM: "spectrum", TAB_MODES: "modes", TAB_DMDC_MODES: "dmdc-modes", FIG_ERRORS: "prediction",
            TAB_PREDICTION: "prediction-table", TAB_CONTROL: "control", FIG_CONTROL: "control-figure"}


def _cite(names) -> str:
    return " <span class=cite>[" + "; ".join(f'<a href="#{_ANCHORS.get(n, "")}">{_fmt(n)}</a>' for n in names) + "]</span>"


def _mode_rows(m: dict, top: int = 10) -> tuple[dict, dict]:
    """Rows of the modes table: the `top` most excited modes, then every unstable mode not
    among them (so no unstable mode is hidden); plus their row classes."""
    n = len(m["magnitude"])
    idx = list(range(min(top, n))) + [i for i in range(top, n) if m["unstable"][i]]
    rows, cls = {}, {}
    for i in idx:
        lam = complex(*m["eigenvalues"][i]) if isinstance(m["eigenvalues"][i], (list, tuple)) else complex(m["eigenvalues"][i])
        why = ("supported" if m["supported"][i] else
               ("not excited" if m["excitation"][i] < m["min_excitation"] else "NOT SUPPORTED: residual too large"))
        if m["unstable"][i]:
            why += "; instability supported" if m["unstable_supported"][i] else "; instability not supported"
        rows[f"mode {i + 1}"] = {"Re λ": lam.real, "Im λ": lam.imag, "|λ|": m["magnitude"][i],
                                 "f (Hz)": m["frequency_hz"][i], "ζ": m["damping_ratio"][i],
                                 "excitation": m["excitation"][i], "residual ρ": m["residual"][i], "evidence": why}
        cls[f"mode {i + 1}"] = "ok" if m["supported"][i] else "unsupported"
    return rows, cls


def _write_html(path: str, s: dict, files: dict) -> None:
    ck, ro, sp, pr, co, h = s["checkpoint"], s["rollout"], s["spectrum"], s["prediction"], s["control"], s["headline"]
    st = s["settings"]
    parts = [f"<h1>kippo inspect: {_fmt(ck['env_id'])} / {_fmt(ck['algo'])}</h1>",
             f"<p class=meta>{_fmt(ck['path'])} · step {_fmt(ck['global_step'])} · created {_fmt(ck['created'])} · "
             f"dt {_fmt(ck['dt'])} s · obs {_fmt(ck['obs_dim'])} · act {_fmt(ck['act_dim'])} · "
             f"latent {_fmt(ck['latent_dim'])}</p>",
             "<h2>Verdicts</h2><ul>"
             + "".join(f"<li>{_fmt(v['text'])}{_cite(v['cites'])}</li>" for v in s.get("verdicts", []))
             + "</ul>",
             "<h2>Headline</h2>", _table({k: {"value": v} for k, v in h.items()}, "figure"),
             "<h2>Trained policy</h2>",
             f"<p>{_fmt(ro['episodes'])} episodes ({'deterministic' if st['deterministic'] else 'sampled'}, "
             f"seeds {_fmt(st['seed'])}…): return {_fmt(ro['return_mean'])} ± {_fmt(ro['return_std'])}, "
             f"{_fmt(ro['transitions'])} transitions, clipped actions {_fmt(100 * ro['clipped_action_fraction'])}%.</p>",
             "<h2 id=spectrum>Spectrum of K and evidence for each mode</h2>"]
    dm = s["dmdc_modes"]
    if "no_latent_model" in sp:
        parts.append(f"<p class=warn>No latent model: {_fmt(sp['no_latent_model'])}</p>")
    else:
        m = s["modes"]
        parts.append(f"<p>Spectral radius {_fmt(sp['spectral_radius'])}; {_fmt(sp['n_outside_unit_circle'])} of "
                     f"{_fmt(len(sp['magnitude']))} eigenvalues outside the unit circle. Each mode's eigenfunction "
                     "ψᵢ(x) = wᵢᴴ φx(x) (wᵢ a left eigenvector of K) is evaluated on the "
                     f"{_fmt(m['n_transitions'])} transitions of episodes {_fmt(s['mode_evidence_episodes'])} "
                     + ("(the held-out test episodes): " if list(s["mode_evidence_episodes"]) == list(pr["test_episodes"])
                        else "(every episode: the test episodes were too short): ")
                     + 
                     "<b>excitation</b> is the share of the latent motion the mode carries, <b>residual ρ</b> = "
                     "‖ψᵢ(x<sub>t+1</sub>) − λᵢ ψᵢ(x<sub>t</sub>) − wᵢᴴ B φu(u<sub>t</sub>)‖ / ‖ψᵢ(x<sub>t</sub>)‖ "
                     "(ResDMD's residual, Colbrook &amp; Townsend 2023). A mode is supported when its excitation is ≥ "
                     f"{_fmt(m['min_excitation'])} and ρ ≤ {_fmt(m['residual_tol'])}; an unstable mode's instability is "
                     "supported only when |λ| − ρ &gt; 1. In the plot, supported modes are filled, unsupported ones "
                     "hollow; the affine DMDc's eigenvalues are squares.</p>")
        parts.append(_img(files.get("spectrum_png"), "spectrum"))
        rows, cls = _mode_rows(m)
        parts.append("<h3 id=modes>Modes of K, ranked by excitation</h3>")
        parts.append(_table(rows, "mode", row_class=lambda k: cls.get(k)))
        parts.append(_img(files.get("pca_png"), "latent PCA"))
    parts.append("<h3 id=dmdc-modes>Affine DMDc modes" + (" vs K" if "modes" in s else "") + "</h3>")
    parts.append("<p>DMDc fitted on the training episodes as x′ = A x + B u + c (normalised observations); the "
                 "same evidence on the same held-out transitions, with forcing B u + c."
                 + (" For each DMDc mode, the nearest eigenvalue of K and whether the two agree within their "
                    "residuals (|λ − μ| ≤ ρ_K + ρ_DMDc + 0.001)." if "modes" in s else "") + "</p>")
    drows = {}
    mm = s.get("mode_match")
    for j in range(len(dm["magnitude"])):
        mu = complex(*dm["eigenvalues"][j]) if isinstance(dm["eigenvalues"][j], (list, tuple)) else complex(dm["eigenvalues"][j])
        row = {"Re μ": mu.real, "Im μ": mu.imag, "|μ|": dm["magnitude"][j], "excitation": dm["excitation"][j],
               "residual ρ": dm["residual"][j], "supported": bool(dm["supported"][j])}
        if mm:
            i = int(mm["nearest"][j])
            row.update({"nearest K mode": f"mode {i + 1}", "|λ − μ|": mm["distance"][j], "tolerance": mm["tolerance"][j],
                        "match": bool(mm["match"][j]), "K mode supported": bool(s["modes"]["supported"][i])})
        drows[f"DMDc mode {j + 1}"] = row
    parts.append(_table(drows, "mode", row_class=lambda k: None if drows[k]["supported"] else "unsupported"))
    floor = pr["float32_floor"]
    parts += ["<h2 id=prediction>Multi-step prediction</h2>",
              f"<p>Baselines fitted on episodes {_fmt(pr['train_episodes'])} (EDMDc's ridge chosen on a validation "
              f"split of them), everything scored on the windows of episodes {_fmt(pr['test_episodes'])} (normalised "
              "observations, applied actions; windows never cross an episode end). e(k) = mean |x̂_k − x_k|; CTE(H) "
              "from kippo.algo.metrics (thesis Eq. 4.2). The float32 floor row is the error of a prediction one float32 "
              f"spacing off at every true value: numbers within {FLOOR_TIE:g}× of it are round-off and are marked "
              "'at floor'; rankings clip at it and tie the models there.</p>",
              "".join(f"<p class=warn>{_fmt(n)}</p>" for n in pr["notes"]),
              _img(files.get("errors_png"), "prediction errors")]
    H = len(pr["horizons"])

    def pcell(k, c, v):
        txt = _fmt(v)
        if k == "float32 floor" or not isinstance(v, float) or not c.startswith(("e(", "CTE(")):
            return txt
        hh = int(c[c.index("(") + 1:-1])
        f_ = floor[hh - 1] if c.startswith("e(") else s["prediction"]["float32_floor_cte"][hh - 1]
        return txt + " (at floor)" if f_ is not None and math.isfinite(v) and v <= FLOOR_TIE * f_ else txt
    table = {k: v for k, v in pr["table"].items() if not k.endswith("(latent space)")}
    parts.append("<div id=prediction-table></div>" + _table(table, "model", cell=pcell))
    lat = {k: v for k, v in pr["table"].items() if k.endswith("(latent space)")}
    if lat:
        parts.append("<p>The learned model in its own latent space (against φx(x_k)):</p>" + _table(lat, "model"))
    fits = {n: {"lifted dim": d.get("lifted_dim"), "rank": d.get("rank"), "of": d.get("n_regressors"),
                "condition number": d.get("condition_number"), "relative ridge": d.get("relative_ridge"),
                "samples": d.get("n_samples")} for n, d in pr["fits"].items() if "rank" in d}
    if fits:
        parts.append("<p>Each affine fit's regressor matrix [z, u] (centred): numerical rank, condition number and "
                     "the ridge penalty (relative to its mean squared singular value; chosen on validation episodes "
                     "for EDMDc, none for DMDc).</p>" + _table(fits, "fit"))
    parts.append(f"<p class=meta>{_fmt(H)} horizons; test windows valid at k = 1: {_fmt(pr['n_windows'][0])}.</p>")
    parts.append("<h2 id=control>Latent LQR</h2>")
    rows = {}
    if "no_latent_model" in co:
        parts.append(f"<p class=warn>No latent model: {_fmt(co['no_latent_model'])}</p>")
    elif "not_stabilisable" in co:
        parts.append(f"<p class=warn>Not stabilisable: {_fmt(co['not_stabilisable'])}</p>")
    else:
        lq = co["lqr"]
        what = ("LQR on (K, B·∂φu/∂u at u = 0) over the action" if co["design"] == "action" else
                "LQR on (K, B) over φu(u), action by least squares through ∂φu/∂u")
        parts.append(f"<p>{what}, regulating y to φx(x*) with x* the zero raw state; Q diagonal "
                     f"{_fmt(float(np.mean(lq['Q_diag'])))}, R diagonal {_fmt(float(np.mean(lq['R_diag'])))} (means); "
                     f"controllability rank {_fmt(lq['controllability_rank'])} of {_fmt(lq['n'])}, stabilisable "
                     f"{_fmt(lq['stabilisable'])}; closed-loop spectral radius {_fmt(lq['closed_loop_spectral_radius'])} "
                     f"(open loop {_fmt(lq['open_loop_spectral_radius'])}).</p>")
        rows["latent LQR"] = co
    kb = co.get("lqr_K_B", {})
    if "closed_loop_spectral_radius" in kb:
        parts.append(f"<p>dlqr on (K, B) itself: controllability rank {_fmt(kb['controllability_rank'])} of "
                     f"{_fmt(kb['n'])}, closed-loop spectral radius {_fmt(kb['closed_loop_spectral_radius'])}, "
                     f"|G| {_fmt(kb['gain_norm'])}.</p>")
    elif "not_stabilisable" in kb:
        parts.append(f"<p class=warn>dlqr on (K, B): {_fmt(kb['not_stabilisable'])}</p>")
    cb = s.get("control_baseline")
    if cb:
        parts.append(f"<p>Reference: the same regulation with an LQR on the {_fmt(cb['baseline'])} fit "
                     "(the affine linear model of the normalised observation, fitted on the training episodes)"
                     + (f" — not stabilisable: {_fmt(cb['not_stabilisable'])}" if "not_stabilisable" in cb else "")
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
        parts.append(_table(table, f"{_fmt(any_rep['episodes'])} episodes, seeds {_fmt(any_rep['seed'])}…"))
        parts.append("<div id=control-figure></div>" + _img(files.get("control_png"), "control"))
    parts += ["<h2>Timings</h2>", _table({k: {"seconds": v} for k, v in s["timings_s"].items()}, "stage"),
              "<p class=meta>Every number is in summary.json; the rollout is in trajectories.npz.</p>"]
    css = ("body{font-family:system-ui,sans-serif;max-width:1150px;margin:2em auto;color:#222}"
           "table{border-collapse:collapse;margin:1em 0;font-size:0.9em}td,th{border:1px solid #ccc;padding:3px 8px;"
           "text-align:right}th{background:#f3f3f3}.warn{color:#a40}.meta{color:#666;font-size:0.9em}img{max-width:100%}"
           "tr.unsupported td{color:#999;font-style:italic}.cite{color:#666;font-size:0.85em}")
    with open(path, "w") as fh:
        fh.write(f"<!doctype html><html><head><meta charset='utf-8'><title>kippo inspect</title><style>{css}</style>"
                 f"</head><body>{''.join(parts)}</body></html>")


def _print_headline(console, s: dict) -> None:
    from rich.table import Table

    t = Table(title="kippo inspect: headline")
    t.add_column("figure")
    t.add_column("value")
    for k, v in s["headline"].items():
        t.add_row(_esc_console(k), _esc_console(html.unescape(_fmt(v))))
    for k, v in s["timings_s"].items():
        t.add_row(f"time: {k}", f"{v:.2f} s")
    console.print(t)
    for v in s.get("verdicts", []):
        console.print("• " + _esc_console(v["text"]) + " [dim]\\[" + _esc_console("; ".join(v["cites"])) + "][/dim]")
