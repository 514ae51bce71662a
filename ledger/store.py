"""The ledger: ``Ledger`` (read side, verify) and ``LedgerWriter`` (one buffered batch).

Writes follow DuckDB's rule of one read-write process per file: a writer block takes the
exclusive lock, buffers entries in memory and, on a clean exit, appends them all in one
transaction (one Arrow bulk insert) and advances the head file. A block that raises writes
nothing. Readers take the lock shared and open the file read-only.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa

from ledger import liveness, lock, payloads
from ledger.chain import GENESIS_HASH, entry_hash, utc_now
from ledger.db import connect, db_head, first_line
from ledger.errors import LedgerError, LedgerInputError, LedgerIntegrityError, LedgerNotFoundError
from ledger.headfile import Head, head_problem, read_head_file, write_head_file
from ledger.queries import check_read_only, lineage, run_query
from ledger.schema import ensure_schema, expected_view_definitions, has_entries_table
from ledger.schema import view_definitions as stored_views
from ledger.verify import (
    Entries,
    Mismatch,
    VerifyReport,
    check_chain,
    check_files,
    default_workers,
    recorded_artifacts,
)
from parallelcbf_core.data.integrity import sha256_file

DEFAULT_LOCK_TIMEOUT_S = 30.0
LEDGER_FILENAME = "ledger.duckdb"

_BATCH_SCHEMA = pa.schema(
    [
        ("seq", pa.int64()),
        ("kind", pa.string()),
        ("created_at", pa.string()),
        ("payload", pa.string()),
        ("prev_hash", pa.string()),
        ("entry_hash", pa.string()),
    ]
)
_COLUMNS = ", ".join(_BATCH_SCHEMA.names)


class Ledger:
    """A ledger file (``runs/ledger.duckdb``) with its sibling ``.lock`` and ``.head`` files.
    Constructing one opens nothing; each method takes the lock for as long as it needs."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path).absolute()
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self.head_path = self.path.with_name(self.path.name + ".head")

    @classmethod
    def in_runs_dir(cls, runs_dir: str | os.PathLike[str]) -> Ledger:
        return cls(Path(runs_dir) / LEDGER_FILENAME)

    def __repr__(self) -> str:
        return f"Ledger({str(self.path)!r})"

    @property
    def root(self) -> Path:
        """The directory artifact paths are stored relative to (the ledger's own), so a runs
        directory moved as a whole still verifies."""
        return self.path.parent

    def stored_path(self, path: str | os.PathLike[str]) -> str:
        """How an artifact path is recorded: relative to ``root`` when inside it (POSIX
        separators), else absolute. A relative ``path`` is taken from the working directory."""
        return _stored_path(path, os.path.realpath(self.root))

    def resolve_path(self, stored: str) -> Path:
        """The file a recorded artifact path names (the inverse of ``stored_path``)."""
        candidate = Path(stored)
        return candidate if candidate.is_absolute() else self.root / candidate

    # -- writing -----------------------------------------------------------------------------

    @contextmanager
    def writer(self, lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S) -> Iterator[LedgerWriter]:
        """A writer block; creates the ledger's directory. Raises LedgerLockTimeout when
        another process keeps the ledger for ``lock_timeout`` seconds."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with lock.hold(self.lock_path, self.path, exclusive=True, timeout=lock_timeout):
            batch = LedgerWriter(self)
            try:
                yield batch
            finally:
                pending = batch._close()
            self._commit(pending, lock_timeout)

    def append_many(
        self,
        entries: Iterable[tuple[str, Mapping[str, Any]]],
        lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S,
    ) -> None:
        """Append ``(kind, payload)`` pairs in one writer block."""
        with self.writer(lock_timeout) as w:
            for kind, payload in entries:
                w.append(kind, payload)

    def _commit(self, pending: Sequence[tuple[str, str, str]], timeout: float) -> None:
        if not pending:
            return
        con = connect(self.path, read_only=False, timeout=timeout)
        try:
            con.begin()
            try:
                ensure_schema(con)
                current = db_head(con)
                problem = head_problem(current, read_head_file(self.head_path), self.head_path)
                if problem is not None:
                    raise LedgerIntegrityError(
                        f"refusing to append to ledger {self.path}: {problem}; "
                        "run `parallelcbf ledger verify`"
                    )
                committed: Head = current or (0, GENESIS_HASH)
                batch, last = _chain(committed, pending)
                con.register("_ledger_batch", batch)
                con.execute(
                    f"INSERT INTO ledger_entries ({_COLUMNS}) SELECT {_COLUMNS} FROM _ledger_batch"
                )
                con.unregister("_ledger_batch")
                write_head_file(self.head_path, committed, pending=last)
                con.commit()
            except BaseException:
                with contextlib.suppress(duckdb.Error):
                    con.rollback()
                raise
        except duckdb.Error as exc:
            raise LedgerError(f"cannot append to ledger {self.path}: {first_line(exc)}") from exc
        finally:
            con.close()
        write_head_file(self.head_path, last)

    # -- reading -----------------------------------------------------------------------------

    @contextmanager
    def _reading(self, lock_timeout: float) -> Iterator[Any]:
        """A read-only connection under the shared lock."""
        if not self.path.exists():
            raise LedgerNotFoundError(f"no ledger at {self.path} (run a flow first)")
        with lock.hold(self.lock_path, self.path, exclusive=False, timeout=lock_timeout):
            con = connect(self.path, read_only=True, timeout=lock_timeout)
            try:
                yield con
            finally:
                con.close()

    def query(
        self,
        sql: str,
        params: Sequence[Any] | Mapping[str, Any] | None = None,
        *,
        lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S,
    ) -> pa.Table:
        """Run one read-only statement (SELECT or EXPLAIN); anything else raises
        LedgerReadOnlyError naming the statement type."""
        with self._reading(lock_timeout) as con:
            check_read_only(con, sql)
            table: pa.Table = run_query(con, sql, params)
            return table

    def lineage(
        self, sha256: str, *, lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S
    ) -> list[dict[str, Any]]:
        """The artifact ``sha256`` and its ancestors back to the roots: dicts with depth,
        sha256, kind, path, bytes, rows, run_id, stage, created_at and parents."""
        with self._reading(lock_timeout) as con:
            return lineage(con, sha256)

    def head(self, *, lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S) -> Head | None:
        """(seq, entry_hash) of the last entry; None when the ledger has none (or no file)."""
        if not self.path.exists():
            return None
        with self._reading(lock_timeout) as con:
            return db_head(con) if has_entries_table(con) else None

    def verify(
        self,
        rehash_files: bool = True,
        *,
        lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S,
        workers: int | None = None,
    ) -> VerifyReport:
        """Recompute the chain, compare the head with the head file and the views with their
        definitions, and (``rehash_files``) re-hash every recorded artifact file. The lock is
        held only while reading the database, not while hashing files."""
        started = time.perf_counter()
        found: list[Mismatch] = []

        def report(
            entries: int = 0, head: Head | None = None, files: int = 0, size: int = 0
        ) -> VerifyReport:
            elapsed = time.perf_counter() - started
            return VerifyReport(self.path, entries, head, files, size, elapsed, found)

        if not self.path.exists():
            if not self.head_path.exists():
                raise LedgerNotFoundError(f"no ledger at {self.path} (run a flow first)")
            found.append(Mismatch("database", str(self.path), "missing, but its head file exists"))
            return report()
        try:
            with self._reading(lock_timeout) as con:
                entries = _read_entries(con)
                views = stored_views(con)
                head = (entries.seq[-1], entries.entry_hash[-1]) if entries.seq else None
                found.extend(self._check_head(head))  # under the lock: no writer in between
        except (LedgerIntegrityError, duckdb.Error) as exc:
            found.append(Mismatch("database", str(self.path), f"unreadable: {first_line(exc)}"))
            return report()
        found[:0] = check_chain(entries)
        if entries.seq or views:
            for name, sql in expected_view_definitions().items():
                if views.get(name) != sql:
                    state = "missing" if name not in views else "its definition was changed"
                    found.append(Mismatch("view", name, state))
        if not rehash_files:
            return report(len(entries.seq), head)
        records, unreadable = recorded_artifacts(entries)
        found.extend(unreadable)
        file_problems, files, size = check_files(
            records, self.resolve_path, workers or default_workers()
        )
        found.extend(file_problems)
        return report(len(entries.seq), head, files, size)

    def _check_head(self, head: Head | None) -> list[Mismatch]:
        try:
            problem = head_problem(head, read_head_file(self.head_path), self.head_path)
        except LedgerIntegrityError as exc:
            problem = str(exc)
        return [] if problem is None else [Mismatch("head", self.head_path.name, problem)]


def _stored_path(path: str | os.PathLike[str], real_root: str) -> str:
    """``Ledger.stored_path`` with the root's real path computed once per writer block (this
    runs for every recorded artifact)."""
    real = os.path.realpath(path)
    if real.startswith(real_root + os.sep):
        return Path(os.path.relpath(real, real_root)).as_posix()
    return real


def _read_entries(con: Any) -> Entries:
    if not has_entries_table(con):
        return Entries([], [], [], [], [], [])
    table = con.sql(f"SELECT {_COLUMNS} FROM ledger_entries ORDER BY seq").to_arrow_table()
    return Entries(*(table.column(name).to_pylist() for name in _BATCH_SCHEMA.names))


def _chain(committed: Head, pending: Sequence[tuple[str, str, str]]) -> tuple[pa.Table, Head]:
    """The batch as an Arrow table, hash-chained onto ``committed``; and its last head."""
    seq, previous = committed
    seqs: list[int] = []
    prevs: list[str] = []
    hashes: list[str] = []
    for kind, created_at, payload_json in pending:
        seq += 1
        current = entry_hash(previous, seq, kind, created_at, payload_json)
        seqs.append(seq)
        prevs.append(previous)
        hashes.append(current)
        previous = current
    kinds, created, bodies = (list(column) for column in zip(*pending, strict=True))
    table = pa.Table.from_arrays(
        [pa.array(seqs, pa.int64()), kinds, created, bodies, prevs, hashes], schema=_BATCH_SCHEMA
    )
    return table, (seq, previous)


class LedgerWriter:
    """Entries buffered for one writer block (see ``Ledger.writer``); each is validated and
    serialised when appended, so a bad payload fails at the call that made it."""

    def __init__(self, ledger: Ledger) -> None:
        self._real_root = os.path.realpath(ledger.root)
        self._pending: list[tuple[str, str, str]] = []
        self._open = True

    def __len__(self) -> int:
        return len(self._pending)

    def _close(self) -> list[tuple[str, str, str]]:
        self._open = False
        return self._pending

    def append(self, kind: str, payload: Mapping[str, Any]) -> None:
        """Buffer one entry. Known kinds (run_started, run_finished, artifact, gate,
        evaluation) must carry their fields; an artifact's path is stored relative to the
        ledger's directory when inside it and must name an existing file."""
        if not self._open:
            raise LedgerError("this writer block has ended; open a new one to append")
        payloads.validate(kind, payload)
        if kind == "artifact":
            path = payload["path"]
            if not os.path.isfile(path):
                raise LedgerInputError(f"cannot record artifact: no file at {path}")
            payload = {**payload, "path": _stored_path(path, self._real_root)}
        self._pending.append((kind, utc_now(), payloads.encode(kind, payload)))

    def record_run_started(
        self,
        run_id: str,
        flow: str,
        campaign: str | None,
        prereg_sha256: str | None,
        parameters: Mapping[str, Any],
        code_version: str | None,
        *,
        environment: Mapping[str, Any] | None = None,
        safety: Mapping[str, Any] | None = None,
        process: Mapping[str, Any] | None = None,
    ) -> None:
        """Record a run's start; ``environment`` and ``safety`` are the committed spec's
        sections the run executes with (``ledger query``: which filter and scene settings
        produced what). ``process`` is the run's writer (pid, host, start time; default this
        process): a run left ``running`` whose process is gone is stale (``ledger.liveness``)."""
        payload: dict[str, Any] = {
            "run_id": run_id,
            "flow": flow,
            "campaign": campaign,
            "prereg_sha256": prereg_sha256,
            "parameters": dict(parameters),
            "code_version": code_version,
        }
        if environment is not None:
            payload["environment"] = dict(environment)
        if safety is not None:
            payload["safety"] = dict(safety)
        payload["process"] = dict(process) if process is not None else liveness.this_process()
        self.append("run_started", payload)

    def record_run_finished(self, run_id: str, status: str) -> None:
        self.append("run_finished", {"run_id": run_id, "status": status})

    def record_artifact(
        self,
        path: str | os.PathLike[str],
        kind: str,
        *,
        sha256: str | None = None,
        bytes: int | None = None,
        rows: int | None = None,
        run_id: str | None = None,
        stage: str | None = None,
        parents: Iterable[str] = (),
        metadata: Mapping[str, Any] | None = None,
    ) -> str:
        """Record a file; its sha256 and size are computed when not given (give them when the
        task that wrote the file already hashed it). Returns the sha256."""
        if kind not in payloads.ARTIFACT_KINDS:
            expected = ", ".join(sorted(payloads.ARTIFACT_KINDS))
            raise LedgerInputError(f"unknown artifact kind {kind!r}: expected one of {expected}")
        file = os.fspath(path)
        try:
            size = bytes if bytes is not None else os.stat(file).st_size
            digest = sha256 if sha256 is not None else sha256_file(file)
        except OSError as exc:
            raise LedgerInputError(
                f"cannot record {kind} artifact: no file at {file} ({exc.strerror})"
            ) from None
        self.append(
            "artifact",
            {
                "sha256": digest,
                "kind": kind,
                "path": file,
                "bytes": size,
                "rows": rows,
                "run_id": run_id,
                "stage": stage,
                "parents": list(dict.fromkeys(parents)),
                "metadata": None if metadata is None else dict(metadata),
            },
        )
        return digest

    def record_gate(
        self,
        run_id: str,
        stage: str,
        metric: str,
        value: float,
        threshold: float | None,
        passed: bool,
        *,
        op: str | None = None,
        message: str | None = None,
    ) -> None:
        """A gate verdict. ``value`` may be NaN or infinite (a diverged loss is exactly what a
        gate halts on); it is stored by name and the ``gates`` view casts it back."""
        self.append(
            "gate",
            {
                "run_id": run_id,
                "stage": stage,
                "metric": metric,
                "value": payloads.as_number("gate", "value", value),
                "threshold": (
                    None
                    if threshold is None
                    else payloads.as_number("gate", "threshold", threshold)
                ),
                "passed": bool(passed),
                "op": op,
                "message": message,
            },
        )

    def record_evaluation(
        self,
        run_id: str,
        stage: str,
        scene: str,
        episodes: int,
        success: int,
        collision: int,
        out_of_arena: int,
        timeout: int,
    ) -> None:
        counts = {
            "episodes": episodes,
            "success": success,
            "collision": collision,
            "out_of_arena": out_of_arena,
            "timeout": timeout,
        }
        self.append(
            "evaluation",
            {"run_id": run_id, "stage": stage, "scene": scene}
            | {name: payloads.as_count("evaluation", name, n) for name, n in counts.items()},
        )
