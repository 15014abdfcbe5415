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

A stop request is SIGINT, as Ctrl-C: the trainer saves its checkpoints at its last completed
iteration and returns. When a worker fails, every other running worker is asked to stop. A
Ctrl-C in the parent is forwarded to every worker. The terminal's Ctrl-C reaches the workers too,
so a worker takes the first stop request and ignores the others: the save the first one starts is
never cut short by a second. A second Ctrl-C in the parent stops waiting for the workers (they
are terminated after a few seconds).
"""

from __future__ import annotations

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

    def __init__(self, conn):
        self.conn, self.sending, self.held, self.stopping = conn, False, False, False
        # installed even when the parent ignores SIGINT (a background job passes SIG_IGN on to its
        # children): the parent's stop request must reach the trainer
        signal.signal(signal.SIGINT, self._on_sigint)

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


def _worker_main(target: Target, args: tuple, conn) -> None:
    """A worker process: target(channel, *args), then its last word."""
    channel = Channel(conn)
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
                # made one at a time: a forked worker inherits no other worker's end
                conn, child = self.ctx.Pipe()
                p = self.ctx.Process(target=_worker_main, args=(target, args, child), name=f"{self.name}{j}")
                p.start()
                child.close()  # the worker holds the only other end: its exit is this end's end of file
                self.procs[j], self.conns[j] = p, conn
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
