"""One supervisor for kippo's worker processes (`kippo train --workers`, experiments' `--jobs`).

Every worker has a pipe of its own to the parent. `Channel.send` writes the whole message before
it returns (no feeder thread), so whatever a worker said before it died reaches the parent, in
order, before the pipe's end of file; that end of file says the worker is gone, its exit code
how. A worker's last word is one of

    ("finished", value)                      its target returned `value`
    ("interrupted", None)                    it stopped on a stop request before its target returned
    ("error", (text, traceback, exception))  its target raised (exception: None where it does not pickle)

and every message before it is the caller's (`on_message`). A worker that exits without a last
word died (segfault, OOM killer, os._exit): a failure, unless it had been asked to stop and exits
as an uncaught KeyboardInterrupt does (1) or by the signal (-2): stopped while still importing.

`start_worker` starts one such worker; `Supervisor` starts and waits for a set of them, and
kippo.training.spare_core starts its helper with it (a worker that ignores SIGINT and dies with
its parent).

A stop request is SIGINT, as Ctrl-C: the trainer saves its checkpoints at its last completed
iteration and returns. When a worker fails, every other running worker is asked to stop. A
Ctrl-C in the parent is forwarded to every worker. The terminal's Ctrl-C reaches the workers too,
so a worker takes the first stop request and ignores the others: the save the first one starts is
never cut short by a second. A second Ctrl-C in the parent stops waiting for the workers (they
are terminated after a few seconds).
"""

from __future__ import annotations

import ctypes
import os
import pickle
import signal
import threading
import traceback
import warnings
from dataclasses import dataclass, field
from multiprocessing import connection as mp_connection
from typing import Any, Callable, Optional

import gymnasium  # noqa: F401 - its import resets the DeprecationWarning filter: imported before a worker sets it

Target = Callable[..., Any]  # target(channel, *args), run in the worker


class Channel:
    """A worker's end of its pipe. The first stop request (SIGINT) raises KeyboardInterrupt; one
    that arrives while a message is being written is held until the write is done, then raised (a
    KeyboardInterrupt half-way through a write would leave the parent a torn message). Later
    requests are ignored."""

    def __init__(self, conn, stop_on_sigint: bool = True):
        self.conn, self.sending, self.held, self.stopping = conn, False, False, False
        # installed even when the parent ignores SIGINT (a background job passes SIG_IGN on to its
        # children): the parent's stop request must reach the trainer. A worker that is not to
        # stop on it (a helper whose parent ends it) ignores it.
        signal.signal(signal.SIGINT, self._on_sigint if stop_on_sigint else signal.SIG_IGN)

    def _on_sigint(self, signum, frame) -> None:
        if self.stopping:
            return
        if self.sending:
            self.held = True
        else:
            self.stop()

    def stop(self) -> None:
        """Stop as a stop request does: KeyboardInterrupt, and no further stop requests."""
        self.stopping = True
        raise KeyboardInterrupt

    def send(self, kind: str, payload: Any = None) -> None:
        self.sending = True
        try:
            self.conn.send((kind, payload))
        finally:
            self.sending = False
        if self.held:
            self.stop()

    def recv(self) -> Any:
        """The parent's next word (Supervisor.tell)."""
        return self.conn.recv()

    def last_word(self, kind: str, payload: Any) -> None:
        self.stopping = True  # one stop is enough: the last word must get through
        self.conn.send((kind, payload))


def start_worker(ctx, target: Target, args: tuple, name: str, *, stop_on_sigint: bool = True,
                 die_with_parent: bool = False, daemon: bool = False):
    """One worker process running target(channel, *args), then its last word; returns (the
    process, the parent's end of its pipe). stop_on_sigint=False: it ignores SIGINT (its parent
    ends it); die_with_parent: Linux kills it when its parent dies (a SIGKILLed trainer leaves no
    helper behind holding its run directory's lock)."""
    conn, child = ctx.Pipe()
    # a forked worker holds a copy of the parent's end too: it closes it, so that the parent's
    # exit is an end of file for it (spawned workers inherit nothing)
    inherited = conn if ctx.get_start_method() == "fork" else None
    p = ctx.Process(target=_worker_main, args=(target, args, child, stop_on_sigint, die_with_parent, inherited),
                    name=name, daemon=daemon)
    p.start()
    child.close()  # the worker holds the only other end: its exit is this end's end of file
    return p, conn


def _die_with_parent() -> None:
    """Linux's PR_SET_PDEATHSIG: this process gets SIGKILL when the process that forked it dies."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - not glibc: the pipe's EOF still ends it
        pass


def _worker_main(target: Target, args: tuple, conn, stop_on_sigint: bool = True, die_with_parent: bool = False,
                 inherited=None) -> None:
    """A worker process: target(channel, *args), then its last word."""
    if die_with_parent:
        _die_with_parent()
    if inherited is not None:
        inherited.close()
    channel = Channel(conn, stop_on_sigint)
    warnings.simplefilter("ignore", DeprecationWarning)  # gymnasium's -v4 notices, as in the parent
    try:
        word = ("finished", target(channel, *args))
    except KeyboardInterrupt:  # a stop request: the trainer saved its checkpoints
        word = ("interrupted", None)
    except BaseException as e:  # noqa: BLE001 - handed to the parent, which reports it
        channel.stopping = True  # a stop request must not cut the report short
        word = ("error", (f"{type(e).__name__}: {e}", traceback.format_exc(), _portable(e)))
    try:
        channel.last_word(*word)
    except OSError:  # the parent is gone: nobody to tell
        pass
    finally:
        conn.close()


def _portable(e: BaseException) -> Optional[BaseException]:
    """The exception, where it survives pickling (the parent can raise it); else None."""
    try:
        pickle.loads(pickle.dumps(e))
    except Exception:  # noqa: BLE001 - e.g. an __init__ that its pickled args do not fit
        return None
    return e


@dataclass
class Failure:
    worker: int
    error: str  # "RuntimeError: ..." or "died with exit code 3"
    trace: str = ""  # the worker's traceback ("" when it died)
    exception: Optional[BaseException] = None  # what it raised, where that pickles

    def as_exception(self, who: str) -> BaseException:
        """What the parent raises for it: the worker's own exception where it pickled, else a
        RuntimeError naming `who` and the worker's error."""
        if self.exception is not None:
            return self.exception
        return RuntimeError(f"{who}: {self.error}")


@dataclass
class Outcome:
    values: dict[int, Any] = field(default_factory=dict)  # worker -> its target's return value
    failures: list[Failure] = field(default_factory=list)  # in the order they were seen
    interrupted: bool = False  # Ctrl-C, or a worker stopped by a request this supervisor did not make


class _CtrlC(Exception):
    """The first Ctrl-C, raised only inside the parent's wait for messages (never mid-message)."""


class Supervisor:
    """`with Supervisor(ctx, name, targets) as sup: outcome = sup.wait(on_message)`: one process
    per (target, args), started on entering; `wait` reads every worker's messages until all have
    exited; leaving stops (SIGINT) and joins whatever still runs."""

    def __init__(self, ctx, name: str, targets: list[tuple[Target, tuple]]):
        self.ctx, self.name, self.targets = ctx, name, targets
        self.procs: dict[int, Any] = {}
        self.conns: dict[int, Any] = {}
        self.exited: set[int] = set()
        self.asked: set[int] = set()  # the workers sent a stop request: their stop is not a failure
        self.outcome = Outcome()
        self.ctrl_c = False
        self.waiting = False

    def __enter__(self) -> "Supervisor":
        try:
            for j, (target, args) in enumerate(self.targets):
                # one at a time: start_worker closes the worker's end here before the next fork,
                # so no worker holds another's (whose exit would then not be an end of file)
                self.procs[j], self.conns[j] = start_worker(self.ctx, target, args, f"{self.name}{j}")
        except BaseException:  # the workers started so far stop
            self.stop_all()
            self._close(patience=5)
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:  # an error here, or a second Ctrl-C: the workers save and stop
            self.stop_all()
        self._close(patience=5 if exc_type is KeyboardInterrupt else 60)

    def _close(self, patience: float) -> None:
        """Join every worker (terminated after `patience` seconds) and close the pipes."""
        for p in self.procs.values():
            p.join(timeout=patience)
            if p.is_alive():
                p.terminate()
                p.join()
        for conn in self.conns.values():
            conn.close()

    def wait(self, on_message: Callable[[int, str, Any], None]) -> Outcome:
        """Hand every message but the last words to on_message(worker, kind, payload), in the
        order each worker sent them, until every worker has exited."""
        open_conns = {conn: j for j, conn in self.conns.items()}
        previous = self._catch_ctrl_c()
        try:
            while open_conns:
                for conn in self._ready(list(open_conns)):
                    j = open_conns[conn]
                    try:
                        kind, payload = conn.recv()
                    except EOFError:  # the worker exited: everything it sent has been read
                        del open_conns[conn]
                        self._exited(j)
                        continue
                    self._handle(j, kind, payload, on_message)
                if self.ctrl_c:
                    self.stop_all()  # forwarded, once each
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
        return self.outcome

    def tell(self, word: Any) -> None:
        """Send `word` to every worker still running (a worker in step waits for it)."""
        for j, conn in self.conns.items():
            if j not in self.exited:
                try:
                    conn.send(word)
                except OSError:  # it is exiting: its end of file comes next
                    pass

    def stop_all(self) -> None:
        """Ask every running worker to stop as Ctrl-C does (once each; they save their checkpoints)."""
        for j, p in self.procs.items():
            # is_alive reaps a worker that has exited, so the pid signalled is still the worker's
            if j not in self.asked and j not in self.exited and p.is_alive():
                try:
                    os.kill(p.pid, signal.SIGINT)
                    self.asked.add(j)
                except ProcessLookupError:
                    pass

    def _handle(self, j: int, kind: str, payload: Any, on_message) -> None:
        if kind == "finished":
            self.outcome.values[j] = payload
        elif kind == "interrupted":
            self.outcome.interrupted |= j not in self.asked  # a stop asked for here is not the user's Ctrl-C
        elif kind == "error":
            self._fail(Failure(j, *payload))
        else:
            on_message(j, kind, payload)
            return
        self.exited.add(j)  # its last word: nothing is sent to it any more

    def _exited(self, j: int) -> None:
        p = self.procs[j]
        p.join()
        said_last = j in self.exited
        self.exited.add(j)
        if said_last:
            return
        # a worker stopped before its loop began (still importing) exits as an uncaught
        # KeyboardInterrupt does (1) or by the signal (-2): that is the stop, not a failure
        if (j in self.asked or self.ctrl_c) and p.exitcode in (1, -signal.SIGINT):
            return
        self._fail(Failure(j, f"died with exit code {p.exitcode}"))

    def _fail(self, failure: Failure) -> None:
        self.outcome.failures.append(failure)
        self.stop_all()  # the others stop as Ctrl-C stops them, keeping what they finished

    def _ready(self, conns: list) -> list:
        try:
            try:
                self.waiting = True
                return mp_connection.wait(conns)
            finally:
                self.waiting = False
        except _CtrlC:  # also when it lands in the finally: the conns still ready are read next time
            return []

    def _catch_ctrl_c(self):
        """Take SIGINT for the wait (the previous handler, to restore; None when it is left as it
        is: not the main thread, or a parent that ignores SIGINT)."""
        if threading.current_thread() is not threading.main_thread():
            return None
        previous = signal.getsignal(signal.SIGINT)
        if previous in (signal.SIG_IGN, None):
            return None
        signal.signal(signal.SIGINT, self._on_sigint)
        return previous

    def _on_sigint(self, signum, frame) -> None:
        if self.ctrl_c:
            raise KeyboardInterrupt  # the second: stop waiting
        self.ctrl_c = self.outcome.interrupted = True
        if self.waiting:
            raise _CtrlC
