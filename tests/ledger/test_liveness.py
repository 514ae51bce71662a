"""Stale runs: a run recorded ``running`` whose writer process is gone (``ledger.liveness``)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ledger import Ledger, LedgerInputError
from ledger.liveness import process_start_ticks, running_runs, this_process


def _finished_pid() -> int:
    """The pid of a process that has exited and been reaped."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_record_run_started_stores_the_writer_process(tmp_path: Path) -> None:
    ledger = Ledger.in_runs_dir(tmp_path)
    with ledger.writer() as w:
        w.record_run_started("r", "collect", "smoke", None, {}, None)
    rows = ledger.query("SELECT payload->'$.process' AS p FROM entries").to_pylist()
    process = json.loads(rows[0]["p"])
    assert process["pid"] == os.getpid() and process["host"] == socket.gethostname()
    assert process == this_process()
    if sys.platform == "linux":
        assert process["start_ticks"] == process_start_ticks(os.getpid()) is not None


def test_running_runs_tell_live_stale_and_remote_runs_apart(tmp_path: Path) -> None:
    host = socket.gethostname()
    reused = {**this_process(), "start_ticks": (process_start_ticks(os.getpid()) or 0) + 1}
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    try:
        zombie_pid = zombie.pid
        deadline = time.monotonic() + 30
        while _state(zombie_pid) not in (None, "Z") and time.monotonic() < deadline:
            time.sleep(0.01)  # until it has exited, not reaped
        ledger = Ledger.in_runs_dir(tmp_path)
        with ledger.writer() as w:
            w.record_run_started("alive", "collect", "smoke", None, {}, None)
            w.record_run_started("killed", "collect", "smoke", None, {},
                                 None, process={"pid": _finished_pid(), "host": host})
            w.record_run_started("reused-pid", "train", "smoke", None, {}, None,
                                 process=reused if sys.platform == "linux" else
                                 {"pid": _finished_pid(), "host": host})
            w.record_run_started("zombie", "train", "smoke", None, {}, None,
                                 process={"pid": zombie_pid, "host": host})
            w.record_run_started("remote", "train", "smoke", None, {}, None,
                                 process={"pid": 1, "host": "elsewhere.example"})
            w.record_run_started("done", "collect", "smoke", None, {}, None,
                                 process={"pid": _finished_pid(), "host": host})
            w.record_run_finished("done", "interrupted")
            w.append("run_started", {"run_id": "old", "flow": "collect", "parameters": {}})
        found = {r.run_id: r for r in running_runs(ledger)}
    finally:
        zombie.wait()
    assert list(found) == ["alive", "killed", "reused-pid", "zombie", "remote", "old"]
    assert [r.run_id for r in found.values() if r.stale] == ["killed", "reused-pid", "zombie"]
    assert found["alive"].status == "running" and found["old"].status == "running"
    assert found["killed"].status == "running (stale: process gone)"
    assert found["remote"].status == "running on elsewhere.example (cannot check from here)"
    assert found["killed"].warning == (
        f"run killed: recorded running but its process (pid {found['killed'].pid} on {host}) "
        "is gone: it was killed without recording its end")
    assert [r.run_id for r in running_runs(ledger, "killed")] == ["killed"]
    assert running_runs(ledger, "done") == []


def _state(pid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except OSError:
        return None


@pytest.mark.parametrize(("kind", "payload", "message"), [
    ("run_started", {"run_id": "r", "flow": "f", "parameters": {}, "process": {"pid": 3}},
     "'process' must be an object with a pid > 0 and a host"),
    ("run_started", {"run_id": "r", "flow": "f", "parameters": {},
                     "process": {"pid": True, "host": "h"}}, "'process' must be"),
    ("run_finished", {"run_id": "r", "status": "stopped"},
     "one of completed, halted, failed, interrupted"),
])
def test_run_payloads_are_checked(tmp_path: Path, kind: str, payload: dict[str, object],
                                  message: str) -> None:
    with pytest.raises(LedgerInputError, match=message), \
            Ledger.in_runs_dir(tmp_path).writer() as w:
        w.append(kind, payload)
