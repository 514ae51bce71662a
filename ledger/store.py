"""The ledger: ``Ledger`` (read side, verify) and ``LedgerWriter`` (one buffered batch).

Writes follow DuckDB's rule of one read-write process per file: a writer block takes the
exclusive lock, buffers entries in memory and, on a clean exit, appends them all in one
transaction (one Arrow bulk insert) and advances the head file. A block that raises writes
nothing. Readers take the lock shared (where they can: see ``lock``) and open the file
read-only; a query also runs under a memory limit and a time limit below the writers' lock
timeout, so a writer waiting for the lock outlasts any one query.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import duckdb
import pyarrow as pa

from ledger import catalog, liveness, lock, payloads
from ledger.chain import GENESIS_HASH, entry_hash, utc_now
from ledger.db import (
    DEFAULT_READER_MEMORY_LIMIT,
    check_memory_limit,
    connect,
    db_head,
    first_line,
    set_memory_limit,
)
from ledger.errors import (
    LedgerError,
    LedgerInputError,
    LedgerIntegrityError,
    LedgerNotFoundError,
    os_reason,
)
from ledger.headfile import Head, head_problem, read_head_file, write_head_file
from ledger.queries import Deadline, QueryRows, check_read_only, lineage, open_rows, query_error
from ledger.schema import ensure_schema, expected_view_definitions, has_entries_table
from ledger.schema import view_definitions as stored_views
from ledger.verify import (
    Entries,
    Mismatch,
    VerifyReport,
    check_chain,
    check_files,
    check_lineage,
    default_workers,
    recorded_artifacts,
)
from ledger.witness import (
    WitnessAppender,
    Witnessed,
    check_witnesses,
    default_witness_path,
    first_hashes,
    read_witness_file,
)
from parallelcbf_core.data.integrity import sha256_file

DEFAULT_LOCK_TIMEOUT_S = 30.0
#: a query's time limit: below DEFAULT_LOCK_TIMEOUT_S, with room for opening the database and
#: for DuckDB noticing the interrupt, so a writer waiting for the lock outlasts the query
DEFAULT_QUERY_TIMEOUT_S = 20.0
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


WitnessOption = str | os.PathLike[str] | None | Literal["default"]


class Ledger:
    """A ledger file (``runs/ledger.duckdb``) with its sibling ``.lock`` and ``.head`` files,
    and its witness file outside the runs directory (``ledger.witness``: ``witness`` is a path,
    None for none, or ``"default"``: ``$PARALLELCBF_WITNESS`` or the user's state directory).
    Constructing one opens nothing; each method takes the lock for as long as it needs."""

    def __init__(self, path: str | os.PathLike[str], *, witness: WitnessOption = "default") -> None:
        self.path = Path(path).absolute()
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self.head_path = self.path.with_name(self.path.name + ".head")
        self.witness_path: Path | None = (
            default_witness_path() if witness == "default"
            else None if witness is None else Path(witness).absolute()
        )

    @classmethod
    def in_runs_dir(
        cls, runs_dir: str | os.PathLike[str], *, witness: WitnessOption = "default"
    ) -> Ledger:
        return cls(Path(runs_dir) / LEDGER_FILENAME, witness=witness)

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
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LedgerError(
                f"cannot write ledger {self.path}: cannot create {self.path.parent}: "
                f"{os_reason(exc)}"
            ) from None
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
        """Append ``pending`` in one transaction. The head file names the batch as pending
        before the commit (failing to write it aborts the transaction: nothing is appended)
        and as committed after it; every failure is a LedgerError naming the file."""
        if not pending:
            return
        witness = None if self.witness_path is None else WitnessAppender(self.witness_path)
        try:
            genesis, last = self._commit_batch(pending, timeout)
            if witness is not None:
                witness.write(self.path, genesis, last)
        finally:
            if witness is not None:
                witness.close()

    def _commit_batch(
        self, pending: Sequence[tuple[str, str, str]], timeout: float
    ) -> tuple[str, Head]:
        """Append the batch; its ledger's first entry hash and the new head."""
        con = connect(self.path, read_only=False, timeout=timeout)
        try:
            con.begin()
            try:
                ensure_schema(con, self.path)
                current = db_head(con)
                problem = head_problem(current, read_head_file(self.head_path), self.head_path)
                if problem is not None:
                    raise LedgerIntegrityError(
                        f"refusing to append to ledger {self.path}: {problem}; "
                        "run `parallelcbf ledger verify`"
                    )
                committed: Head = current or (0, GENESIS_HASH)
                batch, last = _chain(committed, pending)
                genesis = (
                    str(batch.column("entry_hash")[0]) if committed[0] == 0
                    else _genesis(con) or GENESIS_HASH
                )
                con.register("_ledger_batch", batch)
                con.execute(
                    f"INSERT INTO ledger_entries ({_COLUMNS}) SELECT {_COLUMNS} FROM _ledger_batch"
                )
                con.unregister("_ledger_batch")
                try:
                    write_head_file(self.head_path, committed, pending=last)
                except OSError as exc:
                    raise LedgerError(
                        f"cannot append to ledger {self.path}: cannot write its head file "
                        f"{self.head_path}: {os_reason(exc)}; nothing was appended"
                    ) from None
                con.commit()
            except BaseException:
                with contextlib.suppress(duckdb.Error):
                    con.rollback()
                raise
        except duckdb.Error as exc:
            raise LedgerError(f"cannot append to ledger {self.path}: {first_line(exc)}") from exc
        finally:
            con.close()
        try:
            write_head_file(self.head_path, last)
        except OSError as exc:
            raise LedgerError(
                f"ledger {self.path}: {_entries(committed[0] + 1, last[0])} committed, but its "
                f"head file {self.head_path} could not be updated ({os_reason(exc)}); the head "
                "file names the batch as pending, which verify accepts and the next writer "
                "block completes"
            ) from None
        return genesis, last

    # -- reading -----------------------------------------------------------------------------

    @contextmanager
    def _reading(
        self, lock_timeout: float, memory_limit: str | None = None, *, guard: bool = True
    ) -> Iterator[Any]:
        """A read-only connection under the shared lock (without it where the lock file can
        neither be opened nor created: see ``lock``); ``memory_limit`` (None:
        DEFAULT_READER_MEMORY_LIMIT) for as long as it is open; ``guard``: refuse a database
        with objects the ledger did not create (``verify`` lists them instead)."""
        if memory_limit == DEFAULT_READER_MEMORY_LIMIT:
            memory_limit = None
        if memory_limit is not None:
            check_memory_limit(memory_limit)
        if not self.path.exists():
            raise LedgerNotFoundError(f"no ledger at {self.path} (run a flow first)")
        with lock.hold(self.lock_path, self.path, exclusive=False, timeout=lock_timeout):
            con = connect(self.path, read_only=True, timeout=lock_timeout)
            try:
                if guard:
                    catalog.refuse_foreign(con, self.path, "read")
                if memory_limit is not None:
                    set_memory_limit(con, memory_limit)
                yield con
            finally:
                if memory_limit is not None:  # for the readers that share the instance
                    with contextlib.suppress(duckdb.Error):
                        set_memory_limit(con, DEFAULT_READER_MEMORY_LIMIT)
                con.close()

    @contextmanager
    def query_stream(
        self,
        sql: str,
        params: Sequence[Any] | Mapping[str, Any] | None = None,
        *,
        timeout: float | None = DEFAULT_QUERY_TIMEOUT_S,
        memory_limit: str = DEFAULT_READER_MEMORY_LIMIT,
        lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S,
    ) -> Iterator[QueryRows]:
        """Run one read-only statement (SELECT or EXPLAIN) and yield its rows, computed as
        they are read (Arrow record batches); anything but a read raises LedgerReadOnlyError
        naming the statement type. The ledger stays locked for the ``with`` block: ``timeout``
        seconds (None: no limit) after the database was opened DuckDB is interrupted and the
        next read raises LedgerQueryTimeout, so read the rows and leave the block; don't wait
        on anything slow (a pipe to a pager) inside it. DuckDB may use ``memory_limit`` (see
        ``set_memory_limit``) and never spills to disk."""
        seconds = _time_limit(timeout)
        with self._reading(lock_timeout, memory_limit) as con:
            deadline = Deadline(con, seconds)
            try:

                def translate(exc: BaseException) -> LedgerError:
                    return query_error(exc, deadline, self.path, memory_limit)

                check_read_only(con, sql)
                yield open_rows(con, sql, params, translate)
            finally:
                deadline.cancel()

    def query(
        self,
        sql: str,
        params: Sequence[Any] | Mapping[str, Any] | None = None,
        *,
        timeout: float | None = DEFAULT_QUERY_TIMEOUT_S,
        memory_limit: str = DEFAULT_READER_MEMORY_LIMIT,
        max_rows: int | None = None,
        lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S,
    ) -> pa.Table:
        """Run one read-only statement (SELECT or EXPLAIN) and return all its rows; see
        ``query_stream``. More than ``max_rows`` rows (None: no cap) raises LedgerInputError
        without reading the rest."""
        if max_rows is not None and max_rows < 0:
            raise LedgerInputError(f"max_rows must be 0 or more, not {max_rows}")
        with self.query_stream(
            sql, params, timeout=timeout, memory_limit=memory_limit, lock_timeout=lock_timeout
        ) as rows:
            table = rows.read_all(max_rows)
        if rows.truncated:
            raise LedgerInputError(
                f"query returned more than {max_rows} rows (add a LIMIT, or raise max_rows)"
            )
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

    def genesis(self, *, lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S) -> str | None:
        """The entry hash of the first entry: the ledger's identity for its witnesses."""
        if not self.path.exists():
            return None
        with self._reading(lock_timeout) as con:
            return _genesis(con) if has_entries_table(con) else None

    def verify(
        self,
        rehash_files: bool = True,
        *,
        lock_timeout: float = DEFAULT_LOCK_TIMEOUT_S,
        workers: int | None = None,
        witnesses: Sequence[Witnessed] = (),
    ) -> VerifyReport:
        """Recompute the chain, compare the head with the head file, the views with their
        definitions and the catalog with the objects the ledger creates, check every lineage
        parent is recorded, check the head against the outside witnesses (the witness file,
        and ``witnesses``: pinned or Prefect-published heads), and (``rehash_files``) re-hash
        every recorded artifact file. The lock is held only while reading the database, not
        while hashing files."""
        started = time.perf_counter()
        found: list[Mismatch] = []
        witnessed = 0
        sources: list[str] = []

        def report(
            entries: int = 0, head: Head | None = None, files: int = 0, size: int = 0
        ) -> VerifyReport:
            elapsed = time.perf_counter() - started
            return VerifyReport(self.path, entries, head, files, size, elapsed, found,
                                witnessed, tuple(sources))

        if not self.path.exists():
            if not self.head_path.exists():
                raise LedgerNotFoundError(f"no ledger at {self.path} (run a flow first)")
            found.append(Mismatch("database", str(self.path), "missing, but its head file exists"))
            return report()
        try:
            with self._reading(lock_timeout, guard=False) as con:
                planted = catalog.foreign_objects(con)
                entries = _read_entries(con)
                views = stored_views(con)
                head = (entries.seq[-1], entries.entry_hash[-1]) if entries.seq else None
                found.extend(self._check_head(head))  # under the lock: no writer in between
        except (LedgerIntegrityError, duckdb.Error) as exc:
            found.append(Mismatch("database", str(self.path), f"unreadable: {first_line(exc)}"))
            return report()
        found[:0] = check_chain(entries)
        all_witnessed = list(witnesses)
        if self.witness_path is not None and self.witness_path.exists():
            from_file, malformed = read_witness_file(self.witness_path)
            all_witnessed += from_file
            found.extend(malformed)
        witness_problems, witnessed = check_witnesses(
            first_hashes(entries.seq, entries.entry_hash), self.path, all_witnessed
        )
        sources = sorted({w.source for w in all_witnessed})
        found.extend(witness_problems)
        if entries.seq or views:
            for name, sql in expected_view_definitions().items():
                if views.get(name) != sql:
                    state = "missing" if name not in views else "its definition was changed"
                    found.append(Mismatch("view", name, state))
        found.extend(
            Mismatch("catalog", thing, "not created by the ledger (planted in the database)")
            for thing in planted
        )
        records, unreadable = recorded_artifacts(entries)
        found.extend(unreadable)
        complete = not unreadable and None not in entries.payload
        found.extend(check_lineage(records, complete))
        if not rehash_files:
            return report(len(entries.seq), head)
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


def _entries(first: int, last: int) -> str:
    return f"entry {first} was" if first == last else f"entries {first} to {last} were"


def _time_limit(timeout: float | None) -> float | None:
    if timeout is None:
        return None
    if not (isinstance(timeout, int | float) and math.isfinite(timeout) and timeout > 0):
        raise LedgerInputError(f"a query's timeout must be positive seconds, not {timeout!r}")
    return float(timeout)


def _stored_path(path: str | os.PathLike[str], real_root: str) -> str:
    """``Ledger.stored_path`` with the root's real path computed once per writer block (this
    runs for every recorded artifact)."""
    real = os.path.realpath(path)
    if real.startswith(real_root + os.sep):
        return Path(os.path.relpath(real, real_root)).as_posix()
    return real


def _genesis(con: Any) -> str | None:
    rows = con.execute("SELECT entry_hash FROM ledger_entries WHERE seq = 1 LIMIT 1").fetchall()
    return str(rows[0][0]) if rows else None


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
