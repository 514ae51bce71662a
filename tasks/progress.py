"""Progress of long collection work, reported to whoever listens in this process (the CLI's
progress bars). Tasks on the thread runner report episodes as they finish; on a remote runner
only shard completions (from the flow process) reach the listener."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol


class ProgressListener(Protocol):
    def plan(self, plans: Sequence[Any], reused: Sequence[Mapping[str, Any]]) -> None: ...
    def episodes(self, bucket: str, n: int) -> None: ...
    def shard_done(self, meta: Mapping[str, Any]) -> None: ...


_listener: ProgressListener | None = None


def listen(listener: ProgressListener | None) -> None:
    """Install (or with None remove) the process's progress listener."""
    global _listener
    _listener = listener


def plan(plans: Sequence[Any], reused: Sequence[Mapping[str, Any]]) -> None:
    if _listener is not None:
        _listener.plan(plans, reused)


def episodes(bucket: str, n: int) -> None:
    if _listener is not None and n:
        _listener.episodes(bucket, n)


def shard_done(meta: Mapping[str, Any]) -> None:
    if _listener is not None:
        _listener.shard_done(meta)
