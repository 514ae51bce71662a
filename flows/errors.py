"""How the CLI reports failure: one readable line on stderr and an exit code that means
something (0 done, 1 a check failed or a gate halted, 2 bad input). ``PARALLELCBF_DEBUG=1``
re-raises with the full traceback."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

import typer
from rich.console import Console
from rich.markup import escape

EXIT_OK = 0
EXIT_HALTED = 1
EXIT_BAD_INPUT = 2

err_console = Console(stderr=True, soft_wrap=True)  # one line per error, never wrapped


@contextmanager
def cli_errors() -> Iterator[None]:
    """Turn bad-input exceptions into one line on stderr and exit status 2."""
    try:
        yield
    except (typer.Exit, KeyboardInterrupt):
        raise
    except (ValueError, OSError, LookupError) as err:
        if os.environ.get("PARALLELCBF_DEBUG"):
            raise
        err_console.print(f"[red]error[/red]: {escape(str(err))}", highlight=False)
        raise typer.Exit(EXIT_BAD_INPUT) from None
