"""The training panel's two figures (plotly), from a run's latent history (kippo.run.latent_history):
K's eigenvalues in the complex plane at every recorded iteration, coloured by iteration and joined
into paths, with the unit circle and the selected iteration's eigenvalues ringed; and the CTE and
EWMA over the iterations with the checkpoint on screen marked. Plain functions of the history:
the panel decides what is selected and when to redraw.

The history stores each iteration's eigenvalues sorted by magnitude, which reorders them whenever
two magnitudes cross; `track` matches consecutive iterations (the assignment with the least total
distance) so that a path follows one eigenvalue."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

MAX_POINTS = 20_000  # eigenvalue markers drawn at most: past it every k-th iteration is drawn (said so)
UNIT = "#888888"
PATH = "rgba(120, 120, 120, 0.35)"
SELECTED = "#d62728"
CTE_COLOR, EWMA_COLOR, CHECKPOINT = "#1f77b4", "#ff7f0e", "#111111"


def track(eigenvalues: np.ndarray) -> np.ndarray:
    """[N, L] eigenvalues -> the same, each row permuted so that column j is one eigenvalue's path
    (row n + 1 matched to row n by scipy's linear_sum_assignment on |lambda - mu|)."""
    from scipy.optimize import linear_sum_assignment  # heavy (~1 s): off the viewer's start, first used at a draw

    ev = np.array(eigenvalues, dtype=np.complex128, copy=True)
    for n in range(1, len(ev)):
        _, col = linear_sum_assignment(np.abs(ev[n - 1][:, None] - ev[n][None, :]))
        ev[n] = ev[n][col]
    return ev


@dataclass
class Drawn:
    """What the eigenvalue figure shows (for the panel's text and for tests)."""

    iterations: np.ndarray  # the iterations whose eigenvalues are drawn
    stride: int  # every stride-th record (1: all)
    points: int  # eigenvalue markers


def drawn_records(n: int, latent_dim: int, selected: Optional[int] = None) -> tuple[np.ndarray, int]:
    """(indices of the records drawn, stride): all of them, or every stride-th when n x L would
    pass MAX_POINTS (always with the last one and the selected one)."""
    stride = max(1, int(np.ceil(n * max(latent_dim, 1) / MAX_POINTS)))
    idx = set(range(0, n, stride)) | ({n - 1} if n else set()) | ({selected} if selected is not None else set())
    return np.array(sorted(i for i in idx if 0 <= i < n), dtype=int), stride


def eigenvalue_figure(history, selected: int, title: str = "eigenvalues of K over training"):
    """(plotly Figure, Drawn). selected: index of the highlighted record."""
    import plotly.graph_objects as go  # optional heavy dep: only a page that shows the training panel needs it

    N, L = history.eigenvalues.shape
    keep, stride = drawn_records(N, L, selected)
    ev = track(history.eigenvalues[keep]) if L else np.zeros((len(keep), 0), complex)
    its = history.iteration[keep]
    fig = go.Figure()
    th = np.linspace(0, 2 * np.pi, 181)
    fig.add_trace(go.Scatter(x=np.cos(th), y=np.sin(th), mode="lines", name="unit circle",
                             line={"color": UNIT, "width": 1, "dash": "dot"}, hoverinfo="skip"))
    if L and len(keep) > 1:  # the paths: one line per tracked eigenvalue, NaN between them
        px = np.concatenate([np.append(ev[:, j].real, np.nan) for j in range(L)])
        py = np.concatenate([np.append(ev[:, j].imag, np.nan) for j in range(L)])
        fig.add_trace(go.Scatter(x=px.astype(np.float32), y=py.astype(np.float32), mode="lines", name="paths",
                                 line={"color": PATH, "width": 1}, hoverinfo="skip", connectgaps=False))
    if L:
        fig.add_trace(go.Scatter(
            x=ev.real.ravel().astype(np.float32), y=ev.imag.ravel().astype(np.float32), mode="markers",
            name="eigenvalues", marker={"size": 4, "color": np.repeat(its, L).astype(np.int32), "colorscale": "Viridis",
                                        "colorbar": {"title": {"text": "iteration"}, "thickness": 12},
                                        "cmin": int(history.iteration.min()), "cmax": int(history.iteration.max())},
            hovertemplate="iteration %{marker.color}<br>λ = %{x:.4f} %{y:+.4f}i<extra></extra>"))
        lam = history.eigenvalues[selected]
        fig.add_trace(go.Scatter(x=lam.real.astype(np.float32), y=lam.imag.astype(np.float32), mode="markers",
                                 name=f"iteration {int(history.iteration[selected])}",
                                 marker={"size": 10, "color": "rgba(0,0,0,0)", "line": {"color": SELECTED, "width": 2}},
                                 hovertemplate="λ = %{x:.4f} %{y:+.4f}i<extra></extra>"))
    fig.update_layout(title={"text": title, "font": {"size": 13}}, showlegend=False, margin={"l": 40, "r": 10, "t": 36,
                      "b": 36}, plot_bgcolor="white", xaxis={"title": "Re λ", "zeroline": True, "gridcolor": "#eee"},
                      yaxis={"title": "Im λ", "scaleanchor": "x", "scaleratio": 1, "zeroline": True, "gridcolor": "#eee"})
    return fig, Drawn(iterations=its, stride=stride, points=len(keep) * L)


def curves_figure(history, selected: int, checkpoint_iteration: Optional[int]):
    """CTE (left axis) and EWMA (right axis) against the iteration; a line at the selected
    iteration, diamonds at the checkpoint on screen."""
    import plotly.graph_objects as go  # optional heavy dep: only a page that shows the training panel needs it

    it = history.iteration.astype(np.int32)  # plotly.js has no 64-bit integer arrays
    fig = go.Figure()
    has_cte = bool(np.isfinite(history.cte).any())
    if has_cte:
        fig.add_trace(go.Scatter(x=it, y=history.cte, mode="lines", name="CTE", line={"color": CTE_COLOR, "width": 2}))
    fig.add_trace(go.Scatter(x=it, y=history.ewma, mode="lines", name="EWMA return", yaxis="y2",
                             line={"color": EWMA_COLOR, "width": 2}))
    if checkpoint_iteration is not None and checkpoint_iteration in set(it.tolist()):
        k = int(np.flatnonzero(it == checkpoint_iteration)[-1])
        if has_cte:
            fig.add_trace(go.Scatter(x=[it[k]], y=[history.cte[k]], mode="markers", name="checkpoint on screen",
                                     marker={"symbol": "diamond", "size": 11, "color": CHECKPOINT}))
        fig.add_trace(go.Scatter(x=[it[k]], y=[history.ewma[k]], mode="markers", yaxis="y2",
                                 name="checkpoint on screen", showlegend=not has_cte,
                                 marker={"symbol": "diamond", "size": 11, "color": CHECKPOINT}))
    fig.add_vline(x=int(it[selected]), line={"color": SELECTED, "width": 1, "dash": "dash"})
    fig.update_layout(title={"text": "CTE and EWMA over training", "font": {"size": 13}}, plot_bgcolor="white",
                      margin={"l": 50, "r": 50, "t": 36, "b": 36},
                      legend={"orientation": "h", "y": -0.25, "x": 0},
                      xaxis={"title": "iteration", "gridcolor": "#eee"},
                      yaxis={"title": {"text": "CTE", "font": {"color": CTE_COLOR}}, "type": "log" if has_cte and
                             bool(np.nanmin(history.cte) > 0) else "linear", "gridcolor": "#eee"},
                      yaxis2={"title": {"text": "EWMA return", "font": {"color": EWMA_COLOR}}, "overlaying": "y",
                              "side": "right", "showgrid": False, "tickmode": "auto", "tickformat": ".4~g"})
    return fig
