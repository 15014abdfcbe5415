"""The report's figures that belong to no single analysis module: the latent PCA and the closed
loop per observation dimension. matplotlib's object API only (never switches pyplot's backend)."""

from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np

from koopman_tools.trajectories import latent_pca


def plain(text: str) -> str:
    """Text from a checkpoint for a matplotlib title: '$' escaped, so it is never parsed as
    mathtext (a stray '$\\frac{' would stop the report)."""
    return str(text).replace("$", r"\$")


def plot_pca(traj, path: str) -> Optional[str]:
    if traj.latents is None or len(traj) < 3:
        return None
    from matplotlib.figure import Figure  # lazy heavy dep: only the report's plots need matplotlib

    p = latent_pca(traj.latents, n=3)
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2)
    for e in range(traj.n_episodes):
        r = traj.episode == e
        axes[0].plot(p.coords[r, 0], p.coords[r, 1] if p.coords.shape[1] > 1 else 0 * p.coords[r, 0], lw=0.8, alpha=0.8)
    axes[0].set(xlabel="PC1 (latent units)", ylabel="PC2 (latent units)",
                title="latent trajectories y_t = φx(x_t), first two principal axes")
    axes[1].bar(np.arange(1, len(p.explained_variance_ratio) + 1), p.explained_variance_ratio)
    axes[1].set(xlabel="principal axis", ylabel="explained variance ratio (fraction)", title="latent variance")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_control(reps: dict, normalize: Callable[[np.ndarray], np.ndarray], path: str,
                 names: Optional[list] = None, episode: int = 0) -> str:
    """One panel per observation dimension: x_n,i(t) - x*_n,i in normalised units (the units the
    models work in, so metres, radians and their rates are never summed) for one episode of
    each controller and of the trained policy (same seed). reps: label -> ControllerReport."""
    control_figure(reps, normalize, names, episode).savefig(path, dpi=100)
    return path


def control_figure(reps: dict, normalize: Callable[[np.ndarray], np.ndarray], names: Optional[list] = None,
                   episode: int = 0):
    """The matplotlib Figure plot_control saves."""
    from matplotlib.figure import Figure  # lazy heavy dep: only the report's plots need matplotlib

    first = next(iter(reps.values()))
    target = normalize(np.asarray(first.target, dtype=np.float64)[None])[0].astype(np.float64)
    runs = [(label, rep.controller_states) for label, rep in reps.items()] + [("trained policy", first.policy_states)]
    d = len(target)
    ncols = min(4, d)
    nrows = math.ceil(d / ncols)
    fig = Figure(figsize=(3.2 * ncols, 2.4 * nrows + 0.6))
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    styles = ["-", "--", ":", "-."]
    for j, (label, states) in enumerate(runs):
        if episode >= len(states):
            continue
        dev = normalize(np.asarray(states[episode], dtype=np.float64)).astype(np.float64) - target
        for i in range(d):
            axes[i].plot(dev[:, i], color=f"C{j}", ls=styles[j % len(styles)], lw=1.1, label=label if i == 0 else None)
    for i in range(d):
        name = names[i] if names and i < len(names) else f"observation x[{i}]"
        axes[i].set(title=name, xlabel="step", ylabel="x_n − x*_n (normalised)")
        axes[i].grid(alpha=0.3)
        axes[i].title.set_fontsize(8)
        axes[i].xaxis.label.set_fontsize(7)
        axes[i].yaxis.label.set_fontsize(7)
    for ax in axes[d:]:
        ax.set_visible(False)
    fig.legend(loc="upper center", ncol=len(runs), fontsize=8)
    fig.suptitle(f"closed loop, episode {episode} (seed {first.seed + episode}): deviation from the target per "
                 "observation dimension", fontsize=9, y=0.995 - 0.35 / (2.4 * nrows + 0.6))
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.6 / (2.4 * nrows + 0.6)))
    return fig
