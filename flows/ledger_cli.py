"""``parallelcbf ledger ...``: verify, query and walk the lineage of the run ledger.

Exit codes:

- 0 success: an intact ledger for ``verify``; rows for ``query`` (also when ``--max-rows``
  cut them short: the table says so, csv and json add a note on stderr);
- 1 integrity failure: ``verify`` found mismatches (each on its own line), or the database is
  not a readable DuckDB file (a corrupt header or block): ``verify`` names it as a mismatch,
  ``query`` and ``lineage`` fail with one line;
- 2 bad input, or the command could not run: no ledger, a file the operating system will not
  open, a refused or failing query, a query past its ``--timeout`` or ``--memory-limit``, an
  unknown sha256, a lock timeout.

Errors are one line on stderr (``error: ...``), never a traceback. Reading needs no write
access: the commands work on a read-only mount.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path
from typing import IO, Annotated, Any, NoReturn

import pyarrow as pa
import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from ledger import (
    DEFAULT_LOCK_TIMEOUT_S,
    DEFAULT_QUERY_TIMEOUT_S,
    DEFAULT_READER_MEMORY_LIMIT,
    Ledger,
    LedgerError,
    LedgerIntegrityError,
    VerifyReport,
)
from ledger.liveness import running_runs
from ledger.queries import QueryRows
from ledger.witness import WITNESS_ENV, Witnessed, parse_pinned

ledger_app = typer.Typer(
    help="The hash-chained run ledger (runs/ledger.duckdb): verify it, query it, trace lineage.",
    no_args_is_help=True,
    add_completion=False,
)

RunsDir = Annotated[
    Path,
    typer.Option(
        "--runs-dir",
        help="Runs directory holding ledger.duckdb, shards, checkpoints and reports.",
        file_okay=False,
    ),
]


def _console() -> Console:
    console = Console(highlight=False)
    console.width = max(console.width, 160)  # sha256 digests are 64 columns
    return console


def _fail(message: str, code: int = 2) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _fail_with(exc: LedgerError) -> NoReturn:
    """Exit 1 for a database that is not a readable ledger, 2 for everything else."""
    _fail(str(exc), 1 if isinstance(exc, LedgerIntegrityError) else 2)


def _size(n: int) -> str:
    for scale, unit in ((1 << 30, "GiB"), (1 << 20, "MiB"), (1 << 10, "KiB")):
        if n >= scale:
            return f"{n / scale:.2f} {unit}"
    return f"{n} B"


def _print_report(report: VerifyReport, rehashed: bool) -> None:
    head = "none" if report.head is None else f"seq {report.head[0]} {report.head[1]}"
    files = (
        f"{report.files_checked} files re-hashed ({_size(report.bytes_hashed)})"
        if rehashed
        else "files not re-hashed"
    )
    typer.echo(f"ledger {report.ledger}: {report.entries} entries, {files}, head {head}")
    if report.witnessed:
        typer.echo(f"witnessed: {report.witnessed} heads checked against "
                   f"{'; '.join(report.witness_sources)}")
    else:
        typer.echo("witnessed: no outside witness holds a head of this ledger, so a consistent "
                   "rewrite of the database and its head file would go unnoticed (pin one with "
                   "--expect-head, or check --prefect)")
    if report.ok:
        typer.echo(f"intact (verified in {report.elapsed_s:.2f} s)")
        return
    typer.echo(f"TAMPERED: {len(report.mismatches)} mismatches")
    for mismatch in report.mismatches:
        typer.echo(f"  {mismatch}")


def _print_stale_runs(ledger: Ledger) -> None:
    """One line per run recorded running whose process is gone (``ledger.liveness``)."""
    try:
        runs = running_runs(ledger)
    except LedgerError:
        return  # an unreadable ledger: verify has said so
    for run in runs:
        if run.stale:
            typer.echo(run.warning)


@ledger_app.command()
def verify(
    runs_dir: RunsDir = Path("runs"),
    rehash_files: Annotated[
        bool, typer.Option("--rehash-files/--no-rehash-files", help="Re-hash recorded files.")
    ] = True,
    expect_head: Annotated[
        list[str] | None,
        typer.Option(
            "--expect-head", metavar="SEQ:SHA256",
            help="A head you kept from an earlier verify: the ledger must still hold it "
            "(repeatable).",
        ),
    ] = None,
    witness: Annotated[
        Path | None,
        typer.Option(
            "--witness", dir_okay=False,
            help=f"Witness file to check (default: ${WITNESS_ENV}, else "
            "~/.local/state/parallelcbf/witness.jsonl; every commit appends its head there).",
        ),
    ] = None,
    prefect: Annotated[
        bool,
        typer.Option(
            "--prefect/--no-prefect",
            help="Also check the ledger-head artifacts every run published to Prefect (the "
            "server at PREFECT_API_URL, else the local Prefect database).",
        ),
    ] = False,
) -> None:
    """Check the chain, the head file, the catalog, the lineage, every recorded file, and the
    head against outside witnesses.

    Exit 0 when intact, 1 naming each mismatch on its own line, 2 when there is no ledger or an
    option is malformed. A run recorded running whose process is gone (killed without recording
    its end) is named on a line of its own: a warning, not a mismatch.
    """
    if witness is not None and not witness.is_file():
        _fail(f"no witness file at {witness} (--witness)")
    ledger = Ledger.in_runs_dir(runs_dir, witness=witness or "default")
    try:
        witnesses = [parse_pinned(text) for text in expect_head or ()]
        if prefect:
            witnesses += _published_heads()
        report = ledger.verify(rehash_files=rehash_files, witnesses=witnesses)
    except LedgerError as exc:
        _fail_with(exc)
    _print_report(report, rehash_files)
    _print_stale_runs(ledger)
    if not report.ok:
        raise typer.Exit(1)


def _published_heads() -> list[Witnessed]:
    from tasks.summary import published_heads

    try:
        return published_heads()
    except Exception as exc:  # an unreachable or refusing API: one line, whatever httpx raised
        message = str(exc).strip().splitlines()
        _fail(f"cannot read the ledger-head artifacts from Prefect: "
              f"{message[0] if message else type(exc).__name__}")


def _cell(value: Any) -> str:
    if value is None:
        return ""
    return value if isinstance(value, str) else json.dumps(value, default=str)


def _jsonable(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return value


#: rows the table format prints unless --max-rows says otherwise
TABLE_MAX_ROWS = 10_000
#: csv and json output is buffered in memory up to this size, then in a temporary file
_SPOOL_BYTES = 32 << 20
_NARROW = "use LIMIT, or a smaller --max-rows"


def _more_rows(shown: int) -> str:
    return (
        f"showing the first {shown:,} row{'' if shown == 1 else 's'}; the query returned more "
        "(use LIMIT, or --max-rows N, 0 for all)"
    )


def _print_table(table: pa.Table, truncated: bool) -> None:
    shown = Table(show_lines=False)
    for name in table.column_names:
        shown.add_column(name, overflow="fold")
    for row in table.to_pylist():
        shown.add_row(*(Text(_cell(v)) for v in row.values()))
    console = _console()
    console.print(shown)
    n = table.num_rows
    console.print(_more_rows(n) if truncated else f"{n} row{'' if n == 1 else 's'}")


def _write_rows(rows: QueryRows, fmt: str, out: IO[str], max_rows: int | None) -> int:
    """Write the rows as csv or as a json array of objects, batch by batch; their number."""
    count = 0
    if fmt == "csv":
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(rows.column_names)
        for batch in rows.capped(max_rows):
            writer.writerows([_cell(v) for v in row.values()] for row in batch.to_pylist())
            count += batch.num_rows
        return count
    out.write("[")
    for batch in rows.capped(max_rows):
        for row in batch.to_pylist():
            document = {k: _jsonable(v) for k, v in row.items()}
            out.write(", " if count else "")
            out.write(json.dumps(document, default=str, ensure_ascii=False, allow_nan=False))
            count += 1
    out.write("]\n")
    return count


@ledger_app.command()
def query(
    sql: Annotated[str, typer.Argument(help='One SELECT, e.g. "SELECT * FROM runs".')],
    runs_dir: RunsDir = Path("runs"),
    fmt: Annotated[
        str,
        typer.Option("--format", help="table, csv or json (an array of row objects)."),
    ] = "table",
    timeout: Annotated[
        float,
        typer.Option(
            "--timeout",
            metavar="SECONDS",
            help="Interrupt the query after this long (exit 2); 0 for no limit. The default "
            f"stays below the writers' lock timeout ({DEFAULT_LOCK_TIMEOUT_S:g} s), so a query "
            "never makes a flow's writer give up.",
        ),
    ] = DEFAULT_QUERY_TIMEOUT_S,
    max_rows: Annotated[
        int | None,
        typer.Option(
            "--max-rows",
            metavar="N",
            help=f"Print at most N rows (default {TABLE_MAX_ROWS:,} for table, every row for "
            "csv and json); 0 for no cap.",
        ),
    ] = None,
    memory_limit: Annotated[
        str,
        typer.Option("--memory-limit", help="DuckDB's memory limit for the query, e.g. 4GB."),
    ] = DEFAULT_READER_MEMORY_LIMIT,
) -> None:
    """Run one read-only SQL query.

    The views: runs, artifacts, lineage, gates, evaluations, entries. Anything that would
    write (INSERT, DELETE, COPY, ATTACH, SET, ...) is refused with exit 2; EXPLAIN, with or
    without options such as (FORMAT JSON), runs. The ledger is locked only while the query
    runs: rows are read into memory (table, at most --max-rows) or a buffer (csv, json)
    and printed after.
    """
    if fmt not in ("table", "csv", "json"):
        _fail(f"--format must be table, csv or json, not {fmt!r}")
    if not (math.isfinite(timeout) and timeout >= 0):
        _fail(f"--timeout must be 0 (no limit) or a positive number of seconds, not {timeout}")
    if max_rows is not None and max_rows < 0:
        _fail(f"--max-rows must be 0 (no cap) or more, not {max_rows}")
    cap = (TABLE_MAX_ROWS if fmt == "table" else None) if max_rows is None else max_rows or None
    ledger = Ledger.in_runs_dir(runs_dir)
    with tempfile.SpooledTemporaryFile(_SPOOL_BYTES, "w+", encoding="utf-8", newline="") as spool:
        try:
            with ledger.query_stream(
                sql, timeout=timeout or None, memory_limit=memory_limit
            ) as rows:
                if fmt == "table":
                    table = rows.read_all(cap)
                else:
                    count = _write_rows(rows, fmt, spool, cap)
        except LedgerError as exc:
            _fail_with(exc)
        except OSError as exc:  # the buffer's temporary file
            _fail(f"cannot buffer the query's output: {exc}")
        except MemoryError:
            _fail(f"out of memory holding the query's rows: {_NARROW}")
        if fmt == "table":
            try:
                _print_table(table, rows.truncated)
            except MemoryError:
                _fail(f"out of memory printing the query's rows: {_NARROW}")
            return
        spool.seek(0)
        shutil.copyfileobj(spool, sys.stdout)
    if rows.truncated:
        typer.echo(f"note: {_more_rows(count)}", err=True)


@ledger_app.command()
def lineage(
    sha256: Annotated[str, typer.Argument(help="The artifact's sha256.")],
    runs_dir: RunsDir = Path("runs"),
) -> None:
    """The artifact and every ancestor it was made from, back to the roots."""
    try:
        rows = Ledger.in_runs_dir(runs_dir).lineage(sha256.strip().lower())
    except LedgerError as exc:
        _fail_with(exc)
    shown = Table(title=f"lineage of {sha256}")
    for name in ("depth", "sha256", "kind", "path", "run_id", "stage", "bytes", "rows"):
        shown.add_column(name, overflow="fold", justify="right" if name == "depth" else "left")
    for row in rows:
        shown.add_row(
            str(row["depth"]),
            row["sha256"],
            Text(row["kind"] or "(not recorded)"),
            *(Text(_cell(row[name])) for name in ("path", "run_id", "stage", "bytes", "rows")),
        )
    _console().print(shown)
