"""The run's logs: metrics.csv (one row per iteration, METRIC_FIELDS), episodes.csv (one row per
episode), TensorBoard (CleanRL's tags plus koopman/*) and, with --track, the same scalars to
Weights & Biases (kippo.run.tracking), written at iteration boundaries."""

from __future__ import annotations

import csv
import math
import os
from typing import Optional


from kippo.terms import TERMS
from kippo.run.atomic import atomic_open
from kippo.run.results import TrialResult
from kippo.run.tracking import EPISODE_TAGS, WandbRun

METRIC_FIELDS = [
    "iteration", "global_step", "time_s", "sps", "rollout_s", "update_s", "learning_rate", "episodes", "episodic_return",
    "episodic_length", "ewma_return", "pg_loss", "value_loss", "entropy", "old_approx_kl", "approx_kl",
    "clipfrac", "explained_variance", *(t.metric for t in TERMS), "cte",
]

# CleanRL's TensorBoard tags (plus koopman/...)
TB_TAGS = {
    "learning_rate": "charts/learning_rate", "sps": "charts/SPS", "ewma_return": "charts/ewma_return",
    "value_loss": "losses/value_loss", "pg_loss": "losses/policy_loss", "entropy": "losses/entropy",
    "old_approx_kl": "losses/old_approx_kl", "approx_kl": "losses/approx_kl", "clipfrac": "losses/clipfrac",
    "explained_variance": "losses/explained_variance", **{t.metric: f"koopman/{t.metric}" for t in TERMS},
    "cte": "koopman/cte",
    # from K's eigenvalues (kippo.run.latent_history), not in metrics.csv: old runs' columns stay as they are
    "spectral_radius": "koopman/spectral_radius", "unstable_eigenvalues": "koopman/unstable_eigenvalues",
}


def tagged(row: dict) -> dict:
    """A metrics row's scalars by TensorBoard tag (TB_TAGS), without the missing and NaN ones
    (PPO has no koopman/*; an iteration without episodes no return): what TensorBoard and W&B
    both log at the row's global_step."""
    out = {}
    for k, tag in TB_TAGS.items():
        v = row.get(k)
        if v is not None and not (isinstance(v, float) and math.isnan(v)):
            out[tag] = v
    return out


class RunWriter:
    """Appends one row per iteration to metrics.csv, one per episode to episodes.csv, and the same
    to TensorBoard and (`wandb`, with --track) to the trial's W&B run. Rows are written at
    iteration boundaries only, so after a resume the files line up with the checkpoint (rows past
    it are dropped first)."""

    def __init__(self, run_dir: str, tensorboard: bool, resume_iteration: int = 0, wandb: Optional[WandbRun] = None):
        self.run_dir = run_dir
        self.metrics_path = os.path.join(run_dir, "metrics.csv")
        self.episodes_path = os.path.join(run_dir, "episodes.csv")
        keep = lambda r: _iteration(r) is not None and _iteration(r) <= resume_iteration  # noqa: E731
        if resume_iteration:
            _truncate_csv(self.metrics_path, keep)
            _truncate_csv(self.episodes_path, keep)
        # a fresh run starts its files anew (the trainer has checked, under the run directory's
        # lock, that they hold no rows: nothing of an earlier run is dropped)
        self._open(self.metrics_path, METRIC_FIELDS, fresh=not resume_iteration)
        self._open(self.episodes_path, ["iteration", "global_step", "episodic_return", "episodic_length"],
                   fresh=not resume_iteration)
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter  # lazy: ~1 s to import; --no-track-tensorboard skips it
            self.tb = SummaryWriter(os.path.join(run_dir, "tb"), purge_step=None)
        self.wandb = wandb

    @staticmethod
    def _open(path: str, fields: list[str], fresh: bool = False) -> None:
        if fresh or not os.path.exists(path):
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(fields)

    def write(self, row: dict, episodes: list[tuple[int, float, int]]) -> None:
        with open(self.episodes_path, "a", newline="") as f:
            w = csv.writer(f)
            for step, ret, length in episodes:
                w.writerow([row["iteration"], step, f"{ret:.6g}", length])
        with open(self.metrics_path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(k)) for k in METRIC_FIELDS])
        scalars, step = tagged(row), row["global_step"]
        if self.tb is not None:
            for s, ret, length in episodes:
                self.tb.add_scalar(EPISODE_TAGS[0], ret, s)
                self.tb.add_scalar(EPISODE_TAGS[1], length, s)
            for tag, v in scalars.items():
                self.tb.add_scalar(tag, v, step)
        if self.wandb is not None:
            self.wandb.log(scalars, episodes, step)

    def close(self, result: Optional[TrialResult] = None) -> None:
        """End the logs; `result`: the trial's final numbers for its W&B summary (None: an error
        ended the training, and its W&B run ends as failed)."""
        if self.tb is not None:
            self.tb.close()
            self.tb = None
        if self.wandb is not None:
            self.wandb.finish(result)
            self.wandb = None


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _iteration(row: dict) -> Optional[int]:
    """A row's iteration, or None for a row a crash or a full disk cut short (missing cells)."""
    if any(v is None for v in row.values()) or None in row:
        return None
    try:
        return int(row["iteration"])
    except (KeyError, TypeError, ValueError):
        return None


def _truncate_csv(path: str, keep) -> None:
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
        fields = rows[0].keys() if rows else None
    if fields is None:
        return
    with atomic_open(path, newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        w.writeheader()
        w.writerows(r for r in rows if keep(r))


def read_metrics(run_dir: str):
    """metrics.csv as a pandas DataFrame."""
    import pandas as pd  # lazy: readers only; the trainer's processes (one per core) would each carry pandas' ~60 MB
    return pd.read_csv(os.path.join(run_dir, "metrics.csv"))
