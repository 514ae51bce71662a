"""``parallelcbf ledger verify|query|lineage`` through typer's test runner."""

from __future__ import annotations

import csv
import errno
import io
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import duckdb
import pytest
import typer
from typer.testing import CliRunner

from flows.ledger_cli import ledger_app
from ledger import Ledger

app = typer.Typer()
app.add_typer(ledger_app, name="ledger")


@app.callback()
def _root() -> None:
    """A parent app, as ``flows.cli`` mounts the ledger commands."""


def run(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(app, ["ledger", *args])
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    runs = tmp_path / "runs"
    shard = runs / "shards" / "shard-0.parquet"
    shard.parent.mkdir(parents=True)
    shard.write_bytes(b"rows" * 1000)
    model = runs / "checkpoints" / "bc.pt"
    model.parent.mkdir()
    model.write_bytes(b"weights" * 100)
    with Ledger.in_runs_dir(runs).writer() as w:
        w.record_run_started("run-1", "pipeline", "smoke", None, {"profile": "cpu"}, None)
        parent = w.record_artifact(shard, "shard", rows=250, run_id="run-1", stage="collect")
        w.record_artifact(model, "checkpoint", run_id="run-1", stage="bc", parents=[parent])
        w.record_run_finished("run-1", "completed")
    return runs


def test_verify_exit_0_when_intact(runs: Path) -> None:
    code, out, err = run("verify", "--runs-dir", str(runs))
    assert code == 0, err
    assert "4 entries" in out and "2 files re-hashed" in out and "intact" in out


def test_verify_exit_1_naming_each_mismatch(runs: Path) -> None:
    (runs / "checkpoints" / "bc.pt").write_bytes(b"tampered")
    con = duckdb.connect(str(runs / "ledger.duckdb"))
    con.execute("UPDATE ledger_entries SET payload = replace(payload, 'cpu', 'gpu') WHERE seq = 1")
    con.close()
    code, out, _ = run("verify", "--runs-dir", str(runs))
    assert code == 1
    assert "TAMPERED: 2 mismatches" in out
    lines = [line.strip() for line in out.splitlines() if line.startswith("  ")]
    assert lines[0].startswith("entry seq 1:")
    assert lines[1].startswith(f"file {runs / 'checkpoints' / 'bc.pt'}:")


def test_verify_exit_2_without_a_ledger(tmp_path: Path) -> None:
    code, out, err = run("verify", "--runs-dir", str(tmp_path / "nothing"))
    assert code == 2 and out == ""
    assert err.strip() == f"error: no ledger at {tmp_path / 'nothing' / 'ledger.duckdb'} " + (
        "(run a flow first)"
    )


def test_query_as_a_table(runs: Path) -> None:
    code, out, err = run("query", "SELECT run_id, status FROM runs", "--runs-dir", str(runs))
    assert code == 0, err
    assert "run-1" in out and "completed" in out and "1 row" in out


def test_query_as_csv(runs: Path) -> None:
    code, out, _ = run(
        "query",
        "SELECT kind, rows FROM artifacts ORDER BY seq",
        "--format",
        "csv",
        "--runs-dir",
        str(runs),
    )
    assert code == 0
    assert list(csv.reader(io.StringIO(out))) == [
        ["kind", "rows"],
        ["shard", "250"],
        ["checkpoint", ""],
    ]


def test_query_as_json(runs: Path) -> None:
    code, out, _ = run(
        "query",
        "SELECT seq, kind FROM entries ORDER BY seq",
        "--format",
        "json",
        "--runs-dir",
        str(runs),
    )
    assert code == 0
    assert json.loads(out) == [
        {"seq": 1, "kind": "run_started"},
        {"seq": 2, "kind": "artifact"},
        {"seq": 3, "kind": "artifact"},
        {"seq": 4, "kind": "run_finished"},
    ]


@pytest.mark.parametrize(
    ("sql", "named"),
    [
        ("INSERT INTO ledger_entries SELECT * FROM ledger_entries", "INSERT"),
        ("DELETE FROM ledger_entries WHERE seq = 4", "DELETE"),
        ("COPY (SELECT * FROM entries) TO 'dump.csv'", "COPY"),
        ("ATTACH 'other.duckdb'", "ATTACH"),
    ],
)
def test_query_refuses_writes(runs: Path, sql: str, named: str) -> None:
    code, out, err = run("query", sql, "--runs-dir", str(runs))
    assert code == 2 and out == ""
    assert err.startswith(f"error: the ledger is read-only: {named} statements are refused")
    assert err.count("\n") == 1 and "Traceback" not in err
    assert run("verify", "--runs-dir", str(runs))[0] == 0


def test_query_with_a_bad_format_or_bad_sql_is_exit_2(runs: Path) -> None:
    code, _, err = run("query", "SELECT 1", "--format", "xml", "--runs-dir", str(runs))
    assert code == 2 and "--format must be table, csv or json" in err
    code, _, err = run("query", "SELEC nonsense", "--runs-dir", str(runs))
    assert code == 2 and err.startswith("error: query failed: Parser Error")


def test_lineage_lists_the_ancestors(runs: Path) -> None:
    ledger = Ledger.in_runs_dir(runs)
    shard, model = ledger.query("SELECT sha256 FROM artifacts ORDER BY seq").column(0).to_pylist()
    code, out, err = run("lineage", model, "--runs-dir", str(runs))
    assert code == 0, err
    assert out.index(model) < out.index(shard)
    assert "checkpoint" in out and "shards/shard-0.parquet" in out


def test_lineage_of_an_unknown_sha_is_exit_2(runs: Path) -> None:
    code, _, err = run("lineage", "f" * 64, "--runs-dir", str(runs))
    assert code == 2 and err.strip() == f"error: no artifact with sha256 {'f' * 64} in the ledger"
    code, _, err = run("lineage", "not-a-sha", "--runs-dir", str(runs))
    assert code == 2 and "is not a sha256" in err


# -- issue #24: readers without write access, query limits, one-line errors ----------------------

LONG = "SELECT count(*) FROM range(1e12::BIGINT)"


def query(runs: Path, sql: str, *args: str) -> tuple[int, str, str]:
    return run("query", sql, *args, "--runs-dir", str(runs))


def one_line_error(err: str) -> str:
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    return err


def test_query_past_its_timeout_is_one_line_exit_2(runs: Path) -> None:
    started = time.monotonic()
    code, out, err = query(runs, LONG, "--timeout", "1")
    assert time.monotonic() - started < 5
    assert code == 2 and out == ""
    assert one_line_error(err).startswith("error: query interrupted at its time limit of 1 s")


def test_query_timeout_while_the_rows_are_read(runs: Path) -> None:
    for fmt in ("csv", "json", "table"):
        code, out, err = query(
            runs,
            "SELECT * FROM range(1e12::BIGINT)",
            "--format",
            fmt,
            "--max-rows",
            "0",
            "--timeout",
            "0.5",
        )
        assert code == 2 and out == "", fmt  # nothing half-printed
        assert "time limit of 0.5 s" in one_line_error(err)


def test_query_limits_are_checked(runs: Path) -> None:
    for args, message in [
        (("--timeout", "-1"), "--timeout must be 0 (no limit) or a positive number"),
        (("--max-rows", "-1"), "--max-rows must be 0 (no cap) or more"),
        (("--memory-limit", "lots"), "memory limit 'lots' is not a size"),
    ]:
        code, out, err = query(runs, "SELECT 1", *args)
        assert code == 2 and out == "" and message in one_line_error(err)
    code, out, err = query(
        runs,
        "SELECT count(DISTINCT repeat('x', 50) || i) FROM range(8000000) t(i)",
        "--memory-limit",
        "100MB",
    )
    assert code == 2 and "query needs more memory than a reader's limit of 100MB" in err
    one_line_error(err)
    code, out, _ = query(runs, "SELECT 1 AS n", "--timeout", "0")
    assert code == 0 and "1 row" in out


def test_query_table_shows_at_most_max_rows(runs: Path) -> None:
    code, out, _ = query(runs, "SELECT * FROM range(3)", "--max-rows", "2")
    assert code == 0 and "│ 1 " in out and "│ 2 " not in out
    assert out.rstrip().endswith(
        "showing the first 2 rows; the query returned more (use LIMIT, or --max-rows N, 0 for all)"
    )
    code, out, _ = query(runs, "SELECT * FROM range(3)", "--max-rows", "3")
    assert code == 0 and out.rstrip().endswith("3 rows")
    code, out, _ = query(runs, "SELECT * FROM range(10001)", "--max-rows", "0")  # 0: no cap
    assert code == 0 and out.rstrip().endswith("10001 rows")


def test_query_csv_and_json_print_every_row_unless_capped(runs: Path) -> None:
    sql = "SELECT i, i % 7 AS k FROM range(25000) t(i) ORDER BY i"  # several record batches
    code, out, _ = query(runs, sql, "--format", "json")
    assert code == 0 and json.loads(out) == [{"i": i, "k": i % 7} for i in range(25000)]
    code, out, _ = query(runs, sql, "--format", "csv")
    assert code == 0 and out == "i,k\n" + "".join(f"{i},{i % 7}\n" for i in range(25000))
    for fmt in ("csv", "json"):
        code, out, err = query(runs, sql, "--format", fmt, "--max-rows", "3")
        assert code == 0
        assert err == (
            "note: showing the first 3 rows; the query returned more (use LIMIT, or --max-rows N, "
            "0 for all)\n"
        )
        rows = json.loads(out) if fmt == "json" else list(csv.DictReader(io.StringIO(out)))
        assert [int(row["i"]) for row in rows] == [0, 1, 2]
    code, out, _ = query(runs, "SELECT 1 AS n WHERE false", "--format", "json")
    assert code == 0 and json.loads(out) == []


def cli_process(*args: str, address_space: int | None = None) -> subprocess.CompletedProcess[str]:
    """The ledger CLI in a process of its own (what DuckDB writes to the real stderr shows)."""

    def bounded() -> None:
        if address_space is not None:
            resource.setrlimit(resource.RLIMIT_AS, (address_space, address_space))

    return subprocess.run(
        [sys.executable, "-c", "from flows.ledger_cli import ledger_app; ledger_app()", *args],
        cwd=Path(__file__).resolve().parents[2],
        preexec_fn=bounded,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_a_long_query_writes_nothing_but_its_error_to_stderr(runs: Path) -> None:
    """DuckDB draws a progress bar on stderr for a query that runs past 2 s."""
    done = cli_process("query", LONG, "--timeout", "3", "--runs-dir", str(runs))
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr == (
        "error: query interrupted at its time limit of 3 s (narrow the query, or raise the "
        "limit with --timeout SECONDS)\n"
    )


def test_query_of_a_huge_result_prints_the_first_rows_in_bounded_memory(runs: Path) -> None:
    """Under a 4 GiB address-space limit, 60 million rows were a MemoryError traceback."""
    sql = "SELECT * FROM range(60000000)"
    done = cli_process("query", sql, "--runs-dir", str(runs), address_space=4 << 30)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "│ 9999 " in done.stdout and "│ 10000 " not in done.stdout
    assert "showing the first 10,000 rows; the query returned more" in done.stdout


def test_query_explain_with_options(runs: Path) -> None:
    code, out, err = query(runs, "EXPLAIN (FORMAT JSON) SELECT * FROM runs", "--format", "json")
    assert code == 0, err
    [row] = json.loads(out)
    assert row["explain_key"] == "physical_plan" and json.loads(row["explain_value"])
    code, out, err = query(runs, "EXPLAIN (FORMAT JSON) DELETE FROM ledger_entries")
    assert code == 2 and out == ""
    assert one_line_error(err).startswith("error: the ledger is read-only: EXPLAIN DELETE")


def test_a_corrupt_database_header_is_exit_1_in_one_line(runs: Path) -> None:
    database = runs / "ledger.duckdb"
    with database.open("r+b") as handle:
        handle.write(b"garbage!")
    code, out, err = run("verify", "--runs-dir", str(runs))
    assert code == 1 and err == ""
    assert "TAMPERED: 1 mismatches" in out
    assert f"  database {database}: unreadable: cannot open ledger {database}: Corrupt" in out
    code, out, err = query(runs, "SELECT 1")
    assert code == 1 and out == ""
    assert one_line_error(err).startswith(f"error: cannot open ledger {database}: Corrupt database")
    code, out, err = run("lineage", "f" * 64, "--runs-dir", str(runs))
    assert code == 1 and out == "" and "Corrupt database file" in one_line_error(err)


def test_verify_and_query_without_write_access(runs: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """As on a read-only mount (an EROFS for every open that could write in the runs
    directory), with and without a lock file."""
    real_open = os.open
    inside = str(runs) + os.sep

    def guarded(path: Any, flags: int, mode: int = 0o777, *, dir_fd: int | None = None) -> int:
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and os.fspath(path).startswith(inside):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path))
        return real_open(path, flags, mode, dir_fd=dir_fd)

    monkeypatch.setattr(os, "open", guarded)
    for _ in ("with a lock file", "without"):
        code, out, err = run("verify", "--runs-dir", str(runs))
        assert code == 0 and "intact" in out, err
        code, out, err = query(runs, "SELECT count(*) AS n FROM entries", "--format", "csv")
        assert code == 0 and out == "n\n4\n", err
        (runs / "ledger.duckdb.lock").unlink(missing_ok=True)
