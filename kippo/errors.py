"""The errors kippo raises for bad input, each with a one-line message that names the problem
and the fix; the CLI prints that line (no traceback). Here, below every other module, so any
layer can raise them without importing the one that owns the input."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field and the fix."""


class EnvError(ValueError):
    """The environment id cannot be trained here; the message says why and what to do."""


class CheckpointError(ValueError):
    """The file is missing, is not a kippo checkpoint, has another format version, is incomplete,
    or would run code; the message (one line) says which and what to do."""


class DiskFullError(CheckpointError):
    """No space left while writing a checkpoint; the previous one (if any) is unchanged."""


def first_line(e: BaseException | str, limit: int = 200) -> str:
    """The first non-empty line of an exception's text (or its type name), cut to `limit`
    characters: third-party messages can span many lines (yaml, torch), and kippo's errors are
    one line."""
    text = str(e) if not isinstance(e, str) else e
    line = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    if not line and isinstance(e, BaseException):
        line = type(e).__name__
    return line if len(line) <= limit else line[:limit - 3] + "..."


class DivergenceError(RuntimeError):
    """A loss became NaN or Inf; the last good checkpoint is kept."""
