"""One writer per directory: the lock every writer of a run or experiment directory takes.

`hold(directory, what)` takes an OS-level lock (fcntl.flock, exclusive, non-blocking) on
`<directory>/.kippo.lock` and writes the holder's pid and command into it. The kernel drops the
lock when the holding process ends, however it ends (SIGKILL included), so there is never a stale
lock to clear by hand; a second process gets BusyError naming the holder's pid.

Within one process the lock is re-entrant (counted per directory): an experiment holding its
seed directories calls `kippo.training.train`, which takes the same locks again. Forked worker
processes inherit the open lock file, so a directory stays held while any of them still runs.
Spawned processes (experiments' --jobs, Ray trials) do not inherit it (the descriptor is
close-on-exec): each takes the locks of the directories it writes itself. Nothing may delete a held
directory's lock file (`clear_directory` keeps it): a second writer would lock a new file while
the first still writes.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import sys
import time
from typing import Iterator

from kippo.errors import ConfigError

LOCK_NAME = ".kippo.lock"

_held: dict[str, list] = {}  # realpath -> [fd, count] (this process)


class BusyError(ConfigError):
    """Another process holds the directory (a ConfigError: `kippo` prints it with exit status 2)."""


def _key(directory: str) -> str:
    return os.path.realpath(directory)


def holder(directory: str) -> str:
    """What the lock file says about its holder ('pid 123, kippo train'), or '' when unknown."""
    try:
        with open(os.path.join(directory, LOCK_NAME), encoding="utf-8", errors="replace") as f:
            return f.read(200).strip()
    except OSError:
        return ""


def acquire(directory: str, what: str) -> None:
    """Lock `directory` (created if missing) for this process; BusyError if another holds it.
    `what` names the directory in the message (e.g. "run directory")."""
    if _key(directory) in _held:
        _held[_key(directory)][1] += 1
        return
    try:
        os.makedirs(directory, exist_ok=True)
        # O_NOFOLLOW: a run directory from elsewhere may hold a .kippo.lock that links to a file of
        # the user's, which locking would then truncate
        fd = os.open(os.path.join(directory, LOCK_NAME), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o666)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise ConfigError(f"{what} {directory!r}: its {LOCK_NAME} is a symbolic link, not kippo's lock file; "
                              f"delete it (rm {os.path.join(directory, LOCK_NAME)}) and run again") from None
        if isinstance(e, (FileExistsError, NotADirectoryError)):
            raise ConfigError(f"{what} {directory!r}: a file is in the way (not a directory); choose another "
                              "directory") from None
        if isinstance(e, PermissionError):
            raise ConfigError(f"{what} {directory!r}: no permission to write there ({e.strerror}); choose a "
                              "directory you can write") from None
        raise
    key = _key(directory)  # after makedirs: the directory's real path, symlinks resolved
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            who = _holder_named(directory) or "pid unknown"
            raise BusyError(f"{what} {directory!r} is in use by another kippo process ({who}); wait for it "
                            "to finish or stop it, or choose another directory") from None
        raise
    os.ftruncate(fd, 0)
    prog = os.path.basename(sys.argv[0] or "")
    cmd = " ".join(["kippo"] + sys.argv[1:2]) if prog in ("kippo", "cli.py") else \
        (prog if prog and prog != "-c" else "python")
    os.write(fd, f"pid {os.getpid()}, {cmd}\n".encode())
    _held[key] = [fd, 1]


def _holder_named(directory: str, patience_s: float = 2.0) -> str | None:
    """The holder's line, waiting a moment if it is empty: the holder writes it just after taking
    the flock, and a second process refused in between would otherwise name nobody."""
    deadline = time.monotonic() + patience_s
    while True:
        who = holder(directory)
        if who or time.monotonic() > deadline:
            return who
        time.sleep(0.01)


def release(directory: str) -> None:
    key = _key(directory)
    entry = _held.get(key)
    if entry is None:
        return
    entry[1] -= 1
    if entry[1] == 0:
        del _held[key]
        os.close(entry[0])  # closing the last descriptor drops the flock


def is_held_here(directory: str) -> bool:
    return _key(directory) in _held


@contextlib.contextmanager
def hold(directories, what: str = "directory") -> Iterator[None]:
    """`with hold([d1, d2], "run directory"):` every directory locked for the block; all or none."""
    if isinstance(directories, (str, os.PathLike)):
        directories = [directories]
    directories = list(dict.fromkeys(os.fspath(d) for d in directories))
    taken: list[str] = []
    try:
        for d in directories:
            acquire(d, what)
            taken.append(d)
        yield
    finally:
        for d in reversed(taken):
            release(d)


def clear_directory(directory: str) -> None:
    """Delete everything in a directory this process holds, except its lock file (deleting that
    would let a second writer lock a new file while this one still writes)."""
    if not is_held_here(directory):
        raise RuntimeError(f"clear_directory({directory!r}): lock it first (kippo.run.locking.hold)")
    for name in os.listdir(directory):
        if name == LOCK_NAME:
            continue
        p = os.path.join(directory, name)
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p)
        else:
            os.unlink(p)
