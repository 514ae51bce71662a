"""Watchdogs: fail closed, trigger at exactly the right step, thresholds only from the spec."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from parallelcbf_core.ops.prereg import PreRegistration, SpecMismatchError
from parallelcbf_core.ops.watchdog import (
    DefaultWatchdogRegistry,
    PlateauWatchdog,
    RatioWatchdog,
    ThresholdWatchdog,
)

CAMPAIGNS = Path(__file__).resolve().parents[3] / "campaigns"


def _smoke() -> PreRegistration:
    return PreRegistration.from_yaml(CAMPAIGNS / "smoke.yaml")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, None, "0.1"])
def test_non_finite_or_non_numeric_metric_halts(bad: object) -> None:
    dog = ThresholdWatchdog("kl", "kl", "<=", 0.1)
    events = dog.update({"kl": bad}, step=3)  # type: ignore[dict-item]
    if bad == "0.1":  # a numeric string is a number
        assert events == [] and not dog.should_halt
        return
    assert dog.should_halt and len(events) == 1
    assert events[0].kind in ("missing", "non_finite") and events[0].step == 3


def test_missing_metric_halts_every_kind() -> None:
    dogs = [
        ThresholdWatchdog("t", "loss", "<=", 1.0),
        PlateauWatchdog("p", "loss", window=3),
        RatioWatchdog("r", "val", "train", 1.5),
    ]
    for dog in dogs:
        events = dog.update({"unrelated": 1.0}, step=0)
        assert dog.should_halt, dog.name
        assert events[0].kind == "missing"
        assert "fail closed" in events[0].message


def test_halt_latches() -> None:
    dog = ThresholdWatchdog("kl", "kl", "<=", 0.1)
    dog.update({"kl": 0.5}, step=0)
    dog.update({"kl": 0.01}, step=1)
    assert dog.should_halt


def test_threshold_boundary_is_inclusive() -> None:
    dog = ThresholdWatchdog("kl", "kl", "<=", 0.1)
    assert dog.update({"kl": 0.1}, 0) == []
    assert dog.update({"kl": 0.1000001}, 1)[0].kind == "threshold"


@pytest.mark.parametrize("window", [1, 2, 3, 5, 10])
def test_plateau_triggers_on_exactly_the_window_th_stale_update(window: int) -> None:
    dog = PlateauWatchdog("p", "loss", window=window, min_delta=0.01)
    values = [1.0, 0.8, 0.6]  # improving: steps 0-2
    values += [0.595] * window  # improvements smaller than min_delta: stale
    fired_at = []
    for step, v in enumerate(values):
        if dog.update({"loss": v}, step):
            fired_at.append(step)
    assert fired_at == [2 + window]  # not one step early, not late


@given(
    st.lists(st.floats(0.0, 10.0, allow_nan=False), min_size=1, max_size=40),
    st.integers(1, 6),
    st.floats(0.0, 0.5),
)
def test_plateau_matches_a_reference_definition(values: list[float], window: int,
                                                min_delta: float) -> None:
    dog = PlateauWatchdog("p", "loss", window=window, min_delta=min_delta)
    first = next((s for s, v in enumerate(values) if dog.update({"loss": v}, s)), None)
    # reference: the first step at which the last `window` updates all failed to improve the
    # running best (which only moves on a strict improvement of at least min_delta)
    best, stale, expected = None, 0, None
    for step, v in enumerate(values):
        if best is None or (best - v > 0 and best - v >= min_delta):
            best, stale = v, 0
        else:
            stale += 1
            if stale == window:
                expected = step
                break
    assert first == expected


def test_plateau_max_mode_mirrors_min() -> None:
    dog = PlateauWatchdog("p", "success", window=2, min_delta=0.0, mode="max")
    fired = [bool(dog.update({"success": v}, s)) for s, v in enumerate([0.1, 0.5, 0.4, 0.5])]
    assert fired == [False, False, False, True]


def test_ratio_triggers_at_the_first_overfit_step() -> None:
    dog = RatioWatchdog("overfit", "val", "train", max_ratio=1.5)
    history = [(1.0, 1.1), (0.5, 0.7), (0.3, 0.45), (0.2, 0.31), (0.1, 0.3)]
    fired = [s for s, (train, val) in enumerate(history)
             if dog.update({"train": train, "val": val}, s)]
    assert fired == [3, 4]  # 0.31 / 0.2 = 1.55 > 1.5 first at step 3; 0.45/0.3 = 1.5 holds


def test_ratio_with_non_positive_denominator_halts() -> None:
    dog = RatioWatchdog("overfit", "val", "train", max_ratio=1.5)
    assert dog.update({"train": 0.0, "val": 0.1}, 0)[0].kind == "ratio"


def test_invalid_construction_is_refused() -> None:
    with pytest.raises(ValueError, match="window"):
        PlateauWatchdog("p", "loss", window=0)
    with pytest.raises(ValueError, match="threshold must be finite"):
        ThresholdWatchdog("t", "loss", "<=", math.nan)
    with pytest.raises(ValueError, match="max_ratio"):
        RatioWatchdog("r", "a", "b", -1.0)


# -- the registry: thresholds only from the committed spec --------------------------------
def test_gate_registry_uses_the_spec_thresholds() -> None:
    spec = _smoke()
    registry = DefaultWatchdogRegistry.from_preregistration(spec, "stage0")
    threshold = spec.gates.stage0.min_success_rate
    ok = {"stage0/success_rate": threshold, "stage0/collisions": 0, "stage0/out_of_arena": 0}
    assert registry.update(ok, 0) == []
    assert not registry.should_halt
    events = registry.update(dict(ok, **{"stage0/success_rate": threshold - 0.01}), 1)
    assert registry.should_halt and [e.watchdog for e in events] == ["stage0-success"]
    assert str(threshold) in registry.halt_reason() or f"{threshold:.6g}" in \
        registry.halt_reason()


def test_bc_training_monitors_fire_on_nan_plateau_and_overfit() -> None:
    spec = _smoke()
    window = spec.gates.bc.plateau_window
    nan = DefaultWatchdogRegistry.from_preregistration(spec, "bc", during_training=True)
    nan.update({"bc/train_loss": 0.5, "bc/val_loss": math.nan}, 0)
    assert nan.should_halt and nan.events[0].kind == "non_finite"

    plateau = DefaultWatchdogRegistry.from_preregistration(spec, "bc", during_training=True)
    steps = [s for s in range(window + 1)
             if plateau.update({"bc/train_loss": 0.5, "bc/val_loss": 0.6}, s)]
    assert steps == [window]

    overfit = DefaultWatchdogRegistry.from_preregistration(spec, "bc", during_training=True)
    ratio = spec.gates.bc.max_train_val_ratio
    events = overfit.update({"bc/train_loss": 0.1, "bc/val_loss": 0.1 * ratio * 1.01}, 0)
    assert [e.kind for e in events] == ["ratio"]


def test_ppo_training_monitors_halt_on_a_collision() -> None:
    registry = DefaultWatchdogRegistry.from_preregistration(_smoke(), "ppo",
                                                            during_training=True)
    ok = {"ppo/approx_kl": 0.001, "ppo/clip_fraction": 0.1, "ppo/collisions": 0}
    assert registry.update(ok, 0) == []
    events = registry.update(dict(ok, **{"ppo/collisions": 1}), 1)
    assert [e.watchdog for e in events] == ["ppo-collisions"]


def test_stage_without_training_monitors_is_refused() -> None:
    with pytest.raises(ValueError, match="no training monitors"):
        DefaultWatchdogRegistry.from_preregistration(_smoke(), "audit", during_training=True)


def test_edited_spec_refuses_to_start_watchdogs(tmp_path: Path) -> None:
    path = tmp_path / "prereg.json"
    sha = _smoke().commit_to_artifact(path)
    assert DefaultWatchdogRegistry.from_committed(path, sha, "ppo").spec_sha256 == sha
    data = json.loads(path.read_text())
    data["gates"]["ppo"]["min_success_rate"] = 0.0
    path.write_text(json.dumps(data))
    with pytest.raises(SpecMismatchError):
        DefaultWatchdogRegistry.from_committed(path, sha, "ppo")
    edited = PreRegistration.from_yaml(path)
    with pytest.raises(SpecMismatchError, match="refusing to start"):
        DefaultWatchdogRegistry.from_preregistration(edited, "ppo", committed_sha256=sha)


def test_dagger_monitors_use_dagger_ratio_and_bc_plateau() -> None:
    spec = _smoke()
    assert spec.gates.dagger is not None
    registry = DefaultWatchdogRegistry.from_preregistration(spec, "dagger", during_training=True)
    ratio = spec.gates.dagger.max_train_val_ratio
    assert ratio > spec.gates.bc.max_train_val_ratio  # DAgger's aggregated data sits higher
    between = (spec.gates.bc.max_train_val_ratio + ratio) / 2
    assert registry.update({"bc/train_loss": 0.1, "bc/val_loss": 0.1 * between}, 0) == []
    events = registry.update({"bc/train_loss": 0.1, "bc/val_loss": 0.1 * ratio * 1.01}, 1)
    assert [e.watchdog for e in events] == ["dagger-overfit"]


def test_dagger_gate_requires_every_round() -> None:
    spec = _smoke()
    assert spec.stages.dagger is not None
    ok = {"dagger/success_rate": 1.0, "dagger/rounds": spec.stages.dagger.rounds}
    assert spec.evaluate(ok, "dagger").passed
    short = dict(ok, **{"dagger/rounds": spec.stages.dagger.rounds - 1})
    assert [f.criterion.name for f in spec.evaluate(short, "dagger").failures] == [
        "dagger-rounds"]
