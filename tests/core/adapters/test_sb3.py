"""SB3VecEnv: SB3's VecEnv conventions from one batched filtered env, the filter's record in
SB3's logs, and the same steps as the env it wraps."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecMonitor

from parallelcbf_core.adapters.sb3 import SafetyLogCallback, SB3VecEnv
from parallelcbf_core.envs import MuJoCoUAVVecEnv, Toy2DAvoidanceVecEnv
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper


def filtered(n: int = 8, scene: str = "open", seed: int = 0) -> SafetyWrapper:
    return SafetyWrapper(Toy2DAvoidanceVecEnv(n, scene=scene, seed=seed), DualBarrierCBF())


def test_steps_follow_sb3s_conventions_and_match_the_wrapped_env() -> None:
    n = 8
    adapter, reference = SB3VecEnv(filtered(n)), filtered(n)
    assert adapter.num_envs == n
    assert adapter.observation_space == reference.single_observation_space
    obs = adapter.reset()
    expected, _ = reference.reset()
    assert isinstance(obs, np.ndarray) and np.array_equal(obs, expected.numpy())
    rng = np.random.default_rng(0)
    dones_seen = 0
    for _ in range(250):
        goal = obs[:, 4:6] - obs[:, 0:2]
        action = np.clip(goal + rng.normal(0, 0.2, (n, 2)), -1, 1).astype(np.float32)
        obs, reward, done, infos = adapter.step(action)
        ref_obs, ref_reward, terminated, truncated, info = reference.step(torch.from_numpy(action))
        assert np.array_equal(obs, ref_obs.numpy()) and np.array_equal(reward, ref_reward.numpy())
        assert reward.dtype == np.float32 and done.dtype == bool and len(infos) == n
        assert np.array_equal(done, (terminated | truncated).numpy())
        for i, row in enumerate(infos):
            assert row["TimeLimit.truncated"] == bool(truncated[i] and not terminated[i])
            assert row["safety"]["intervened"] == bool(info["safety"]["intervened"][i])
            assert row["termination_reason"] == int(info["termination_reason"][i])
            if done[i]:
                dones_seen += 1
                assert np.array_equal(row["terminal_observation"],
                                      info["final_obs"][i].numpy())
            else:
                assert "terminal_observation" not in row
    assert dones_seen >= n


def test_seed_attributes_and_methods_reach_the_batched_env() -> None:
    adapter = SB3VecEnv(filtered(4))
    adapter.seed(7)
    first = adapter.reset()
    adapter.seed(7)
    assert np.array_equal(adapter.reset(), first)
    assert adapter.get_attr("max_episode_steps") == [adapter.env.unwrapped.max_episode_steps] * 4
    assert adapter.get_attr("num_envs", indices=[0, 2]) == [4, 4]
    metrics = adapter.env_method("safety_metrics", indices=[1])
    assert len(metrics) == 1 and "intervention_rate" in metrics[0]
    assert adapter.env_is_wrapped(SafetyWrapper) == [True] * 4
    adapter.set_attr("custom", 3)
    assert adapter.get_attr("custom") == [3] * 4


def test_an_env_without_same_step_autoreset_is_refused() -> None:
    env = SafetyWrapper(Toy2DAvoidanceVecEnv(2, autoreset_mode="next_step"), DualBarrierCBF())
    with pytest.raises(ValueError, match="same-step autoreset"):
        SB3VecEnv(env)


def test_ppo_trains_and_logs_the_filter(tmp_path: Path) -> None:
    env = filtered(16, scene="single")
    model = PPO("MlpPolicy", VecMonitor(SB3VecEnv(env)), n_steps=16, batch_size=128,
                n_epochs=1, seed=0, device="cpu")
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(16 * 16 * 3, callback=SafetyLogCallback())
    with (tmp_path / "progress.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 3
    for key in ("safety/intervention_rate", "safety/fallback_rate", "safety/h_hard_min"):
        assert all(row[key] != "" for row in rows), key
    assert all(float(row["safety/h_hard_min"]) >= 0 for row in rows)
    assert env.safety_metrics()["collision"] == 0


def test_the_uav_through_the_adapter() -> None:
    env = SafetyWrapper(MuJoCoUAVVecEnv(4, scene="single", seed=0, nthread=1), DualBarrierCBF())
    adapter = SB3VecEnv(env)
    obs = adapter.reset()
    assert obs.shape == (4, env.env.world.obs_dim)
    for _ in range(5):
        obs, _, _, infos = adapter.step(np.zeros((4, 3), dtype=np.float32))
    assert obs.dtype == np.float32 and infos[0]["safety"]["h_hard"] >= 0
