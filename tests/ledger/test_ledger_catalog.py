"""The catalog: an object planted in the ledger's database (a macro shadowing a built-in, a
table, a sequence, a type, a schema, an index) fails verify, and no query the ledger runs is
answered through it: readers and writers refuse the file instead."""

from __future__ import annotations

from typing import TYPE_CHECKING

import duckdb
import pytest

from ledger import LedgerIntegrityError

if TYPE_CHECKING:  # the fixture's type; conftest is not imported at run time
    from conftest import Populated


def plant(populated: Populated, *statements: str) -> None:
    con = duckdb.connect(str(populated.ledger.path))
    try:
        for statement in statements:
            con.execute(statement)
    finally:
        con.close()


@pytest.mark.parametrize(
    ("statements", "named"),
    [
        (["CREATE MACRO main.list_contains(l, x) AS true"], "macro main.list_contains"),
        (["CREATE MACRO json_extract_string(a, b) AS 'x'"], "macro main.json_extract_string"),
        (["CREATE MACRO duckdb_views() AS TABLE SELECT 1 AS view_name"],
         "table macro main.duckdb_views"),
        (["CREATE TABLE notes (a INTEGER)"], "table main.notes"),
        (["CREATE VIEW extra AS SELECT 1"], "view main.extra"),
        (["CREATE SEQUENCE ids"], "sequence main.ids"),
        (["CREATE TYPE mood AS ENUM ('ok')"], "type main.mood"),
        (["CREATE SCHEMA shadow", "CREATE VIEW shadow.runs AS SELECT 1 AS run_id"],
         "schema shadow"),
        (["CREATE INDEX by_seq ON ledger_entries (seq)"], "index main.by_seq"),
        (["ALTER TABLE ledger_entries ADD COLUMN note VARCHAR"],
         "table main.ledger_entries (its definition was altered)"),
    ],
)
def test_a_planted_object_fails_verify(
    populated: Populated, statements: list[str], named: str
) -> None:
    plant(populated, *statements)
    report = populated.ledger.verify(rehash_files=False)
    found = {(m.kind, m.where) for m in report.mismatches}
    assert ("catalog", named) in found, report.mismatches
    assert {kind for kind, _ in found} == {"catalog"}


def test_a_macro_shadowing_list_contains_cannot_change_the_lineage(populated: Populated) -> None:
    truth = populated.ledger.lineage(populated.report_sha)
    assert len(truth) == 4  # the report and its three shards
    plant(populated, "CREATE MACRO main.list_contains(l, x) AS true")
    with pytest.raises(LedgerIntegrityError, match=r"macro main\.list_contains") as refused:
        populated.ledger.lineage(populated.shard_shas[0])
    assert "\n" not in str(refused.value)


def test_a_macro_shadowing_json_extract_string_is_one_line_not_a_traceback(
    populated: Populated,
) -> None:
    plant(populated, "CREATE MACRO json_extract_string(a, b) AS 'x'")
    for read in (
        lambda: populated.ledger.lineage(populated.report_sha),
        lambda: populated.ledger.query("SELECT * FROM lineage"),
        populated.ledger.head,
    ):
        with pytest.raises(LedgerIntegrityError, match="did not create"):
            read()


def test_a_writer_refuses_to_append_to_a_ledger_with_planted_objects(
    populated: Populated,
) -> None:
    plant(populated, "CREATE MACRO coalesce(a, b) AS 'completed'")
    before = populated.ledger.head_path.read_bytes()
    with pytest.raises(LedgerIntegrityError, match="refusing to append to"):
        populated.ledger.append_many([("note", {"k": 1})])
    assert populated.ledger.head_path.read_bytes() == before


def test_a_lineage_parent_that_names_no_artifact_fails_verify(populated: Populated) -> None:
    ghost = "c" * 64
    with populated.ledger.writer() as w:
        w.record_artifact(populated.shards[0], "plot", parents=[ghost, populated.report_sha])
    report = populated.ledger.verify(rehash_files=False)
    assert [(m.kind, m.detail) for m in report.mismatches] == [
        ("lineage", f"parent {ghost[:12]} of artifact {populated.shard_shas[0][:12]} names no "
                    "artifact in the ledger"),
    ]
