"""The ledger database's catalog: exactly the objects the ledger creates, nothing planted.

The chain protects the rows of ``ledger_entries``; it says nothing about other objects stored in
the same file. A macro can shadow a built-in function (``CREATE MACRO list_contains(l, x) AS
true`` makes every ``list_contains`` in the file's connections return true), so a planted
object could change what a view, a lineage walk or a user's query answers without touching one
entry. Every connection the ledger opens therefore checks the catalog before it runs anything
else: readers refuse a ledger with foreign objects (``LedgerIntegrityError``), writers refuse
to append to one, and ``verify`` lists each object. The check itself reads only DuckDB's
``system.main`` catalog functions, which a macro in the ledger's own file cannot shadow, and
filters their rows in Python.
"""

from __future__ import annotations

import functools
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.compute as pc

from ledger.errors import LedgerIntegrityError

#: the schema that holds the table and the views
SCHEMA = "main"
TABLE = "ledger_entries"
#: databases every connection has, which are not the ledger file
_BUILTIN_DATABASES = frozenset({"system", "temp"})


def _rows(con: Any, function: str) -> list[dict[str, Any]]:
    """The rows of ``system.main.<function>()`` that describe the ledger's own database.

    Read as Arrow and filtered with pyarrow before any row becomes Python objects:
    ``duckdb_functions()`` alone lists some 3,300 built-in functions of ``system``, and
    converting each of them row by row was most of a check's time (every ledger read runs
    one). The filter still runs outside DuckDB, where no macro can reach it."""
    table = con.sql(f"SELECT * FROM system.main.{function}()").to_arrow_table()
    if "database_name" in table.column_names:
        builtin = pc.is_in(table.column("database_name"),
                           value_set=pa.array(sorted(_BUILTIN_DATABASES), pa.string()))
        table = table.filter(pc.invert(pc.fill_null(builtin, False)))
    rows: list[dict[str, Any]] = table.to_pylist()
    return rows


def table_sql(con: Any) -> str | None:
    """The stored definition of ``main.ledger_entries``; None when there is no such table."""
    for row in _rows(con, "duckdb_tables"):
        if row["schema_name"] == SCHEMA and row["table_name"] == TABLE:
            return str(row["sql"])
    return None


def view_sql(con: Any) -> dict[str, str]:
    """The SQL DuckDB stores for each non-internal view of the ledger's main schema."""
    return {
        str(row["view_name"]): str(row["sql"])
        for row in _rows(con, "duckdb_views")
        if not row["internal"] and row["schema_name"] == SCHEMA
    }


@functools.cache
def expected_table_sql() -> str:
    """The table's definition as this DuckDB normalises it (from a scratch database)."""
    from ledger.schema import TABLE_DDL

    con = duckdb.connect()
    try:
        con.execute(TABLE_DDL)
        sql = table_sql(con)
    finally:
        con.close()
    assert sql is not None
    return sql


def foreign_objects(con: Any) -> list[str]:
    """Every object in the ledger's database that the ledger did not create, one phrase each
    (``macro main.list_contains``); empty for a clean ledger or an empty file. A view with a
    ledger name but another definition is the schema check's finding, not listed here."""
    from ledger.schema import VIEWS

    found: list[str] = []
    for row in _rows(con, "duckdb_schemas"):
        if row["schema_name"] != SCHEMA and not row.get("internal", False):
            found.append(f"schema {row['schema_name']}")
    for row in _rows(con, "duckdb_tables"):
        name = f"{row['schema_name']}.{row['table_name']}"
        if (row["schema_name"], row["table_name"]) != (SCHEMA, TABLE):
            found.append(f"table {name}")
        elif str(row["sql"]) != expected_table_sql():
            found.append(f"table {name} (its definition was altered)")
    for row in _rows(con, "duckdb_views"):
        if not row["internal"] and (row["schema_name"] != SCHEMA or row["view_name"] not in VIEWS):
            found.append(f"view {row['schema_name']}.{row['view_name']}")
    for row in _rows(con, "duckdb_functions"):
        if not row["internal"]:
            kind = str(row["function_type"]).replace("_", " ")
            found.append(f"{kind} {row['schema_name']}.{row['function_name']}")
    for function, kind, column in (
        ("duckdb_sequences", "sequence", "sequence_name"),
        ("duckdb_indexes", "index", "index_name"),
    ):
        found.extend(f"{kind} {row['schema_name']}.{row[column]}" for row in _rows(con, function))
    for row in _rows(con, "duckdb_types"):
        if not row["internal"]:
            found.append(f"type {row['schema_name']}.{row['type_name']}")
    return sorted(dict.fromkeys(found))


def refuse_foreign(con: Any, path: object, action: str) -> None:
    """Raise LedgerIntegrityError naming the planted objects, if any (before ``action``)."""
    planted = foreign_objects(con)
    if planted:
        shown = ", ".join(planted[:5]) + (f" and {len(planted) - 5} more" if len(planted) > 5
                                          else "")
        raise LedgerIntegrityError(
            f"refusing to {action} ledger {path}: its database holds objects the ledger did not "
            f"create ({shown}), which could change what its queries answer; run "
            "`parallelcbf ledger verify`"
        )
