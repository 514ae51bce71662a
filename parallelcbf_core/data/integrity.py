"""Integrity primitives every artifact goes through: canonical JSON, SHA-256, atomic writes.

An artifact is either absent or complete on disk: it is written to a temporary file in the same
directory, flushed and fsynced, renamed over the target (atomic on POSIX) and then the directory
entry itself is fsynced, so a crash at any instant leaves the old file or the new one, never a
torn mix. Hashes are plain SHA-256 of the file bytes, the same value ``sha256sum`` prints.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

#: read size for hashing: large enough that hashlib, not Python, sets the pace
HASH_CHUNK_BYTES = 1 << 20
#: permissions of written artifacts (readable by anyone who may audit them)
ARTIFACT_MODE = 0o644


def canonical_json(obj: Any) -> str:
    """Deterministic JSON: sorted keys, no whitespace, UTF-8, and no NaN or infinity (which
    are not JSON and would make two equal documents hash differently)."""
    return json.dumps(
        obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    )


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB chunks into one reused buffer."""
    digest = hashlib.sha256()
    buffer = bytearray(HASH_CHUNK_BYTES)
    view = memoryview(buffer)
    with open(path, "rb", buffering=0) as handle:
        while True:
            n = handle.readinto(buffer)
            if not n:
                break
            digest.update(view[:n])
    return digest.hexdigest()


def fsync_directory(directory: str | os.PathLike[str]) -> None:
    """Make a rename or unlink inside ``directory`` durable."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> str:
    """Write ``data`` to ``path`` atomically and durably; returns its SHA-256."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        os.fchmod(fd, ARTIFACT_MODE)  # mkstemp makes 0600; artifacts are for every reader
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    fsync_directory(target.parent)
    return sha256_bytes(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> str:
    """Write UTF-8 ``text`` to ``path`` atomically and durably; returns its SHA-256."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> str:
    """Write ``obj`` as canonical JSON atomically; returns the file's SHA-256."""
    return atomic_write_text(path, canonical_json(obj) + "\n")
