"""How well does each predictor predict k = 1..H_max steps ahead, open loop, from real states and
the actions actually applied? Per-step error e(k) and CTE(H) (thesis Eq. 4.2, from kippo.algo.metrics,
the one definition) for the learned model and the baselines, on the same held-out windows
(koopman_tools.windows), every model through the one predictor interface
(koopman_tools.predictors).

Precision floor: observations are float32, so an error at their float32 resolution (the mean
spacing of float32 numbers at the true values, up to FLOOR_TIE of them) is round-off, not skill.
Such e(k) are reported as such, and rankings compare errors clipped at the floor, so two models
that are both exact to float32 tie instead of one "winning" on noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from kippo.algo.metrics import cte_curve, step_errors
from koopman_tools.loading import LoadedModel
from koopman_tools.figures import plain
from koopman_tools.predictors import DEFAULT_BASELINES, LEARNED, PREDICTORS, fit_predictors, learned_predictors
from koopman_tools.trajectories import Trajectories
from koopman_tools.windows import Windows, make_windows, split_episodes

FLOOR_TIE = 4.0
"""Models whose floor-clipped CTE is within this factor of the floor's own CTE are tied at it: a
model exact but for the float32 rounding of its inputs and targets still misses by one or two
spacings per step, so 4 spacings is round-off, while 10 is not."""


def float32_floor(states: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """e(k) of a prediction off by one float32 spacing at every true value: states [N, H, d]
    (x_{t+1..t+H}), mask [N, H] -> [H]."""
    spacing = np.spacing(np.abs(np.asarray(states, dtype=np.float32))).astype(np.float64)
    return step_errors(spacing, np.zeros_like(spacing), mask)


def window_errors(x_hat: np.ndarray, w: Windows) -> np.ndarray:
    """Per-window, per-step error mean_features |x_hat_k - x_k| [N, H], NaN where masked: the
    numbers e(k) averages (step_errors), kept so a single window can be checked."""
    err = np.abs(np.asarray(x_hat, dtype=np.float64) - w.states[:, 1:]).mean(-1)
    return np.where(w.mask > 0, err, np.nan)


@dataclass
class PredictionReport:
    horizons: np.ndarray  # [H] = 1..H_max
    step_error: dict  # name -> e(k) [H], state space (normalised observations)
    cte: dict  # name -> CTE(H) [H]
    latent_step_error: Optional[np.ndarray]  # learned model, latent space
    latent_cte: Optional[np.ndarray]
    n_windows: np.ndarray  # [H]: test windows valid at step k
    floor: np.ndarray  # [H]: e(k) of a prediction one float32 spacing off (see module doc)
    train_episodes: list
    test_episodes: list
    fits: dict = field(default_factory=dict)  # name -> predictor.describe()
    notes: list = field(default_factory=list)
    window_errors: dict = field(default_factory=dict, repr=False)  # name -> [N, H] (not in to_dict)
    windows: Optional[Windows] = field(default=None, repr=False)  # the test windows scored
    learned: tuple = ()  # the scored names whose predictor is the checkpoint's own model (Predictor.is_learned)
    latent_name: Optional[str] = None  # whose latent_step_error it is (the predictor with latents)

    @property
    def baselines(self) -> list[str]:
        """The scored names that are baselines (not Predictor.is_learned), in scoring order."""
        return [n for n in self.step_error if n not in self.learned]

    @property
    def floor_cte(self) -> np.ndarray:
        return cte_curve(self.floor)

    def ranked_cte(self, name: str) -> np.ndarray:
        """CTE(H) of e(k) clipped below at the floor: what rankings compare."""
        return cte_curve(np.maximum(self.step_error[name], self.floor))  # NaN stays NaN

    def at_floor(self, name: str, h: Optional[int] = None) -> bool:
        """CTE(h) of `name` is at float32 resolution (within FLOOR_TIE of the floor's CTE)."""
        i = (len(self.horizons) if h is None else h) - 1
        return bool(self.ranked_cte(name)[i] <= FLOOR_TIE * self.floor_cte[i])

    def ranking(self, names: Optional[Sequence[str]] = None, h: Optional[int] = None) -> list[list[str]]:
        """Groups of names from best to worst by floor-clipped CTE(h) (default H_max); names at
        the float32 floor form one tied group; non-finite CTEs come last."""
        i = (len(self.horizons) if h is None else h) - 1
        names = [n for n in (names if names is not None else self.step_error) if n in self.step_error]
        tied = [n for n in names if np.isfinite(self.ranked_cte(n)[i]) and self.at_floor(n, i + 1)]
        rest = sorted((n for n in names if n not in tied and np.isfinite(self.ranked_cte(n)[i])),
                      key=lambda n: self.ranked_cte(n)[i])
        bad = [n for n in names if not np.isfinite(self.ranked_cte(n)[i])]
        return ([tied] if tied else []) + [[n] for n in rest] + ([bad] if bad else [])

    def table(self) -> dict:
        """name -> headline numbers: e(1), e(H_max), CTE(H) at H = 1, 5, 10, 20 and H_max."""
        H = len(self.horizons)
        hs = sorted({h for h in (1, 5, 10, 20) if h <= H} | {H})
        out = {}
        rows = list(self.step_error.items()) + [("float32 floor", self.floor)]
        for name, e in rows:
            c = cte_curve(e)
            row = {"e(1)": float(e[0]), f"e({H})": float(e[-1])}
            row.update({f"CTE({h})": float(c[h - 1]) for h in hs})
            out[name] = row
        if self.latent_step_error is not None:
            row = {"e(1)": float(self.latent_step_error[0]), f"e({H})": float(self.latent_step_error[-1])}
            row.update({f"CTE({h})": float(self.latent_cte[h - 1]) for h in hs})
            out[f"{self.latent_name} (latent space)"] = row
        return out

    def to_dict(self) -> dict:
        return {"horizons": self.horizons, "step_error": self.step_error, "cte": self.cte,
                "latent_step_error": self.latent_step_error, "latent_cte": self.latent_cte,
                "n_windows": self.n_windows, "float32_floor": self.floor, "float32_floor_cte": self.floor_cte,
                "train_episodes": self.train_episodes, "test_episodes": self.test_episodes,
                "ranking": self.ranking(), "fits": self.fits, "table": self.table(), "notes": self.notes}


def default_predictors(model: LoadedModel) -> tuple[str, ...]:
    return learned_predictors(model) + DEFAULT_BASELINES


def evaluate_predictions(model: LoadedModel, traj: Trajectories, h_max: int = 20, train_frac: float = 0.7,
                         predictors: Optional[Sequence[str]] = None, seed: int = 0,
                         fitted: Optional[dict] = None) -> tuple[PredictionReport, dict]:
    """Fit the predictors on the training episodes and score them on the test windows.
    `predictors`: names of koopman_tools.predictors.PREDICTORS (default: learned when the
    checkpoint has a latent model, persistence, DMDc); `fitted`: predictors already fitted on the
    same training episodes, reused. Returns (report, {name: fitted predictor})."""
    names = list(default_predictors(model) if predictors is None else predictors)
    unknown = [n for n in names if n not in PREDICTORS]
    if unknown:
        raise ValueError(f"unknown predictor(s) {unknown}; choose from {', '.join(PREDICTORS)}")
    train, test = split_episodes(traj.n_episodes, train_frac)
    notes = []
    if train == test:
        notes.append("only one episode: the baselines are scored on the episode they were fitted on")
    if any(PREDICTORS[n].is_learned for n in names) and not model.has_latent_model:
        names = [n for n in names if not PREDICTORS[n].is_learned]
        notes.append("no latent model (PPO-baseline checkpoint): only the baselines are scored")
    w = make_windows(traj, h_max).of_episodes(test)
    fitted = dict(fitted or {})
    fitted.update(fit_predictors([n for n in names if n not in fitted], model, traj, train, seed))
    step_err, per_window, fits = {}, {}, {}
    e_y = latent_name = None
    for name in names:
        p = fitted[name]
        y_hat, x_hat = p.predict_with_latents(w.states[:, 0], w.actions)
        if p.has_latents:  # the error in its own latent space too, against encode(x_k)
            N, H1, d = w.states.shape
            y_true = p.encode(w.states[:, 1:].reshape(N * (H1 - 1), d)).reshape(N, H1 - 1, -1)
            e_y, latent_name = step_errors(y_hat, y_true, w.mask), name
        step_err[name] = step_errors(x_hat, w.states[:, 1:], w.mask)
        per_window[name] = window_errors(x_hat, w)
        fits[name] = p.describe()
        notes += [n for n in fits[name].get("notes", []) if n not in notes]
        bad = ~np.isfinite(step_err[name]) & (w.mask.sum(0) > 0)
        if bad.any():
            notes.append(f"{name}: the prediction overflows (inf/NaN) from k = {int(np.argmax(bad)) + 1}")
    n_windows = w.mask.sum(0).astype(np.int64)
    if (n_windows == 0).any():
        k = int(np.argmax(n_windows == 0)) + 1
        notes.append(f"no test episode lasts {k} steps past a window start: e(k) and CTE(H) are NaN from k = {k}")
    return PredictionReport(
        horizons=np.arange(1, h_max + 1), step_error=step_err, cte={k: cte_curve(v) for k, v in step_err.items()},
        latent_step_error=e_y, latent_cte=None if e_y is None else cte_curve(e_y), n_windows=n_windows,
        floor=float32_floor(w.states[:, 1:], w.mask), train_episodes=train, test_episodes=test, fits=fits,
        notes=notes, window_errors=per_window, windows=w, learned=tuple(n for n in names if fitted[n].is_learned),
        latent_name=latent_name), fitted


STYLES = {  # one distinct (colour, line style, marker) per predictor; unknown names cycle the rest
    LEARNED: dict(color="k", ls="-", marker="o", lw=2.3),
    "persistence": dict(color="C7", ls=(0, (1, 1.5)), marker="x", lw=1.4),
    "dmdc": dict(color="C0", ls="--", marker="s", lw=1.4),
    "edmdc_rbf": dict(color="C1", ls="-.", marker="^", lw=1.4),
    "edmdc_poly2": dict(color="C2", ls=(0, (5, 1, 1, 1, 1, 1)), marker="v", lw=1.4),
}
_SPARE = [dict(color=f"C{i}", ls=ls, marker=m, lw=1.4) for i, (ls, m) in
          enumerate([((0, (3, 1)), "D"), ((0, (1, 3)), "P"), ((0, (6, 2, 2, 2)), "*")], start=3)]


def style(name: str, i: int = 0) -> dict:
    return dict(STYLES.get(name) or _SPARE[i % len(_SPARE)], markersize=4)


def plot_errors(report: PredictionReport, path: str, title: str = "") -> str:
    """One PNG, two panels: e(k) and CTE(H) for every model, side by side (log scale), each model
    with its own colour, line style and marker; the float32 floor as a grey band."""
    errors_figure(report, title).savefig(path, dpi=110)
    return path


def errors_figure(report: PredictionReport, title: str = ""):
    """The matplotlib Figure plot_errors saves."""
    from matplotlib.figure import Figure  # lazy heavy dep (only plots need it); object API: no pyplot backend switch

    fig = Figure(figsize=(11, 4.2))
    axes = fig.subplots(1, 2)
    spare = 0
    for name in report.step_error:
        st = style(name, spare)
        spare += name not in STYLES
        label = name + (" (at float32 floor)" if report.at_floor(name) else "")
        axes[0].plot(report.horizons, report.step_error[name], label=label, **st)
        axes[1].plot(report.horizons, report.cte[name], label=label, **st)
    values = np.concatenate([np.ravel(v) for v in report.step_error.values()] + [report.floor])
    values = values[np.isfinite(values) & (values > 0)]
    bottom = values.min() / 10 if len(values) else 0.0
    for ax, floor in ((axes[0], report.floor), (axes[1], report.floor_cte)):
        ax.fill_between(report.horizons, np.full_like(floor, bottom), floor, color="0.85", label="below float32 resolution")
    axes[0].set(xlabel="steps ahead k", ylabel="e(k): mean |x̂_k − x_k| (normalised units)",
                title="per-step error e(k)")
    axes[1].set(xlabel="horizon H (steps)", ylabel="CTE(H) (normalised units)", title="CTE(H), thesis Eq. 4.2")
    for ax in axes:
        if len(values):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.suptitle(plain(title) + f"  (normalised observations; {len(report.test_episodes)} test episodes)", fontsize=9)
    fig.tight_layout()
    return fig
