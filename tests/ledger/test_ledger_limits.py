"""Readers without write access, a query's limits (time, memory, rows) and the one-line
errors for EXPLAIN options, corrupt databases and full disks (issue #24, parts 4, 5 and 7)."""

from __future__ import annotations

import errno
import fcntl
import inspect
import json
import os
import shlex
import shutil
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from ledger import (
    DEFAULT_LOCK_TIMEOUT_S,
    DEFAULT_QUERY_TIMEOUT_S,
    Ledger,
    LedgerError,
    LedgerInputError,
    LedgerIntegrityError,
    LedgerLockTimeout,
    LedgerQueryTimeout,
    LedgerReadOnlyError,
    headfile,
)

if TYPE_CHECKING:  # the fixture's type; conftest is not imported at run time
    from conftest import Populated

REPO = Path(__file__).resolve().parents[2]
#: a query that runs for hours
LONG = "SELECT count(*) FROM range(1e12::BIGINT)"
CLI = "from flows.ledger_cli import ledger_app; ledger_app()"


def count(ledger: Ledger) -> int:
    return int(ledger.query("SELECT count(*) FROM ledger_entries").column(0)[0].as_py())


def one_line(exc: pytest.ExceptionInfo[BaseException]) -> str:
    message = str(exc.value)
    assert message and "\n" not in message
    return message


# -- part 4: readers need no write access ------------------------------------------------------


def forbid_writes(monkeypatch: pytest.MonkeyPatch, directory: Path) -> None:
    """As on a read-only mount: any ``os.open`` in ``directory`` that could write fails with
    EROFS (the lock file, the head file's temporary file; DuckDB opens files on its own)."""
    real_open = os.open
    inside = str(directory) + os.sep

    def guarded(path: Any, flags: int, mode: int = 0o777, *, dir_fd: int | None = None) -> int:
        writes = flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC)
        if writes and os.path.abspath(os.fspath(path)).startswith(inside):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))
        return real_open(path, flags, mode, dir_fd=dir_fd)

    monkeypatch.setattr(os, "open", guarded)


@pytest.mark.parametrize("lock_file", ["kept", "absent"])
def test_reads_need_no_write_access(
    populated: Populated, monkeypatch: pytest.MonkeyPatch, lock_file: str
) -> None:
    ledger = populated.ledger
    if lock_file == "absent":  # e.g. the runs directory was copied without it
        ledger.lock_path.unlink()
    forbid_writes(monkeypatch, populated.runs)
    report = ledger.verify()
    assert report.ok and report.entries == 8 and report.files_checked == 4
    assert count(ledger) == 8 and ledger.head() == report.head
    assert ledger.lineage(populated.report_sha)[0]["sha256"] == populated.report_sha
    assert ledger.lock_path.exists() == (lock_file == "kept")
    with pytest.raises(LedgerError) as info:  # a writer still needs the lock, and says so
        ledger.append_many([("note", {"x": 1})])
    assert str(ledger.lock_path) in one_line(info) and "Read-only file system" in str(info.value)
    monkeypatch.undo()
    assert count(ledger) == 8


@pytest.mark.skipif(
    os.geteuid() == 0,
    reason="root ignores permissions: the EROFS and read-only mount tests cover it",
)
def test_reads_from_a_runs_dir_without_write_permission(populated: Populated) -> None:
    ledger = populated.ledger
    ledger.lock_path.unlink()
    populated.runs.chmod(0o555)
    try:
        assert ledger.verify().ok and count(ledger) == 8
    finally:
        populated.runs.chmod(0o755)


def private_mount(tmp_path: Path) -> None:
    """Skip unless ``unshare -rm`` gives this process a mount namespace of its own."""
    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1)")
    probe = tmp_path / "probe"
    probe.mkdir()
    done = subprocess.run(
        ["unshare", "-rm", "sh", "-c", f"mount -t tmpfs tmpfs {shlex.quote(str(probe))}"],
        capture_output=True,
        text=True,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount in a private namespace: {done.stderr.strip()}")


def in_namespace(script: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["unshare", "-rm", "sh", "-c", script],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow
def test_verify_and_query_on_a_read_only_mount(populated: Populated, tmp_path: Path) -> None:
    """A real read-only file system (a bind mount in a private mount namespace), with no
    lock file in it: the CLI verifies and queries."""
    private_mount(tmp_path)
    populated.ledger.lock_path.unlink()
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    cli = f"{shlex.quote(sys.executable)} -c {shlex.quote(CLI)}"
    where = f"--runs-dir {shlex.quote(str(mnt))}"
    sql = shlex.quote("SELECT count(*) AS n FROM entries")
    done = in_namespace(
        f"mount --bind -o ro {shlex.quote(str(populated.runs))} {shlex.quote(str(mnt))} "
        f"|| exit 99; touch {shlex.quote(str(mnt / 'probe'))} 2>/dev/null && exit 98; "
        f"{cli} verify {where}; echo verify=$?; {cli} query {sql} --format csv {where}; "
        "echo query=$?"
    )
    assert done.returncode == 0, done.stderr
    assert "intact" in done.stdout and "verify=0" in done.stdout, done.stderr
    assert "n\n8\nquery=0" in done.stdout, done.stderr
    assert done.stderr == ""
    assert not populated.ledger.lock_path.exists()


# -- part 5: a query's limits ------------------------------------------------------------------


def test_the_default_query_timeout_leaves_a_waiting_writer_time() -> None:
    """A writer waits DEFAULT_LOCK_TIMEOUT_S for the lock; a query at its defaults is
    interrupted well before, with room for opening the database and the interrupt."""
    assert DEFAULT_QUERY_TIMEOUT_S + 5 <= DEFAULT_LOCK_TIMEOUT_S
    for method in (Ledger.query, Ledger.query_stream):
        assert inspect.signature(method).parameters["timeout"].default == DEFAULT_QUERY_TIMEOUT_S


def test_a_query_past_its_timeout_is_interrupted(populated: Populated) -> None:
    started = time.monotonic()
    with pytest.raises(LedgerQueryTimeout) as info:
        populated.ledger.query(LONG, timeout=1)
    assert time.monotonic() - started < 5
    assert "time limit of 1 s" in one_line(info)
    assert populated.ledger.query("SELECT 42 AS n").to_pylist() == [{"n": 42}]


def test_the_timeout_also_covers_reading_the_rows(populated: Populated) -> None:
    started, read = time.monotonic(), 0
    with (
        pytest.raises(LedgerQueryTimeout),
        populated.ledger.query_stream("SELECT * FROM range(1e12::BIGINT)", timeout=0.5) as rows,
    ):
        for batch in rows:
            read += batch.num_rows
            time.sleep(0.01)
    assert read > 0 and time.monotonic() - started < 5


def test_bad_limits_are_refused(populated: Populated) -> None:
    for timeout in (0, -1, float("nan")):
        with pytest.raises(LedgerInputError, match="timeout must be positive"):
            populated.ledger.query("SELECT 1", timeout=timeout)
    with pytest.raises(LedgerInputError, match="max_rows must be 0 or more"):
        populated.ledger.query("SELECT 1", max_rows=-1)
    with pytest.raises(LedgerInputError, match="'lots' is not a size"):
        populated.ledger.query("SELECT 1", memory_limit="lots")
    assert populated.ledger.query("SELECT 1 AS n", timeout=None).num_rows == 1


def lock_is_held(lock_path: Path) -> bool:
    fd = os.open(lock_path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)  # also releases the probe's own lock
    return False


def test_a_long_reader_does_not_make_a_waiting_writer_give_up(populated: Populated) -> None:
    """Before statement timeouts, a long query kept the shared lock until it ended and a
    writer (``prereg commit``, a flow) failed after its lock timeout."""
    ledger = populated.ledger
    outcome: dict[str, BaseException] = {}

    def read() -> None:
        try:
            ledger.query(LONG, timeout=2)
        except BaseException as exc:
            outcome["error"] = exc

    reader = threading.Thread(target=read)
    reader.start()
    try:
        deadline = time.monotonic() + 30
        while not lock_is_held(ledger.lock_path):
            assert reader.is_alive(), outcome
            assert time.monotonic() < deadline, "the reader never took the lock"
            time.sleep(0.01)
        started = time.monotonic()
        ledger.append_many([("note", {"after": "the reader"})], lock_timeout=10)
        waited = time.monotonic() - started
    finally:
        reader.join(60)
    assert isinstance(outcome.get("error"), LedgerQueryTimeout), outcome
    assert 0.5 < waited < 10
    assert count(ledger) == 9 and ledger.verify().ok


@pytest.mark.slow
def test_overlapping_readers_do_not_keep_a_waiting_writer_out(populated: Populated) -> None:
    """flock alone lets readers that overlap one another hold the shared lock for ever: here
    relays of readers, each holding it 0.6 s and taking it before the last one lets go, for
    8 s; the writer (lock timeout 4 s) gets in once the readers already in have finished."""
    from ledger import lock

    ledger = populated.ledger
    stop = time.monotonic() + 8.0
    refused: list[BaseException] = []

    def relay() -> None:
        while time.monotonic() < stop:
            try:
                with lock.hold(ledger.lock_path, ledger.path, exclusive=False, timeout=0.05):
                    time.sleep(0.6)
            except LedgerLockTimeout as exc:  # behind the writer: what the writer relies on
                refused.append(exc)
                time.sleep(0.05)

    relays = [threading.Thread(target=relay) for _ in range(3)]
    for k, thread in enumerate(relays):
        thread.start()
        time.sleep(0.2 * (k + 1))  # staggered, so at every moment some reader holds the lock
    try:
        started = time.monotonic()
        ledger.append_many([("note", {"past": "the readers"})], lock_timeout=4)
        landed = time.monotonic()
    finally:
        for thread in relays:
            thread.join(30)
    # in, within its 4 s, while the relays were still running (not once they stopped at 8 s);
    # no tighter bound on the clock: a loaded machine stretches every reader's 0.6 s
    assert started < landed < stop
    assert refused, "no reader ever waited behind the writer"
    assert "waiting to write" in str(refused[0]) or "held by pid" in str(refused[0])
    assert count(ledger) == 9 and ledger.verify().ok
    assert ledger.lock_path.read_bytes() == b""  # no mark left behind


def test_readers_have_a_memory_limit_and_never_spill(populated: Populated) -> None:
    ledger = populated.ledger
    setting = "SELECT current_setting('memory_limit') AS m, current_setting('temp_directory') AS t"
    assert ledger.query(setting).to_pylist() == [{"m": "1.0 GiB", "t": ""}]
    assert ledger.query(setting, memory_limit="256MiB").column(0).to_pylist() == ["256.0 MiB"]
    big = "SELECT count(DISTINCT repeat('x', 50) || i) FROM range(8000000) t(i)"
    with pytest.raises(LedgerInputError) as info:
        ledger.query(big, memory_limit="100MB")
    assert one_line(info).startswith("query needs more memory than a reader's limit of 100MB")
    assert not ledger.path.with_name("ledger.duckdb.tmp").exists()


def test_max_rows_stops_a_query_that_returns_more(populated: Populated) -> None:
    ledger = populated.ledger
    assert ledger.query("SELECT * FROM range(25000)").num_rows == 25000  # several batches
    assert ledger.query("SELECT * FROM range(25000)", max_rows=25000).num_rows == 25000
    started = time.monotonic()
    for max_rows in (0, 5, 10_000, 20_000):
        with pytest.raises(LedgerInputError, match=f"more than {max_rows} rows"):
            ledger.query("SELECT * FROM range(1e12::BIGINT)", max_rows=max_rows)
    assert time.monotonic() - started < 10  # stopped at the cap, not run to the end
    with ledger.query_stream("SELECT * FROM range(25000) ORDER BY 1") as rows:
        first = rows.read_all(12_345)
        assert rows.truncated
    assert first.column(0).to_pylist() == list(range(12_345))


# -- part 7: EXPLAIN options, corrupt databases, full disks --------------------------------------


@pytest.mark.parametrize(
    "sql",
    [
        "EXPLAIN (FORMAT JSON) SELECT * FROM runs",
        "EXPLAIN (ANALYZE, FORMAT JSON) SELECT count(*) FROM entries",
        "explain(format json)select 1",
        "EXPLAIN (FORMAT 'json') SELECT 1",
        "EXPLAIN ANALYZE SELECT 1",
    ],
)
def test_explain_with_options_runs(populated: Populated, sql: str) -> None:
    table = populated.ledger.query(sql)
    assert table.column_names == ["explain_key", "explain_value"] and table.num_rows >= 1


@pytest.mark.parametrize(
    ("sql", "named"),
    [
        ("EXPLAIN (FORMAT JSON) DELETE FROM ledger_entries", "EXPLAIN DELETE"),
        ("EXPLAIN (ANALYZE) DELETE FROM ledger_entries", "EXPLAIN DELETE"),
        # a quoted parenthesis must not make the DELETE after it look like a comment
        (
            "EXPLAIN (ANALYZE ') SELECT 1 --') DELETE FROM ledger_entries",
            "EXPLAIN of an unrecognised statement",
        ),
    ],
)
def test_explain_of_a_write_is_refused_whatever_its_options(
    populated: Populated, sql: str, named: str
) -> None:
    with pytest.raises(LedgerReadOnlyError, match=f"read-only: {named} statements") as info:
        populated.ledger.query(sql)
    one_line(info)
    assert count(populated.ledger) == 8


def corrupt(path: Path, offset: int, size: int = 8) -> None:
    with path.open("r+b") as handle:
        handle.seek(offset)
        handle.write(b"\xa5" * size)


def test_a_corrupt_header_is_an_integrity_failure(populated: Populated) -> None:
    ledger = populated.ledger
    corrupt(ledger.path, 0)  # the header's checksum: DuckDB raises a bare duckdb.Error
    [mismatch] = ledger.verify().mismatches
    assert (mismatch.kind, mismatch.where) == ("database", str(ledger.path))
    assert "Corrupt database file" in mismatch.detail
    with pytest.raises(LedgerIntegrityError) as info:
        ledger.query("SELECT 1")
    assert one_line(info).startswith(f"cannot open ledger {ledger.path}: Corrupt database file")


def test_a_corrupt_block_met_by_a_query_is_an_integrity_failure(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "ledger.duckdb")
    ledger.append_many([("note", {"x": "z" * 200 + str(k)}) for k in range(5000)])
    corrupt(ledger.path, ledger.path.stat().st_size // 2, 64)
    assert count(ledger) == 5000  # the header and the catalog are intact
    with pytest.raises(LedgerIntegrityError) as info:
        ledger.query("SELECT * FROM entries")
    assert one_line(info).startswith(f"cannot read ledger {ledger.path}: Corrupt database file")
    assert not ledger.verify().ok


def disk_full_at_head_write(monkeypatch: pytest.MonkeyPatch, failing: int) -> None:
    """The ``failing``-th head-file write of a commit (1: pending, 2: final) hits ENOSPC."""
    real = headfile.atomic_write_json
    calls: list[object] = []

    def write(path: Any, obj: Any) -> str:
        calls.append(path)
        if len(calls) == failing:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # no path, as os.write's
        return real(path, obj)

    monkeypatch.setattr(headfile, "atomic_write_json", write)


def test_a_full_disk_before_the_commit_appends_nothing(
    populated: Populated, monkeypatch: pytest.MonkeyPatch
) -> None:
    ledger = populated.ledger
    head, head_file = ledger.head(), ledger.head_path.read_bytes()
    disk_full_at_head_write(monkeypatch, 1)
    with pytest.raises(LedgerError) as info:
        ledger.append_many([("note", {"x": 1})])
    message = one_line(info)
    assert str(ledger.head_path) in message and "No space left on device" in message
    assert "nothing was appended" in message
    monkeypatch.undo()
    assert ledger.head() == head and ledger.head_path.read_bytes() == head_file
    assert ledger.verify().ok


def test_a_full_disk_after_the_commit_says_it_committed(
    populated: Populated, monkeypatch: pytest.MonkeyPatch
) -> None:
    ledger = populated.ledger
    disk_full_at_head_write(monkeypatch, 2)
    with pytest.raises(LedgerError) as info:
        ledger.append_many([("note", {"x": 1}), ("note", {"x": 2})])
    message = one_line(info)
    assert "entries 9 to 10 were committed, but its head file" in message
    assert str(ledger.head_path) in message and "No space left on device" in message
    monkeypatch.undo()
    assert json.loads(ledger.head_path.read_text())["pending"]["seq"] == 10
    report = ledger.verify()
    assert report.ok and report.entries == 10
    ledger.append_many([("note", {"x": 3})])  # the next writer completes the head file
    assert "pending" not in json.loads(ledger.head_path.read_text()) and ledger.verify().ok


FILL_THEN_APPEND = """
    import json, os, sys
    from ledger import Ledger, LedgerError
    runs = sys.argv[1]
    ledger = Ledger.in_runs_dir(runs)
    ledger.append_many([("note", {"first": True})])
    free = os.statvfs(runs).f_bavail * os.statvfs(runs).f_frsize
    with open(os.path.join(runs, "filler"), "wb") as filler:
        filler.write(bytes(free - (64 << 10)))  # room for the lock and head files, not the WAL
    try:
        ledger.append_many([("note", {"big": "x" * (2 << 20)})])
        error = None
    except LedgerError as exc:
        error = str(exc)
    os.remove(os.path.join(runs, "filler"))
    report = ledger.verify()
    print(json.dumps({"error": error, "ok": report.ok, "entries": report.entries}))
"""


def test_a_full_disk_under_duckdb_names_the_ledger(tmp_path: Path) -> None:
    """A real full disk (a 4 MiB tmpfs): DuckDB cannot write its WAL, the append fails in one
    line naming the ledger, and the ledger is intact without the batch."""
    private_mount(tmp_path)
    runs = tmp_path / "full"
    runs.mkdir()
    script = shlex.quote(textwrap.dedent(FILL_THEN_APPEND))
    done = in_namespace(
        f"mount -t tmpfs -o size=4m tmpfs {shlex.quote(str(runs))} || exit 99; "
        f"{shlex.quote(sys.executable)} -c {script} {shlex.quote(str(runs))}"
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["ok"] and result["entries"] == 1
    error = result["error"]
    assert error and "\n" not in error
    assert error.startswith(f"cannot append to ledger {runs / 'ledger.duckdb'}: ")
    assert "No space left on device" in error


def test_readers_in_two_threads_share_the_database(populated: Populated) -> None:
    """DuckDB refuses a second connection to a file with another configuration in one process:
    a query with its own memory limit and a verify run side by side."""
    ledger = populated.ledger
    outcome: dict[str, BaseException] = {}

    def read() -> None:
        try:
            ledger.query(LONG, timeout=2, memory_limit="512MiB")
        except BaseException as exc:
            outcome["error"] = exc

    reader = threading.Thread(target=read)
    reader.start()
    try:
        deadline = time.monotonic() + 30
        while not lock_is_held(ledger.lock_path):
            assert reader.is_alive() and time.monotonic() < deadline, outcome
            time.sleep(0.01)
        report = ledger.verify()
        assert report.ok, report.mismatches
        assert count(ledger) == 8
    finally:
        reader.join(60)
    assert isinstance(outcome.get("error"), LedgerQueryTimeout), outcome
    setting = "SELECT current_setting('memory_limit') AS m"
    assert ledger.query(setting).column(0).to_pylist() == ["1.0 GiB"]
