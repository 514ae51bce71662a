"""Watchdogs: metric checks that halt a stage, built only from the committed pre-registration.

Every watchdog fails closed: a metric it watches that is missing from an update, not a number,
NaN or infinite halts (the public package silently skipped both, so a diverged run sailed on).
A halt latches: once ``should_halt`` is True it stays True.

Kinds:

* ``ThresholdWatchdog`` — ``metric op threshold`` must hold on every update.
* ``PlateauWatchdog`` — halts on the ``window``-th consecutive update that fails to improve on
  the best value seen before those updates by at least ``min_delta``.
* ``RatioWatchdog`` — ``numerator / denominator <= max_ratio`` (train/val overfit).
"""

from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

from parallelcbf_core.ops.prereg import (
    STAGES,
    Op,
    PreRegistration,
    SpecMismatchError,
    compare,
)

EventKind = Literal["threshold", "plateau", "ratio", "missing", "non_finite"]


@dataclass(frozen=True)
class WatchdogEvent:
    """One halting observation: which watchdog, on which metric, at which step, and why."""

    watchdog: str
    kind: EventKind
    metric: str
    step: int
    value: float | None
    threshold: float | None
    message: str
    halt: bool = True


class Watchdog(ABC):
    """A check over a stream of metric updates; ``update`` returns the events it raised."""

    def __init__(self, name: str, metrics: Sequence[str]) -> None:
        if not metrics:
            raise ValueError(f"watchdog {name!r} must watch at least one metric")
        self.name = name
        self.metrics = tuple(metrics)
        self.events: list[WatchdogEvent] = []

    @property
    def should_halt(self) -> bool:
        return any(e.halt for e in self.events)

    def update(self, metrics: Mapping[str, float], step: int) -> list[WatchdogEvent]:
        """Check one update. Missing or non-finite watched metrics halt before anything else."""
        values: dict[str, float] = {}
        events: list[WatchdogEvent] = []
        for metric in self.metrics:
            value, problem = _read(metrics, metric)
            if problem is None:
                values[metric] = value
                continue
            kind: EventKind = "missing" if problem == "missing" else "non_finite"
            events.append(
                WatchdogEvent(
                    watchdog=self.name, kind=kind, metric=metric, step=step, value=None,
                    threshold=None, message=f"{metric} is {problem} at step {step} (fail closed)",
                )
            )
        if not events:
            events = self._check(values, step)
        self.events.extend(events)
        return events

    @abstractmethod
    def _check(self, values: Mapping[str, float], step: int) -> list[WatchdogEvent]:
        """Check finite values of every watched metric."""


def _read(metrics: Mapping[str, float], metric: str) -> tuple[float, str | None]:
    if metric not in metrics or metrics[metric] is None:
        return math.nan, "missing"
    try:
        value = float(metrics[metric])
    except (TypeError, ValueError):
        return math.nan, f"not a number ({metrics[metric]!r})"
    if math.isnan(value):
        return value, "NaN"
    if math.isinf(value):
        return value, "infinite"
    return value, None


class ThresholdWatchdog(Watchdog):
    """``metric op threshold`` must hold on every update."""

    def __init__(self, name: str, metric: str, op: Op, threshold: float) -> None:
        super().__init__(name, [metric])
        if not math.isfinite(threshold):
            raise ValueError(f"watchdog {name!r}: threshold must be finite, got {threshold}")
        self.metric, self.op, self.threshold = metric, op, float(threshold)

    def _check(self, values: Mapping[str, float], step: int) -> list[WatchdogEvent]:
        value = values[self.metric]
        if compare(value, self.op, self.threshold):
            return []
        return [
            WatchdogEvent(
                watchdog=self.name, kind="threshold", metric=self.metric, step=step, value=value,
                threshold=self.threshold,
                message=f"{self.metric} = {value:.6g} violates {self.op} {self.threshold:.6g} "
                f"at step {step}",
            )
        ]


class PlateauWatchdog(Watchdog):
    """Halts on the ``window``-th consecutive update without an improvement of ``min_delta``.

    With ``mode="min"`` an update improves when it is strictly below the best value before it,
    by at least ``min_delta``; ``mode="max"`` mirrors that. The best-so-far only moves on an
    improvement, so many tiny gains below ``min_delta`` still count as a plateau.
    """

    def __init__(
        self, name: str, metric: str, window: int, min_delta: float = 0.0,
        mode: Literal["min", "max"] = "min",
    ) -> None:
        super().__init__(name, [metric])
        if window < 1:
            raise ValueError(f"watchdog {name!r}: window must be >= 1, got {window}")
        if min_delta < 0 or not math.isfinite(min_delta):
            raise ValueError(f"watchdog {name!r}: min_delta must be finite and >= 0")
        if mode not in ("min", "max"):
            raise ValueError(f"watchdog {name!r}: mode must be 'min' or 'max', got {mode!r}")
        self.metric, self.window, self.min_delta, self.mode = metric, window, min_delta, mode
        self.best: float | None = None
        self.stale = 0

    def _check(self, values: Mapping[str, float], step: int) -> list[WatchdogEvent]:
        value = values[self.metric]
        sign = 1.0 if self.mode == "min" else -1.0
        gain = math.inf if self.best is None else sign * (self.best - value)
        if gain > 0 and gain >= self.min_delta:
            self.best, self.stale = value, 0
            return []
        self.stale += 1
        if self.stale < self.window:
            return []
        return [
            WatchdogEvent(
                watchdog=self.name, kind="plateau", metric=self.metric, step=step, value=value,
                threshold=self.best,
                message=f"{self.metric} has not improved on {self.best:.6g} by {self.min_delta:g}"
                f" for {self.stale} updates (window {self.window}) at step {step}",
            )
        ]


class RatioWatchdog(Watchdog):
    """``numerator / denominator <= max_ratio`` on every update; a non-positive denominator
    halts (the ratio is meaningless and the losses it guards are positive)."""

    def __init__(self, name: str, numerator: str, denominator: str, max_ratio: float) -> None:
        super().__init__(name, [numerator, denominator])
        if not (math.isfinite(max_ratio) and max_ratio > 0):
            raise ValueError(f"watchdog {name!r}: max_ratio must be finite and > 0")
        self.numerator, self.denominator, self.max_ratio = numerator, denominator, max_ratio

    def _check(self, values: Mapping[str, float], step: int) -> list[WatchdogEvent]:
        num, den = values[self.numerator], values[self.denominator]
        metric = f"{self.numerator}/{self.denominator}"
        if den <= 0:
            message = f"{self.denominator} = {den:.6g} must be > 0 for the ratio at step {step}"
            ratio = None
        else:
            ratio = num / den
            if ratio <= self.max_ratio:
                return []
            message = f"{metric} = {ratio:.6g} exceeds {self.max_ratio:.6g} at step {step}"
        return [
            WatchdogEvent(
                watchdog=self.name, kind="ratio", metric=metric, step=step, value=ratio,
                threshold=self.max_ratio, message=message,
            )
        ]


class DefaultWatchdogRegistry:
    """The watchdogs of one stage, updated together. Build it with ``from_preregistration``
    (or ``from_committed``) so that every threshold comes from the committed spec."""

    def __init__(
        self, watchdogs: Sequence[Watchdog], stage: str, spec_sha256: str | None = None
    ) -> None:
        if not watchdogs:
            raise ValueError(f"stage {stage!r} has no watchdogs: refusing to run unwatched")
        self.watchdogs = list(watchdogs)
        self.stage = stage
        self.spec_sha256 = spec_sha256

    @classmethod
    def from_preregistration(
        cls,
        prereg: PreRegistration,
        stage: str,
        *,
        committed_sha256: str | None = None,
        during_training: bool = False,
    ) -> DefaultWatchdogRegistry:
        """Watchdogs for ``stage``: its gate criteria, or with ``during_training`` the
        per-update monitors of a training stage (``bc``: NaN, plateau, overfit ratio;
        ``dagger``: the same over each round's retraining, with DAgger's own ratio;
        ``ppo``: approx KL, clip fraction, collisions). With ``committed_sha256`` the spec
        must still hash to it, else ``SpecMismatchError`` and no watchdog starts."""
        actual = prereg.sha256()
        if committed_sha256 is not None and actual != committed_sha256.strip().lower():
            raise SpecMismatchError(
                f"campaign {prereg.name!r}: spec hash {actual} differs from the committed "
                f"{committed_sha256}; refusing to start watchdogs from an edited spec"
            )
        watchdogs: list[Watchdog]
        if not during_training:
            watchdogs = [
                ThresholdWatchdog(c.name, c.metric, c.op, c.threshold)
                for c in prereg.criteria(stage)
            ]
        elif stage == "bc":
            bc = prereg.gates.bc
            watchdogs = [
                PlateauWatchdog("bc-plateau", "bc/val_loss", bc.plateau_window,
                                bc.plateau_min_delta),
                RatioWatchdog("bc-overfit", "bc/val_loss", "bc/train_loss",
                              bc.max_train_val_ratio),
            ]
        elif stage == "dagger" and prereg.gates.dagger is not None:
            bc, dagger = prereg.gates.bc, prereg.gates.dagger
            watchdogs = [
                PlateauWatchdog("dagger-plateau", "bc/val_loss", bc.plateau_window,
                                bc.plateau_min_delta),
                RatioWatchdog("dagger-overfit", "bc/val_loss", "bc/train_loss",
                              dagger.max_train_val_ratio),
            ]
        elif stage == "ppo":
            ppo = prereg.gates.ppo
            watchdogs = [
                ThresholdWatchdog("ppo-approx-kl", "ppo/approx_kl", "<=", ppo.max_approx_kl),
                ThresholdWatchdog("ppo-clip-fraction", "ppo/clip_fraction", "<=",
                                  ppo.max_clip_fraction),
                ThresholdWatchdog("ppo-collisions", "ppo/collisions", "<=", ppo.max_collisions),
            ]
        else:
            raise ValueError(
                f"stage {stage!r} has no training monitors (only 'bc', 'dagger' and 'ppo'); "
                f"gate stages are {STAGES}"
            )
        return cls(watchdogs, stage, spec_sha256=actual)

    @classmethod
    def from_committed(
        cls,
        path: str | os.PathLike[str],
        sha256: str,
        stage: str,
        *,
        during_training: bool = False,
    ) -> DefaultWatchdogRegistry:
        """Load the committed spec at ``path``, verify it against ``sha256``, then build."""
        prereg = PreRegistration.verify(path, sha256)
        return cls.from_preregistration(
            prereg, stage, committed_sha256=sha256, during_training=during_training
        )

    def update(self, metrics: Mapping[str, float], step: int) -> list[WatchdogEvent]:
        """Feed one update to every watchdog; returns all events raised."""
        return [event for w in self.watchdogs for event in w.update(metrics, step)]

    @property
    def should_halt(self) -> bool:
        return any(w.should_halt for w in self.watchdogs)

    @property
    def events(self) -> list[WatchdogEvent]:
        return [e for w in self.watchdogs for e in w.events]

    def halt_reason(self) -> str:
        """One line per halting event, for forensics and the gate's artifact."""
        return "; ".join(e.message for e in self.events if e.halt)
