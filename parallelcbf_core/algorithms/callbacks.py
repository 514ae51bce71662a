"""What every trainer does after an update, written once: forensics, watchdogs, halt, progress.

A trainer (``BehaviorCloning``, ``KLAnchoredPPO``, ``DAgger``, ``warmup_critic``) runs one
sequence after each update (an epoch, an iteration, a round), the shape of Stable-Baselines3's
``BaseCallback``::

    reason = callbacks.on_update(metrics, step)  # forensics records, watchdogs judge
    ...the trainer saves its checkpoint (it alone knows its state)...
    callbacks.on_saved(metrics, step)            # progress: after the checkpoint is durable

``on_update`` returns the halt reason (None: go on), and the trainer stops at it; progress
runs after the checkpoint, so a progress bar never shows work that a crash would lose. A
trainer takes a list of callbacks and ``training_callbacks`` builds the usual one from the
pipeline's parts; a user adds any ``Callback`` (a logger, an early stop) beside them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import TYPE_CHECKING

from parallelcbf_core.ops.forensics import FailureForensics

if TYPE_CHECKING:
    from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry

Metrics = Mapping[str, float]


class Callback:
    """A hook into a trainer's updates; both methods do nothing unless overridden."""

    def on_update(self, metrics: Metrics, step: int) -> str | None:
        """One update's metrics, before its checkpoint; return a reason to halt, or None."""
        del metrics, step
        return None

    def on_saved(self, metrics: Metrics, step: int) -> None:
        """After the update's checkpoint was saved (or skipped, for a halting update)."""
        del metrics, step

    def on_restored(self, metrics: Metrics, step: int) -> str | None:
        """An update a resumed trainer restored from its checkpoint instead of running (so
        monitors that look back, such as a plateau, see the same history either way); return a
        reason to halt, or None."""
        del metrics, step
        return None


class ForensicsCallback(Callback):
    """Every update's metrics into ``forensics``' rolling buffer (stage ``stage``)."""

    def __init__(self, forensics: FailureForensics, stage: str) -> None:
        self.forensics = forensics
        self.stage = stage

    def on_update(self, metrics: Metrics, step: int) -> str | None:
        self.forensics.record(metrics, step=step, stage=self.stage)
        return None

    on_restored = on_update  # a resumed process's buffer holds the restored updates too


class WatchdogCallback(Callback):
    """The stage's monitors (``DefaultWatchdogRegistry``): halts once any of them does."""

    def __init__(self, watchdogs: DefaultWatchdogRegistry) -> None:
        self.watchdogs = watchdogs

    def on_update(self, metrics: Metrics, step: int) -> str | None:
        self.watchdogs.update(metrics, step)
        return self.watchdogs.halt_reason() if self.watchdogs.should_halt else None

    on_restored = on_update  # a plateau is detected at the same epoch after a resume


class ProgressCallback(Callback):
    """Calls ``report`` with a copy of every update's metrics, after its checkpoint."""

    def __init__(self, report: Callable[[dict[str, float]], None]) -> None:
        self.report = report

    def on_saved(self, metrics: Metrics, step: int) -> None:
        self.report(dict(metrics))


class CallbackList(Callback):
    """Callbacks run in order; ``on_update`` runs them all and returns the first halt reason."""

    def __init__(self, callbacks: Iterable[Callback] = ()) -> None:
        self.callbacks = list(callbacks)

    def on_update(self, metrics: Metrics, step: int) -> str | None:
        reasons = [c.on_update(metrics, step) for c in self.callbacks]
        return next((r for r in reasons if r is not None), None)

    def on_saved(self, metrics: Metrics, step: int) -> None:
        for callback in self.callbacks:
            callback.on_saved(metrics, step)

    def on_restored(self, metrics: Metrics, step: int) -> str | None:
        reasons = [c.on_restored(metrics, step) for c in self.callbacks]
        return next((r for r in reasons if r is not None), None)


def training_callbacks(
    stage: str,
    *,
    forensics: FailureForensics | None = None,
    watchdogs: DefaultWatchdogRegistry | None = None,
    progress: Callable[[dict[str, float]], None] | None = None,
    callbacks: Iterable[Callback] = (),
) -> CallbackList:
    """The pipeline's sequence for ``stage``: forensics, then the watchdogs, then ``callbacks``
    (a user's own), with progress last."""
    parts: list[Callback] = []
    if forensics is not None:
        parts.append(ForensicsCallback(forensics, stage))
    if watchdogs is not None:
        parts.append(WatchdogCallback(watchdogs))
    parts.extend(callbacks)
    if progress is not None:
        parts.append(ProgressCallback(progress))
    return CallbackList(parts)
