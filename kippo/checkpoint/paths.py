"""Where a checkpoint lives: <run_dir>/checkpoints/latest.pt, a run directory, or a shipped
agent's name (`zoo:ENV[/ALGO]`); and the temp files a killed writer left behind."""

from __future__ import annotations

import glob
import os
from typing import Optional

from kippo import zoo
from kippo.checkpoint.format import CHECKPOINT_NAME
from kippo.errors import CheckpointError, ConfigError
from kippo.run.locking import is_held_here


def checkpoint_path(run_dir: str) -> str:
    return os.path.join(run_dir, "checkpoints", CHECKPOINT_NAME)


def _owner_dir(checkpoint: str) -> str:
    """<run_dir> of <run_dir>/checkpoints/<file>: the directory whose holder writes the file."""
    return os.path.dirname(os.path.dirname(os.path.abspath(checkpoint)))


def remove_orphan_temps(run_dir: str) -> list[str]:
    """Delete the temp files (`.tmp-*`, kippo.run.atomic) a killed writer left in a run directory and
    its checkpoints/ folder. Only the process holding the run directory (kippo.run.locking) does this:
    a temp file there can then be nobody else's write in progress. Returns what was removed."""
    if not is_held_here(run_dir):
        return []
    removed = []
    for pattern in (os.path.join(run_dir, ".tmp-*"), os.path.join(run_dir, "checkpoints", ".tmp-*")):
        for p in glob.glob(pattern):
            try:
                os.unlink(p)
                removed.append(p)
            except (FileNotFoundError, IsADirectoryError):
                pass
    return removed


def resolve_path(path: str) -> str:
    """A checkpoint file, a run directory (-> its checkpoints/latest.pt) or a shipped agent's
    name (`zoo:Hopper-v4`, `zoo:Hopper-v4/ppo`)."""
    if zoo.is_name(path):
        return zoo.resolve(path)
    if os.path.isdir(path):
        p = checkpoint_path(path)
        if not os.path.exists(p):
            raise CheckpointError(f"{path!r} is a directory without {os.path.join('checkpoints', CHECKPOINT_NAME)}: "
                                  "pass a kippo run directory (runs/...) or a .pt checkpoint file")
        return p
    if not os.path.exists(path):
        raise CheckpointError(f"no such checkpoint or run directory: {path!r}; pass a kippo run directory (runs/...) "
                              "or a .pt checkpoint file")
    return path


def run_dir_of(path: str) -> Optional[str]:
    """The run directory a checkpoint path (file or run directory) belongs to, or None for a file
    outside a run's checkpoints/ or a shipped agent (where no latent_history.npz is to be found)."""
    if zoo.is_name(path):
        return None
    if os.path.isdir(path):
        return os.path.abspath(path)
    parent = os.path.dirname(os.path.abspath(path))
    return os.path.dirname(parent) if os.path.basename(parent) == "checkpoints" else None


def resume_target(path: str) -> tuple[str, str]:
    """(run directory, checkpoint file) for `kippo train --resume PATH`: a run directory, or a
    checkpoint in a run directory's checkpoints/ folder. Anything else is refused: resuming writes
    config.json, metrics.csv and checkpoints/ into the run directory, which for a loose file would
    be whatever folder lies two levels up."""
    if os.path.isdir(path):
        return os.path.abspath(path), resolve_path(path)
    if not os.path.exists(path):
        raise CheckpointError(f"--resume {path!r}: no such run directory or checkpoint")
    parent = os.path.dirname(os.path.abspath(path))
    if os.path.basename(parent) != "checkpoints":
        raise ConfigError(f"--resume {path!r}: not in a run directory's checkpoints/ folder; --resume takes a run "
                          "directory (RUN or RUN/checkpoints/latest.pt); evaluate a loose file with kippo eval")
    return os.path.dirname(parent), path
