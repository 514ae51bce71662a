"""``parallelcbf ledger verify|query|lineage`` through typer's test runner."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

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
