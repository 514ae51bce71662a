"""Run bookkeeping shared by the flows: the runs directory, the code version, run status."""

from __future__ import annotations

import os
import subprocess
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ledger import Ledger
from parallelcbf_core.settings import plain

if TYPE_CHECKING:  # (the spec pulls in torch: the CLI's torch-free commands import this)
    from parallelcbf_core.ops.prereg import PreRegistration


class RunsDirError(ValueError):
    """The runs directory cannot hold a run (not a directory, not writable)."""


def check_runs_dir(runs_dir: str | os.PathLike[str]) -> Path:
    """Create ``runs_dir`` if needed and prove it is writable, before any work starts."""
    path = Path(runs_dir)
    if path.exists() and not path.is_dir():
        raise RunsDirError(f"runs dir {path} exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise RunsDirError(f"runs dir {path} is not writable: {err.strerror or err}") from None
    return path


def code_version() -> str | None:
    """The git commit of the working tree (with ``-dirty`` when modified), if in a checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{commit}-dirty" if dirty else commit


#: run_id -> "running" or its final status, for every run this process recorded the start
#: of (in order): the CLI's signal handling reads it to tell when an interrupted run is
#: safely recorded, and to say so
_recorded: dict[str, str] = {}


def recorded_runs() -> dict[str, str]:
    """run_id -> ``running`` or the final status recorded, for each run this process has
    recorded, in start order."""
    return dict(_recorded)


def run_finished(ledger: Ledger, run_id: str, status: str) -> None:
    """Record a run's final status."""
    with ledger.writer() as writer:
        writer.record_run_finished(run_id, status)
    _recorded[run_id] = status


def parent_run_id() -> str | None:
    """The flow run this one is a subflow of (the pipeline), if any: recorded with the run so
    the pipeline's summary can find its stages."""
    from prefect.runtime import flow_run

    parent = flow_run.parent_flow_run_id
    return str(parent) if parent else None


def interrupted_by_signal(exc: BaseException,
                          signals: tuple[type[BaseException], ...]) -> bool:
    """Whether ``exc`` is one of ``signals`` or was raised from or while handling one (its
    ``__cause__`` / ``__context__`` chain)."""
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, signals):
            return True
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return False


@contextmanager
def recording_run(ledger: Ledger, run_id: str, flow: str, spec: PreRegistration,
                  prereg_sha256: str, parameters: Mapping[str, Any]) -> Iterator[None]:
    """Record the run's start (with its code version, parent run, writer process, and the
    committed spec's ``environment`` and ``safety`` sections: what the run executes with), and
    however the block ends its status (completed; halted by a gate; interrupted by SIGINT,
    i.e. KeyboardInterrupt, or SIGTERM, Prefect's TerminationSignal; failed), then publish the
    ledger head and the run's summary to the dashboard (not after an interruption: the
    process is stopping, and its Prefect API may be gone with it)."""
    from prefect.exceptions import TerminationSignal

    from tasks.gate import GateHalted
    from tasks.summary import publish_ledger_head, publish_run_summary

    with ledger.writer() as writer:
        writer.record_run_started(run_id, flow, spec.name, prereg_sha256,
                                  {**parameters, "parent_run_id": parent_run_id()},
                                  code_version(), environment=plain(spec.environment),
                                  safety=plain(spec.safety))
    _recorded[run_id] = "running"
    status = "failed"
    try:
        yield
        status = "completed"
    except GateHalted:
        status = "halted"
        raise
    except BaseException as exc:
        # a signal may reach the flow inside code that wraps what it raises (a task, a ledger
        # commit): the run was interrupted if the exception is the signal's or was raised
        # while handling it
        if interrupted_by_signal(exc, (KeyboardInterrupt, TerminationSignal)):
            status = "interrupted"
        raise
    finally:
        run_finished(ledger, run_id, status)
        if status != "interrupted":
            publish_ledger_head(ledger)
            publish_run_summary(ledger, run_id)
