"""One writer at a time: an ``flock`` on a sibling lock file, taken before DuckDB is opened.

DuckDB itself refuses a second process outright (even a read-only one) while a writer has the
file open; the lock turns that refusal into a wait with a timeout and a message naming the
holder. Writers take it exclusively and record their pid in the lock file; readers (query,
verify, lineage) take it shared, so they run side by side and wait only for a writer.
``flock`` is released by the kernel when its holder dies, so a crash never leaves it stuck.

Writers go first: ``flock`` alone lets a stream of overlapping readers keep a writer out for
ever, so a writer that has to wait writes ``{"waiting": pid}`` into the empty lock file, and a
reader that sees a live waiting writer waits behind it instead of joining the readers. The
writer then gets the lock as soon as the readers already in finish (each within its query
timeout, below the writer's lock timeout).

Readers need no write access: they open the lock file read-only (``flock`` works on any
descriptor), and where it does not exist and cannot be created (a read-only mount, a runs
directory they may not write) they read without it: no writer can exist there either, since a
writer must create the lock file before it opens the database, and DuckDB's own file lock
still keeps a reader out while a writer has the database open.
"""

from __future__ import annotations

import fcntl
import json
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from ledger import liveness
from ledger.chain import utc_now
from ledger.errors import LedgerError, LedgerLockTimeout, os_reason

_POLL_S = 0.02
#: a waiting writer's mark older than this is stale (its process was killed while waiting)
_WAITING_STALE_S = 600.0
#: (lock file, thread id) of every exclusive lock this process holds: a same-thread request
#: for the same ledger could only deadlock, so it fails at once instead
_writers: set[tuple[str, int]] = set()
_writers_guard = threading.Lock()


def _record(fd: int) -> dict[str, Any]:
    """The lock file's JSON object (a writer's record or a waiting writer's mark), or {}."""
    try:
        info = json.loads(os.pread(fd, 4096, 0) or b"null")
    except (OSError, ValueError):
        return {}
    return info if isinstance(info, dict) else {}


def _holder(fd: int) -> str:
    info = _record(fd)
    if "pid" in info:
        return f"held by pid {info['pid']} (writing since {info.get('since', '?')})"
    waiting = info.get("waiting")
    if isinstance(waiting, dict):
        return f"pid {waiting.get('pid', '?')} is waiting to write, behind a reader"
    return "held by a reader (query, verify or lineage)"


def _writer_waiting(fd: int) -> bool:
    """A writer has marked that it waits for the readers to finish, and its process is not
    known to be gone (``liveness.process_state``: a reused pid does not count)."""
    info = _record(fd)
    since = info.get("waiting_since")
    fresh = isinstance(since, (int, float)) and time.time() - since < _WAITING_STALE_S
    return fresh and liveness.process_state(info.get("waiting")) in ("alive", "elsewhere")


def _mark_waiting(fd: int) -> bool:
    """Mark this writer as waiting, when no one else is recorded; whether it did."""
    mark = {"waiting": liveness.this_process(), "waiting_since": time.time()}
    try:
        if os.fstat(fd).st_size:
            return False
        os.pwrite(fd, json.dumps(mark).encode(), 0)
    except OSError:
        return False
    return True


def _clear_mark(fd: int) -> None:
    waiting = _record(fd).get("waiting")
    if isinstance(waiting, dict) and waiting.get("pid") == os.getpid():
        with suppress(OSError):
            os.ftruncate(fd, 0)


def _open(lock_path: Path, ledger_path: Path, *, exclusive: bool) -> int | None:
    """A descriptor on the lock file; None for a reader that can neither open nor create it."""
    if exclusive:
        try:
            return os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise LedgerError(
                f"cannot write ledger {ledger_path}: cannot open its lock file "
                f"{lock_path}: {os_reason(exc)}"
            ) from None
    try:
        return os.open(lock_path, os.O_RDONLY)
    except FileNotFoundError:
        pass
    except OSError:
        return None  # there but unreadable (another user's): DuckDB's own lock still holds
    try:
        return os.open(lock_path, os.O_RDONLY | os.O_CREAT, 0o644)
    except OSError:
        return None  # an unwritable directory: no writer can create the lock file there either


@contextmanager
def hold(lock_path: Path, ledger_path: Path, *, exclusive: bool, timeout: float) -> Iterator[None]:
    """Hold the ledger's lock for the ``with`` block, polling for up to ``timeout`` seconds."""
    key = (str(lock_path.resolve()), threading.get_ident())
    with _writers_guard:
        if key in _writers:
            raise LedgerError(
                f"ledger {ledger_path} is already being written by this thread: read or write "
                "it after the writer block ends, not inside it"
            )
    fd = _open(lock_path, ledger_path, exclusive=exclusive)
    if fd is None:
        yield
        return
    try:
        started = time.monotonic()
        operation = fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH
        marked = False
        while True:
            try:
                if not exclusive and _writer_waiting(fd):
                    raise BlockingIOError  # behind the waiting writer, not beside the readers
                fcntl.flock(fd, operation | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if exclusive and not marked:
                    marked = _mark_waiting(fd)
                waited = time.monotonic() - started
                if waited >= timeout:
                    if marked:
                        _clear_mark(fd)
                    raise LedgerLockTimeout(
                        f"ledger {ledger_path} is locked, {_holder(fd)}; gave up after "
                        f"{waited:.1f} s: only one process (the flow) may write to the ledger at "
                        "a time, and readers wait for it"
                    ) from None
                time.sleep(min(_POLL_S, max(timeout - waited, 0.0)))
        if exclusive:
            record = json.dumps({"pid": os.getpid(), "since": utc_now()}).encode()
            try:
                os.ftruncate(fd, 0)
                os.pwrite(fd, record, 0)
            except OSError as exc:
                raise LedgerError(
                    f"cannot write ledger {ledger_path}: cannot record this writer in its lock "
                    f"file {lock_path}: {os_reason(exc)}"
                ) from None
            with _writers_guard:
                _writers.add(key)
        try:
            yield
        finally:
            if exclusive:
                with _writers_guard:
                    _writers.discard(key)
                os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
