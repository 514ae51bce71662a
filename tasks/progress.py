"""Progress of long work, broadcast to whoever listens in this process: the CLI's progress
bars and the dashboard's progress artifacts.

Collection reports episodes as they finish (from the shard tasks: on the thread runner they
reach this process, on a remote runner they do not) and each shard as it lands (from the flow
process). Training reports each stage's units of work (epochs, rounds, iterations) from the
flow process.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, Protocol


class ProgressListener(Protocol):
    def plan(self, plans: Sequence[Any], reused: Sequence[Mapping[str, Any]]) -> None: ...
    def episodes(self, bucket: str, n: int) -> None: ...
    def shard_done(self, meta: Mapping[str, Any]) -> None: ...
    def training(self, stage: str, done: int, total: int) -> None: ...


_listeners: list[ProgressListener] = []
_lock = threading.Lock()


@contextlib.contextmanager
def listening(listener: ProgressListener) -> Iterator[ProgressListener]:
    """Install ``listener`` for the duration of the block."""
    with _lock:
        _listeners.append(listener)
    try:
        yield listener
    finally:
        with _lock:
            _listeners.remove(listener)


def _each() -> list[ProgressListener]:
    with _lock:
        return list(_listeners)


def plan(plans: Sequence[Any], reused: Sequence[Mapping[str, Any]]) -> None:
    """The collection's shard plans, and the recorded shards a resume reuses."""
    for listener in _each():
        listener.plan(plans, reused)


def episodes(bucket: str, n: int) -> None:
    """``n`` more episodes of ``bucket`` finished (inside a running shard)."""
    if n:
        for listener in _each():
            listener.episodes(bucket, n)


def shard_done(meta: Mapping[str, Any]) -> None:
    """A shard landed and was recorded."""
    for listener in _each():
        listener.shard_done(meta)


def training(stage: str, done: int, total: int) -> None:
    """Training ``stage`` has done ``done`` of its ``total`` units (0 when it starts)."""
    for listener in _each():
        listener.training(stage, done, total)
