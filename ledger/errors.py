"""The ledger's exceptions: one base class, so callers (the CLI above all) can catch every
ledger failure with one ``except`` and print it as a single line."""

from __future__ import annotations


class LedgerError(Exception):
    """Any ledger failure; the message is one line meant for a person."""


class LedgerInputError(LedgerError, ValueError):
    """Bad input: an unknown artifact kind, a missing file, a payload that is not JSON, a
    query that DuckDB rejects, an unknown sha256."""


class LedgerNotFoundError(LedgerError):
    """There is no ledger file to read."""


class LedgerLockTimeout(LedgerError, TimeoutError):
    """Another process held the ledger for longer than the lock timeout."""


class LedgerQueryTimeout(LedgerError, TimeoutError):
    """A query ran past its time limit and was interrupted."""


class LedgerReadOnlyError(LedgerError):
    """A query tried to do more than read."""


class LedgerIntegrityError(LedgerError):
    """The ledger on disk disagrees with its head file (appending would launder the change), or
    its database file is not a readable DuckDB database (a corrupt header or block)."""


def os_reason(exc: OSError) -> str:
    """An OSError's reason without the traceback's noise ("No space left on device")."""
    return exc.strerror or str(exc) or type(exc).__name__
