"""`kippo view RUN_DIR --follow`: watch a run that is still training. A thread polls the
checkpoint file (its mtime, size and inode: the trainer replaces it by a rename, so any new
checkpoint changes them); when one lands with another iteration it loads it, rolls it out (off
the render thread: the old rollout plays on meanwhile) and hands both to Viewer.reload.

Polling rather than inotify: it works the same on every filesystem (NFS, a bind mount, macOS)
and a checkpoint lands every few seconds at most, so a second's delay is the whole cost."""

from __future__ import annotations

import os
import threading
import time
import traceback
from typing import Callable, Optional

from kippo.errors import CheckpointError
from kippo.checkpoint import checkpoint_path, resolve_path
from viz import data as vdata


def file_stamp(path: str) -> Optional[tuple[int, int, int]]:
    """(mtime_ns, size, inode) of the file, None while it does not exist."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return st.st_mtime_ns, st.st_size, st.st_ino


def wait_for_checkpoint(run_dir: str, interval: float = 1.0, say: Callable[[str], None] = print) -> str:
    """The run's checkpoint path once it exists (a run started moments ago has none yet)."""
    path = checkpoint_path(run_dir)
    if not os.path.exists(path):
        say(f"kippo view: waiting for the first checkpoint of {run_dir} (Ctrl+C to stop)")
        while not os.path.exists(path):
            time.sleep(interval)
    return path


class CheckpointFollower:
    """Reloads `viewer` whenever the checkpoint at `path` changes to another iteration.
    rollout(model) -> Trajectories is what `kippo view` ran for the first checkpoint."""

    def __init__(self, viewer, path: str, rollout: Callable, interval: float = 1.0, allow_env_module=()):
        self.viewer, self.rollout, self.interval = viewer, rollout, float(interval)
        self.allow_env_module = tuple(allow_env_module)  # the user's opt-in holds for the newer checkpoints too
        self.path = resolve_path(path)
        self.iteration = int(viewer.model.ckpt["iteration"])
        self._stamp = file_stamp(self.path)
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self.checks = 0
        self._say(f"following: iteration {self.iteration} on screen; checking for a newer checkpoint "
                  f"every {self.interval:g} s")

    def _say(self, text: str) -> None:
        self.viewer.follow_md.content = f"<small>{text}</small>"

    def start(self) -> "CheckpointFollower":
        self._thread = threading.Thread(target=self._run, name="kippo-view-follow", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.checks += 1
            try:
                self.check()
            except Exception as e:  # noqa: BLE001 - shown; the next change is tried again
                self.viewer.errors.append(traceback.format_exc())
                self._say(f"could not show the newer checkpoint ({type(e).__name__}: {e}); still following")

    def check(self) -> bool:
        """One poll: True when a newer checkpoint was swapped in."""
        stamp = file_stamp(self.path)
        if stamp is None or stamp == self._stamp:
            return False
        try:
            model = vdata.load_model(self.path, self.allow_env_module)
        except CheckpointError:
            return False  # not readable yet (a non-atomic copy in progress): the stamp will change again
        self._stamp = stamp
        it = int(model.ckpt["iteration"])
        if it == self.iteration:
            return False
        self._say(f"iteration {it} landed: rolling it out…")
        t0 = time.monotonic()
        traj = self.rollout(model)
        if self._stop.is_set() or self.viewer.stopped:
            return False
        self.viewer.reload(model, traj)
        self.iteration = it
        self._say(f"following: iteration {it} on screen (reloaded in {time.monotonic() - t0:.1f} s, "
                  f"{time.strftime('%H:%M:%S')}); checking every {self.interval:g} s")
        return True
