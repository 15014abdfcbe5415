"""How well does each model predict k = 1..H_max steps ahead, open loop, from real states and the
actions actually applied? Per-step error e(k) and CTE(H) (thesis Eq. 4.2, from kippo.metrics,
the one definition) for the learned model and the baselines, on the same held-out windows.

Windows come from kippo.rollout.build_windows (the trainer's windows): a window starting at t
holds x_t..x_{t+H} and u_t..u_{t+H-1}; step k is masked once the episode has ended, so no window
crosses an episode boundary. Episodes are split in order: the first `train_frac` fit the
baselines, the rest are scored (the learned model is scored on the same test windows)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch

from kippo.metrics import cte_curve, step_errors
from kippo.rollout import build_windows
from koopman_tools.baselines import BASELINES, fit_baselines
from koopman_tools.loading import LoadedModel
from koopman_tools.trajectories import Trajectories

LEARNED = "learned"


@dataclass
class Windows:
    states: np.ndarray  # [N, H+1, d] normalised observations x_t..x_{t+H}
    actions: np.ndarray  # [N, H, A] applied actions u_t..u_{t+H-1}
    mask: np.ndarray  # [N, H]: 1 where x_{t+k} exists in x_t's episode
    episode: np.ndarray  # [N]
    start_step: np.ndarray  # [N]

    def subset(self, rows: np.ndarray) -> "Windows":
        return Windows(self.states[rows], self.actions[rows], self.mask[rows], self.episode[rows], self.start_step[rows])

    def __len__(self) -> int:
        return len(self.episode)


def make_windows(traj: Trajectories, h_max: int, action_key: str = "actions") -> Windows:
    """All H_max-step windows of a rollout (one per step), masked at episode ends.
    action_key "actions" (applied, clipped; default: the input the env executed, what the
    trainer's latent model and the baselines are fitted on) or "policy_actions" (unclipped)."""
    if h_max < 1:
        raise ValueError(f"h_max={h_max}: the horizon must be >= 1")
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64)).unsqueeze(0)  # noqa: E731
    states, acts, mask = build_windows(t(traj.obs), t(traj.next_obs), t(getattr(traj, action_key)),
                                       t(traj.done.astype(np.float64)), h_max)
    return Windows(states[0].numpy(), acts[0].numpy(), mask[0].numpy(), traj.episode.copy(), traj.step.copy())


def split_episodes(n_episodes: int, train_frac: float = 0.7) -> tuple[list[int], list[int]]:
    """First ceil(train_frac * n) episodes for fitting, the rest for scoring (at least one each
    when n >= 2; with one episode both are that episode, and the report says so)."""
    if n_episodes < 1:
        raise ValueError("no episodes to split")
    if not 0 < train_frac < 1:
        raise ValueError(f"train_frac={train_frac}: must be in (0, 1)")
    if n_episodes == 1:
        return [0], [0]
    n_train = min(max(1, math.ceil(train_frac * n_episodes)), n_episodes - 1)
    return list(range(n_train)), list(range(n_train, n_episodes))


def model_errors(model: LoadedModel, w: Windows) -> tuple[np.ndarray, np.ndarray]:
    """Learned model on windows: (e(k) in normalised-observation space after decoding,
    e(k) in latent space against phi_x(x_k)), each [H]."""
    N, H1, d = w.states.shape
    y_hat, x_hat = model.predict(w.states[:, 0], w.actions)
    y_true = model.encode(w.states[:, 1:].reshape(N * (H1 - 1), d)).reshape(N, H1 - 1, -1)
    return step_errors(x_hat, w.states[:, 1:], w.mask), step_errors(y_hat, y_true, w.mask)


@dataclass
class PredictionReport:
    horizons: np.ndarray  # [H] = 1..H_max
    step_error: dict  # name -> e(k) [H], state space (normalised observations)
    cte: dict  # name -> CTE(H) [H]
    latent_step_error: Optional[np.ndarray]  # learned model, latent space
    latent_cte: Optional[np.ndarray]
    n_windows: np.ndarray  # [H]: test windows valid at step k
    train_episodes: list
    test_episodes: list
    notes: list = field(default_factory=list)

    def table(self) -> dict:
        """name -> headline numbers: e(1), e(H_max), CTE(H) at H = 1, 5, 10, 20 and H_max."""
        H = len(self.horizons)
        hs = sorted({h for h in (1, 5, 10, 20) if h <= H} | {H})
        out = {}
        for name, e in self.step_error.items():
            row = {"e(1)": float(e[0]), f"e({H})": float(e[-1])}
            row.update({f"CTE({h})": float(self.cte[name][h - 1]) for h in hs})
            out[name] = row
        if self.latent_step_error is not None:
            row = {"e(1)": float(self.latent_step_error[0]), f"e({H})": float(self.latent_step_error[-1])}
            row.update({f"CTE({h})": float(self.latent_cte[h - 1]) for h in hs})
            out[f"{LEARNED} (latent space)"] = row
        return out

    def to_dict(self) -> dict:
        return {"horizons": self.horizons, "step_error": self.step_error, "cte": self.cte,
                "latent_step_error": self.latent_step_error, "latent_cte": self.latent_cte,
                "n_windows": self.n_windows, "train_episodes": self.train_episodes,
                "test_episodes": self.test_episodes, "table": self.table(), "notes": self.notes}


def evaluate_predictions(model: LoadedModel, traj: Trajectories, h_max: int = 20, train_frac: float = 0.7,
                         baselines: Sequence[str] = BASELINES, action_key: str = "actions",
                         **baseline_kw) -> tuple[PredictionReport, dict]:
    """Fit the baselines on the training episodes, score them and (for KIPPO checkpoints) the
    learned model on the test windows. Returns (report, fitted baselines by name)."""
    train, test = split_episodes(traj.n_episodes, train_frac)
    notes = []
    if train == test:
        notes.append("only one episode: the baselines are scored on the episode they were fitted on")
    w_all = make_windows(traj, h_max, action_key)
    w = w_all.subset(np.isin(w_all.episode, test))
    step_err, fitted = {}, {}
    if model.has_latent_model:
        e_x, e_y = model_errors(model, w)
        step_err[LEARNED] = e_x
    else:
        e_y = None
        notes.append("no latent model (PPO-baseline checkpoint): only the baselines are scored")
    if baselines:
        fitted = fit_baselines(traj, train, list(baselines), **baseline_kw)
        for name, b in fitted.items():
            step_err[name] = step_errors(b.rollout(w.states[:, 0], w.actions), w.states[:, 1:], w.mask)
    n_windows = w.mask.sum(0).astype(np.int64)
    if (n_windows == 0).any():
        k = int(np.argmax(n_windows == 0)) + 1
        notes.append(f"no test episode lasts {k} steps past a window start: e(k) and CTE(H) are NaN from k = {k}")
    return PredictionReport(
        horizons=np.arange(1, h_max + 1), step_error=step_err, cte={k: cte_curve(v) for k, v in step_err.items()},
        latent_step_error=e_y, latent_cte=None if e_y is None else cte_curve(e_y), n_windows=n_windows,
        train_episodes=train, test_episodes=test, notes=notes), fitted


def plot_errors(report: PredictionReport, path: str, title: str = "") -> str:
    """One PNG, two panels: e(k) and CTE(H) for every model, side by side (log scale)."""
    from matplotlib.figure import Figure  # object API: never switches a notebook's pyplot backend

    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for i, name in enumerate(report.step_error):
        # dashes keep coinciding curves visible (full-rank DMDc equals EDMDc with Identity)
        style = dict(lw=2.5, color="k") if name == LEARNED else dict(lw=1.3, color=f"C{i}", ls="-:--"[i % 3])
        axes[0].plot(report.horizons, report.step_error[name], marker=".", label=name, **style)
        axes[1].plot(report.horizons, report.cte[name], marker=".", label=name, **style)
    values = np.concatenate([np.ravel(v) for v in report.step_error.values()]) if report.step_error else np.zeros(0)
    values = values[np.isfinite(values)]
    for ax, lab in zip(axes, ("per-step error e(k) = mean |x̂_k − x_k|", "CTE(H), thesis Eq. 4.2")):
        ax.set(xlabel="steps ahead" if "e(k)" in lab else "horizon H", title=lab)
        if len(values) and values.min() > 0:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle(title + f"  (normalised observations; {len(report.test_episodes)} test episodes)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
