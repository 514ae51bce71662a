"""The hash chain: how one entry's hash is computed from its predecessor's.

``entry_hash = sha256(prev_hash || canonical_json(body))`` with
``body = {"seq", "kind", "created_at", "payload"}``: DESIGN.md's "payload" is this whole body, so
an entry's position, kind and timestamp are protected along with its content. The stored
``payload`` column is ``canonical_json(payload)``; the body's canonical JSON is assembled from
that stored text (keys in sorted order), which is byte-for-byte ``canonical_json(body)`` and
means verification hashes exactly the bytes on disk.
"""

from __future__ import annotations

import datetime as dt

from parallelcbf_core.data.integrity import canonical_json, sha256_bytes

#: ``prev_hash`` of the first entry (seq 1)
GENESIS_HASH = "0" * 64


def entry_hash(prev_hash: str, seq: int, kind: str, created_at: str, payload_json: str) -> str:
    """Hex SHA-256 of ``prev_hash`` followed by the canonical JSON of the entry's body."""
    body = (
        f'{{"created_at":{canonical_json(created_at)},"kind":{canonical_json(kind)},'
        f'"payload":{payload_json},"seq":{seq}}}'
    )
    return sha256_bytes((prev_hash + body).encode("utf-8"))


def utc_now() -> str:
    """The entry timestamp: UTC, ISO-8601 with microseconds (sorts as text)."""
    return dt.datetime.now(dt.UTC).isoformat(timespec="microseconds")
