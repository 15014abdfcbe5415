"""GUI charts (viser uPlot): prediction error vs horizon, reward / return, predicted vs actual
observation curves. Each takes plain arrays (computed by koopman_tools) and only draws."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import viser
import viser.uplot as up

BLUE, ORANGE, GREEN, GREY = "#1f77b4", "#ff7f0e", "#2ca02c", "#888888"
PREDICTED = "#c026d3"  # the model's predictions, everywhere (charts, ghost, latent branch)
X_LINEAR = {"time": False}


def _series(label: str, stroke: str, dash: Optional[tuple] = None, scale: Optional[str] = None, points: bool = False) -> up.Series:
    s: dict = {"label": label, "stroke": stroke, "width": 2}
    if dash:
        s["dash"] = dash
    if scale:
        s["scale"] = scale
    if points:
        s["points"] = {"show": True, "size": 5}
    return s  # type: ignore[return-value]


def add_error_chart(gui: viser.GuiApi, horizons: np.ndarray, curves: dict[str, np.ndarray], ylabel: str,
                    reference: tuple[str, ...] = ("learned", "persistence"), cap_factor: float = 30.0):
    """Prediction error vs horizon, one line per model (learned, EDMDc, ...), log scale. A
    baseline that blows up would squash the others: values above cap_factor x the largest
    reference curve are drawn at that cap and the legend says so."""
    colors = [BLUE, ORANGE, GREEN, GREY]
    curves = {k: np.asarray(v, dtype=np.float64) for k, v in curves.items()}
    refs = [np.nanmax(curves[k]) for k in reference if k in curves and np.isfinite(curves[k]).any()]
    labels = {k: k for k in curves}
    if refs:
        cap = cap_factor * max(refs)
        for k, v in curves.items():
            if np.nanmax(v) > cap:
                curves[k] = np.minimum(v, cap)
                labels[k] = f"{k} (capped at {cap:.3g})"
    data = (np.asarray(horizons, dtype=np.float64),) + tuple(curves.values())
    series = (_series("horizon", GREY),) + tuple(
        _series(labels[k], colors[i % len(colors)], points=True) for i, k in enumerate(curves))
    positive = all(np.all(v > 0) for v in curves.values())
    scales = {"x": X_LINEAR, "y": {"distr": 3, "log": 10} if positive else {"auto": True}}
    return gui.add_uplot(data, series, title="prediction error vs horizon" + (" (log)" if positive else ""),
                         scales=scales, axes=({"label": "steps ahead"}, {"label": ylabel, "scale": "y", "size": 56}),
                         aspect=1.4)


class RewardChart:
    """Reward and cumulative return of the current episode up to the current frame."""

    def __init__(self, gui: viser.GuiApi):
        self.handle = gui.add_uplot(
            (np.zeros(1), np.zeros(1), np.zeros(1)),
            (_series("step", GREY), _series("reward", BLUE), _series("return", ORANGE, scale="ret")),
            title="reward and return", scales={"x": X_LINEAR, "y": {"auto": True}, "ret": {"auto": True}},
            axes=({"label": "step"}, {"label": "reward", "scale": "y"},
                  {"label": "return", "scale": "ret", "side": 1, "grid": {"show": False}}),
            aspect=1.6)
        self._key: Optional[tuple[int, int]] = None

    def forget(self) -> None:
        """The episodes changed (a newer checkpoint): redraw at the next update."""
        self._key = None

    def update(self, episode: int, rewards: np.ndarray, frame: int) -> None:
        if self._key == (episode, frame):
            return
        self._key = (episode, frame)
        n = len(rewards)
        upto = max(1, min(frame + 1, n))
        r = np.asarray(rewards[:upto], dtype=np.float64)
        self.handle.scales = {"x": {"time": False, "range": (0.0, float(max(n - 1, 1)))},
                              "y": {"auto": True}, "ret": {"auto": True}}
        self.handle.data = (np.arange(upto, dtype=np.float64), r, np.cumsum(r))


class PredictionChart:
    """One observation dimension over t .. t + H: actual vs the model's open-loop prediction, or
    the normalised prediction error over all dimensions."""

    ALL = "error e(k), all dims (mean |x̂ − x|, normalised)"

    def __init__(self, gui: viser.GuiApi, dim_names: Sequence[str]):
        self.dim_names = list(dim_names)
        self.options = [self.ALL] + [f"{i}: {n}" for i, n in enumerate(self.dim_names)]
        self.dropdown = gui.add_dropdown("Dimension", self.options, initial_value=self.options[min(1, len(self.options) - 1)])
        self.handle = gui.add_uplot(
            (np.zeros(2), np.zeros(2), np.zeros(2)),
            (_series("step", GREY), _series("actual", BLUE), _series("predicted", PREDICTED, dash=(6, 4), points=True)),
            title="predicted vs actual", scales={"x": X_LINEAR}, aspect=1.6)
        self._mode: object = self.selected

    @property
    def selected(self) -> Optional[int]:
        v = self.dropdown.value
        return None if v == self.ALL else int(v.split(":", 1)[0])

    def update(self, pred) -> None:
        """pred: viz.data.Prediction or None."""
        if pred is None:
            self.handle.data = (np.zeros(2), np.zeros(2), np.zeros(2))
            return
        x = pred.steps.astype(np.float64)
        d = self.selected
        if d != self._mode:  # the series change only with the dimension (resending them redraws the chart)
            self._mode = d
            self.handle.series = (
                (_series("step", GREY), _series("zero", BLUE), _series("mean |x̂ − x|", PREDICTED, points=True))
                if d is None else
                (_series("step", GREY), _series("actual", BLUE), _series("predicted", PREDICTED, dash=(6, 4), points=True)))
        if d is None:
            err = np.concatenate([[np.abs(pred.pred_norm[0] - pred.true_norm[0]).mean()], pred.step_errors])
            self.handle.data = (x, np.zeros_like(err), err)
        else:
            self.handle.data = (x, pred.true_raw[:, d], pred.pred_raw[:, d])
