"""Stopping a run by SIGINT / SIGTERM (``flows.interrupts``), and runs killed without recording
their end (stale: ``ledger verify`` warns, the report says so)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from collect_support import tiny_spec
from typer.testing import CliRunner

from flows.cli import app
from flows.errors import EXIT_SIGINT, EXIT_SIGTERM
from flows.interrupts import GRACE_S
from ledger import Ledger, LedgerError

REPO = Path(__file__).resolve().parents[2]
linux_only = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")


def _session(sid: int) -> list[str]:
    """Every process (zombies included) still in session ``sid``."""
    left = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rpartition(")")[2].split()
                command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if int(fields[3]) == sid:
                left.append(f"pid {entry.name} ({fields[0]}): {command[:120]}")
    return left


def _no_process_left(sid: int) -> None:
    assert _session(sid) == []
    with pytest.raises(ProcessLookupError):
        os.killpg(sid, 0)


def _count(runs: Path, sql: str) -> int:
    ledger = Ledger.in_runs_dir(runs)
    if not ledger.path.exists():
        return 0
    try:
        return int(ledger.query(sql, lock_timeout=0.5).column(0)[0].as_py())
    except LedgerError:  # the writer holds it right now
        return -1


def _start_collect(tmp_path: Path, spec: Path, runs: Path) -> subprocess.Popen[bytes]:
    """``parallelcbf run collect`` in its own session, with its own ephemeral Prefect API."""
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect-home")}
    env.pop("PREFECT_API_URL", None)  # its own ephemeral API, as a user's process would have
    return subprocess.Popen(
        [sys.executable, "-m", "flows.cli", "run", "collect", "--campaign", str(spec),
         "--runs-dir", str(runs), "--workers", "1"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        start_new_session=True,
    )


def _wait_for(proc: subprocess.Popen[bytes], runs: Path, sql: str, at_least: int) -> None:
    deadline = time.monotonic() + 240
    while _count(runs, sql) < at_least:
        if proc.poll() is not None:
            pytest.fail(proc.stderr.read().decode() if proc.stderr else "exited")
        assert time.monotonic() < deadline, f"never reached: {sql} >= {at_least}"
        time.sleep(0.1)


def _stopped(proc: subprocess.Popen[bytes], sent: float) -> tuple[int, float, str]:
    """The exit status, seconds from the signal to the exit, and the last stderr line."""
    try:
        code = proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        pytest.fail("still running 30 s after the signal")
    elapsed = time.monotonic() - sent
    assert proc.stderr is not None
    lines = proc.stderr.read().decode().strip().splitlines()
    return code, elapsed, lines[-1] if lines else ""


SHARDS = "SELECT count(*) FROM artifacts WHERE kind = 'shard'"
RUNS = "SELECT count(*) FROM runs"


@linux_only
@pytest.mark.slow
@pytest.mark.usefixtures("prefect_harness")
def test_ctrl_c_to_the_process_group_stops_collect_recorded_interrupted_and_resumable(
        tmp_path: Path) -> None:
    from flows.collect import collect_flow

    spec, runs = tiny_spec(tmp_path), tmp_path / "runs"
    proc = _start_collect(tmp_path, spec, runs)
    try:
        _wait_for(proc, runs, SHARDS, 1)
        sent = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        code, elapsed, line = _stopped(proc, sent)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    print(f"SIGINT to the process group: exit {code} after {elapsed:.2f} s")
    assert code == EXIT_SIGINT and elapsed < 10
    _no_process_left(proc.pid)  # the ephemeral Prefect server went with it
    assert line.startswith("interrupted by SIGINT: run ") and "recorded as interrupted" in line
    assert "Rerun the same command to resume" in line
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    assert [r["status"] for r in ledger.query("SELECT status FROM runs").to_pylist()] == [
        "interrupted"]
    recorded = _count(runs, SHARDS)
    assert 1 <= recorded < 5

    summary = collect_flow(str(spec), runs_dir=str(runs))  # rerunning resumes
    assert summary["reused_shards"] == recorded and summary["audit_passed"]
    assert ledger.verify().ok
    statuses = ledger.query("SELECT status FROM runs ORDER BY started_at").to_pylist()
    assert [s["status"] for s in statuses] == ["interrupted", "completed"]


@linux_only
@pytest.mark.slow
def test_sigterm_to_the_main_pid_alone_leaves_no_ephemeral_server(tmp_path: Path) -> None:
    spec, runs = tiny_spec(tmp_path), tmp_path / "runs"
    proc = _start_collect(tmp_path, spec, runs)
    try:
        _wait_for(proc, runs, RUNS, 1)  # the flow runs: its ephemeral API server is up
        assert any("uvicorn" in p for p in _session(proc.pid))
        sent = time.monotonic()
        os.kill(proc.pid, signal.SIGTERM)  # the main pid only: the server gets no signal
        code, elapsed, line = _stopped(proc, sent)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    print(f"SIGTERM to the main pid: exit {code} after {elapsed:.2f} s")
    assert code == EXIT_SIGTERM and elapsed < 10
    _no_process_left(proc.pid)  # no orphaned uvicorn
    assert line.startswith("interrupted by SIGTERM: run ") and "recorded as interrupted" in line
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    assert [r["status"] for r in ledger.query("SELECT status FROM runs").to_pylist()] == [
        "interrupted"]


STUCK_RUN = """
import subprocess, sys, time
from flows.interrupts import SignalGuard

with SignalGuard():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    try:
        print(child.pid, flush=True)
        time.sleep(120)
    except KeyboardInterrupt:
        print("unwinding", flush=True)
        time.sleep(120)  # a run that does not unwind: the guard must force the exit
"""


def _start_stuck() -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen([sys.executable, "-c", STUCK_RUN], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    assert proc.stdout is not None
    return proc, int(proc.stdout.readline())


@linux_only
def test_a_run_that_does_not_unwind_is_forced_out_and_its_children_stopped() -> None:
    proc, child = _start_stuck()
    try:
        sent = time.monotonic()
        os.kill(proc.pid, signal.SIGINT)
        assert proc.stdout is not None and proc.stdout.readline() == "unwinding\n"
        code = proc.wait(timeout=30)
        elapsed = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    print(f"a run that does not unwind: exit {code} after {elapsed:.2f} s")
    assert code == EXIT_SIGINT and GRACE_S <= elapsed < 10
    assert proc.stderr is not None
    assert proc.stderr.read().strip() == (
        f"interrupted by SIGINT (forced: still running {GRACE_S:g} s after the signal): no run "
        "was in progress to record; the ledger is intact. Rerun the same command to resume "
        "(recorded shards are reused).")
    assert not Path(f"/proc/{child}").exists()
    _no_process_left(proc.pid)


@linux_only
def test_a_second_ctrl_c_forces_a_quicker_exit() -> None:
    proc, _ = _start_stuck()
    try:
        os.kill(proc.pid, signal.SIGINT)
        assert proc.stdout is not None and proc.stdout.readline() == "unwinding\n"
        sent = time.monotonic()
        os.kill(proc.pid, signal.SIGINT)
        code = proc.wait(timeout=30)
        elapsed = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    print(f"second Ctrl-C: exit {code} after {elapsed:.2f} s")
    assert code == EXIT_SIGINT and elapsed < GRACE_S
    assert proc.stderr is not None and "(forced: a second Ctrl-C)" in proc.stderr.read()
    _no_process_left(proc.pid)


def _stale_run(tmp_path: Path) -> tuple[Path, int]:
    """A ledger with a run recorded running by a process that has exited, and one completed."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    runs = tmp_path / "runs"
    with Ledger.in_runs_dir(runs).writer() as w:
        w.record_run_started("killed-run", "collect", "smoke", "a" * 64, {}, None,
                             process={"pid": dead.pid, "host": socket.gethostname()})
        w.record_run_started("done-run", "collect", "smoke", "a" * 64, {}, None)
        w.record_run_finished("done-run", "completed")
    return runs, dead.pid


def test_ledger_verify_warns_about_a_run_whose_process_is_gone(tmp_path: Path) -> None:
    runs, pid = _stale_run(tmp_path)
    result = CliRunner().invoke(app, ["ledger", "verify", "--runs-dir", str(runs)])
    assert result.exit_code == 0, result.output  # a warning, not tampering
    lines = result.stdout.splitlines()
    assert any(line.startswith("intact") for line in lines), lines
    assert lines[-1:] == [
        f"run killed-run: recorded running but its process (pid {pid} on "
        f"{socket.gethostname()}) is gone: it was killed without recording its end"]


def test_report_shows_a_run_whose_process_is_gone_as_stale(tmp_path: Path) -> None:
    from tasks.report import write_report
    from tasks.summary import summary_markdown

    runs, _ = _stale_run(tmp_path)
    result = CliRunner().invoke(app, ["report", "killed-run", "--runs-dir", str(runs)])
    assert result.exit_code == 0, result.output
    html = Path(result.stdout.strip()).read_text()
    assert 'Status: <span class="status-running">running (stale: process gone)</span>' in html
    assert "Status: <span class=\"status-completed\">completed</span>" in \
        write_report(runs, "done-run").read_text()
    ledger = Ledger.in_runs_dir(runs)
    assert summary_markdown(ledger, "killed-run").startswith(
        "# collect run of `smoke`: running (stale: process gone)\n")


@pytest.mark.parametrize("wrapped", [False, True])
def test_a_signal_wrapped_on_its_way_out_still_records_the_run_interrupted(
        tmp_path: Path, wrapped: bool) -> None:
    """SIGTERM can land inside code that wraps what it raises (a task, a ledger commit): the
    run is recorded as interrupted whether the signal's exception arrives as it is or as the
    cause or context of another; an unrelated failure is recorded as failed."""
    from prefect.exceptions import TerminationSignal

    from tasks.prereg import commit_spec
    from tasks.runs import recording_run

    runs = tmp_path / "runs"
    committed = commit_spec(tiny_spec(tmp_path), runs)
    ledger = Ledger.in_runs_dir(runs)
    for run_id, signalled in (("stopped", True), ("broken", False)):
        with pytest.raises(BaseException), recording_run(  # noqa: B017 (each its own)
                ledger, run_id, "collect", committed.spec, committed.sha256, {}):
            if not signalled:
                raise ValueError("a bug")
            if not wrapped:
                raise TerminationSignal(signal.SIGTERM)
            try:
                raise TerminationSignal(signal.SIGTERM)
            except TerminationSignal as exc:
                raise LedgerError("commit abandoned") from exc
    statuses = {r["run_id"]: r["status"] for r in ledger.query(
        "SELECT run_id, status FROM runs").to_pylist()}
    assert statuses == {"stopped": "interrupted", "broken": "failed"}
