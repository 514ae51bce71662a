"""Preloaded into each process of the local Dask cluster (``runners.make_task_runner``). The
SIGINT that a terminal sends to the whole process group on Ctrl-C ends a worker at once and
quietly: the run's own process stops its flow, records the run interrupted and shuts the
cluster down, and the shard a worker was writing is not recorded, so a rerun collects it
again. Without this each worker printed a KeyboardInterrupt traceback and then tried to log
to the API the run had already stopped."""

from __future__ import annotations

import contextlib
import os
import signal
from types import FrameType
from typing import Any

from flows.errors import EXIT_SIGINT


def _leave(signum: int, frame: FrameType | None) -> None:
    os._exit(EXIT_SIGINT)


def dask_setup(worker: Any) -> None:
    """End this worker process quietly on SIGINT (distributed calls this as it starts)."""
    with contextlib.suppress(ValueError):  # (not the process's main thread: nothing to set)
        signal.signal(signal.SIGINT, _leave)
