"""Writing and reading a checkpoint: atomic saves, and the one `load` every reader goes through
(weights-only, format and version, `validate`, env ids vetted)."""

from __future__ import annotations

import _compat_pickle
import errno
import io
import os
import pickletools
import re
import zipfile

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


def pickled_globals(path: str, limit: int = 64 << 20) -> list[str]:
    """The callables ("module.name") a non-zip pickle file would import, read from its opcodes by
    pickletools, which executes nothing. Why: torch >= 2.16 refuses every file in its legacy
    (non-zip) format before looking inside, so its message no longer names the code a crafted
    file carries; this does, whatever torch's wording. Consecutive pickles (torch's legacy format
    writes several) are all read; STACK_GLOBAL's module and name are the two strings pushed before
    it (memoised strings are looked up). A pickle counts only if it parses to its end (so a text file
    that happens to start like a protocol-0 GLOBAL is not taken for code); unreadable bytes end the scan."""
    with open(path, "rb") as f:
        data = f.read(limit)
    found: list[str] = []
    pos = 0
    while pos < len(data):
        local: list[str] = []  # this pickle's globals, kept only if it parses to its STOP
        strings: list[str] = []  # every string pushed, in order
        memo: dict[int, str] = {}  # memo index -> the string stored there
        n_memo, top = 0, None  # MEMOIZE's next index; the string on top of the stack, if the last push was one
        try:
            for op, arg, at in pickletools.genops(io.BytesIO(data[pos:])):
                if op.name == "GLOBAL":  # protocols 0-3: "module name"
                    mod, name = str(arg).split(" ", 1)  # as Python 3 reads a protocol < 3 name (fix_imports)
                    py3 = (_compat_pickle.IMPORT_MAPPING.get(mod, mod), name)
                    mod, name = _compat_pickle.NAME_MAPPING.get((mod, name), py3)
                    local.append(f"{mod}.{name}")
                elif op.name == "STACK_GLOBAL" and len(strings) >= 2:  # protocol 4+
                    local.append(f"{strings[-2]}.{strings[-1]}")
                elif op.name == "MEMOIZE":
                    if top is not None:
                        memo[n_memo] = top
                    n_memo += 1
                    continue  # the top of the stack stays
                elif op.name in ("PUT", "BINPUT", "LONG_BINPUT"):
                    if top is not None:
                        memo[int(arg)] = top
                    continue
                elif op.name in ("GET", "BINGET", "LONG_BINGET") and int(arg) in memo:
                    top = memo[int(arg)]
                    strings.append(top)
                    continue
                elif isinstance(arg, str) and "UNICODE" in op.name:
                    top = arg
                    strings.append(top)
                    continue
                elif op.name == "STOP":
                    found += local
                    pos += at + 1
                    break
                top = None
            else:
                break
        except Exception:  # noqa: BLE001 - garbage after (or instead of) a pickle: what was read stands
            break
    return list(dict.fromkeys(found))


def _weights_only_allowed() -> set[str]:
    """The globals torch's weights-only reader accepts (tensor rebuilders, OrderedDict, ...), so that
    a legacy file of plain tensors is not described as code. Private torch API: if it moves, fall
    back to torch's and collections' names."""
    try:
        from torch._weights_only_unpickler import _get_allowed_globals  # private: may be gone in another torch

        return set(_get_allowed_globals())
    except Exception:  # noqa: BLE001 - any torch version without it
        return set()


def _is_allowed(name: str, allowed: set[str]) -> bool:
    return name in allowed if allowed else name.startswith(("torch.", "collections.OrderedDict"))


def _why_unreadable(e: Exception, path: str) -> tuple[bool, str]:
    """(whether the file pickles code, detail) for a failed torch.load(weights_only=True), from
    its message but never quoting torch's own advice, which suggests weights_only=False: the one
    thing a user must not do with a file from elsewhere. Every object other than tensors and
    plain values is pickled as a GLOBAL (a callable to import and call), which is what it names;
    for a legacy (non-zip) file, which torch >= 2.16 refuses unread, `pickled_globals` names it."""
    text = str(e)
    m = re.search(r"GLOBAL\s+(\S+)", text)  # "Unsupported global: GLOBAL x" and "unsupported GLOBAL x whose module"
    if m:
        return True, m.group(1).rstrip(".,;:")
    if not zipfile.is_zipfile(path):
        allowed = _weights_only_allowed()
        names = [n for n in pickled_globals(path) if not _is_allowed(n, allowed)]
        if names:
            return True, ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
        if "zipfile format" in text:  # torch >= 2.16 on any legacy file
            return False, "torch's legacy non-zip format, which the weights-only reader refuses; kippo writes zip files"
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
        code, detail = _why_unreadable(e, p)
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
