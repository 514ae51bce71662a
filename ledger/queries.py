"""Read-only SQL and lineage walks over an open reader connection.

Queries are screened by DuckDB's own parser (statement types, not keyword matching), and
the connection they run on is read-only with file access disabled, so a statement the screen
misjudged still cannot modify the ledger or write a file. A query's rows come as a stream of
Arrow record batches (``QueryRows``), under a deadline that interrupts DuckDB when it passes.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa

from ledger.db import first_line
from ledger.errors import (
    LedgerError,
    LedgerInputError,
    LedgerIntegrityError,
    LedgerQueryTimeout,
    LedgerReadOnlyError,
)
from ledger.payloads import is_sha256

#: one EXPLAIN option, ``FORMAT JSON`` or ``ANALYZE``: words only, so that no quoted string
#: can hide a parenthesis and make the statement after the options look like another
_OPTION = r"\w+(?:\s+(?:\w+|'\w*'))?"
#: EXPLAIN, EXPLAIN ANALYZE or EXPLAIN (option, ...), then the statement it explains
_OPTIONS = rf"\(\s*{_OPTION}(?:\s*,\s*{_OPTION})*\s*\)"
_EXPLAIN = re.compile(
    rf"\s*explain(?:\s*{_OPTIONS}|\s+analy[sz]e\b)?\s*(?P<inner>.*)", re.IGNORECASE | re.DOTALL
)
#: rows per Arrow record batch a query's result is read in
BATCH_ROWS = 10_000


def _statement_type(con: Any, statement: Any) -> str:
    """The statement's type name; an EXPLAIN is judged by the statement it explains (EXPLAIN
    ANALYZE executes it)."""
    name = str(statement.type.name)
    if name != "EXPLAIN":
        return name
    match = _EXPLAIN.match(statement.query)
    try:
        inner = con.extract_statements(match["inner"]) if match else []
    except duckdb.Error:
        inner = []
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


class Deadline:
    """Interrupts ``con`` (``con.interrupt()`` from a timer thread) once ``seconds`` have
    passed, unless cancelled first; ``seconds`` None: never."""

    def __init__(self, con: Any, seconds: float | None) -> None:
        self.seconds = seconds
        self.fired = False
        self._con = con
        self._guard = threading.Lock()
        self._timer: threading.Timer | None = None
        if seconds is not None:
            self._timer = threading.Timer(seconds, self._fire)
            self._timer.daemon = True
            self._timer.start()

    def _fire(self) -> None:
        with self._guard:  # never after cancel() returned: the connection may be closed by then
            if self._timer is None:
                return
            self.fired = True
            self._con.interrupt()

    def cancel(self) -> None:
        with self._guard:
            timer, self._timer = self._timer, None
        if timer is not None:
            timer.cancel()


def query_error(
    exc: BaseException, deadline: Deadline, ledger: Path, memory_limit: str
) -> LedgerError:
    """The one-line error for a query that failed while it ran or while its rows were read
    (DuckDB's exception, or the OSError pyarrow's stream reader turns it into)."""
    message = first_line(exc)
    interrupted = isinstance(exc, duckdb.InterruptException) or message.startswith("INTERRUPT")
    if deadline.fired and interrupted:
        return LedgerQueryTimeout(
            f"query interrupted at its time limit of {deadline.seconds:g} s "
            "(narrow the query, or raise the limit with --timeout SECONDS)"
        )
    if isinstance(exc, duckdb.PermissionException) or message.startswith("Permission Error"):
        return LedgerReadOnlyError(f"query refused: {message}")
    if isinstance(exc, duckdb.OutOfMemoryException) or message.startswith("Out of Memory"):
        return LedgerInputError(
            f"query needs more memory than a reader's limit of {memory_limit} "
            f"(narrow the query, or raise the limit with --memory-limit): {message}"
        )
    if "corrupt database file" in message.lower():
        return LedgerIntegrityError(f"cannot read ledger {ledger}: {message}")
    return LedgerInputError(f"query failed: {message}")


_READ_ERRORS = (duckdb.Error, pa.ArrowException, OSError)


class QueryRows:
    """A running query's rows as Arrow record batches, computed as they are read; valid only
    inside the ``with`` block that made it (``Ledger.query_stream``)."""

    def __init__(self, reader: Any, translate: Callable[[BaseException], LedgerError]) -> None:
        self.schema: pa.Schema = reader.schema
        self.truncated = False
        self._reader = reader
        self._translate = translate

    @property
    def column_names(self) -> list[str]:
        return list(self.schema.names)

    def __iter__(self) -> Iterator[pa.RecordBatch]:
        while True:
            try:
                batch = self._reader.read_next_batch()
            except StopIteration:
                return
            except _READ_ERRORS as exc:
                raise self._translate(exc) from None
            if batch.num_rows:
                yield batch

    def capped(self, max_rows: int | None) -> Iterator[pa.RecordBatch]:
        """The batches up to ``max_rows`` rows in all (None: every row); ``truncated`` says
        afterwards whether the query had more (it is not run further)."""
        if max_rows is None:
            yield from self
            return
        count = 0
        batches = iter(self)
        for batch in batches:
            if count + batch.num_rows > max_rows:
                self.truncated = True
                if max_rows > count:
                    yield batch.slice(0, max_rows - count)
                return
            count += batch.num_rows
            yield batch
            if count == max_rows:
                self.truncated = next(batches, None) is not None
                return

    def read_all(self, max_rows: int | None = None) -> pa.Table:
        """Every row, or the first ``max_rows`` (then see ``truncated``)."""
        return pa.Table.from_batches(list(self.capped(max_rows)), schema=self.schema)


def open_rows(
    con: Any, sql: str, params: Any, translate: Callable[[BaseException], LedgerError]
) -> QueryRows:
    """Start the (screened) query and return its rows."""
    try:
        relation = con.sql(sql, params=params)
        if relation is None:
            raise LedgerInputError("query failed: the statement returns no rows")
        return QueryRows(relation.to_arrow_reader(BATCH_ROWS), translate)
    except _READ_ERRORS as exc:
        raise translate(exc) from None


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
