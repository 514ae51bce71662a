"""Is the process that recorded a run still alive?

``record_run_started`` stores the writer's identity (``this_process``: pid, host, and on Linux
the process's start time in clock ticks since boot and the boot id, so a reused pid or a reboot
is not mistaken for the same process, and the pid namespace, so another container's pids are
not taken for ours). A run the ``runs`` view shows as ``running`` whose process is gone was
killed without recording its end (SIGKILL, a crash, a power cut): it is stale, not running.

``running_runs`` reports each running run's state; ``parallelcbf ledger verify`` warns about
stale ones (a warning, not tampering: the exit status stays 0) and ``parallelcbf report``
shows their status as ``running (stale: process gone)``. A run recorded on another host (or in
another container) cannot be checked from here: the report shows ``running on HOST (cannot
check from here)`` and ``ledger verify`` leaves it alone. A run recorded before the process was
stored (older ledgers) stays plain ``running``.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from ledger.store import Ledger

#: alive: same host and the same process is running; gone: same host and it is not (no such
#: pid, a zombie, another process under a reused pid, or a reboot since); elsewhere: recorded
#: on another host (or in another pid namespace: another container); unrecorded: the
#: run_started entry predates the process fields
State = Literal["alive", "gone", "elsewhere", "unrecorded"]

_PROC = Path("/proc")
_BOOT_ID = _PROC / "sys/kernel/random/boot_id"


def _stat_fields(pid: int) -> list[str] | None:
    """``/proc/PID/stat`` from field 3 (state) on; None where it cannot be read."""
    try:
        text = (_PROC / str(pid) / "stat").read_text(encoding="ascii", errors="replace")
    except OSError:
        return None
    _, _, rest = text.rpartition(")")  # the command name (field 2) may hold spaces and ')'
    fields = rest.split()
    return fields if len(fields) > 19 else None


def process_start_ticks(pid: int) -> int | None:
    """The process's start time in clock ticks after boot (``/proc/PID/stat`` field 22), or
    None where ``/proc`` cannot tell (not Linux, no such process)."""
    fields = _stat_fields(pid)
    return int(fields[19]) if fields is not None else None


def _boot_id() -> str | None:
    try:
        return _BOOT_ID.read_text(encoding="ascii").strip() or None
    except OSError:
        return None


def _pid_namespace() -> str | None:
    """Which pid namespace pids are numbered in (containers have their own)."""
    try:
        return os.readlink(_PROC / "self/ns/pid")
    except OSError:
        return None


def this_process() -> dict[str, Any]:
    """The calling process's identity, as ``run_started`` records it."""
    pid = os.getpid()
    return {"pid": pid, "host": socket.gethostname(), "start_ticks": process_start_ticks(pid),
            "boot_id": _boot_id(), "pid_namespace": _pid_namespace()}


def process_state(process: Mapping[str, Any] | None) -> State:
    """Whether the process ``process`` (as ``this_process`` returned it) is still alive."""
    if not process or not isinstance(process.get("pid"), int):
        return "unrecorded"
    if process.get("host") != socket.gethostname():
        return "elsewhere"
    namespace = process.get("pid_namespace")
    if namespace is not None and _pid_namespace() not in (None, namespace):
        return "elsewhere"  # another container on this host: its pids are not ours
    boot_id = process.get("boot_id")
    if boot_id is not None and _boot_id() not in (None, boot_id):
        return "gone"  # rebooted since: every process of that boot is gone
    pid = int(process["pid"])
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return "gone"
    except PermissionError:
        pass  # it exists, under another user
    fields = _stat_fields(pid)
    if fields is None:
        return "alive"  # no /proc to tell a reused pid apart: the pid exists
    if fields[0] in ("Z", "X"):
        return "gone"  # exited, not yet reaped by its parent
    start_ticks = process.get("start_ticks")
    if start_ticks is not None and int(fields[19]) != start_ticks:
        return "gone"  # the pid was reused by another process
    return "alive"


@dataclass(frozen=True)
class RunningRun:
    """A run the ``runs`` view shows as ``running``, with its writer process's state."""

    run_id: str
    state: State
    pid: int | None
    host: str | None

    @property
    def stale(self) -> bool:
        """Recorded running, but its process is gone: it will never record its end."""
        return self.state == "gone"

    @property
    def status(self) -> str:
        """The status to show: ``running``, ``running (stale: process gone)`` or ``running on
        HOST (cannot check from here)``."""
        if self.state == "gone":
            return "running (stale: process gone)"
        if self.state == "elsewhere":
            return f"running on {self.host} (cannot check from here)"
        return "running"

    @property
    def warning(self) -> str:
        """One line for ``ledger verify`` about a stale run."""
        return (f"run {self.run_id}: recorded running but its process (pid {self.pid} on "
                f"{self.host}) is gone: it was killed without recording its end")


def running_runs(ledger: Ledger, run_id: str | None = None) -> list[RunningRun]:
    """Every run (or only ``run_id``) the ``runs`` view shows as ``running``, in start order,
    with the state of the process that recorded its start."""
    table = ledger.query(
        "SELECT r.run_id, e.payload->'$.process' AS process FROM runs AS r "
        "JOIN entries AS e ON e.kind = 'run_started' AND e.payload->>'$.run_id' = r.run_id "
        "WHERE r.status = 'running' AND (? IS NULL OR r.run_id = ?) ORDER BY e.seq",
        [run_id, run_id],
    )
    latest: dict[str, Mapping[str, Any] | None] = {}
    for row in table.to_pylist():  # a run id started twice: its last start counts
        latest.pop(row["run_id"], None)
        process = json.loads(row["process"]) if row["process"] else None
        latest[row["run_id"]] = process if isinstance(process, Mapping) else None
    found = []
    for rid, process in latest.items():
        pid = process.get("pid") if process else None
        host = process.get("host") if process else None
        found.append(RunningRun(str(rid), process_state(process),
                                pid if isinstance(pid, int) else None,
                                host if isinstance(host, str) else None))
    return found
