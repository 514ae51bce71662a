"""verify: an untouched ledger is intact; each kind of tampering is caught and named."""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import duckdb
import pytest

from ledger import GENESIS_HASH, Ledger, LedgerIntegrityError, LedgerNotFoundError, entry_hash
from parallelcbf_core.data.integrity import canonical_json, sha256_bytes

if TYPE_CHECKING:  # the fixture's type; conftest is not imported at run time
    from conftest import Populated


@contextmanager
def raw(ledger: Ledger) -> Iterator[Any]:
    """The database opened behind the ledger's back, as a tamperer would."""
    con = duckdb.connect(str(ledger.path))
    try:
        yield con
    finally:
        con.close()


def kinds(ledger: Ledger, **kwargs: Any) -> set[tuple[str, str]]:
    return {(m.kind, m.where) for m in ledger.verify(**kwargs).mismatches}


def test_entry_hash_is_sha256_of_prev_hash_and_canonical_body() -> None:
    payload = {"b": [1, 2.5, None], "a": "é", "nested": {"z": True}}
    body = {"seq": 7, "kind": "artifact", "created_at": "2025-01-01T00:00:00+00:00"}
    expected = sha256_bytes((GENESIS_HASH + canonical_json({**body, "payload": payload})).encode())
    assert entry_hash(GENESIS_HASH, 7, "artifact", body["created_at"], canonical_json(payload)) == (
        expected
    )


def test_untampered_ledger_verifies(populated: Populated) -> None:
    report = populated.ledger.verify()
    assert report.ok, report.mismatches
    assert report.entries == 8
    assert report.files_checked == 4
    assert report.bytes_hashed == sum(p.stat().st_size for p in populated.shards) + 13
    assert report.head == populated.ledger.head()


def test_flipped_byte_in_a_shard_is_named_by_path(populated: Populated) -> None:
    shard = populated.shards[1]
    data = bytearray(shard.read_bytes())
    data[100] ^= 0x01
    shard.write_bytes(bytes(data))
    report = populated.ledger.verify()
    assert [(m.kind, m.where) for m in report.mismatches] == [("file", str(shard))]
    assert populated.shard_shas[1] in report.mismatches[0].detail
    assert populated.ledger.verify(rehash_files=False).ok


def test_missing_shard_is_named(populated: Populated) -> None:
    populated.shards[0].unlink()
    report = populated.ledger.verify()
    assert [(m.kind, m.where) for m in report.mismatches] == [("file", str(populated.shards[0]))]
    assert "missing" in report.mismatches[0].detail


def test_edited_payload_is_caught_at_its_seq(populated: Populated) -> None:
    with raw(populated.ledger) as con:
        con.execute(
            "UPDATE ledger_entries SET payload = replace(payload, '0.9', '0.1') WHERE seq = 6"
        )
    assert kinds(populated.ledger) == {("entry", "seq 6")}


def test_edited_payload_with_recomputed_hash_breaks_the_next_link(populated: Populated) -> None:
    with raw(populated.ledger) as con:
        seq, kind, created, payload, prev = con.execute(
            "SELECT seq, kind, created_at, payload, prev_hash FROM ledger_entries WHERE seq = 6"
        ).fetchall()[0]
        forged = payload.replace("0.9", "0.1")
        con.execute(
            "UPDATE ledger_entries SET payload = ?, entry_hash = ? WHERE seq = 6",
            [forged, entry_hash(prev, seq, kind, created, forged)],
        )
    assert kinds(populated.ledger) == {("chain", "seq 7")}


def test_deleted_middle_row_is_a_gap(populated: Populated) -> None:
    with raw(populated.ledger) as con:
        con.execute("DELETE FROM ledger_entries WHERE seq = 4")
    found = kinds(populated.ledger)
    assert ("seq", "seq 5") in found and ("chain", "seq 5") in found
    assert ("file", str(populated.shards[2])) not in found  # its file is fine, its entry gone


def test_nulled_column_is_caught_without_cascading(populated: Populated) -> None:
    with raw(populated.ledger) as con:
        con.execute("ALTER TABLE ledger_entries ALTER COLUMN payload DROP NOT NULL")
        con.execute("UPDATE ledger_entries SET payload = NULL WHERE seq = 3")
    assert kinds(populated.ledger, rehash_files=False) == {
        ("entry", "seq 3"),
        ("catalog", "table main.ledger_entries (its definition was altered)"),
    }


def test_deleted_last_row_is_caught_by_the_head_file(populated: Populated) -> None:
    with raw(populated.ledger) as con:
        con.execute("DELETE FROM ledger_entries WHERE seq = 8")
    report = populated.ledger.verify()
    assert [m.kind for m in report.mismatches] == ["head", "witness"]
    assert "after seq 7 were deleted" in report.mismatches[0].detail
    assert "ends at seq 7: entries were deleted" in report.mismatches[1].detail


def test_reordered_rows_are_caught(populated: Populated) -> None:
    with raw(populated.ledger) as con:
        con.execute(
            "UPDATE ledger_entries SET seq = CASE seq WHEN 3 THEN 5 ELSE 3 END WHERE seq IN (3, 5)"
        )
    found = kinds(populated.ledger)
    assert {("entry", "seq 3"), ("entry", "seq 5")} <= found
    assert ("chain", "seq 3") in found


def test_rewritten_database_with_a_valid_chain_is_caught_by_the_head_and_the_witness(
    populated: Populated, tmp_path: Path
) -> None:
    forger = Ledger(tmp_path / "forged" / "ledger.duckdb")
    with forger.writer() as w:
        for k in range(8):
            w.append("note", {"k": k})
    assert forger.verify().ok
    shutil.copyfile(forger.path, populated.ledger.path)
    report = populated.ledger.verify()
    assert [m.kind for m in report.mismatches] == ["head", "witness"], report.mismatches
    assert "rewritten" in report.mismatches[0].detail
    assert "replaced it" in report.mismatches[1].detail


def test_missing_head_file_is_a_mismatch(populated: Populated) -> None:
    populated.ledger.head_path.unlink()
    assert kinds(populated.ledger) == {("head", "ledger.duckdb.head")}


def test_deleted_database_with_a_head_file_is_a_mismatch(populated: Populated) -> None:
    populated.ledger.path.unlink()
    assert kinds(populated.ledger) == {("database", str(populated.ledger.path))}


def test_garbage_database_is_a_mismatch(populated: Populated) -> None:
    populated.ledger.path.write_bytes(b"not a database" * 100)
    assert kinds(populated.ledger) == {("database", str(populated.ledger.path))}


def test_edited_view_is_caught(populated: Populated) -> None:
    with raw(populated.ledger) as con:
        con.execute("CREATE OR REPLACE VIEW artifacts AS SELECT 1 AS sha256")
    assert kinds(populated.ledger) == {("view", "artifacts")}


def hash_at(ledger: Ledger, seq: int) -> str:
    table = ledger.query("SELECT entry_hash FROM entries WHERE seq = ?", [seq])
    return str(table.column(0)[0].as_py())


def test_writer_refuses_to_extend_a_tampered_chain(populated: Populated) -> None:
    """Appending after a deleted tail would rewrite the head file and launder the deletion."""
    with raw(populated.ledger) as con:
        con.execute("DELETE FROM ledger_entries WHERE seq = 8")
    before = populated.ledger.head_path.read_bytes()
    with (
        pytest.raises(LedgerIntegrityError, match="refusing to append"),
        populated.ledger.writer() as w,
    ):
        w.append("note", {"x": 1})
    assert populated.ledger.head_path.read_bytes() == before
    assert populated.ledger.head() == (7, hash_at(populated.ledger, 7))


def test_head_file_with_a_pending_head_verifies_and_heals(populated: Populated) -> None:
    """As if the writer died between the commit and the final head-file write."""
    ledger = populated.ledger
    seq, last = ledger.head() or (0, "")
    head = json.loads(ledger.head_path.read_text())
    head.update(seq=seq - 1, entry_hash=hash_at(ledger, seq - 1))
    head["pending"] = {"seq": seq, "entry_hash": last}
    ledger.head_path.write_text(json.dumps(head))
    assert ledger.verify().ok
    with ledger.writer() as w:
        w.append("note", {"after": "crash"})
    assert ledger.verify().ok
    assert "pending" not in json.loads(ledger.head_path.read_text())


def test_head_file_naming_neither_head_is_a_mismatch(populated: Populated) -> None:
    ledger = populated.ledger
    head = json.loads(ledger.head_path.read_text())
    head["pending"] = {"seq": 9, "entry_hash": "f" * 64}
    head["entry_hash"] = "e" * 64
    ledger.head_path.write_text(json.dumps(head))
    assert kinds(ledger) == {("head", "ledger.duckdb.head")}


def test_verify_without_a_ledger_says_so(tmp_path: Path) -> None:
    with pytest.raises(LedgerNotFoundError, match=r"no ledger at .* \(run a flow first\)"):
        Ledger.in_runs_dir(tmp_path / "runs").verify()
