"""Checking a ledger against itself, its head file and the files it records.

The chain is recomputed in seq order (a break is reported at the seq where it shows), the
database head is compared with the head file, and every recorded artifact is re-hashed on a
small thread pool (hashlib releases the GIL on large buffers, so threads add real throughput).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from ledger.chain import GENESIS_HASH, entry_hash
from ledger.headfile import Head
from parallelcbf_core.data.integrity import sha256_file


@dataclass(frozen=True)
class Mismatch:
    """One thing that differs. ``kind``: seq, chain, entry, head, witness, view, catalog,
    database, payload, lineage or file; ``where``: the seq, view, object, head file or file path
    it concerns."""

    kind: str
    where: str
    detail: str

    def __str__(self) -> str:
        return f"{self.kind} {self.where}: {self.detail}"


@dataclass(frozen=True)
class VerifyReport:
    ledger: Path
    entries: int
    head: Head | None
    files_checked: int
    bytes_hashed: int
    elapsed_s: float
    mismatches: list[Mismatch] = field(default_factory=list)
    #: witnessed heads of this ledger that were checked, and where they came from
    witnessed: int = 0
    witness_sources: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.mismatches


@dataclass(frozen=True)
class Entries:
    """The ``ledger_entries`` columns in seq order, as Python lists."""

    seq: Sequence[int]
    kind: Sequence[str]
    created_at: Sequence[str]
    payload: Sequence[str]
    prev_hash: Sequence[str]
    entry_hash: Sequence[str]


def _entry_problems(
    row: tuple[int, str, str, str, str, str], expected: int, previous: str, previous_seq: int
) -> list[Mismatch]:
    seq, kind, created_at, payload, prev_hash, stored = row
    where = f"seq {seq}"
    if None in row:
        return [Mismatch("entry", where, "has NULL columns (the table was altered)")]
    found = []
    if seq != expected:
        missing = "a repeated seq" if seq < expected else f"seq {expected}..{seq - 1} missing"
        found.append(
            Mismatch("seq", where, f"expected seq {expected}: {missing} (rows deleted or moved)")
        )
    if prev_hash != previous:
        link = "genesis" if previous_seq == 0 else f"the entry_hash of seq {previous_seq}"
        found.append(
            Mismatch("chain", where, f"prev_hash is not {link} (an entry before it was changed)")
        )
    if entry_hash(prev_hash, seq, kind, created_at, payload) != stored:
        found.append(
            Mismatch(
                "entry",
                where,
                "entry_hash does not match the entry's seq, kind, created_at and payload "
                "(edited or moved)",
            )
        )
    return found


def check_chain(entries: Entries) -> list[Mismatch]:
    """Every seq gap or repeat, broken prev link and entry whose hash disagrees with its
    contents. After a gap the expected seq resynchronises, so one deletion is one report."""
    found: list[Mismatch] = []
    expected, previous, previous_seq = 1, GENESIS_HASH, 0
    rows = zip(
        entries.seq,
        entries.kind,
        entries.created_at,
        entries.payload,
        entries.prev_hash,
        entries.entry_hash,
        strict=True,
    )
    for row in rows:
        found.extend(_entry_problems(row, expected, previous, previous_seq))
        seq = row[0]
        if seq is not None:
            expected, previous, previous_seq = max(expected, seq + 1), row[5], seq
    return found


@dataclass(frozen=True)
class Recorded:
    seq: int
    path: str
    sha256: str
    parents: tuple[str, ...] = ()


def recorded_artifacts(entries: Entries) -> tuple[list[Recorded], list[Mismatch]]:
    """The (seq, stored path, sha256) of every artifact entry."""
    records: list[Recorded] = []
    problems: list[Mismatch] = []
    for seq, kind, payload in zip(entries.seq, entries.kind, entries.payload, strict=True):
        if kind != "artifact" or payload is None:  # a NULL column is the chain's finding
            continue
        try:
            document = json.loads(payload)
            parents = tuple(str(p) for p in document.get("parents") or ())
            records.append(
                Recorded(seq, str(document["path"]), str(document["sha256"]), parents)
            )
        except (ValueError, TypeError, KeyError) as exc:
            problems.append(Mismatch("payload", f"seq {seq}", f"unreadable artifact entry: {exc}"))
    return records, problems


def check_lineage(records: Sequence[Recorded], complete: bool = True) -> list[Mismatch]:
    """Every lineage parent that names no artifact recorded before its child (the flows
    record a parent before anything made from it). Not ``complete`` (some artifact entries
    could not be read): a parent found nowhere may be one of them, and is not reported."""
    first_seq: dict[str, int] = {}
    for record in records:
        first_seq.setdefault(record.sha256, record.seq)
    found: list[Mismatch] = []
    for record in records:
        for parent in record.parents:
            seen = first_seq.get(parent)
            if seen is None:
                if not complete:
                    continue
                why = "names no artifact in the ledger"
            elif seen >= record.seq:
                why = f"is recorded only after it (seq {seen})"
            else:
                continue
            found.append(Mismatch(
                "lineage", f"seq {record.seq}",
                f"parent {parent[:12]} of artifact {record.sha256[:12]} {why}",
            ))
    return found


def _hash(path: Path) -> tuple[str | None, int, str | None]:
    """(sha256, bytes, None) or (None, 0, why it could not be hashed)."""
    try:
        size = path.stat().st_size
        return sha256_file(path), size, None
    except FileNotFoundError:
        return None, 0, "missing"
    except OSError as exc:
        return None, 0, f"unreadable ({exc.strerror or exc})"


def default_workers() -> int:
    """Hashing threads: one per CPU this process may use, at most 4 (disk-bound beyond)."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(4, cpus or 1))


def check_files(
    records: Sequence[Recorded], resolve: Callable[[str], Path], workers: int
) -> tuple[list[Mismatch], int, int]:
    """Re-hash each recorded file once; (mismatches, files hashed, bytes hashed), mismatches
    in the order the files were first recorded. A path recorded with two different hashes
    was overwritten: the older record fails."""
    by_path: dict[Path, list[Recorded]] = {}
    for record in records:
        by_path.setdefault(resolve(record.path), []).append(record)
    paths = list(by_path)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        results = list(pool.map(_hash, paths))
    found: list[Mismatch] = []
    files = total = 0
    for path, (actual, size, problem) in zip(paths, results, strict=True):
        if problem is not None:
            seqs = ", ".join(str(r.seq) for r in by_path[path])
            found.append(Mismatch("file", str(path), f"{problem} (recorded at seq {seqs})"))
            continue
        files += 1
        total += size
        for record in by_path[path]:
            if record.sha256 != actual:
                found.append(
                    Mismatch(
                        "file",
                        str(path),
                        f"sha256 is {actual} but seq {record.seq} recorded {record.sha256} "
                        "(file changed)",
                    )
                )
    return found, files, total
