"""SafetyWrapper over the single env and the vector env, unchanged."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from gymnasium.vector import VectorEnv

from parallelcbf_core.envs import SafeVectorEnv, Toy2DAvoidanceEnv, Toy2DAvoidanceVecEnv
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper
from parallelcbf_core.safety.wrapper import SingleSafetyWrapper, VectorSafetyWrapper
from parallelcbf_core.types import TerminationReason


def test_vector_wrapper_filters_and_reports() -> None:
    env = Toy2DAvoidanceVecEnv(64, scene="multi", seed=0)
    wrapped = SafetyWrapper(env, DualBarrierCBF())
    assert isinstance(wrapped, VectorSafetyWrapper) and isinstance(wrapped, VectorEnv)
    assert isinstance(wrapped, SafetyWrapper)
    wrapped.reset(seed=0)
    nominal = torch.ones(64, 2)
    for _ in range(100):
        _obs, _reward, _terminated, _truncated, info = wrapped.step(nominal)
        safety = info["safety"]
        assert set(safety) >= {"intervened", "fallback", "h_hard", "h_soft", "action"}
        assert safety["intervened"].shape == (64,) and safety["h_hard"].shape == (64,)
        reasons = info["termination_reason"]
        assert not bool((reasons == TerminationReason.COLLISION).any())
        assert not bool((reasons == TerminationReason.OUT_OF_ARENA).any())
    metrics = wrapped.safety_metrics()
    assert metrics["filter_calls"] == 6400 and metrics["interventions"] > 0
    assert wrapped.safety_state().position.shape == (64, 2)
    assert wrapped.hard_constraint_violations().collision.shape == (64,)


@pytest.mark.parametrize(("scene", "native"), [("multi", None), ("dynamic", None),
                                              ("multi", False)])
def test_the_metrics_count_the_flags_the_steps_returned(scene: str, native: bool | None
                                                         ) -> None:
    """The wrapper's interventions and fallbacks are the sums of the steps' flags: counted by
    the kernel as it filters (static scenes), or from the flags (the gate, the torch path).
    Over 3 batch sizes across the kernel's 16-env blocks and its parallel threshold."""
    for n in (5, 64, 4099):
        wrapped = SafetyWrapper(Toy2DAvoidanceVecEnv(n, scene=scene, seed=n),
                                DualBarrierCBF(native=native))
        obs, _ = wrapped.reset(seed=n)
        gen = torch.Generator().manual_seed(n)
        intervened = fallback = 0
        for step in range(30):
            toward = obs[:, 6:8] if step % 2 else torch.rand(n, 2, generator=gen) * 4 - 2
            obs, _reward, _terminated, _truncated, info = wrapped.step(toward)
            intervened += int(info["safety"]["intervened"].sum())
            fallback += int(info["safety"]["fallback"].sum())
        metrics = wrapped.safety_metrics()
        assert metrics["filter_calls"] == 30 * n
        assert (metrics["interventions"], metrics["fallbacks"]) == (intervened, fallback)
        assert intervened > 0


def test_single_wrapper_filters_and_reports() -> None:
    env = Toy2DAvoidanceEnv(scene="single", seed=0)
    wrapped = SafetyWrapper(env, DualBarrierCBF())
    assert isinstance(wrapped, SingleSafetyWrapper)
    obs, _ = wrapped.reset(seed=0)
    for _ in range(200):
        direction = obs[6:8]  # toward the obstacle: the adversarial nominal
        obs, _reward, terminated, truncated, info = wrapped.step(np.sign(direction))
        assert isinstance(info["safety"]["intervened"], bool)
        assert isinstance(info["safety"]["h_hard"], float) and info["safety"]["h_hard"] > 0
        if terminated or truncated:
            assert info["termination_reason"] not in (
                TerminationReason.COLLISION,
                TerminationReason.OUT_OF_ARENA,
            )
            obs, _ = wrapped.reset()
    assert wrapped.safety_metrics()["interventions"] > 0


def test_the_same_filter_instance_serves_both_envs() -> None:
    cbf = DualBarrierCBF()
    single = SafetyWrapper(Toy2DAvoidanceEnv(seed=1), cbf)
    vector = SafetyWrapper(Toy2DAvoidanceVecEnv(8, seed=1), cbf)
    single.reset(seed=1)
    vector.reset(seed=1)
    *_, single_info = single.step(np.ones(2, dtype=np.float32))
    *_, vector_info = vector.step(torch.ones(8, 2))
    assert single.safety_filter is vector.safety_filter is cbf
    assert isinstance(vector, SafeVectorEnv | VectorEnv)
    assert single_info["safety"].keys() == vector_info["safety"].keys()


def test_wrapper_rejects_an_env_without_safety_state() -> None:
    import gymnasium

    with pytest.raises(TypeError, match="safety_state"):
        SafetyWrapper(gymnasium.make("CartPole-v1"), DualBarrierCBF())
    with pytest.raises(TypeError, match="SafetyFilter"):
        SafetyWrapper(Toy2DAvoidanceVecEnv(2), object())  # type: ignore[arg-type]


@pytest.mark.parametrize("simulator", ["toy2d", "mujoco_uav"])
def test_spawns_are_certified_for_the_filter_in_the_loop(
    simulator: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The env's spawn certificate uses the wrapped filter's backup library (its
    ``dodge_steps``), not a default one: the filter's gate verifies that same certificate."""
    from parallelcbf_core.envs.factory import environment
    from parallelcbf_core.safety import backup

    used: list[int] = []
    original = backup.certify

    def spy(state: Any, dodge_steps: int = backup.DODGE_STEPS, **kwargs: Any) -> Any:
        used.append(dodge_steps)
        return original(state, dodge_steps=dodge_steps, **kwargs)

    monkeypatch.setattr(backup, "certify", spy)
    env = environment(simulator).make(16, "dynamic", 0)
    env.reset(seed=0)
    assert set(used) == {backup.DODGE_STEPS}  # unwrapped: the default library
    used.clear()
    wrapped = SafetyWrapper(env, DualBarrierCBF(dodge_steps=7))
    wrapped.reset(seed=1)
    assert used and set(used) == {7}
