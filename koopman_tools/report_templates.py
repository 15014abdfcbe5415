"""report.html from an `inspect` summary: the page, one function per section, and the helpers
they share. Everything that comes from a checkpoint, its config or the analysis (names, paths,
free text, numbers) goes through fmt, which formats numbers and escapes all else, so no input
can inject HTML; the markup itself is fixed text here.

    write_html(path, summary, files)   # files: kind -> path of the PNGs to inline
"""

from __future__ import annotations

import base64
import html
import math
import os
from typing import Optional

import numpy as np

from koopman_tools.prediction import FLOOR_TIE
from koopman_tools.verdicts import (FIG_CONTROL, FIG_ERRORS, FIG_SPECTRUM, TAB_CONTROL, TAB_DMDC_MODES, TAB_MODES,
                                    TAB_PREDICTION)

CSS = ("body{font-family:system-ui,sans-serif;max-width:1150px;margin:2em auto;color:#222}"
       "table{border-collapse:collapse;margin:1em 0;font-size:0.9em}td,th{border:1px solid #ccc;padding:3px 8px;"
       "text-align:right}th{background:#f3f3f3}.warn{color:#a40}.meta{color:#666;font-size:0.9em}img{max-width:100%}"
       "tr.unsupported td{color:#999;font-style:italic}.cite{color:#666;font-size:0.85em}")
PAGE = ("<!doctype html><html><head><meta charset='utf-8'><title>kippo inspect</title><style>{css}</style>"
        "</head><body>{body}</body></html>")

ANCHORS = {FIG_SPECTRUM: "spectrum", TAB_MODES: "modes", TAB_DMDC_MODES: "dmdc-modes", FIG_ERRORS: "prediction",
           TAB_PREDICTION: "prediction-table", TAB_CONTROL: "control", FIG_CONTROL: "control-figure"}


def fmt(v) -> str:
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
        return ", ".join(f"{fmt(a)}: {fmt(b)}" for a, b in v.items())
    if isinstance(v, (list, tuple)):
        return ", ".join(fmt(x) for x in v)
    return html.escape(str(v))


def _img(path: Optional[str], alt: str) -> str:
    if not path or not os.path.exists(path):
        return ""
    with open(path, "rb") as fh:
        data = base64.b64encode(fh.read()).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _table(rows: dict, first: str = "", row_class=None, cell=None) -> str:
    """rows: {row name: {column: value}}; every name and value escaped by fmt."""
    if not rows:
        return ""
    cols = list(dict.fromkeys(c for r in rows.values() for c in r))
    cell = cell or (lambda k, c, v: fmt(v))
    head = "".join(f"<th>{fmt(c)}</th>" for c in [first] + cols)
    body = "".join(f"<tr{' class=' + row_class(k) if row_class and row_class(k) else ''}><th>{fmt(k)}</th>"
                   + "".join(f"<td>{cell(k, c, r.get(c))}</td>" for c in cols) + "</tr>" for k, r in rows.items())
    return f"<table><tr>{head}</tr>{body}</table>"


def _cite(names) -> str:
    return " <span class=cite>[" + "; ".join(f'<a href="#{ANCHORS.get(n, "")}">{fmt(n)}</a>' for n in names) + "]</span>"


def _complex(v) -> complex:
    """An eigenvalue as the summary holds it: complex, or [re, im] once through JSON."""
    return complex(*v) if isinstance(v, (list, tuple)) else complex(v)


def _mode_rows(m: dict, top: int = 10) -> tuple[dict, dict]:
    """Rows of the modes table: the `top` most excited modes, then every unstable mode not
    among them (so no unstable mode is hidden); plus their row classes."""
    n = len(m["magnitude"])
    idx = list(range(min(top, n))) + [i for i in range(top, n) if m["unstable"][i]]
    rows, cls = {}, {}
    for i in idx:
        lam = _complex(m["eigenvalues"][i])
        why = ("supported" if m["supported"][i] else
               ("not excited" if m["excitation"][i] < m["min_excitation"] else "NOT SUPPORTED: residual too large"))
        if m["unstable"][i]:
            why += "; instability supported" if m["unstable_supported"][i] else "; instability not supported"
        rows[f"mode {i + 1}"] = {"Re λ": lam.real, "Im λ": lam.imag, "|λ|": m["magnitude"][i],
                                 "f (Hz)": m["frequency_hz"][i], "ζ": m["damping_ratio"][i],
                                 "excitation": m["excitation"][i], "residual ρ": m["residual"][i], "evidence": why}
        cls[f"mode {i + 1}"] = "ok" if m["supported"][i] else "unsupported"
    return rows, cls


# ---- the sections, in page order ------------------------------------------------------------------

def _overview(s: dict) -> list[str]:
    """Title, checkpoint line, verdicts, headline and the trained policy's rollout."""
    ck, ro, h, st = s["checkpoint"], s["rollout"], s["headline"], s["settings"]
    return [f"<h1>kippo inspect: {fmt(ck['env_id'])} / {fmt(ck['algo'])}</h1>",
            f"<p class=meta>{fmt(ck['path'])} · step {fmt(ck['global_step'])} · created {fmt(ck['created'])} · "
            f"dt {fmt(ck['dt'])} s · obs {fmt(ck['obs_dim'])} · act {fmt(ck['act_dim'])} · "
            f"latent {fmt(ck['latent_dim'])}</p>",
            "<h2>Verdicts</h2><ul>"
            + "".join(f"<li>{fmt(v['text'])}{_cite(v['cites'])}</li>" for v in s.get("verdicts", []))
            + "</ul>",
            "<h2>Headline</h2>", _table({k: {"value": v} for k, v in h.items()}, "figure"),
            "<h2>Trained policy</h2>",
            f"<p>{fmt(ro['episodes'])} episodes ({'deterministic' if st['deterministic'] else 'sampled'}, "
            f"seeds {fmt(st['seed'])}…): return {fmt(ro['return_mean'])} ± {fmt(ro['return_std'])}, "
            f"{fmt(ro['transitions'])} transitions, clipped actions {fmt(100 * ro['clipped_action_fraction'])}%.</p>"]


def _spectrum(s: dict, files: dict) -> list[str]:
    """K's spectrum, the evidence for each of its modes and the latent PCA."""
    sp, pr = s["spectrum"], s["prediction"]
    parts = ["<h2 id=spectrum>Spectrum of K and evidence for each mode</h2>"]
    if "no_latent_model" in sp:
        return parts + [f"<p class=warn>No latent model: {fmt(sp['no_latent_model'])}</p>"]
    m = s["modes"]
    parts.append(f"<p>Spectral radius {fmt(sp['spectral_radius'])}; {fmt(sp['n_outside_unit_circle'])} of "
                 f"{fmt(len(sp['magnitude']))} eigenvalues outside the unit circle. Each mode's eigenfunction "
                 "ψᵢ(x) = wᵢᴴ φx(x) (wᵢ a left eigenvector of K) is evaluated on the "
                 f"{fmt(m['n_transitions'])} transitions of episodes {fmt(s['mode_evidence_episodes'])} "
                 + ("(the held-out test episodes): " if list(s["mode_evidence_episodes"]) == list(pr["test_episodes"])
                    else "(every episode: the test episodes were too short): ")
                 + "<b>excitation</b> is the share of the latent motion the mode carries, <b>residual ρ</b> = "
                 "‖ψᵢ(x<sub>t+1</sub>) − λᵢ ψᵢ(x<sub>t</sub>) − wᵢᴴ B φu(u<sub>t</sub>)‖ / ‖ψᵢ(x<sub>t</sub>)‖ "
                 "(ResDMD's residual, Colbrook &amp; Townsend 2023). A mode is supported when its excitation is ≥ "
                 f"{fmt(m['min_excitation'])} and ρ ≤ {fmt(m['residual_tol'])}; an unstable mode's instability is "
                 "supported only when |λ| − ρ &gt; 1. In the plot, supported modes are filled, unsupported ones "
                 "hollow; the affine DMDc's eigenvalues are squares.</p>")
    parts.append(_img(files.get("spectrum_png"), "spectrum"))
    rows, cls = _mode_rows(m)
    parts.append("<h3 id=modes>Modes of K, ranked by excitation</h3>")
    parts.append(_table(rows, "mode", row_class=lambda k: cls.get(k)))
    parts.append(_img(files.get("pca_png"), "latent PCA"))
    return parts


def _dmdc_modes(s: dict) -> list[str]:
    """The affine DMDc's modes, each matched to the nearest mode of K when there is a K."""
    dm, mm = s["dmdc_modes"], s.get("mode_match")
    parts = ["<h3 id=dmdc-modes>Affine DMDc modes" + (" vs K" if "modes" in s else "") + "</h3>",
             "<p>DMDc fitted on the training episodes as x′ = A x + B u + c (normalised observations); the "
             "same evidence on the same held-out transitions, with forcing B u + c."
             + (" For each DMDc mode, the nearest eigenvalue of K and whether the two agree within their "
                "residuals (|λ − μ| ≤ ρ_K + ρ_DMDc + 0.001)." if "modes" in s else "") + "</p>"]
    drows = {}
    for j in range(len(dm["magnitude"])):
        mu = _complex(dm["eigenvalues"][j])
        row = {"Re μ": mu.real, "Im μ": mu.imag, "|μ|": dm["magnitude"][j], "excitation": dm["excitation"][j],
               "residual ρ": dm["residual"][j], "supported": bool(dm["supported"][j])}
        if mm:
            i = int(mm["nearest"][j])
            row.update({"nearest K mode": f"mode {i + 1}", "|λ − μ|": mm["distance"][j], "tolerance": mm["tolerance"][j],
                        "match": bool(mm["match"][j]), "K mode supported": bool(s["modes"]["supported"][i])})
        drows[f"DMDc mode {j + 1}"] = row
    parts.append(_table(drows, "mode", row_class=lambda k: None if drows[k]["supported"] else "unsupported"))
    return parts


def _prediction(s: dict, files: dict) -> list[str]:
    """Multi-step prediction: the errors figure, the table (with the float32 floor marked), the
    learned model in its latent space and the affine fits' conditioning."""
    pr = s["prediction"]
    floor = pr["float32_floor"]
    parts = ["<h2 id=prediction>Multi-step prediction</h2>",
             f"<p>Baselines fitted on episodes {fmt(pr['train_episodes'])} (EDMDc's ridge chosen on a validation "
             f"split of them), everything scored on the windows of episodes {fmt(pr['test_episodes'])} (normalised "
             "observations, applied actions; windows never cross an episode end). e(k) = mean |x̂_k − x_k|; CTE(H) "
             "from kippo.algo.metrics (thesis Eq. 4.2). The float32 floor row is the error of a prediction one float32 "
             f"spacing off at every true value: numbers within {FLOOR_TIE:g}× of it are round-off and are marked "
             "'at floor'; rankings clip at it and tie the models there.</p>",
             "".join(f"<p class=warn>{fmt(n)}</p>" for n in pr["notes"]),
             _img(files.get("errors_png"), "prediction errors")]
    H = len(pr["horizons"])

    def pcell(k, c, v):
        txt = fmt(v)
        if k == "float32 floor" or not isinstance(v, float) or not c.startswith(("e(", "CTE(")):
            return txt
        hh = int(c[c.index("(") + 1:-1])
        f_ = floor[hh - 1] if c.startswith("e(") else pr["float32_floor_cte"][hh - 1]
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
    parts.append(f"<p class=meta>{fmt(H)} horizons; test windows valid at k = 1: {fmt(pr['n_windows'][0])}.</p>")
    return parts


def _control(s: dict, files: dict) -> list[str]:
    """The latent LQR, dlqr on (K, B), the reference LQR on the DMDc fit and their closed loops."""
    co = s["control"]
    parts = ["<h2 id=control>Latent LQR</h2>"]
    rows = {}
    if "no_latent_model" in co:
        parts.append(f"<p class=warn>No latent model: {fmt(co['no_latent_model'])}</p>")
    elif "not_stabilisable" in co:
        parts.append(f"<p class=warn>Not stabilisable: {fmt(co['not_stabilisable'])}</p>")
    else:
        lq = co["lqr"]
        what = ("LQR on (K, B·∂φu/∂u at u = 0) over the action" if co["design"] == "action" else
                "LQR on (K, B) over φu(u), action by least squares through ∂φu/∂u")
        parts.append(f"<p>{what}, regulating y to φx(x*) with x* the zero raw state; Q diagonal "
                     f"{fmt(float(np.mean(lq['Q_diag'])))}, R diagonal {fmt(float(np.mean(lq['R_diag'])))} (means); "
                     f"controllability rank {fmt(lq['controllability_rank'])} of {fmt(lq['n'])}, stabilisable "
                     f"{fmt(lq['stabilisable'])}; closed-loop spectral radius {fmt(lq['closed_loop_spectral_radius'])} "
                     f"(open loop {fmt(lq['open_loop_spectral_radius'])}).</p>")
        rows["latent LQR"] = co
    kb = co.get("lqr_K_B", {})
    if "closed_loop_spectral_radius" in kb:
        parts.append(f"<p>dlqr on (K, B) itself: controllability rank {fmt(kb['controllability_rank'])} of "
                     f"{fmt(kb['n'])}, closed-loop spectral radius {fmt(kb['closed_loop_spectral_radius'])}, "
                     f"|G| {fmt(kb['gain_norm'])}.</p>")
    elif "not_stabilisable" in kb:
        parts.append(f"<p class=warn>dlqr on (K, B): {fmt(kb['not_stabilisable'])}</p>")
    cb = s.get("control_baseline")
    if cb:
        parts.append(f"<p>Reference: the same regulation with an LQR on the {fmt(cb['baseline'])} fit "
                     "(the affine linear model of the normalised observation, fitted on the training episodes)"
                     + (f" — not stabilisable: {fmt(cb['not_stabilisable'])}" if "not_stabilisable" in cb else "")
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
        parts.append(_table(table, f"{fmt(any_rep['episodes'])} episodes, seeds {fmt(any_rep['seed'])}…"))
        parts.append("<div id=control-figure></div>" + _img(files.get("control_png"), "control"))
    return parts


def _closed_loop(s: dict, files: dict) -> list[str]:
    """The policy's own closed loop in the latent space: its Jacobian's spectral radius per step
    beside the DMD of the policy's latent trajectory."""
    cl = s.get("closed_loop")
    if not cl:
        return []
    parts = ["<h2 id=closed-loop>The policy's closed loop in the latent space</h2>",
             f"<p>{fmt(cl['verdict'])}</p>",
             _table({"Jacobian of y' = K y + B φu(π(y)), per step": {
                 "median radius": cl["radius_median"], "5 %": cl["radius_p5"], "95 %": cl["radius_p95"],
                 "contracting steps": cl["contracting_fraction"]},
                 "the same at the steps whose action is not clipped": {
                     "median radius": cl["radius_median_unclipped"],
                     "contracting steps": cl["contracting_fraction_unclipped"]},
                 "radius of the mean Jacobian": {"median radius": cl["mean_jacobian_spectral_radius"]},
                 "DMD of the policy's latent trajectory": {"median radius": cl["dmd_spectral_radius"]},
                 "K alone (open loop)": {"median radius": cl["open_loop_spectral_radius"]}},
                 f"{fmt(cl['steps'])} steps"),
             "<div id=closed-loop-figure></div>" + _img(files.get("closed_loop_png"), "closed loop")]
    return parts


def _mpc(s: dict) -> list[str]:
    """Koopman MPC (and the task LQR) on each linear model, beside the policy, on the same episodes."""
    mp = s.get("mpc")
    if not mp:
        return []
    parts = ["<h2 id=mpc>Koopman MPC</h2>"]
    if "error" in mp:
        return parts + [f"<p class=warn>{fmt(mp['error'])}</p>"]
    c = mp["cost"]
    ro = "; ".join(f"{k} {fmt(v['rmse'])}" for k, v in mp.get("readouts", {}).items())
    parts.append(f"<p>Target: {fmt(c['note'])} (x* = {fmt(list(c['x_target']))}, weights q = {fmt(list(c['q']))} on "
                 f"the normalised observation, r = {fmt(c['r'])} on the action); OSQP, warm-started; the learned "
                 f"model read out with {fmt(mp['readout'])}" + (f" (held-out RMSE: {ro})" if ro else "") + ".</p>")
    rows = {}
    for r in mp["controllers"]:
        if "error" in r:
            rows[r["label"]] = {"return mean": r["error"]}
            continue
        rows[r["label"]] = {"return mean": r["return_mean"], "95 % interval": _interval(r["return_ci"]),
                            "length mean": r["length_mean"],
                            "box active": r.get("constraint_active_fraction", "–"),
                            "solve ms (median)": r.get("solve_ms_median", "–"),
                            "solve ms (p95)": r.get("solve_ms_p95", "–"), "failed solves": r.get("failed_solves", "–"),
                            **{f"CTE(10) of {k} on these episodes": v
                               for k, v in r.get("model_cte_on_its_episodes", {}).items()}}
    parts.append(_table(rows, f"{fmt(mp['episodes'])} episodes, seeds {fmt(mp['seed'])}…"))
    rp = mp.get("replay")
    if rp:
        parts.append(f"<p>Watch them: <code>kippo view CHECKPOINT --trajectories {fmt(rp['file'])}</code> replays the "
                     f"first episodes of {fmt(', '.join(rp['drivers']))}, each named in the episode list.</p>")
    return parts


def _interval(ci) -> Optional[str]:
    return None if ci is None else f"[{fmt(ci[0])}, {fmt(ci[1])}]"


def _robustness(s: dict, files: dict) -> list[str]:
    """The noise audit: what was perturbed and how, return and CTE per agent, kind and sigma, and
    the comparison of the two agents when there are two."""
    rb = s.get("robustness")
    if not rb:
        return []
    H, n = rb["h_max"], rb["episodes"]
    parts = ["<h2 id=robustness>Robustness to observation and action noise</h2>",
             f"<p>The deterministic policy (its mean action), {fmt(n)} episodes per noise size σ, episode i reset "
             f"with seed {fmt(rb['seed'])} + i. <b>Observation noise</b>: the networks see x<sub>n</sub> + σ z, "
             "z ~ N(0, I), with x<sub>n</sub> the observation after the frozen normalisation and its [−10, 10] "
             "clip (normalised units: σ = 0.1 is a tenth of the training-time std), clipped to [−10, 10] again; "
             "the env is untouched. <b>Action noise</b>: the env receives u + σ h z before its action clip, u the "
             "policy's unclipped mean and h the action box's half-width per dimension (σ is a fraction of the "
             "action range). Each episode has its own noise stream seeded with (seed, kind, episode), the same "
             "draws at every σ and for every agent here (common random numbers). σ = 0 is kippo eval's "
             f"computation. <b>CTE({fmt(H)})</b> (thesis Eq. 4.2) of the latent model on the windows of the "
             "noise-free rollout, every episode, when φx encodes a noisy window start (noise of the same σ, "
             "re-clipped) and the targets stay the clean x<sub>t+1..t+H</sub>: what noise on the encoder's "
             "input does to the prediction (none for PPO). Intervals: 95 % bootstrap percentile intervals over "
             "episodes. <b>Retained</b>: the mean over episodes of 1 + (R<sub>i</sub>(σ) − R<sub>i</sub>(0)) / "
             "|mean R(0)|, each episode paired with its own noise-free run (the noise-free mean held fixed).</p>",
             _img(files.get("robustness_png"), "robustness")]
    rows = {}
    for a in rb["agents"]:
        for kind in ("obs", "action"):
            for r in a[kind]:
                rows[f"{a['label']} · {kind} · σ {fmt(r['sigma'])}"] = {
                    "return mean": r["mean"], "95 % CI": _interval(r["ci"]), "std": r["std"],
                    "mean length": float(np.mean(r["lengths"])), "retained": r["retained"],
                    "retained 95 % CI": _interval(r["retained_ci"]), f"CTE({H})": r["cte"]}
    parts.append("<div id=robustness-table></div>" + _table(rows, "agent · noise · σ"))
    c = rb.get("comparison")
    if c:
        crow = {}
        for kind in ("obs", "action"):
            for r in c[kind]:
                if r["sigma"] > 0:
                    crow[f"{kind} · σ {fmt(r['sigma'])}"] = {
                        f"retained {c['a']}": r["retained_a"], f"retained {c['b']}": r["retained_b"],
                        "difference": r["difference"], "95 % CI": _interval(r["ci"]),
                        "verdict": r["verdict"] or "no difference shown"}
        parts.append(f"<p>{fmt(c['a'])} against {fmt(c['b'])}: the difference of the retained fractions, episode "
                     "by episode (same reset seed, same noise draws); the verdict names the agent that degrades "
                     "more gracefully where the interval excludes 0.</p>" + _table(crow, "noise · σ"))
    d = rb.get("rollout_minus_sigma0_abs_mean")
    if d is not None:
        parts.append("<p class=meta>The rollout at the top batches its episodes into one network call, which rounds "
                     "float32 differently from this audit's (eval's) per-episode arithmetic; the dynamics amplify "
                     f"that ~1e-7 difference of the actions: the two noise-free returns differ by {fmt(d)} per "
                     "episode on average, a floor for reading small-σ effects.</p>")
    return parts


def _timings(s: dict) -> list[str]:
    return ["<h2>Timings</h2>", _table({k: {"seconds": v} for k, v in s["timings_s"].items()}, "stage"),
            "<p class=meta>Every number is in summary.json; the rollout is in trajectories.npz.</p>"]


def render_html(s: dict, files: dict) -> str:
    """The whole page for summary `s` (koopman_tools.report.inspect's), PNGs of `files` inlined."""
    parts = (_overview(s) + _spectrum(s, files) + _dmdc_modes(s) + _prediction(s, files) + _control(s, files)
             + _mpc(s) + _closed_loop(s, files) + _robustness(s, files) + _timings(s))
    return PAGE.format(css=CSS, body="".join(parts))


def write_html(path: str, s: dict, files: dict) -> None:
    with open(path, "w") as fh:
        fh.write(render_html(s, files))
