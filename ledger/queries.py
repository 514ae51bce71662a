"""Read-only SQL and lineage walks over an open reader connection.

Queries are screened by DuckDB's own parser (statement types, not keyword matching), and
the connection they run on is read-only with file access disabled, so a statement the screen
misjudged still cannot modify the ledger or write a file.
"""

from __future__ import annotations

import re
from typing import Any

import duckdb

from ledger.db import first_line
from ledger.errors import LedgerInputError, LedgerReadOnlyError
from ledger.payloads import is_sha256

_EXPLAIN = re.compile(r"\s*explain\s+(?:analyze\s+)?(?P<inner>.*)", re.IGNORECASE | re.DOTALL)


def _statement_type(con: Any, statement: Any) -> str:
    """The statement's type name; an EXPLAIN is judged by the statement it explains (EXPLAIN
    ANALYZE executes it)."""
    name = str(statement.type.name)
    if name != "EXPLAIN":
        return name
    match = _EXPLAIN.match(statement.query)
    inner = con.extract_statements(match["inner"]) if match else []
    if len(inner) != 1:
        return "EXPLAIN of an unrecognised statement"
    explained = _statement_type(con, inner[0])
    return "SELECT" if explained == "SELECT" else f"EXPLAIN {explained}"


def check_read_only(con: Any, sql: str) -> None:
    """Raise LedgerReadOnlyError unless ``sql`` is exactly one SELECT (or EXPLAIN of one);
    parsed on ``con`` (a second DuckDB instance would cost ~30 ms to start)."""
    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise LedgerInputError(f"query failed: {first_line(exc)}") from None
    for statement in statements:
        name = _statement_type(con, statement)
        if name != "SELECT":
            raise LedgerReadOnlyError(
                f"the ledger is read-only: {name} statements are refused "
                "(only SELECT and EXPLAIN queries run)"
            )
    if len(statements) != 1:
        raise LedgerInputError(f"one SQL statement per query, got {len(statements)}")


def run_query(con: Any, sql: str, params: Any) -> Any:
    """The query's result as a pyarrow Table."""
    try:
        return con.sql(sql, params=params).to_arrow_table()
    except duckdb.PermissionException as exc:
        raise LedgerReadOnlyError(f"query refused: {first_line(exc)}") from None
    except duckdb.Error as exc:
        raise LedgerInputError(f"query failed: {first_line(exc)}") from None


_ARTIFACT_FIELDS = ("kind", "path", "bytes", "rows", "run_id", "stage", "created_at")


def lineage(con: Any, sha256: str) -> list[dict[str, Any]]:
    """The artifact and all its ancestors, nearest first: one row each with its depth (0 for
    the artifact itself, its shortest distance otherwise), its first recorded fields, and
    its parents. Walked level by level, so a cycle in bad lineage data cannot loop."""
    if not is_sha256(sha256):
        raise LedgerInputError(f"{sha256!r} is not a sha256 (64 lowercase hex digits)")
    known = con.execute("SELECT 1 FROM artifacts WHERE sha256 = ? LIMIT 1", [sha256]).fetchall()
    if not known:
        raise LedgerInputError(f"no artifact with sha256 {sha256} in the ledger")
    depth = {sha256: 0}
    parents: dict[str, list[str]] = {}
    frontier, level = [sha256], 0
    while frontier:
        level += 1
        edges = con.execute(
            "SELECT child_sha256, parent_sha256 FROM lineage "
            "WHERE list_contains(?, child_sha256) ORDER BY ALL",
            [frontier],
        ).fetchall()
        frontier = []
        for child, parent in edges:
            parents.setdefault(child, []).append(parent)
            if parent not in depth:
                depth[parent] = level
                frontier.append(parent)
    columns = ", ".join(f"arg_min({name}, seq)" for name in _ARTIFACT_FIELDS)
    rows = con.execute(
        f"SELECT sha256, {columns} FROM artifacts WHERE list_contains(?, sha256) GROUP BY sha256",
        [list(depth)],
    ).fetchall()
    info = {row[0]: dict(zip(_ARTIFACT_FIELDS, row[1:], strict=True)) for row in rows}
    missing = dict.fromkeys(_ARTIFACT_FIELDS)
    return [
        {"depth": d, "sha256": sha, **info.get(sha, missing), "parents": parents.get(sha, [])}
        for sha, d in sorted(depth.items(), key=lambda item: (item[1], item[0]))
    ]
