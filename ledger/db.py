"""Opening the DuckDB file: retries while a process that bypasses the ledger lock holds it,
and readers get a read-only connection with file-system access disabled, so that even a
statement that slipped past the read-only check cannot write to the ledger or to any file."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import duckdb

from ledger.errors import LedgerError, LedgerIntegrityError, LedgerLockTimeout
from ledger.headfile import Head

_RETRY_S = 0.05


def first_line(exc: BaseException) -> str:
    """DuckDB messages run over several lines (a caret under the SQL); the first says it all."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def connect(path: Path, *, read_only: bool, timeout: float) -> Any:
    """A DuckDB connection to ``path``; the caller already holds the ledger lock."""
    config: dict[str, str | bool | int | float | list[str]] = (
        {"enable_external_access": False} if read_only else {}
    )
    started = time.monotonic()
    while True:
        try:
            return duckdb.connect(str(path), read_only=read_only, config=config)
        except duckdb.IOException as exc:
            message = first_line(exc)
            if "could not set lock" not in message.lower():
                raise LedgerIntegrityError(f"cannot open ledger {path}: {message}") from None
            waited = time.monotonic() - started
            if waited >= timeout:
                raise LedgerLockTimeout(
                    f"ledger {path} is open in a process that bypasses the ledger lock "
                    f"({message}); gave up after {waited:.1f} s: only one process (the flow) "
                    "may write to the ledger at a time"
                ) from None
            time.sleep(_RETRY_S)
        except duckdb.Error as exc:
            raise LedgerError(f"cannot open ledger {path}: {first_line(exc)}") from None


def db_head(con: Any) -> Head | None:
    """(seq, entry_hash) of the entry with the highest seq; None for an empty ledger."""
    rows = con.execute(
        "SELECT seq, entry_hash FROM ledger_entries ORDER BY seq DESC LIMIT 1"
    ).fetchall()
    return (int(rows[0][0]), str(rows[0][1])) if rows else None
