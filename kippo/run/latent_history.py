"""The latent model's history over a training: one small record per iteration (K's eigenvalues,
spectral radius, eigenvalues outside the unit circle, CTE, EWMA) in <run_dir>/latent_history.npz.

Why a file of its own: a checkpoint holds only the latest K, so how the spectrum *emerged* (when
the eigenvalues settle, whether the unstable modes are there from the start) is lost without it;
metrics.csv has the scalars but not the eigenvalues, and its columns are fixed for old runs. The
format is documented with the checkpoint's, in kippo.checkpoint's docstring.

The file is rewritten whole (kippo.run.atomic: temp file + rename) just before each checkpoint, with
every iteration up to the checkpoint's, so a reader (`kippo view --follow`) sees a complete file
that reaches the checkpoint it is about to load. A crash between the two writes can leave records
past the checkpoint; a resume drops them (as metrics.csv's rows). Size: 8 bytes per eigenvalue
(complex64) and 48 per record, so a 48-dim latent over 1M steps at 2048 steps per iteration (488
iterations) takes about 0.2 MB. It is output only: nothing in training reads it back.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, fields
from typing import Optional

import numpy as np

from kippo.run.atomic import atomic_open

HISTORY_NAME = "latent_history.npz"
FORMAT = "kippo-latent-history"
FORMAT_VERSION = 1
UNIT_CIRCLE_TOL = 1e-9  # |lambda| > 1 + tol is outside (koopman_tools.spectrum's tolerance)


def history_path(run_dir: str) -> str:
    return os.path.join(run_dir, HISTORY_NAME)


def eigen_summary(K: Optional[np.ndarray]) -> tuple[np.ndarray, float, int]:
    """(eigenvalues sorted by |lambda| descending then Im descending, as koopman_tools.spectrum
    sorts them; spectral radius; number outside the unit circle). K None (PPO): ([], NaN, 0)."""
    if K is None:
        return np.zeros(0, np.complex64), float("nan"), 0
    lam = np.linalg.eigvals(np.asarray(K, dtype=np.float64))
    lam = lam[np.lexsort((-lam.imag, -np.abs(lam)))]
    mag = np.abs(lam)
    return lam.astype(np.complex64), float(mag.max(initial=0.0)), int((mag > 1 + UNIT_CIRCLE_TOL).sum())


@dataclass
class LatentHistory:
    """The records of one run, oldest first (N records; L eigenvalues each, L = 0 for PPO)."""

    iteration: np.ndarray  # [N] int64
    global_step: np.ndarray  # [N] int64
    eigenvalues: np.ndarray  # [N, L] complex64, each row sorted as eigen_summary sorts
    spectral_radius: np.ndarray  # [N] float64 (NaN without a latent model)
    unstable: np.ndarray  # [N] int64: eigenvalues with |lambda| > 1 + 1e-9
    cte: np.ndarray  # [N] float64, the iteration's CTE (NaN without a latent model)
    ewma: np.ndarray  # [N] float64, EWMA of the episodic return (NaN before the first episode)

    @classmethod
    def empty(cls, latent_dim: int = 0) -> "LatentHistory":
        i, f = np.zeros(0, np.int64), np.zeros(0, np.float64)
        return cls(i, i.copy(), np.zeros((0, latent_dim), np.complex64), f, i.copy(), f.copy(), f.copy())

    def __len__(self) -> int:
        return len(self.iteration)

    def select(self, keep: np.ndarray) -> "LatentHistory":
        return LatentHistory(**{f.name: getattr(self, f.name)[keep] for f in fields(self)})

    def upto(self, iteration: int) -> "LatentHistory":
        """The records of iterations <= `iteration` (what a checkpoint at that iteration had seen)."""
        return self.select(self.iteration <= int(iteration))

    @classmethod
    def from_records(cls, records: list[dict], latent_dim: int = 0) -> "LatentHistory":
        if not records:
            return cls.empty(latent_dim)
        out = cls.empty(len(records[0]["eigenvalues"]))
        return cls(**{f.name: np.asarray([r[f.name] for r in records], getattr(out, f.name).dtype).reshape(
            (len(records),) + getattr(out, f.name).shape[1:]) for f in fields(cls)})

    def records(self) -> list[dict]:
        return [{f.name: getattr(self, f.name)[i] for f in fields(self)} for i in range(len(self))]


def write(run_dir: str, history: LatentHistory) -> None:
    """Replace the run's history file atomically."""
    with atomic_open(history_path(run_dir), "wb") as f:
        np.savez(f, format=np.array(FORMAT), format_version=np.array(FORMAT_VERSION),
                 **{fl.name: getattr(history, fl.name) for fl in fields(history)})


def read(run_dir: str) -> Optional[LatentHistory]:
    """The run's history, or None when it has none (a run from before the history existed, or a
    checkpoint file outside a run directory). Raises ValueError for a file of another format."""
    path = history_path(run_dir)
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z.get("format", "")) != FORMAT or int(z.get("format_version", -1)) != FORMAT_VERSION:
                raise ValueError(f"{path!r} is not a kippo latent history (format version {FORMAT_VERSION})")
            return LatentHistory(**{f.name: z[f.name] for f in fields(LatentHistory)})
    except (zipfile.BadZipFile, EOFError, KeyError, TypeError) as e:  # truncated or foreign: one kind of error
        raise ValueError(f"{path!r} is not a readable kippo latent history ({type(e).__name__}: {e})") from None


class HistoryWriter:
    """The trainer's side: one per run directory. On a resume it keeps the records up to the
    checkpoint's iteration (and rewrites the file at once if it had more), so the history never
    repeats an iteration; a fresh run starts an empty one (a stale file is replaced at the first
    checkpoint)."""

    def __init__(self, run_dir: str, resume_iteration: int = 0):
        self.run_dir = run_dir
        self.records: list[dict] = []  # a list, not arrays: appending stays O(1) per iteration
        if resume_iteration:
            try:
                old = read(run_dir)
            except (ValueError, OSError):
                old = None  # unreadable: start again from the resumed iteration
            if old is not None:
                kept = old.upto(resume_iteration)
                self.records = kept.records()
                if len(kept) != len(old):
                    write(run_dir, kept)

    def record(self, row: dict, K: Optional[np.ndarray]) -> dict:
        """Record a metrics row's iteration (with K of that iteration); returns the scalars for
        TensorBoard: {"spectral_radius", "unstable_eigenvalues"} (None without a latent model)."""
        lam, radius, unstable = eigen_summary(K)
        if self.records and len(self.records[-1]["eigenvalues"]) != len(lam):
            raise ValueError(f"{self.run_dir}: the latent dimension changed from "
                             f"{len(self.records[-1]['eigenvalues'])} to {len(lam)}")
        nan = float("nan")
        cte, ewma = row.get("cte"), row.get("ewma_return")
        self.records.append({"iteration": int(row["iteration"]), "global_step": int(row["global_step"]),
                             "eigenvalues": lam, "spectral_radius": radius, "unstable": unstable,
                             "cte": nan if cte is None else float(cte), "ewma": nan if ewma is None else float(ewma)})
        if K is None:
            return {"spectral_radius": None, "unstable_eigenvalues": None}
        return {"spectral_radius": radius, "unstable_eigenvalues": unstable}

    def save(self, iteration: int) -> None:
        """Write the records up to `iteration` (the checkpoint about to be saved)."""
        write(self.run_dir, LatentHistory.from_records([r for r in self.records if r["iteration"] <= iteration]))
