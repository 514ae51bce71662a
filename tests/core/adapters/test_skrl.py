"""SkrlVecEnv: skrl's env conventions from one batched filtered env, torch in and out."""

from __future__ import annotations

import pytest
import torch

from parallelcbf_core.adapters.skrl import LOG_KEY, SkrlVecEnv
from parallelcbf_core.envs import Toy2DAvoidanceVecEnv
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper


def test_steps_follow_skrls_conventions() -> None:
    n = 8
    inner = SafetyWrapper(Toy2DAvoidanceVecEnv(n, scene="single", seed=0), DualBarrierCBF())
    env = SkrlVecEnv(inner)
    assert env.num_envs == n and env.device == torch.device("cpu")
    assert env.observation_space == inner.single_observation_space
    assert env.action_space == inner.single_action_space
    obs, _ = env.reset()
    assert obs.shape == (n, inner.single_observation_space.shape[0])
    obs, reward, terminated, truncated, info = env.step(torch.ones(n, 2))
    assert reward.shape == terminated.shape == truncated.shape == (n, 1)
    logged = info[LOG_KEY]
    assert set(logged) >= {"Safety / intervention_rate", "Safety / fallback_rate",
                           "Safety / h_hard_min"}
    assert all(isinstance(v, torch.Tensor) and v.numel() == 1 for v in logged.values())
    assert float(logged["Safety / intervention_rate"]) == float(
        info["safety"]["intervened"].float().mean())


def test_an_env_without_same_step_autoreset_is_refused() -> None:
    with pytest.raises(ValueError, match="skrl expects same-step autoreset"):
        SkrlVecEnv(Toy2DAvoidanceVecEnv(2, autoreset_mode="disabled"))
