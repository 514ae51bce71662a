"""Outside witnesses of the chain head, in the way transparency logs anchor theirs.

The head file sits beside the database, so whoever can rewrite the database consistently
(recompute every hash) can rewrite the head file too, and a local ``verify`` passes. A witness
is a head recorded somewhere such a rewrite does not reach. ``verify`` checks that the database
still holds each witnessed head at its seq: an entry hash commits to every entry before it, so
a witnessed seq N pins entries 1..N.

Witnesses come from three places:

* **the witness file**, outside the runs directory: every commit appends the new head as one
  JSON line (``$PARALLELCBF_WITNESS``, default ``$XDG_STATE_HOME/parallelcbf/witness.jsonl``,
  else ``~/.local/state/parallelcbf/witness.jsonl``; ``PARALLELCBF_WITNESS=off`` disables it);
* **the Prefect artifacts** ``ledger-head`` that every flow run publishes (``parallelcbf
  ledger verify --prefect``; the flows layer reads them, this package never imports Prefect);
* **a head the user pinned**, ``--expect-head SEQ:SHA``, copied from an earlier verify.

A witnessed head belongs to one ledger at one path: the hash of its first entry (its
``genesis``) and the database's absolute path. So a runs directory deleted and started again
keeps only its own witnesses, and a copy (a backup, a branch of experiments) written to at
another path is witnessed apart from the original: neither contradicts the other. A ledger
moved to a new path has no witnesses there until its next commit. A database at a path whose
latest witnessed head belongs to another ledger was replaced by one the writer never wrote
there (a forgery copied in, or a backup restored over newer entries): that is reported too.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from ledger.chain import utc_now
from ledger.errors import LedgerError, LedgerInputError
from ledger.headfile import Head
from ledger.payloads import is_sha256
from ledger.verify import Mismatch

WITNESS_ENV = "PARALLELCBF_WITNESS"
FORMAT = "parallelcbf-ledger-witness/1"
_OFF = frozenset({"", "0", "off", "none", "false"})
_PINNED = re.compile(r"(?P<seq>[0-9]+):(?P<sha>[0-9a-fA-F]{64})")


@dataclass(frozen=True)
class Witnessed:
    """One head some outside party recorded. ``genesis`` and ``ledger`` (the database's
    absolute path) say whose head it is; a pinned head has neither and applies to the ledger
    being verified."""

    source: str
    seq: int
    entry_hash: str
    genesis: str | None = None
    ledger: str | None = None
    at: str | None = None
    #: which record of the source (a flow run, a line number)
    record: str | None = None

    def describe(self) -> str:
        said = ", ".join(part for part in (self.record, self.at and f"at {self.at}") if part)
        return f"{self.source} ({said})" if said else self.source


def default_witness_path() -> Path | None:
    """Where commits append their heads; None when witnessing is switched off."""
    value = os.environ.get(WITNESS_ENV)
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser().absolute()
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "parallelcbf" / "witness.jsonl"


def parse_pinned(text: str) -> Witnessed:
    """``SEQ:SHA`` (as ``verify`` prints the head) as a pinned witness."""
    match = _PINNED.fullmatch(text.strip())
    if match is None:
        raise LedgerInputError(
            f"--expect-head must be SEQ:SHA256 (a seq and its 64-hex entry hash, as `ledger "
            f"verify` prints the head), not {text!r}"
        )
    return Witnessed("the pinned head (--expect-head)", int(match["seq"]), match["sha"].lower())


class WitnessAppender:
    """The witness file opened for appending before a batch commits (so a witness that cannot
    be written stops the batch, naming the file), written once the batch has committed."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError as exc:
            raise LedgerError(
                f"cannot open the ledger's witness file {path}: {exc.strerror or exc} (set "
                f"{WITNESS_ENV} to a writable file outside the runs directory, or to 'off')"
            ) from None

    def write(self, ledger: Path, genesis: str, head: Head) -> None:
        """Append one head (one ``write`` of one line under an exclusive lock, then fsync)."""
        line = json.dumps(
            {"format": FORMAT, "ledger": str(ledger), "genesis": genesis, "seq": head[0],
             "entry_hash": head[1], "at": utc_now()},
            sort_keys=True,
        )
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX)
            try:
                os.write(self._fd, (line + "\n").encode())
                os.fsync(self._fd)
            finally:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
        except OSError as exc:
            raise LedgerError(
                f"the batch is committed (head seq {head[0]}), but the witness file "
                f"{self.path} could not record it: {exc.strerror or exc}; verify still checks "
                "the earlier witnessed heads"
            ) from None

    def close(self) -> None:
        os.close(self._fd)


def read_witness_file(path: Path) -> tuple[list[Witnessed], list[Mismatch]]:
    """The heads in a witness file, and a mismatch per line that is not a witness record (a
    witness file that cannot be read is a mismatch: it was meant to be checked)."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        return [], [Mismatch("witness", str(path), f"unreadable: {exc.strerror or exc}")]
    found: list[Witnessed] = []
    problems: list[Mismatch] = []
    source = f"the witness file {path}"
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            seq, entry_hash, genesis = record["seq"], record["entry_hash"], record["genesis"]
            if not (isinstance(seq, int) and is_sha256(entry_hash) and is_sha256(genesis)):
                raise ValueError("bad seq, entry_hash or genesis")
            found.append(Witnessed(source, seq, entry_hash, genesis, str(record["ledger"]),
                                   str(record.get("at") or "") or None, f"line {number}"))
        except (ValueError, TypeError, KeyError) as exc:
            problems.append(Mismatch("witness", f"{path} line {number}",
                                     f"not a witness record ({exc})"))
    return found, problems


def check_witnesses(
    hashes: Mapping[int, str], ledger: Path, witnessed: Iterable[Witnessed]
) -> tuple[list[Mismatch], int]:
    """Mismatches between the database's entry hashes (``hashes``: seq -> entry_hash) and the
    witnessed heads; and how many witnessed heads of this ledger were checked. Each source
    reports its first contradicted head only (the rest follow from it), and a source whose
    latest head at this path belongs to another ledger reports that this one replaced it."""
    genesis = hashes.get(1)
    last = max(hashes, default=0)
    witnessed = list(witnessed)
    here_path = str(ledger)
    mine = [w for w in witnessed if w.genesis is None
            or (w.genesis == genesis and w.ledger in (None, here_path))]
    found: list[Mismatch] = []
    reported: set[str] = set()
    for w in sorted(mine, key=lambda w: w.seq):
        if w.source in reported:
            continue
        if w.seq > last:
            detail = (f"{w.describe()} witnessed seq {w.seq} ({w.entry_hash[:12]}), but the "
                      f"database ends at seq {last}: entries were deleted")
        elif hashes.get(w.seq) != w.entry_hash:
            held = hashes.get(w.seq)
            shown = "no entry" if held is None else f"entry_hash {held[:12]}"
            detail = (f"{w.describe()} witnessed seq {w.seq} as {w.entry_hash[:12]}, but the "
                      f"database holds {shown} there: the ledger was rewritten at or before "
                      f"seq {w.seq}")
        else:
            continue
        reported.add(w.source)
        found.append(Mismatch("witness", f"seq {w.seq}", detail))
    here = [w for w in witnessed if w.ledger == here_path]
    for source in sorted({w.source for w in here} - reported):
        latest = max((w for w in here if w.source == source), key=lambda w: (w.at or "", w.seq))
        if latest.genesis != genesis:
            first = latest.genesis[:12] if latest.genesis else "?"
            found.append(Mismatch(
                "witness", str(ledger),
                f"{latest.describe()}: the last head witnessed at this path (seq {latest.seq}) "
                f"belongs to another ledger (first entry {first}): this database replaced it, "
                "or was rewritten from its first entry",
            ))
    return found, len(mine)


def first_hashes(seqs: Sequence[int], entry_hashes: Sequence[str]) -> dict[int, str]:
    """seq -> entry_hash (the first row of a repeated seq; a repeat is the chain's finding)."""
    hashes: dict[int, str] = {}
    for seq, entry_hash in zip(seqs, entry_hashes, strict=True):
        hashes.setdefault(seq, entry_hash)
    return hashes
