"""Eigen-analysis of the learned latent operator K: is the latent model stable, which modes
oscillate at which frequency, how fast do they decay. K is discrete-time (one agent step, dt),
so continuous-time eigenvalues are s = log(lambda) / dt."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import numpy as np

from koopman_tools.figures import plain
from koopman_tools.loading import LoadedModel

UNIT_CIRCLE_TOL = 1e-9


@dataclass
class Spectrum:
    """Eigenvalues sorted by |lambda|, largest first (eigenvectors as columns, same order).

    continuous = log(lambda)/dt (principal branch: a negative real lambda reads as the Nyquist
    frequency); frequency_hz = |Im s| / 2 pi; damping_ratio = -Re s / |s| (1: pure decay,
    0: undamped, < 0: growing; NaN for lambda = 1, where s = 0). lambda = 0 gives s = -inf."""

    eigenvalues: np.ndarray  # [L] complex
    eigenvectors: np.ndarray  # [L, L] complex
    magnitude: np.ndarray  # [L]
    spectral_radius: float
    n_outside_unit_circle: int
    continuous: np.ndarray  # [L] complex
    frequency_hz: np.ndarray  # [L]
    damping_ratio: np.ndarray  # [L]
    dt: float

    @property
    def stable(self) -> bool:
        return self.n_outside_unit_circle == 0

    def to_dict(self) -> dict:
        return {"eigenvalues_real": self.eigenvalues.real, "eigenvalues_imag": self.eigenvalues.imag,
                "magnitude": self.magnitude, "spectral_radius": self.spectral_radius,
                "n_outside_unit_circle": self.n_outside_unit_circle, "stable": self.stable,
                "continuous_real": self.continuous.real, "continuous_imag": self.continuous.imag,
                "frequency_hz": self.frequency_hz, "damping_ratio": self.damping_ratio, "dt": self.dt}


def spectrum(source: Union[LoadedModel, np.ndarray], dt: Optional[float] = None,
             tol: float = UNIT_CIRCLE_TOL) -> Spectrum:
    """Spectrum of a checkpoint's K (dt from the checkpoint) or of any square matrix (give dt).
    |lambda| > 1 + tol counts as outside the unit circle."""
    if isinstance(source, LoadedModel):
        source.require_latent_model("the spectrum of K")
        K, dt = source.K, source.dt if dt is None else dt
    else:
        K = np.asarray(source, dtype=np.float64)
        if dt is None:
            raise ValueError("spectrum(matrix) needs dt (the time between two steps) for s = log(lambda)/dt")
    if K.ndim != 2 or K.shape[0] != K.shape[1]:
        raise ValueError(f"K must be square; got shape {K.shape}")
    lam, vec = np.linalg.eig(K)
    order = np.lexsort((-lam.imag, -np.abs(lam)))
    lam, vec = lam[order].astype(complex), vec[:, order].astype(complex)
    mag = np.abs(lam)
    s, freq, zeta = continuous_time(lam, dt)
    return Spectrum(eigenvalues=lam, eigenvectors=vec, magnitude=mag, spectral_radius=float(mag.max(initial=0.0)),
                    n_outside_unit_circle=int((mag > 1 + tol).sum()), continuous=s,
                    frequency_hz=freq, damping_ratio=zeta, dt=float(dt))


def continuous_time(lam: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(s = log(lambda)/dt, frequency |Im s|/2 pi in Hz, damping ratio -Re s/|s|) of discrete-time
    eigenvalues; NaN damping at s = 0."""
    lam = np.asarray(lam, dtype=complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.log(lam) / dt
        zeta = np.where(np.abs(s) > 0, -s.real / np.abs(s), np.nan)
    return s, np.abs(s.imag) / (2 * np.pi), zeta


def plot_spectrum(spec: Spectrum, path: str, title: str = "eigenvalues of K",
                  others: Optional[dict[str, np.ndarray]] = None, supported: Optional[np.ndarray] = None,
                  others_supported: Optional[dict[str, np.ndarray]] = None) -> str:
    """PNG of the eigenvalues in the complex plane with the unit circle. `supported` [L] (bool, in
    spec's order; see koopman_tools.modes) draws modes the held-out data support as filled dots
    and the others as hollow ones; colour tells inside (blue) from outside (red) the circle.
    `others` overlays e.g. the affine DMDc's eigenvalues ({label: eigenvalues}), each with its
    own marker; `others_supported` ({label: bool [m]}) draws their unsupported ones hollow.
    When the supported modes and the overlays sit in a small region (typically near λ = 1), a
    second panel zooms onto it."""
    from matplotlib.figure import Figure  # lazy heavy dep (only plots need it); object API: no pyplot backend switch

    lam = spec.eigenvalues
    sup = np.ones(len(lam), dtype=bool) if supported is None else np.asarray(supported, dtype=bool)
    focus = np.concatenate([lam[sup] if supported is not None else np.zeros(0)]
                           + [np.asarray(ev, dtype=complex) for ev in (others or {}).values()])
    lim = max(1.1, 1.05 * float(spec.magnitude.max(initial=0.0)))
    zoom = None
    if len(focus):
        lo, hi = np.array([focus.real.min(), focus.imag.min()]), np.array([focus.real.max(), focus.imag.max()])
        half = max(float((hi - lo).max()) / 2 * 1.3, 0.02)
        if half < 0.25 * lim:
            zoom = ((lo + hi) / 2, half)
    fig = Figure(figsize=(11, 5.6) if zoom else (5.6, 5.6))
    axes = fig.subplots(1, 2 if zoom else 1, squeeze=False)[0]
    th = np.linspace(0, 2 * np.pi, 2000)
    inside = spec.magnitude <= 1 + UNIT_CIRCLE_TOL
    for ax in axes:
        ax.plot(np.cos(th), np.sin(th), color="0.6", lw=1, label="unit circle")
        for where, color, what in ((inside, "C0", "|λ| ≤ 1"), (~inside, "C3", "|λ| > 1")):
            for filled in (True, False):
                m = where & (sup if filled else ~sup)
                if not m.any():
                    continue
                tag = "" if supported is None else (", supported" if filled else ", not supported")
                ax.scatter(lam.real[m], lam.imag[m], s=30, marker="o", zorder=3, linewidths=1.2,
                           facecolors=color if filled else "none", edgecolors=color, label=f"K ({what}{tag})")
        for i, (label, ev) in enumerate((others or {}).items()):
            ev = np.asarray(ev)
            ok = np.ones(len(ev), dtype=bool) if not others_supported or label not in others_supported \
                else np.asarray(others_supported[label], dtype=bool)
            marker = "sD^v"[i % 4]
            for filled in (True, False):
                m = ok if filled else ~ok
                if m.any():
                    tag = "" if not others_supported else (", supported" if filled else ", not supported")
                    ax.scatter(ev.real[m], ev.imag[m], marker=marker, s=60, zorder=2, linewidths=1.3, alpha=0.7,
                               facecolors=f"C{2 + i}" if filled else "none", edgecolors=f"C{2 + i}",
                               label=f"{label}{tag}")
        ax.axhline(0, color="0.85", lw=0.5)
        ax.axvline(0, color="0.85", lw=0.5)
        ax.set(aspect="equal", xlabel="Re λ (per step)", ylabel="Im λ (per step)")
    axes[0].set(xlim=(-lim, lim), ylim=(-lim, lim),
                title=f"{plain(title)}\nspectral radius {spec.spectral_radius:.4f}, {spec.n_outside_unit_circle} outside")
    axes[0].legend(loc="upper right", fontsize=6.5)
    if zoom:
        (cx, cy), half = zoom
        axes[1].set(xlim=(cx - half, cx + half), ylim=(cy - half, cy + half),
                    title="zoom onto the supported modes and the overlay")
        axes[0].add_patch(_rectangle(cx - half, cy - half, 2 * half))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _rectangle(x: float, y: float, size: float):
    from matplotlib.patches import Rectangle  # lazy heavy dep: only plots need matplotlib
    return Rectangle((x, y), size, size, fill=False, ec="0.3", lw=0.8, ls="--")
