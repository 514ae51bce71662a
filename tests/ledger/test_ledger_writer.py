"""Writing: all-or-nothing batches, input validation, the public views, stored paths,
read-only queries and lineage."""

from __future__ import annotations

import math
import shutil
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from ledger import (
    Ledger,
    LedgerError,
    LedgerInputError,
    LedgerNotFoundError,
    LedgerReadOnlyError,
)

if TYPE_CHECKING:  # the fixture's type; conftest is not imported at run time
    from conftest import Populated


def count(ledger: Ledger) -> int:
    return int(ledger.query("SELECT count(*) FROM ledger_entries").column(0)[0].as_py())


def test_an_exception_inside_a_writer_block_writes_nothing(populated: Populated) -> None:
    ledger = populated.ledger
    head, head_file = ledger.head(), ledger.head_path.read_bytes()
    with pytest.raises(RuntimeError, match="boom"), ledger.writer() as w:
        w.record_run_started("run-2", "train", "smoke", None, {}, None)
        w.append("note", {"x": 1})
        raise RuntimeError("boom")
    assert ledger.head() == head and count(ledger) == 8
    assert ledger.head_path.read_bytes() == head_file
    assert ledger.verify().ok


def test_a_first_batch_that_raises_creates_no_ledger(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "runs" / "ledger.duckdb")
    with pytest.raises(RuntimeError), ledger.writer() as w:
        w.append("note", {"x": 1})
        raise RuntimeError
    assert not ledger.path.exists() and not ledger.head_path.exists()
    assert ledger.head() is None


def test_appending_after_the_block_is_refused(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "ledger.duckdb")
    with ledger.writer() as w:
        w.append("note", {})
    with pytest.raises(LedgerError, match="writer block has ended"):
        w.append("note", {})


def test_append_many_is_one_contiguous_batch(tmp_path: Path) -> None:
    ledger = Ledger.in_runs_dir(tmp_path / "runs")
    ledger.append_many([("note", {"k": k}) for k in range(2000)])
    ledger.append_many([("note", {"k": "more"})])
    assert ledger.head() is not None and ledger.head()[0] == 2001  # type: ignore[index]
    seqs = ledger.query("SELECT min(seq), max(seq), count(DISTINCT seq) FROM entries")
    assert [c[0].as_py() for c in seqs.columns] == [1, 2001, 2001]
    assert ledger.verify().ok


@pytest.mark.parametrize(
    ("kind", "payload", "message"),
    [
        ("note", {"x": math.nan}, "NaN or infinity is not JSON"),
        ("note", {"x": object()}, "not valid JSON"),
        ("note", ["not", "a", "dict"], "payload must be a dict"),
        ("Bad Kind", {}, "entry kind 'Bad Kind'"),
        ("run_finished", {"run_id": "r"}, "needs 'status'"),
        ("run_finished", {"run_id": "r", "status": "running"}, "final status"),
        ("gate", {"run_id": "r", "stage": "s", "metric": "m", "value": 1}, "needs 'passed'"),
        ("artifact", {"sha256": "abc"}, "lowercase hex sha256"),
    ],
)
def test_bad_payloads_are_refused_at_append(
    tmp_path: Path, kind: str, payload: object, message: str
) -> None:
    ledger = Ledger(tmp_path / "ledger.duckdb")
    with ledger.writer() as w:
        with pytest.raises(LedgerInputError, match=message):
            w.append(kind, payload)  # type: ignore[arg-type]
        assert len(w) == 0
    assert not ledger.path.exists()


def test_record_artifact_refuses_unknown_kinds_and_missing_files(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "ledger.duckdb")
    (tmp_path / "f.bin").write_bytes(b"x")
    with ledger.writer() as w:
        with pytest.raises(LedgerInputError, match=r"unknown artifact kind 'blob'.*checkpoint"):
            w.record_artifact(tmp_path / "f.bin", "blob")
        with pytest.raises(LedgerInputError, match=r"no file at .*missing\.bin"):
            w.record_artifact(tmp_path / "missing.bin", "shard")
        with pytest.raises(LedgerInputError, match="parents"):
            w.record_artifact(tmp_path / "f.bin", "shard", parents=["not-a-sha"])
        with pytest.raises(LedgerInputError, match="'episodes' must be an integer"):
            w.record_evaluation("r", "s", "open", 1.5, 1, 0, 0, 0)  # type: ignore[arg-type]


def test_runs_view_status_goes_from_running_to_final(tmp_path: Path) -> None:
    ledger = Ledger.in_runs_dir(tmp_path)
    with ledger.writer() as w:
        w.record_run_started("a", "collect", "smoke", "b" * 64, {"profile": "cpu"}, "v1")
        w.record_run_started("b", "train", "smoke", None, {}, None)
    rows = ledger.query("SELECT run_id, status, finished_at FROM runs ORDER BY run_id").to_pylist()
    assert rows == [
        {"run_id": "a", "status": "running", "finished_at": None},
        {"run_id": "b", "status": "running", "finished_at": None},
    ]
    with ledger.writer() as w:
        w.record_run_finished("a", "completed")
        w.record_run_finished("b", "halted")
    runs = ledger.query("SELECT * FROM runs ORDER BY run_id").to_pylist()
    assert [(r["run_id"], r["status"]) for r in runs] == [("a", "completed"), ("b", "halted")]
    assert runs[0]["prereg_sha256"] == "b" * 64 and runs[0]["flow"] == "collect"
    assert runs[0]["started_at"] < runs[0]["finished_at"]
    expected = ["run_id", "flow", "campaign", "prereg_sha256", "status", "started_at"]
    assert ledger.query("SELECT * FROM runs").column_names[:7] == [*expected, "finished_at"]


def test_gates_and_evaluations_views(tmp_path: Path) -> None:
    ledger = Ledger.in_runs_dir(tmp_path)
    with ledger.writer() as w:
        w.record_gate("r", "bc", "loss", math.nan, 1.0, False, op="<=", message="diverged")
        w.record_gate("r", "ppo", "kl", 0.01, None, True)
        w.record_evaluation("r", "stage0", "single", 100, 90, 1, 2, 7)
    gates = ledger.query("SELECT * FROM gates ORDER BY seq").to_pylist()
    assert math.isnan(gates[0]["value"]) and gates[0]["passed"] is False
    assert gates[0]["message"] == "diverged" and gates[1]["threshold"] is None
    (evaluation,) = ledger.query("SELECT * FROM evaluations").to_pylist()
    assert (evaluation["episodes"], evaluation["success"], evaluation["timeout"]) == (100, 90, 7)


def test_lineage_view_and_walk(populated: Populated) -> None:
    ledger = populated.ledger
    edges = ledger.query("SELECT * FROM lineage ORDER BY parent_sha256").to_pylist()
    assert edges == [
        {"child_sha256": populated.report_sha, "parent_sha256": sha}
        for sha in sorted(populated.shard_shas)
    ]
    rows = ledger.lineage(populated.report_sha)
    assert [(r["depth"], r["sha256"]) for r in rows] == [(0, populated.report_sha)] + [
        (1, sha) for sha in sorted(populated.shard_shas)
    ]
    assert rows[0]["kind"] == "audit_report" and rows[0]["path"] == "reports/audit.json"
    assert ledger.lineage(populated.shard_shas[0])[0]["parents"] == []
    with pytest.raises(LedgerInputError, match="no artifact with sha256"):
        ledger.lineage("0" * 64)


def test_lineage_survives_a_cycle_and_names_unrecorded_parents(tmp_path: Path) -> None:
    ledger = Ledger.in_runs_dir(tmp_path)
    base = {"kind": "plot", "bytes": 1, "path": str(tmp_path / "f")}
    (tmp_path / "f").write_bytes(b"1")
    a, b, ghost = "a" * 64, "b" * 64, "c" * 64
    ledger.append_many(
        [
            ("artifact", {**base, "sha256": a, "parents": [b]}),
            ("artifact", {**base, "sha256": b, "parents": [a, ghost]}),
        ]
    )
    rows = ledger.lineage(a)
    assert [(r["depth"], r["sha256"], r["kind"]) for r in rows] == [
        (0, a, "plot"),
        (1, b, "plot"),
        (2, ghost, None),
    ]


def test_artifact_paths_are_relative_inside_the_runs_dir(
    populated: Populated, tmp_path: Path
) -> None:
    outside = tmp_path / "elsewhere" / "prereg.yaml"
    outside.parent.mkdir()
    outside.write_text("campaign: smoke\n")
    with populated.ledger.writer() as w:
        w.record_artifact(outside, "prereg")
    paths = populated.ledger.query("SELECT kind, path FROM artifacts ORDER BY seq").to_pylist()
    assert paths[0] == {"kind": "shard", "path": "shards/scene=open/shard-0.parquet"}
    assert paths[-1] == {"kind": "prereg", "path": str(outside.resolve())}

    moved = tmp_path / "moved-runs"
    shutil.move(populated.runs, moved)
    report = Ledger.in_runs_dir(moved).verify()
    assert report.ok, report.mismatches
    assert report.files_checked == 5
    assert Ledger.in_runs_dir(moved).resolve_path(paths[0]["path"]).is_file()


def test_query_takes_parameters(populated: Populated) -> None:
    table = populated.ledger.query(
        "SELECT count(*) AS n FROM artifacts WHERE kind = $kind", {"kind": "shard"}
    )
    assert table.to_pylist() == [{"n": 3}]


@pytest.mark.parametrize(
    ("sql", "named"),
    [
        ("INSERT INTO ledger_entries SELECT * FROM ledger_entries", "INSERT"),
        ("DELETE FROM ledger_entries", "DELETE"),
        ("UPDATE ledger_entries SET kind = 'x'", "UPDATE"),
        ("COPY ledger_entries TO 'out.csv'", "COPY"),
        ("ATTACH 'other.duckdb' AS other", "ATTACH"),
        ("CREATE TABLE t AS SELECT 1", "CREATE"),
        ("DROP VIEW runs", "DROP"),
        ("SET threads = 1", "SET"),
        ("PRAGMA enable_profiling", "PRAGMA"),
        ("EXPLAIN ANALYZE DELETE FROM ledger_entries", "EXPLAIN DELETE"),
        ("SELECT 1; DELETE FROM ledger_entries", "DELETE"),
    ],
)
def test_query_refuses_anything_but_reads(populated: Populated, sql: str, named: str) -> None:
    with pytest.raises(LedgerReadOnlyError, match=f"{named} statements are refused"):
        populated.ledger.query(sql)
    assert populated.ledger.verify().ok


def test_query_cannot_touch_files_even_from_a_select(populated: Populated) -> None:
    with pytest.raises(LedgerReadOnlyError, match="file system operations are disabled"):
        populated.ledger.query(f"SELECT * FROM read_text('{populated.shards[0]}')")


def test_query_errors_are_one_line(populated: Populated, tmp_path: Path) -> None:
    with pytest.raises(LedgerInputError, match="Table with name nope does not exist") as info:
        populated.ledger.query("SELECT * FROM nope")
    assert "\n" not in str(info.value)
    with pytest.raises(LedgerInputError, match="one SQL statement per query"):
        populated.ledger.query("SELECT 1; SELECT 2")
    with pytest.raises(LedgerNotFoundError, match="run a flow first"):
        Ledger.in_runs_dir(tmp_path / "none").query("SELECT 1")


def test_reading_or_writing_inside_a_writer_block_fails_fast(populated: Populated) -> None:
    ledger = populated.ledger
    with ledger.writer(lock_timeout=30) as w:
        w.append("note", {})
        with pytest.raises(LedgerError, match="already being written by this thread"):
            ledger.query("SELECT 1")
        with pytest.raises(LedgerError, match="already being written by this thread"):
            ledger.append_many([("note", {})])
    assert count(ledger) == 9


def test_threads_of_one_process_take_turns(tmp_path: Path) -> None:
    ledger = Ledger.in_runs_dir(tmp_path)
    errors: list[BaseException] = []

    def work(name: str) -> None:
        try:
            for k in range(5):
                ledger.append_many([(name, {"k": k})] * 3)
                ledger.query("SELECT count(*) FROM entries")
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(f"t{i}",)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert count(ledger) == 45 and ledger.verify().ok
