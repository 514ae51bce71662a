"""Stopping ``parallelcbf run ...`` on SIGINT (Ctrl-C) or SIGTERM, to the process alone or to
its whole process group.

What is guaranteed: the process exits within 10 s of the first signal (at most ``GRACE_S`` +
about 3.5 s), with status 130 (SIGINT) or 143 (SIGTERM) and one line on stderr saying what was
recorded; no child process is left (the ephemeral Prefect API server that Prefect starts when
``PREFECT_API_URL`` is unset, Dask workers); the run is recorded as ``interrupted`` if its flow
unwinds within ``GRACE_S`` (measured: 0.3-2 s), and is otherwise left ``running``, which
``parallelcbf ledger verify`` and ``parallelcbf report`` then show as stale (its process is
gone); the ledger stays intact and resumable: every batch commits in one transaction behind a
crash-consistent head file, so a signal or a forced exit in the middle of a commit loses at
most that batch (a shard recorded again on resume), never the chain. Rerunning the same
command resumes from the shards already recorded. SIGKILL cannot be handled: such a run stays
``running`` and is reported stale the same way.

How:

* The first SIGINT raises ``RunInterrupted`` (a ``KeyboardInterrupt``) in the main thread,
  where the flow runs; a SIGTERM during a flow raises Prefect's ``TerminationSignal`` (Prefect
  installs its own SIGTERM handler around a flow run). Either unwinds the flow through
  ``tasks.runs.recording_run``, which records the run as ``interrupted``.
* A watchdog thread sees every signal whichever Python handler runs (``signal.set_wakeup_fd``)
  and watches ``tasks.runs.recorded_runs``. Once the run's end is recorded it gives Prefect
  ``SETTLE_S`` to report the flow run's state, then stops the process. If nothing is recorded
  within ``GRACE_S`` of the first signal (the run had not started, or does not unwind), or a
  second Ctrl-C arrives, it stops the process at once.
* Stopping: every descendant process is sent SIGTERM, then SIGKILL after ``KILL_WAIT_S``, and
  reaped; a ledger commit in progress in another thread gets up to ``COMMIT_WAIT_S`` to
  finish; then ``os._exit``. A normal interpreter exit would drain Prefect's events worker,
  which retries for minutes against an API server that is already gone (a process-group
  signal stops it too), and join the worker threads still collecting a shard. From the first
  signal on, this process's stderr is silenced (``--debug`` keeps it), so the line is its only
  output there (Dask worker processes, signalled with the process group, print their own).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import select
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from types import CodeType, FrameType, TracebackType
from typing import NoReturn

from flows.errors import EXIT_SIGINT, EXIT_SIGTERM, debugging
from tasks.runs import recorded_runs

#: after the first signal, how long the run may take to record its end before a forced exit
GRACE_S = 5.0
#: after the interrupted run's end is recorded, how long Prefect may take to report its state
SETTLE_S = 1.5
#: how long children get to exit on SIGTERM before SIGKILL
KILL_WAIT_S = 1.5
#: how long a forced exit waits for a ledger commit in progress to finish
COMMIT_WAIT_S = 1.0

_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_POLL_S = 0.05


class RunInterrupted(KeyboardInterrupt):
    """Raised in the main thread by the first SIGINT or SIGTERM a ``SignalGuard`` handles."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def exit_code(signum: int) -> int:
    """130 for SIGINT, 143 for SIGTERM (128 + the signal's number, as shells report it)."""
    return {signal.SIGINT: EXIT_SIGINT, signal.SIGTERM: EXIT_SIGTERM}.get(
        signal.Signals(signum), 128 + signum)


def _ledger_commit_code() -> set[CodeType]:
    from ledger.headfile import write_head_file
    from ledger.store import Ledger

    return {Ledger._commit.__code__, write_head_file.__code__}


def _committing(codes: set[CodeType]) -> bool:
    """Whether another thread is inside a ledger commit right now."""
    me = threading.get_ident()
    for ident, frame in sys._current_frames().items():
        current: FrameType | None = frame
        while current is not None and ident != me:
            if current.f_code in codes:
                return True
            current = current.f_back
    return False


def _parents() -> dict[int, int] | None:
    """pid -> parent pid of every process, from ``/proc`` (None where there is none)."""
    try:
        entries = os.listdir("/proc")
    except OSError:
        return None
    parents: dict[int, int] = {}
    for entry in entries:
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat", encoding="ascii", errors="replace") as f:
                    fields = f.read().rpartition(")")[2].split()
                parents[int(entry)] = int(fields[1])
            except (OSError, IndexError, ValueError):
                continue
    return parents


def descendants() -> list[int]:
    """Every live descendant process of this one (children first), the ephemeral Prefect
    server included."""
    found: list[int] = []
    parents = _parents()
    if parents is not None:
        children: dict[int, list[int]] = {}
        for pid, parent in parents.items():
            children.setdefault(parent, []).append(pid)
        frontier = [os.getpid()]
        while frontier:
            frontier = [c for p in frontier for c in children.get(p, [])]
            found += frontier
    known = set(found)
    extra = [p.pid for p in multiprocessing.active_children() if p.pid is not None]
    if "prefect.server.api.server" in sys.modules:  # it started an ephemeral API server
        from prefect.server.api.server import SubprocessASGIServer

        servers = [s.server_process for s in list(SubprocessASGIServer._instances.values())]
        extra += [p.pid for p in servers if p is not None and p.poll() is None]
    return found + [pid for pid in extra if pid not in known]


def _alive(pid: int) -> bool:
    try:
        return os.waitpid(pid, os.WNOHANG)[0] != pid  # our child: alive until reaped
    except ChildProcessError:
        pass  # not our child (a grandchild): gone once it is a zombie
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            return f.read().rpartition(")")[2].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True


def stop_children(wait_s: float = KILL_WAIT_S) -> list[int]:
    """SIGTERM every descendant, SIGKILL those left after ``wait_s``, reap them; returns the
    pids that were signalled."""
    pids = descendants()
    for pid in pids:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + wait_s
    left = [pid for pid in pids if _alive(pid)]
    while left and time.monotonic() < deadline:
        time.sleep(_POLL_S)
        left = [pid for pid in left if _alive(pid)]
    for pid in left:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 0.5
    while left and time.monotonic() < deadline:
        time.sleep(0.01)
        left = [pid for pid in left if _alive(pid)]
    return pids


def _ends(runs: dict[str, str]) -> int:
    """How many of ``runs`` (``tasks.runs.recorded_runs``) have their end recorded."""
    return sum(status != "running" for status in runs.values())


def _quiet_stderr() -> None:
    """From the first signal on, stderr carries only the line saying how the run stopped:
    not Prefect's reports of failing to reach an API server that the signal stopped too, nor
    tracebacks of threads being torn down (``--debug`` keeps them)."""
    logging.raiseExceptions = False  # Prefect's API log handler checks it before printing
    if not debugging():
        sys.stderr = open(os.devnull, "w", encoding="utf-8")  # noqa: SIM115 (until exit)


class SignalGuard:
    """``with SignalGuard(): ...`` around a run: SIGINT / SIGTERM stop it as described in the
    module's docstring. Outside the main thread (where Python cannot handle signals) it does
    nothing."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._first_at = 0.0
        self._recorded_at: float | None = None
        self._ends_before = 0
        self._runs_before: dict[str, str] = {}
        self._raised = False
        self._signals_seen = 0
        self._state = threading.RLock()  # a signal may arrive while its handler holds it
        self._exiting = threading.Lock()
        self._before_exit: list[Callable[[], object]] = []
        self._installed = False
        self._old_handlers: dict[int, object] = {}
        self._old_wakeup = -1
        self._sockets: tuple[socket.socket, socket.socket] | None = None
        self._watchdog: threading.Thread | None = None
        self._commit_code = _ledger_commit_code()

    def before_exit(self, callback: Callable[[], object]) -> None:
        """Run ``callback`` (closing progress bars, say) before the process exits."""
        self._before_exit.append(callback)

    def __enter__(self) -> SignalGuard:
        if threading.current_thread() is not threading.main_thread():
            return self
        reader, writer = socket.socketpair()
        writer.setblocking(False)
        self._sockets = (reader, writer)
        self._old_wakeup = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
        self._old_handlers = {s: signal.signal(s, self._handle) for s in _SIGNALS}
        self._installed = True
        self._watchdog = threading.Thread(target=self._watch, name="parallelcbf-signals",
                                          daemon=True)
        self._watchdog.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self.signum is not None:  # however the run unwound: the user asked it to stop
            self.stop()
        if not self._installed:
            return
        signal.set_wakeup_fd(self._old_wakeup)
        for signum, handler in self._old_handlers.items():
            signal.signal(signum, handler)  # type: ignore[arg-type]
        assert self._sockets is not None and self._watchdog is not None
        self._sockets[1].close()  # the watchdog sees EOF and ends
        self._watchdog.join(timeout=1.0)
        self._sockets[0].close()
        self._installed = False

    def _note(self, signum: int) -> None:
        with self._state:
            if self.signum is None:
                self.signum = signum
                self._first_at = time.monotonic()
                self._runs_before = recorded_runs()
                self._ends_before = _ends(self._runs_before)
                _quiet_stderr()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self._note(signum)
        if not self._raised:  # once: later signals are the watchdog's
            self._raised = True
            raise RunInterrupted(signum)

    def _watch(self) -> None:
        assert self._sockets is not None
        reader = self._sockets[0]
        while True:
            timeout = None if self.signum is None else _POLL_S
            ready, _, _ = select.select([reader], [], [], timeout)
            if ready:
                try:
                    data = reader.recv(256)
                except OSError:
                    return
                if not data:
                    return  # the guard is closing
                for signum in data:
                    if signum in _SIGNALS:
                        self._signals_seen += 1
                        self._note(signum)
                        if signum == signal.SIGINT and self._signals_seen > 1:
                            self.stop(forced="a second Ctrl-C")
            if self.signum is None:
                continue
            now = time.monotonic()
            if self._recorded_at is None and _ends(recorded_runs()) > self._ends_before:
                self._recorded_at = now
            settled = self._recorded_at is not None and now - self._recorded_at >= SETTLE_S
            if settled or now - self._first_at >= GRACE_S:
                self.stop(forced=None if self._recorded_at is not None
                          else f"still running {GRACE_S:g} s after the signal")

    def message(self, forced: str | None = None) -> str:
        """The one line printed on the way out."""
        assert self.signum is not None
        runs = recorded_runs()
        ended = [(run_id, status) for run_id, status in runs.items()
                 if status != "running" and self._runs_before.get(run_id) != status]
        running = [run_id for run_id, status in runs.items() if status == "running"]
        if ended:
            what = ", ".join(f"run {run_id} recorded as {status}" for run_id, status in ended)
        elif running:
            what = (f"run {', '.join(running)} left running, without its end (`parallelcbf "
                    "ledger verify` reports it as stale)")
        else:
            what = "no run was in progress to record"
        how = f" (forced: {forced})" if forced else ""
        return (f"interrupted by {signal.Signals(self.signum).name}{how}: {what}; the ledger is "
                "intact. Rerun the same command to resume (recorded shards are reused).")

    def stop(self, forced: str | None = None) -> NoReturn:
        """Stop the process now: children first, then (once no other thread is in a ledger
        commit, or ``COMMIT_WAIT_S`` passed) one line on stderr and exit 130 / 143."""
        self._raised = True  # a later signal must not raise into the stopping
        with self._exiting:  # the first caller exits; any other waits for that
            assert self.signum is not None
            closing = threading.Thread(target=self._close_output, daemon=True)
            closing.start()
            closing.join(timeout=0.5)  # never wait on a lock another thread holds
            stop_children()
            deadline = time.monotonic() + COMMIT_WAIT_S
            while _committing(self._commit_code) and time.monotonic() < deadline:
                time.sleep(0.01)
            with contextlib.suppress(OSError):
                os.write(2, (self.message(forced) + "\n").encode())
            os._exit(exit_code(self.signum))

    def _close_output(self) -> None:
        for callback in self._before_exit:
            with contextlib.suppress(Exception):
                callback()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()

