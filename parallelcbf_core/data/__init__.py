"""Layer-3 data: integrity primitives (here), the shard schema (``data.schema``), the shard
writer and reader (``data.shards``) and episode collection (``data.collection``).

Only the integrity primitives are imported by the package itself: the ledger and the CLI use
them, and they must not pay for importing torch or pandera.
"""

from parallelcbf_core.data.integrity import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    canonical_json,
    sha256_bytes,
    sha256_file,
)

__all__ = [
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "canonical_json",
    "sha256_bytes",
    "sha256_file",
]
