"""Outside witnesses: a database rewritten consistently together with its head file verifies
against itself, and fails against the witness file, a pinned head or the heads published to
Prefect (``parallelcbf ledger verify --prefect | --expect-head | --witness``)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import duckdb
import pytest
import typer
from prefect import flow
from typer.testing import CliRunner

from flows.ledger_cli import ledger_app
from ledger import Ledger, LedgerError, LedgerInputError, entry_hash
from ledger.headfile import write_head_file
from ledger.witness import Witnessed, default_witness_path, parse_pinned

if TYPE_CHECKING:  # the fixture's type; conftest is not imported at run time
    from conftest import Populated


def rewrite_consistently(ledger: Ledger, seq: int, old: str, new: str) -> None:
    """What a careful tamperer does: edit one entry's payload, recompute every hash from it
    onwards, and write a matching head file."""
    con = duckdb.connect(str(ledger.path))
    try:
        rows = con.execute(
            "SELECT seq, kind, created_at, payload FROM ledger_entries ORDER BY seq"
        ).fetchall()
        previous = "0" * 64
        for row_seq, kind, created_at, payload in rows:
            if row_seq == seq:
                assert old in payload
                payload = payload.replace(old, new)
            digest = entry_hash(previous, row_seq, kind, created_at, payload)
            con.execute(
                "UPDATE ledger_entries SET payload = ?, prev_hash = ?, entry_hash = ? "
                "WHERE seq = ?",
                [payload, previous, digest, row_seq],
            )
            previous = digest
        write_head_file(ledger.head_path, (rows[-1][0], previous))
    finally:
        con.close()


def witness_lines(path: Path) -> list[dict[str, object]]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_every_commit_appends_its_head_to_the_witness_file(populated: Populated) -> None:
    path = populated.ledger.witness_path
    assert path is not None and path == default_witness_path()
    assert not path.is_relative_to(populated.runs)
    genesis = populated.ledger.genesis()
    mine = [r for r in witness_lines(path) if r["genesis"] == genesis]
    head = populated.ledger.head()
    assert head is not None
    assert [(r["seq"], r["ledger"]) for r in mine] == [
        (4, str(populated.ledger.path)),  # the fixture's two writer blocks
        (head[0], str(populated.ledger.path)),
    ]
    assert mine[-1]["entry_hash"] == head[1]
    report = populated.ledger.verify()
    assert report.ok and report.witnessed == 2


def test_consistent_rewrite_with_its_head_file_is_caught_only_by_the_witness(
    populated: Populated,
) -> None:
    rewrite_consistently(populated.ledger, 2, '"rows":100', '"rows":42')
    unwitnessed = Ledger(populated.ledger.path, witness=None).verify()
    assert unwitnessed.ok  # what a local-only verify cannot detect
    report = populated.ledger.verify()
    assert [m.kind for m in report.mismatches] == ["witness"], report.mismatches
    assert "rewritten at or before seq 4" in report.mismatches[0].detail


def test_a_pinned_head_holds_or_names_the_rewrite(populated: Populated) -> None:
    head = populated.ledger.head()
    assert head is not None
    pinned = parse_pinned(f"{head[0]}:{head[1].upper()}")
    unwitnessed = Ledger(populated.ledger.path, witness=None)
    assert unwitnessed.verify(witnesses=[pinned]).ok
    rewrite_consistently(populated.ledger, 1, '"seed":0', '"seed":1')
    report = unwitnessed.verify(witnesses=[pinned])
    assert [(m.kind, m.where) for m in report.mismatches] == [("witness", f"seq {head[0]}")]
    assert "pinned head" in report.mismatches[0].detail
    with pytest.raises(LedgerInputError, match="SEQ:SHA256"):
        parse_pinned("8:abc")


def test_a_truncated_ledger_with_a_rewritten_head_file_is_caught(populated: Populated) -> None:
    con = duckdb.connect(str(populated.ledger.path))
    con.execute("DELETE FROM ledger_entries WHERE seq >= 7")
    last = con.execute("SELECT entry_hash FROM ledger_entries WHERE seq = 6").fetchall()[0][0]
    con.close()
    write_head_file(populated.ledger.head_path, (6, last))
    report = populated.ledger.verify()
    assert [m.kind for m in report.mismatches] == ["witness"]
    assert "ends at seq 6: entries were deleted" in report.mismatches[0].detail


def test_a_forged_ledger_copied_in_with_its_head_file_is_caught(
    populated: Populated, tmp_path: Path
) -> None:
    forger = Ledger(tmp_path / "forged" / "ledger.duckdb")
    with forger.writer() as w:
        for k in range(8):
            w.append("note", {"k": k})
    shutil.copyfile(forger.path, populated.ledger.path)
    shutil.copyfile(forger.head_path, populated.ledger.head_path)
    report = populated.ledger.verify()
    assert [m.kind for m in report.mismatches] == ["witness"], report.mismatches
    assert "this database replaced it" in report.mismatches[0].detail


def test_a_runs_dir_started_again_keeps_only_its_own_witnesses(populated: Populated) -> None:
    for path in (populated.ledger.path, populated.ledger.head_path):
        path.unlink()
    populated.ledger.append_many([("note", {"again": True})])
    report = populated.ledger.verify()
    assert report.ok, report.mismatches
    assert report.witnessed == 1


def test_a_copy_written_to_at_another_path_is_witnessed_apart(
    populated: Populated, tmp_path: Path
) -> None:
    """A backup or a branch of experiments: both evolve, neither contradicts the other."""
    copy = tmp_path / "branch"
    shutil.copytree(populated.runs, copy)
    branch = Ledger.in_runs_dir(copy)
    branch.append_many([("note", {"branch": True})])
    populated.ledger.append_many([("note", {"main": True})])
    assert branch.genesis() == populated.ledger.genesis()
    assert branch.verify().ok and populated.ledger.verify().ok


def test_a_backup_restored_over_newer_entries_is_caught(populated: Populated,
                                                        tmp_path: Path) -> None:
    backup = tmp_path / "backup"
    shutil.copytree(populated.runs, backup)
    populated.ledger.append_many([("note", {"after": "the backup"})])
    for name in ("ledger.duckdb", "ledger.duckdb.head"):
        shutil.copyfile(backup / name, populated.runs / name)
    report = populated.ledger.verify(rehash_files=False)
    assert [m.kind for m in report.mismatches] == ["witness"]
    assert "entries were deleted" in report.mismatches[0].detail


def test_an_unwritable_witness_file_stops_the_batch_before_it_commits(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    ledger = Ledger(tmp_path / "runs" / "ledger.duckdb", witness=blocker / "witness.jsonl")
    with pytest.raises(LedgerError, match=f"witness file {blocker / 'witness.jsonl'}"):
        ledger.append_many([("note", {"k": 1})])
    assert not ledger.path.exists() and not ledger.head_path.exists()


def test_a_malformed_witness_line_is_a_mismatch(populated: Populated, tmp_path: Path) -> None:
    witness = tmp_path / "witness.jsonl"
    ledger = Ledger(populated.ledger.path, witness=witness)
    ledger.append_many([("note", {"k": 1})])
    with witness.open("a") as out:
        out.write('{"seq": "x"}\n')
    report = ledger.verify(rehash_files=False)
    assert [(m.kind, m.where) for m in report.mismatches] == [("witness", f"{witness} line 2")]


def test_witnessing_is_switched_off_by_the_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("PARALLELCBF_WITNESS", "off")
    assert default_witness_path() is None
    assert Ledger(tmp_path / "ledger.duckdb").witness_path is None
    monkeypatch.setenv("PARALLELCBF_WITNESS", str(tmp_path / "w.jsonl"))
    assert default_witness_path() == tmp_path / "w.jsonl"
    monkeypatch.delenv("PARALLELCBF_WITNESS")
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    assert default_witness_path() == tmp_path / "state" / "parallelcbf" / "witness.jsonl"


def test_heads_of_other_ledgers_are_not_checked(populated: Populated) -> None:
    other = Witnessed("somewhere", 3, "f" * 64, "e" * 64, "/elsewhere/ledger.duckdb")
    report = populated.ledger.verify(rehash_files=False, witnesses=[other])
    assert report.ok
    assert os.fspath(populated.ledger.path) != other.ledger


app = typer.Typer()
app.add_typer(ledger_app, name="ledger")


@app.callback()
def _root() -> None:
    """A parent app, as ``flows.cli`` mounts the ledger commands."""


def run_cli(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(app, ["ledger", *args])
    return result.exit_code, result.stdout, result.stderr


@flow(name="ledger-witness-test")
def _write_and_publish(runs_dir: str) -> None:
    from tasks.summary import publish_ledger_head

    ledger = Ledger.in_runs_dir(runs_dir)
    ledger.append_many([("note", {"k": k, "rows": 100}) for k in range(3)])
    publish_ledger_head(ledger)


@pytest.mark.slow  # starts a Prefect test server
@pytest.mark.usefixtures("prefect_harness")
def test_a_consistent_rewrite_fails_against_the_head_published_to_prefect(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("PARALLELCBF_WITNESS", "off")  # Prefect is the only witness here
    runs = tmp_path / "runs"
    _write_and_publish(str(runs))
    code, out, err = run_cli("verify", "--runs-dir", str(runs), "--prefect")
    assert code == 0, err
    assert "witnessed: 1 heads checked against the Prefect artifacts ledger-head" in out

    rewrite_consistently(Ledger.in_runs_dir(runs), 2, '"rows":100', '"rows":42')
    code, out, _ = run_cli("verify", "--runs-dir", str(runs))
    assert code == 0 and "intact" in out  # the local checks alone cannot see it
    assert "no outside witness" in out
    code, out, _ = run_cli("verify", "--runs-dir", str(runs), "--prefect")
    assert code == 1
    assert "witness seq 3: the Prefect artifacts ledger-head (flow run " in out
    assert "rewritten at or before seq 3" in out


def test_expect_head_and_witness_options(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    witness = tmp_path / "elsewhere" / "witness.jsonl"
    monkeypatch.setenv("PARALLELCBF_WITNESS", str(witness))
    runs = tmp_path / "runs"
    ledger = Ledger.in_runs_dir(runs)
    ledger.append_many([("note", {"k": k, "rows": 100}) for k in range(3)])
    head = ledger.head()
    assert head is not None
    pinned = f"{head[0]}:{head[1]}"
    code, out, err = run_cli("verify", "--runs-dir", str(runs), "--expect-head", pinned)
    assert code == 0, err
    assert "witnessed: 2 heads checked" in out

    monkeypatch.setenv("PARALLELCBF_WITNESS", "off")
    rewrite_consistently(ledger, 1, '"rows":100', '"rows":7')
    code, out, _ = run_cli("verify", "--runs-dir", str(runs), "--expect-head", pinned)
    assert code == 1 and "the pinned head (--expect-head)" in out
    code, out, _ = run_cli("verify", "--runs-dir", str(runs), "--witness", str(witness))
    assert code == 1 and f"the witness file {witness}" in out

    code, _, err = run_cli("verify", "--runs-dir", str(runs), "--expect-head", "3:beef")
    assert code == 2 and err.count("\n") == 1 and "--expect-head must be SEQ:SHA256" in err
    code, _, err = run_cli("verify", "--runs-dir", str(runs), "--witness", str(tmp_path / "none"))
    assert code == 2 and "no witness file at" in err
