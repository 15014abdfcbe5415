"""The report's interpretive sentences, each computed from numbers and naming the figure or table
that backs it, so no conclusion of `kippo inspect` is stated without its evidence.

The instability reading in particular: K's instability is called the system's only when an
unstable mode of K is supported by held-out data (koopman_tools.modes: excited, small residual,
and |lambda| - rho > 1) *and* the affine DMDc fitted on the same episodes has an unstable
eigenvalue that matches it (|lambda - mu| <= rho_K + rho_DMDc + tol); every other unstable mode
is the model's, and the sentence says how many.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from koopman_tools.prediction import FLOOR_TIE

FIG_SPECTRUM = "spectrum.png"
TAB_MODES = "table: modes of K"
TAB_DMDC_MODES = "table: affine DMDc modes vs K"
FIG_ERRORS = "prediction_errors.png"
TAB_PREDICTION = "table: prediction errors"
TAB_CONTROL = "table: closed loop"
FIG_CONTROL = "control.png"
CITE_OUTCOME = "kippo's results: docs/results/README.md, \"Does the audit go with the outcome?\""


@dataclass
class Verdict:
    topic: str  # stability, prediction, control
    text: str
    cites: list  # figure / table names
    numbers: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"topic": self.topic, "text": self.text, "cites": self.cites, "numbers": self.numbers}


def _lam(z: complex) -> str:
    z = complex(z)
    return f"{z.real:.4f}" if abs(z.imag) < 5e-5 else f"{z.real:.4f}{z.imag:+.4f}j"


def system_unstable_modes(modes, dmdc_modes, match_tol: float = 1e-3) -> list[tuple[int, int]]:
    """(K mode index, DMDc mode index) pairs: K's mode has supported instability and the DMDc
    mode is unstable and within the two residuals (+ match_tol) of it."""
    pairs = []
    if dmdc_modes is None:
        return pairs
    for i in np.flatnonzero(modes.unstable_supported):
        d = np.abs(dmdc_modes.eigenvalues - modes.eigenvalues[i])
        ok = dmdc_modes.unstable & (d <= modes.residual[i] + dmdc_modes.residual + match_tol)
        if ok.any():
            j = int(np.flatnonzero(ok)[np.argmin(d[ok])])
            pairs.append((int(i), j))
    return pairs


def missed_unstable_modes(modes, dmdc_modes, match_tol: float = 1e-3) -> list[int]:
    """DMDc mode indices whose instability is supported by the data but that no unstable mode of
    K matches (within the two residuals + match_tol)."""
    if dmdc_modes is None:
        return []
    out = []
    for j in np.flatnonzero(dmdc_modes.unstable_supported):
        d = np.abs(modes.eigenvalues - dmdc_modes.eigenvalues[j])
        if not (modes.unstable & (d <= modes.residual + dmdc_modes.residual[j] + match_tol)).any():
            out.append(int(j))
    return out


def stability_verdicts(spec, modes, dmdc_modes=None, dmdc_radius: Optional[float] = None) -> list[Verdict]:
    """What the spectrum of K says, with its evidence (see the module docstring)."""
    out = []
    L = len(modes)
    tol = modes.residual_tol
    out.append(Verdict("stability",
                       f"{modes.n_supported} of K's {L} modes are supported by the held-out transitions "
                       f"(excitation ≥ {modes.min_excitation:g} and residual ρ ≤ {tol:g})"
                       + ("; the rest are marked 'not supported' and drawn hollow." if modes.n_supported < L else "."),
                       [TAB_MODES, FIG_SPECTRUM],
                       {"n_supported": modes.n_supported, "n_modes": L, "residual_tol": tol}))
    missed = missed_unstable_modes(modes, dmdc_modes)
    if missed:
        out.append(Verdict("stability",
                           f"The affine DMDc has {len(missed)} unstable mode{'s' if len(missed) > 1 else ''} whose "
                           "instability the held-out data support (|μ| − ρ > 1) and that no unstable mode of K "
                           "matches: μ = " + ", ".join(_lam(dmdc_modes.eigenvalues[j]) for j in missed)
                           + ". K does not model that growth.", [TAB_DMDC_MODES, FIG_SPECTRUM],
                           {"missed": missed}))
    if spec.n_outside_unit_circle == 0:
        out.append(Verdict("stability", f"K is stable: all {L} eigenvalues lie inside the unit circle "
                           f"(spectral radius {spec.spectral_radius:.4f}).", [FIG_SPECTRUM, TAB_MODES],
                           {"spectral_radius": spec.spectral_radius}))
        return out
    n_unst = int(modes.n_unstable)
    pairs = system_unstable_modes(modes, dmdc_modes)
    dm = "" if dmdc_radius is None else f" (affine DMDc's spectral radius {dmdc_radius:.4f})"
    if pairs:
        desc = "; ".join(f"λ = {_lam(modes.eigenvalues[i])} (mode {i + 1}, residual {modes.residual[i]:.3g}, "
                         f"excitation {100 * modes.excitation[i]:.1f}%) matches DMDc's μ = {_lam(dmdc_modes.eigenvalues[j])} "
                         f"(|λ − μ| = {abs(modes.eigenvalues[i] - dmdc_modes.eigenvalues[j]):.3g})" for i, j in pairs)
        out.append(Verdict("stability",
                           f"{len(pairs)} of K's {n_unst} unstable modes {'is' if len(pairs) == 1 else 'are'} the "
                           f"system's instability under this policy's data: supported by the held-out data "
                           f"(|λ| − ρ > 1) and matched by an unstable eigenvalue of the affine DMDc: {desc}.",
                           [TAB_MODES, TAB_DMDC_MODES, FIG_SPECTRUM],
                           {"n_unstable": n_unst, "n_system": len(pairs), "pairs": pairs}))
    rest = n_unst - len(pairs)
    if rest:
        unsupported = int((modes.unstable & ~modes.supported).sum())
        weak = int((modes.unstable & modes.supported & ~modes.unstable_supported).sum())
        unmatched = rest - unsupported - weak
        why = [f"{unsupported} not supported by the data (unexcited or residual > {tol:g})" if unsupported else "",
               f"{weak} supported but within {'its' if weak == 1 else 'their'} residual of the unit circle "
               "(|λ| − ρ ≤ 1)" if weak else "",
               f"{unmatched} with no matching unstable eigenvalue of the affine DMDc{dm}" if unmatched else ""]
        out.append(Verdict("stability",
                           f"{'The other ' if pairs else ''}{rest} of K's {n_unst} unstable modes "
                           f"{'is' if rest == 1 else 'are'} the model's instability, not the system's: "
                           + ", ".join(w for w in why if w) + ". Open-loop predictions along those modes grow "
                           "although the data give no evidence for that growth.",
                           [TAB_MODES, TAB_DMDC_MODES, FIG_SPECTRUM],
                           {"n_unstable": n_unst, "n_model": rest, "n_unsupported": unsupported, "n_within_residual": weak,
                            "n_unmatched": unmatched, "dmdc_spectral_radius": dmdc_radius}))
    return out


OUTCOME_LINKS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "outcome_links.json")
MIN_SEEDS_FOR_A_LINK = 8  # a rank correlation's bootstrap over fewer seeds is mostly ties and repeats


def outcome_verdict(env_id: str, links: Optional[dict] = None) -> Verdict:
    """What the CTE does and does not tell about the agent, with kippo's own evidence: across our
    KIPPO seeds of this environment (docs/results/README.md, "Does the audit go with the outcome?";
    outcome_links.json, written by docs/results/make_summary.py), whether the final CTE went with
    the final return (Spearman's rho, paired bootstrap 95 % interval)."""
    if links is None:
        with open(OUTCOME_LINKS) as f:
            links = json.load(f)
    plain = ("The CTE measures how well the latent model predicts the states this policy visits; it is not a "
             "measure of the policy.")
    link = links.get(env_id)
    if link is None:
        return Verdict("outcome", f"{plain} kippo's results hold no KIPPO seeds of {env_id}: no link between a "
                       "run's CTE and its return is known here.", [CITE_OUTCOME], {})
    rho, (lo, hi), n = link["rho"], link["rho_ci"], link["seeds"]
    told = f"Spearman's rho of final CTE and return = {rho:+.2f} [{lo:+.2f}, {hi:+.2f}] over {n} seeds"
    if n < MIN_SEEDS_FOR_A_LINK:
        text = (f"{plain} kippo's results hold only {n} KIPPO seeds of {env_id} ({told}): too few to tell whether "
                "a better-fitting model goes with a better agent here.")
    elif rho < 0 and hi < 0:
        text = (f"{plain} Across kippo's KIPPO seeds of {env_id} a lower final CTE went with a higher return "
                f"({told}): a link across seeds, not evidence that this run's fit makes its return.")
    elif rho > 0 and lo > 0:
        text = (f"{plain} Across kippo's KIPPO seeds of {env_id} a higher final CTE went with a higher return "
                f"({told}): a low CTE is no sign of a good agent here.")
    else:
        text = (f"{plain} Across kippo's KIPPO seeds of {env_id} the final CTE did not go with the return in a way "
                f"that can be told ({told}: the interval covers 0): a better-fitting latent model is not, by "
                "itself, evidence of a better agent.")
    return Verdict("outcome", text, [CITE_OUTCOME], {"rho": rho, "rho_ci": [lo, hi], "seeds": n})


def prediction_verdicts(pred) -> list[Verdict]:
    """Who predicts best at H_max, on floor-clipped CTE (ties at float32 resolution named)."""
    out = []
    H = len(pred.horizons)
    if not pred.step_error:
        return out
    groups = pred.ranking()
    cte = {n: float(pred.cte[n][-1]) for n in pred.step_error}
    floor = float(pred.floor_cte[-1])
    at_floor = [n for n in pred.step_error if np.isfinite(cte[n]) and pred.at_floor(n)]
    if at_floor:
        out.append(Verdict("prediction", f"{', '.join(at_floor)} predict{'s' if len(at_floor) == 1 else ''} the test "
                           f"windows to float32 resolution (CTE({H}) ≤ {FLOOR_TIE:g} × {floor:.3g}, the floor of the observations' "
                           "float32 spacing): their differences are round-off and are not ranked.",
                           [TAB_PREDICTION, FIG_ERRORS], {"at_floor": at_floor, "floor_cte": floor}))
    baselines = pred.baselines
    learned = pred.learned[0] if pred.learned else None  # the checkpoint's own model
    if learned is not None and baselines:
        best_b = next((g for g in pred.ranking(baselines)), [])
        pos = next(k for k, g in enumerate(groups) if learned in g)
        b_pos = next((k for k, g in enumerate(groups) if set(g) & set(best_b)), None)
        bnames = ", ".join(best_b)
        if not np.isfinite(cte[learned]):
            text = f"The learned model's CTE({H}) is not finite: its open-loop prediction overflows."
        elif b_pos is not None and pos < b_pos:
            text = (f"The learned model predicts best at H = {H}: CTE({H}) {cte[learned]:.4g} against the best "
                    f"baseline's ({bnames}) {min(cte[b] for b in best_b):.4g}.")
        elif b_pos is not None and pos == b_pos:
            text = f"The learned model ties with {bnames} at H = {H} (all at float32 resolution)."
        else:
            text = (f"A baseline predicts better than the learned model at H = {H}: {bnames} reach{'es' if len(best_b) == 1 else ''} "
                    f"CTE({H}) {min(cte[b] for b in best_b):.4g} against the learned model's {cte[learned]:.4g}.")
        out.append(Verdict("prediction", text, [TAB_PREDICTION, FIG_ERRORS],
                           {"cte": cte, "ranking": groups, "H": H}))
        if "persistence" in cte and np.isfinite(cte[learned]) and cte[learned] > cte["persistence"] \
                and not pred.at_floor("persistence"):
            out.append(Verdict("prediction", f"The learned model does not beat persistence at H = {H} "
                               f"(CTE({H}) {cte[learned]:.4g} vs {cte['persistence']:.4g}): holding x_0 still predicts "
                               "these windows better.", [TAB_PREDICTION, FIG_ERRORS],
                               {"learned": cte[learned], "persistence": cte["persistence"]}))
    return out


def control_verdicts(control: dict, control_baseline: Optional[dict]) -> list[Verdict]:
    out = []
    rows = []
    if "controller_return" in control:
        rows.append(("the latent LQR controller", control))
    if control_baseline and "controller_return" in control_baseline:
        rows.append((f"the LQR on the {control_baseline['baseline']} fit", control_baseline))
    for label, c in rows:
        r, p = c["controller_return"]["mean"], c["policy_return"]["mean"]
        ln, pl = c["controller_length"]["mean"], c["policy_length"]["mean"]
        out.append(Verdict("control", f"On the same {c['episodes']} episode seeds, {label} returns {r:.4g} on average "
                           f"(episodes {ln:.4g} steps long) against the trained policy's {p:.4g} ({pl:.4g} steps).",
                           [TAB_CONTROL, FIG_CONTROL], {"return": r, "policy_return": p, "length": ln,
                                                        "policy_length": pl}))
    return out
