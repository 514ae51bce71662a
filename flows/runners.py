"""Task runners for the collection shards: threads by default, Dask for scale-out.

Both run the same tasks on the same plan with the same seeds, so they write the same shards,
byte for byte. With several shards in flight each gets one torch thread: two tasks sharing a
2-core intra-op pool would only contend for it.
"""

from __future__ import annotations

import functools
import os
from typing import Any, Literal

import torch
from prefect.task_runners import ThreadPoolTaskRunner

RunnerName = Literal["threads", "dask"]


def default_workers() -> int:
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
               else (os.cpu_count() or 1))


def make_task_runner(
    name: str = "threads", workers: int | None = None, dask_address: str | None = None
) -> Any:
    """``threads`` (``ThreadPoolTaskRunner``) or ``dask`` (``prefect_dask.DaskTaskRunner`` on a
    local cluster of ``workers`` single-threaded processes, or the cluster at
    ``dask_address``)."""
    workers = workers or default_workers()
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if name == "threads":
        if dask_address:
            raise ValueError("--dask-address needs --task-runner dask")
        if workers > 1:
            torch.set_num_threads(1)
        return ThreadPoolTaskRunner(max_workers=workers)
    if name == "dask":
        from prefect_dask.task_runners import DaskTaskRunner

        if dask_address:
            return DaskTaskRunner(address=dask_address)
        return _local_dask_runner(DaskTaskRunner)(
            cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True,
                            "dashboard_address": None, "preload": ["flows.dask_worker"]}
        )
    raise ValueError(f"task runner must be 'threads' or 'dask', got {name!r}")


@functools.cache
def _local_dask_runner(base: type[Any]) -> type[Any]:
    """``DaskTaskRunner`` whose local cluster's workers report to this process's Prefect
    API. A run without ``PREFECT_API_URL`` talks to an ephemeral server that only this
    process knows of; without being told its address, every worker process started an
    ephemeral server of its own (seconds to start, and a stray \"Aborted!\" from each on
    Ctrl-C)."""

    class LocalDaskTaskRunner(base):  # type: ignore[misc]
        def __enter__(self) -> Any:
            url = _api_url()
            if url:
                self.cluster_kwargs["env"] = {**(self.cluster_kwargs.get("env") or {}),
                                              "PREFECT_API_URL": url}
            return super().__enter__()

    return LocalDaskTaskRunner


def _api_url() -> str | None:
    """The Prefect API this process's runs report to (the ephemeral server's address when no
    ``PREFECT_API_URL`` is set)."""
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        return str(client.api_url).rstrip("/") or None
