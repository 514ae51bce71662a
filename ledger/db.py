"""Opening the DuckDB file: retries while a process that bypasses the ledger lock holds it,
and readers get a read-only connection with file-system access disabled, so that even a
statement that slipped past the read-only check cannot write to the ledger or to any file.

Readers never spill to a temporary directory (a reader writes nothing, and the runs directory
may be read-only), and have a memory limit (``DEFAULT_READER_MEMORY_LIMIT`` unless a query
sets another, rather than DuckDB's default of 80 % of RAM): a query that needs more fails in
one line.
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import duckdb

from ledger.errors import LedgerError, LedgerInputError, LedgerIntegrityError, LedgerLockTimeout
from ledger.headfile import Head

_RETRY_S = 0.05
#: DuckDB's memory limit for readers, unless a query asks for another
DEFAULT_READER_MEMORY_LIMIT = "1GiB"
#: every reader opens the file with this configuration: in one process DuckDB refuses a second
#: connection to a file with a configuration other than the open one's (a query and a verify
#: in two threads)
_READER_CONFIG: dict[str, str | bool | int | float | list[str]] = {
    "enable_external_access": False,
    "temp_directory": "",  # never spill: a reader writes nothing
    "memory_limit": DEFAULT_READER_MEMORY_LIMIT,
}
_SIZE = re.compile(r"\s*\d+(\.\d+)?\s*([kmgt]i?b|b|bytes)\s*", re.IGNORECASE)


def first_line(exc: BaseException) -> str:
    """DuckDB messages run over several lines (a caret under the SQL); the first says it all."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def connect(path: Path, *, read_only: bool, timeout: float) -> Any:
    """A DuckDB connection to ``path``; the caller already holds the ledger lock (or, for a
    reader, knows no writer can take it).

    A file DuckDB cannot read as a database (a corrupt header or block) raises
    LedgerIntegrityError; one the operating system will not open (permissions, a read-only
    file system for a writer, a full disk) raises LedgerError naming it."""
    config = dict(_READER_CONFIG) if read_only else {}
    started = time.monotonic()
    while True:
        try:
            con = duckdb.connect(str(path), read_only=read_only, config=config)
            if read_only:  # a long query would draw one on stderr, where errors are one line
                con.execute("SET enable_progress_bar = false")
            return con
        except duckdb.Error as exc:
            message = first_line(exc)
            if "could not set lock" not in message.lower():
                if isinstance(exc, duckdb.IOException) and "cannot open file" in message.lower():
                    raise LedgerError(f"cannot open ledger {path}: {message}") from None
                raise LedgerIntegrityError(f"cannot open ledger {path}: {message}") from None
            waited = time.monotonic() - started
            if waited >= timeout:
                raise LedgerLockTimeout(
                    f"ledger {path} is open in a process that bypasses the ledger lock "
                    f"({message}); gave up after {waited:.1f} s: only one process (the flow) "
                    "may write to the ledger at a time"
                ) from None
            time.sleep(_RETRY_S)


def check_memory_limit(memory_limit: str) -> str:
    if not _SIZE.fullmatch(memory_limit):
        raise LedgerInputError(f"memory limit {memory_limit!r} is not a size like 512MB or 2GiB")
    return memory_limit.strip()


def set_memory_limit(con: Any, memory_limit: str) -> None:
    """Set a reader's memory limit. DuckDB keeps it per database instance, which the process's
    readers of one file share while any of them is open: the last one set applies to all."""
    try:
        con.execute(f"SET memory_limit = '{check_memory_limit(memory_limit)}'")
    except duckdb.Error as exc:
        raise LedgerInputError(f"memory limit {memory_limit!r}: {first_line(exc)}") from None


def db_head(con: Any) -> Head | None:
    """(seq, entry_hash) of the entry with the highest seq; None for an empty ledger."""
    rows = con.execute(
        "SELECT seq, entry_hash FROM ledger_entries ORDER BY seq DESC LIMIT 1"
    ).fetchall()
    return (int(rows[0][0]), str(rows[0][1])) if rows else None
