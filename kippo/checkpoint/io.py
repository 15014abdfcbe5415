"""Writing and reading a checkpoint: atomic saves, and the one `load` every reader goes through
(weights-only, format and version, `validate`, env ids vetted)."""

from __future__ import annotations

import errno
import io
import os
import re

import torch

from kippo.checkpoint.format import FORMAT, FORMAT_VERSION
from kippo.checkpoint.paths import _owner_dir, remove_orphan_temps, resolve_path
from kippo.checkpoint.validate import check_env_ids, validate
from kippo.errors import CheckpointError, DiskFullError, first_line
from kippo.run.atomic import atomic_open


def save(payload: dict, path: str) -> None:
    """Atomic write: a crash mid-write leaves the previous checkpoint intact. The payload is
    serialised in memory first, so a full disk shows as the write's own OSError (ENOSPC), raised
    as DiskFullError, never as torch's "unexpected pos" from inside its zip writer."""

    buf = io.BytesIO()
    torch.save(payload, buf)
    try:
        with atomic_open(path, "wb") as f:
            f.write(buf.getbuffer())
    except OSError as e:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        kept = "no checkpoint had been written there yet"
        if os.path.exists(path):
            try:
                kept = f"the previous one there (iteration {torch.load(path, weights_only=True)['iteration']}) is kept"
            except Exception:  # noqa: BLE001 - only for the message
                kept = "the previous one there is kept unchanged"
        raise DiskFullError(f"no space left on the device while writing {path!r} ({len(buf.getbuffer())} bytes); "
                            f"{kept}. Free some space, then continue with kippo train --resume "
                            f"{_owner_dir(path)}") from None
    remove_orphan_temps(_owner_dir(path))


def _why_unreadable(e: Exception) -> tuple[bool, str]:
    """(whether the file pickles code, detail) for a failed torch.load(weights_only=True), from
    its message but never quoting torch's own advice, which suggests weights_only=False: the one
    thing a user must not do with a file from elsewhere. Every object other than tensors and
    plain values is pickled as a GLOBAL (a callable to import and call), which is what it names."""
    text = str(e)
    m = re.search(r"GLOBAL\s+(\S+)", text)  # "Unsupported global: GLOBAL x" and "unsupported GLOBAL x whose module"
    if m:
        return True, m.group(1).rstrip(".,;:")
    if "eights only" in text or "weights_only" in text:
        m = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\n\n|$)", text, re.S)
        return False, first_line(m.group(1), 120) if m else "refused by torch.load's weights-only reader"
    return False, f"{type(e).__name__}: {first_line(e, 120)}"


def _read(p: str, map_location: str) -> dict:
    if os.path.getsize(p) == 0:
        raise CheckpointError(f"{p!r} is empty (0 bytes), not a checkpoint; pass the checkpoints/latest.pt of a "
                              "kippo run (a killed save never leaves one: look for an earlier copy)")
    try:
        return torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - truncated zip, garbage bytes, pickled code: torch raises many kinds
        code, detail = _why_unreadable(e)
    if code:
        raise CheckpointError(f"{p!r} holds pickled Python code or objects ({detail}), which could run code when "
                              "loaded: refused. A kippo checkpoint holds only tensors and plain values; do not "
                              "load this file with weights_only=False")
    raise CheckpointError(f"{p!r} is not a readable kippo checkpoint ({detail}); it may be truncated or not a "
                          "checkpoint at all: pass the checkpoints/latest.pt of a kippo run")


def load(path: str, map_location: str = "cpu", allow_env_module=()) -> dict:
    """Load, validate (`validate`) and vet (env id) a checkpoint, file or run directory, with
    weights_only=True. `allow_env_module`: module names an env id `mod:Env-v0` may import."""
    p = resolve_path(path)
    ckpt = _read(p, map_location)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{p!r} is a torch file but not a kippo checkpoint (no format={FORMAT!r} field); "
                              "pass the checkpoints/latest.pt of a kippo run")
    v = ckpt.get("format_version")
    if v != FORMAT_VERSION or type(v) is not int:
        what = f"{v!r} ({type(v).__name__})" if type(v) is not int else repr(v)
        raise CheckpointError(f"{p!r} has checkpoint format version {what}; this kippo reads version "
                              f"{FORMAT_VERSION} (int). Use the kippo version that wrote it, or retrain.")
    validate(ckpt, p)
    check_env_ids(ckpt, p, allow_env_module)
    return ckpt
