"""Publishing Prefect artifacts (markdown, tables) under stable keys.

Keys are stable across runs (``gate-audit``, ``yield-table``, ...) so the dashboard shows each
one's history. Outside a flow or task run (a plain function call in a test) there is no run to
attach to, and nothing is published.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any, cast
from uuid import UUID

from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from prefect.context import FlowRunContext, TaskRunContext

_KEY = re.compile(r"^[a-z0-9-]+$")


def _in_run() -> bool:
    return FlowRunContext.get() is not None or TaskRunContext.get() is not None


def _check_key(key: str) -> str:
    if not _KEY.fullmatch(key):
        raise ValueError(f"artifact key {key!r} must match ^[a-z0-9-]+$ (Prefect's rule)")
    return key


def publish_markdown(key: str, markdown: str, description: str) -> None:
    """A markdown artifact under ``key`` (no-op outside a run)."""
    _check_key(key)
    if _in_run():
        create_markdown_artifact(key=key, markdown=markdown, description=description)


def _cell(value: Any) -> Any:
    if isinstance(value, float):
        return None if math.isnan(value) else round(value, 6)
    return value


def publish_table(key: str, rows: Sequence[Mapping[str, Any]], description: str) -> None:
    """A table artifact under ``key`` (no-op outside a run); NaN cells become empty."""
    _check_key(key)
    if _in_run():
        table = [{k: _cell(v) for k, v in row.items()} for row in rows]
        create_table_artifact(key=key, table=table, description=description)


class RunProgressArtifact:
    """A progress artifact under a stable key that moves as the run's work lands.

    A ``tasks.progress`` listener: collection moves it by the attempts of each shard recorded,
    training by each stage's units of work (``stages`` in order, each an equal share). It
    updates only on a whole-percent change, so a run makes about a hundred API calls, from the
    flow process only. Outside a run it does nothing.
    """

    def __init__(self, key: str, description: str, stages: Sequence[str] = ()) -> None:
        self.key = _check_key(key)
        self.description = description
        self.stages = list(stages)
        self.total_attempts = 0
        self.done_attempts = 0
        self.percent = -1
        self.artifact_id: UUID | None = None
        if _in_run():
            self.artifact_id = cast(  # sync context: the call returns the id, not a coroutine
                UUID, create_progress_artifact(0.0, key=key, description=description))
            self.percent = 0

    def plan(self, plans: Sequence[Any], reused: Sequence[Mapping[str, Any]]) -> None:
        self.total_attempts = sum(int(p.attempts) for p in plans)
        self.done_attempts = sum(int(m["attempted"]) for m in reused)
        self._move(self.done_attempts / max(self.total_attempts, 1))

    def episodes(self, bucket: str, n: int) -> None:
        """Ignored: episodes arrive from worker threads; shards move the bar."""

    def shard_done(self, meta: Mapping[str, Any]) -> None:
        self.done_attempts += int(meta["attempted"])
        self._move(self.done_attempts / max(self.total_attempts, 1))

    def training(self, stage: str, done: int, total: int) -> None:
        if stage in self.stages:
            within = min(done / total, 1.0) if total > 0 else 0.0
            self._move((self.stages.index(stage) + within) / len(self.stages))

    def finish(self) -> None:
        """All work done (a halted run keeps the bar where it stopped)."""
        self._move(1.0)

    def _move(self, fraction: float) -> None:
        percent = int(100 * min(max(fraction, 0.0), 1.0))
        if self.artifact_id is not None and percent > self.percent:
            self.percent = percent
            update_progress_artifact(self.artifact_id, float(percent), self.description)
