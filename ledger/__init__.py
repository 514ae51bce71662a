"""The run ledger: an append-only, hash-chained DuckDB file (``runs/ledger.duckdb``).

Every campaign, run, artifact, lineage edge, gate verdict and evaluation is an entry in one
table whose rows chain by SHA-256; SQL views (runs, artifacts, lineage, gates, evaluations,
entries) answer the common questions. One process writes (the flow), in batches; ``verify``
recomputes the chain, checks the head kept outside the database, and re-hashes the files.
Depends on ``parallelcbf_core.data`` only, never on Prefect.
"""

from ledger.chain import GENESIS_HASH, entry_hash
from ledger.db import DEFAULT_READER_MEMORY_LIMIT
from ledger.errors import (
    LedgerError,
    LedgerInputError,
    LedgerIntegrityError,
    LedgerLockTimeout,
    LedgerNotFoundError,
    LedgerQueryTimeout,
    LedgerReadOnlyError,
)
from ledger.payloads import ARTIFACT_KINDS
from ledger.schema import SCHEMA_VERSION
from ledger.store import (
    DEFAULT_LOCK_TIMEOUT_S,
    DEFAULT_QUERY_TIMEOUT_S,
    LEDGER_FILENAME,
    Ledger,
    LedgerWriter,
)
from ledger.verify import Mismatch, VerifyReport

__all__ = [
    "ARTIFACT_KINDS",
    "DEFAULT_LOCK_TIMEOUT_S",
    "DEFAULT_QUERY_TIMEOUT_S",
    "DEFAULT_READER_MEMORY_LIMIT",
    "GENESIS_HASH",
    "LEDGER_FILENAME",
    "SCHEMA_VERSION",
    "Ledger",
    "LedgerError",
    "LedgerInputError",
    "LedgerIntegrityError",
    "LedgerLockTimeout",
    "LedgerNotFoundError",
    "LedgerQueryTimeout",
    "LedgerReadOnlyError",
    "LedgerWriter",
    "Mismatch",
    "VerifyReport",
    "entry_hash",
]
