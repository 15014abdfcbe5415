"""The latent-dynamics panels' numbers, all from koopman_tools: K's spectrum (with its plot) and
the prediction error vs horizon of the learned model and the baselines, through koopman_tools'
predictor registry and evaluate_predictions (the numbers `kippo inspect` reports)."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from PIL import Image

from koopman_tools.modes import latent_modes, linear_modes
from koopman_tools.prediction import evaluate_predictions
from koopman_tools.spectrum import plot_spectrum, spectrum

PREDICTORS = ("learned", "persistence", "dmdc")
"""Always shown (no pykoopman import); baseline=True adds EDMDc (RBF)."""


@dataclass
class Analysis:
    summary: str
    spectrum_png: Optional[np.ndarray] = None  # RGB image
    horizons: Optional[np.ndarray] = None
    errors: dict = field(default_factory=dict)  # name -> e(k)
    notes: list = field(default_factory=list)


def compute(model, traj, h_max: int, baseline: bool = True) -> Analysis:
    """The numbers `kippo inspect` reports for these trajectories: predictors fitted on the first
    episodes and scored on the rest, the mode evidence of K and of the affine DMDc on those held-out
    episodes, and the spectrum plot with supported modes filled and unsupported ones hollow."""
    report, fitted = evaluate_predictions(model, traj, h_max=h_max,
                                          predictors=PREDICTORS + (("edmdc_rbf",) if baseline else ()))
    spec = spectrum(model)
    modes = latent_modes(model, traj, report.test_episodes)
    dmdc = linear_modes(fitted["dmdc"], traj, report.test_episodes, model.dt)
    sup = np.array([modes.supported[int(np.argmin(np.abs(modes.eigenvalues - lam)))] for lam in spec.eigenvalues])
    fd, path = tempfile.mkstemp(suffix=".png", prefix="kippo-view-spectrum-")
    os.close(fd)
    try:
        plot_spectrum(spec, path, title=f"eigenvalues of K ({model.env_id})", others={"affine DMDc": dmdc.eigenvalues},
                      supported=sup, others_supported={"affine DMDc": dmdc.supported})
        img = np.asarray(Image.open(path).convert("RGB"))
    finally:
        os.unlink(path)
    summary = (f"K: {spec.eigenvalues.size} eigenvalues, spectral radius **{spec.spectral_radius:.4f}**, "
               f"{spec.n_outside_unit_circle} outside the unit circle; {modes.n_supported} modes supported by the "
               f"held-out episodes, {modes.n_unstable_supported} of them with a supported instability "
               f"(affine DMDc's spectral radius {float(np.abs(dmdc.eigenvalues).max()):.4f})")
    out = Analysis(summary=summary, spectrum_png=img)
    h = np.asarray(report.horizons)
    finite = np.all([np.isfinite(v) for v in report.step_error.values()], axis=0)
    n = int(np.argmin(finite)) if not finite.all() else len(h)
    out.horizons = h[:n]
    out.errors = {k: np.asarray(v)[:n] for k, v in report.step_error.items()}
    out.notes = list(report.notes)
    return out
