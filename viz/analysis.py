"""The latent-dynamics panels' numbers, all from koopman_tools: K's spectrum (with its plot) and
the prediction error vs horizon of the learned model and the baselines, through koopman_tools'
predictor registry and evaluate_predictions (the numbers `kippo inspect` reports)."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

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
    from PIL import Image

    from koopman_tools.prediction import evaluate_predictions
    from koopman_tools.spectrum import plot_spectrum, spectrum

    spec = spectrum(model)
    fd, path = tempfile.mkstemp(suffix=".png", prefix="kippo-view-spectrum-")
    os.close(fd)
    try:
        plot_spectrum(spec, path, title=f"eigenvalues of K ({model.env_id})")
        img = np.asarray(Image.open(path).convert("RGB"))
    finally:
        os.unlink(path)
    summary = (f"K: {spec.eigenvalues.size} eigenvalues, spectral radius **{spec.spectral_radius:.4f}**, "
               f"{spec.n_outside_unit_circle} outside the unit circle "
               f"({'stable' if spec.stable else 'unstable'} latent model)")
    out = Analysis(summary=summary, spectrum_png=img)
    report, _ = evaluate_predictions(model, traj, h_max=h_max, predictors=PREDICTORS + (("edmdc_rbf",) if baseline else ()))
    h = np.asarray(report.horizons)
    finite = np.all([np.isfinite(v) for v in report.step_error.values()], axis=0)
    n = int(np.argmin(finite)) if not finite.all() else len(h)
    out.horizons = h[:n]
    out.errors = {k: np.asarray(v)[:n] for k, v in report.step_error.items()}
    out.notes = list(report.notes)
    return out
