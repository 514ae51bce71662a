"""The chain head kept outside the database (``ledger.duckdb.head``).

A database rewritten from scratch with a fresh, internally consistent chain, or one with its
last entries deleted, still verifies against itself; it no longer matches this file. The file
is crash-consistent: before a batch commits it names the batch's last entry as ``pending``
beside the committed head, and after the commit it is rewritten without ``pending``. A crash
at any point leaves the database at one of the two heads the file names.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ledger.chain import GENESIS_HASH, utc_now
from ledger.errors import LedgerIntegrityError
from parallelcbf_core.data.integrity import atomic_write_json

Head = tuple[int, str]
#: the head of a ledger with no entries
EMPTY_HEAD: Head = (0, GENESIS_HASH)
FORMAT = "parallelcbf-ledger-head/1"


@dataclass(frozen=True)
class HeadFile:
    committed: Head
    pending: Head | None = None

    def accepts(self, head: Head) -> bool:
        return head == self.committed or head == self.pending


def _head(value: object) -> Head:
    if not isinstance(value, dict):
        raise ValueError("not an object")
    seq, entry_hash = value["seq"], value["entry_hash"]
    if not isinstance(seq, int) or not isinstance(entry_hash, str):
        raise ValueError("bad seq or entry_hash")
    return seq, entry_hash


def read_head_file(path: Path) -> HeadFile | None:
    """The head file's contents; None when it does not exist."""
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise LedgerIntegrityError(f"head file {path} is unreadable: {exc}") from None
    try:
        pending = document.get("pending")
        return HeadFile(_head(document), None if pending is None else _head(pending))
    except (AttributeError, KeyError, ValueError) as exc:
        raise LedgerIntegrityError(f"head file {path} is malformed: {exc}") from None


def write_head_file(path: Path, committed: Head, pending: Head | None = None) -> None:
    document: dict[str, object] = {
        "format": FORMAT,
        "ledger": path.name.removesuffix(".head"),
        "seq": committed[0],
        "entry_hash": committed[1],
        "updated_at": utc_now(),
    }
    if pending is not None:
        document["pending"] = {"seq": pending[0], "entry_hash": pending[1]}
    atomic_write_json(path, document)


def _show(head: Head) -> str:
    return f"seq {head[0]} ({head[1][:12]})"


def head_problem(db_head: Head | None, head_file: HeadFile | None, path: Path) -> str | None:
    """Why the database's head is not one the head file vouches for, or None when it is."""
    current = db_head or EMPTY_HEAD
    if head_file is None:
        if db_head is None:
            return None
        return (
            f"head file {path.name} is missing but the database holds entries up to "
            f"{_show(current)} (deleted, or the database was copied without it)"
        )
    if head_file.accepts(current):
        return None
    recorded = head_file.committed
    if current[0] < recorded[0]:
        why = f"entries after seq {current[0]} were deleted"
    elif current[0] > recorded[0]:
        why = "entries were added without updating the head file"
    else:
        why = "the database was rewritten"
    return f"database head is {_show(current)} but the head file records {_show(recorded)}: {why}"
