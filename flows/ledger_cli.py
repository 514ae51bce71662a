"""``parallelcbf ledger ...``: verify, query and walk the lineage of the run ledger.

Exit codes: 0 success (an intact ledger for ``verify``), 1 a ledger that failed verification,
2 bad input (no ledger, a refused or failing query, an unknown sha256, a lock timeout). Errors
are one line on stderr, never a traceback.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any, NoReturn

import pyarrow as pa
import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from ledger import Ledger, LedgerError, VerifyReport
from ledger.liveness import running_runs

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
) -> None:
    """Check the chain, the head file and every recorded file.

    Exit 0 when intact, 1 naming each mismatch on its own line, 2 when there is no ledger. A
    run recorded running whose process is gone (killed without recording its end) is named
    on a line of its own: a warning, not a mismatch.
    """
    ledger = Ledger.in_runs_dir(runs_dir)
    try:
        report = ledger.verify(rehash_files=rehash_files)
    except LedgerError as exc:
        _fail(str(exc))
    _print_report(report, rehash_files)
    _print_stale_runs(ledger)
    if not report.ok:
        raise typer.Exit(1)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    return value if isinstance(value, str) else json.dumps(value, default=str)


def _jsonable(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    return value


def _print_table(table: pa.Table, fmt: str) -> None:
    rows = table.to_pylist()
    if fmt == "json":
        document = [{k: _jsonable(v) for k, v in row.items()} for row in rows]
        typer.echo(json.dumps(document, default=str, ensure_ascii=False, allow_nan=False))
    elif fmt == "csv":
        out = csv.writer(sys.stdout, lineterminator="\n")
        out.writerow(table.column_names)
        out.writerows([_cell(v) for v in row.values()] for row in rows)
    else:
        shown = Table(show_lines=False)
        for name in table.column_names:
            shown.add_column(name, overflow="fold")
        for row in rows:
            shown.add_row(*(Text(_cell(v)) for v in row.values()))
        console = _console()
        console.print(shown)
        console.print(f"{len(rows)} row{'' if len(rows) == 1 else 's'}")


@ledger_app.command()
def query(
    sql: Annotated[str, typer.Argument(help='One SELECT, e.g. "SELECT * FROM runs".')],
    runs_dir: RunsDir = Path("runs"),
    fmt: Annotated[
        str,
        typer.Option("--format", help="table, csv or json (an array of row objects)."),
    ] = "table",
) -> None:
    """Run one read-only SQL query.

    The views: runs, artifacts, lineage, gates, evaluations, entries. Anything that would
    write (INSERT, DELETE, COPY, ATTACH, SET, ...) is refused with exit 2.
    """
    if fmt not in ("table", "csv", "json"):
        _fail(f"--format must be table, csv or json, not {fmt!r}")
    try:
        table = Ledger.in_runs_dir(runs_dir).query(sql)
    except LedgerError as exc:
        _fail(str(exc))
    _print_table(table, fmt)


@ledger_app.command()
def lineage(
    sha256: Annotated[str, typer.Argument(help="The artifact's sha256.")],
    runs_dir: RunsDir = Path("runs"),
) -> None:
    """The artifact and every ancestor it was made from, back to the roots."""
    try:
        rows = Ledger.in_runs_dir(runs_dir).lineage(sha256.strip().lower())
    except LedgerError as exc:
        _fail(str(exc))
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
