"""``parallelcbf report RUN_ID``: one self-contained HTML report of a run from the ledger."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from flows.errors import EXIT_BAD_INPUT, cli_errors, err_console


def report(
    run_id: Annotated[str, typer.Argument(help="A collect or train run id (the runs view).")],
    runs_dir: Annotated[
        Path, typer.Option("--runs-dir", help="Directory holding the ledger and reports.")
    ] = Path("runs"),
) -> None:
    """Write RUNS_DIR/reports/RUN_ID/report.html (run, spec hash, yields, gates, evaluations,
    artifacts, every verified plot embedded) and print its path. Exit 2 for an unknown run or
    a plot whose file is missing or does not hash to the ledger's record."""
    from ledger import LedgerError
    from tasks.report import write_report

    with cli_errors():
        try:
            path = write_report(runs_dir, run_id)
        except LedgerError as err:
            if isinstance(err, ValueError):
                raise
            err_console.print(f"[red]error[/red]: {escape(str(err))}", highlight=False)
            raise typer.Exit(EXIT_BAD_INPUT) from None
    print(path)
