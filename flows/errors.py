"""How the CLI reports failure: one readable line on stderr and an exit code that means
something (0 done, 1 a check failed or a gate halted, 2 bad input, 130 / 143 a run stopped by
SIGINT (Ctrl-C) / SIGTERM: 128 + the signal's number, as shells report it). ``parallelcbf
--debug`` (or ``PARALLELCBF_DEBUG=1``) re-raises with the full traceback instead."""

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
#: ``parallelcbf run ...`` stopped by SIGINT (Ctrl-C) or SIGTERM: the run is recorded as
#: ``interrupted`` and rerunning the same command resumes it (see ``flows.interrupts``)
EXIT_SIGINT = 130
EXIT_SIGTERM = 143

DEBUG_ENV = "PARALLELCBF_DEBUG"

err_console = Console(stderr=True, soft_wrap=True)  # one line per error, never wrapped


def set_debug(enabled: bool) -> None:
    """``--debug``: full tracebacks from here on (also in flow subprocesses, via the env)."""
    if enabled:
        os.environ[DEBUG_ENV] = "1"


def debugging() -> bool:
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


@contextmanager
def cli_errors() -> Iterator[None]:
    """Bad input (ValueError, OSError, LookupError) becomes one line on stderr and exit 2; any
    other exception one line naming its type and exit 1. ``--debug`` re-raises both."""
    try:
        yield
    except (typer.Exit, typer.Abort, KeyboardInterrupt):
        raise
    except (ValueError, OSError, LookupError) as err:
        if debugging():
            raise
        err_console.print(f"[red]error[/red]: {escape(str(err))}", highlight=False)
        raise typer.Exit(EXIT_BAD_INPUT) from None
    except Exception as err:
        if debugging():
            raise
        err_console.print(f"[red]error[/red]: {type(err).__name__}: {escape(str(err))} "
                          "(rerun with --debug for the traceback)", highlight=False)
        raise typer.Exit(EXIT_HALTED) from None
