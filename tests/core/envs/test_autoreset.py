"""The vector envs' autoreset modes, and gymnasium's own vector wrappers over the filtered env.

``NEXT_STEP`` is held to gymnasium's contract env by env: the step an episode ends returns its
last observation; the next step restarts it (first observation, reward 0, neither flag, the
world's step counter back at 0) and leaves it out of the world's counts. Gymnasium's
``RecordEpisodeStatistics``, ``NormalizeObservation``, ``NormalizeReward``, ``ClipAction`` and
``ArrayConversion`` run over ``SafetyWrapper(env, DualBarrierCBF())`` in both simulators.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers import vector as vw

from parallelcbf_core.algorithms.nominal import goal_seeking_pd, toward_nearest_obstacle
from parallelcbf_core.envs import MuJoCoUAVVecEnv, Toy2DAvoidanceVecEnv
from parallelcbf_core.envs.batched import WorldVecEnv, autoreset_mode
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper
from parallelcbf_core.types import TerminationReason

Make = Callable[..., WorldVecEnv]
SIMULATORS: dict[str, Make] = {
    "toy2d": lambda n, **kw: Toy2DAvoidanceVecEnv(n, scene="open", seed=3, **kw),
    "uav": lambda n, **kw: MuJoCoUAVVecEnv(n, scene="open", seed=3, nthread=1, **kw),
}


def goal_seeking(env: Any, obs: torch.Tensor) -> torch.Tensor:
    state = env.safety_state()
    return goal_seeking_pd(obs[:, 2 * state.dim : 3 * state.dim], state)


@pytest.mark.parametrize(
    ("given", "mode"),
    [
        (AutoresetMode.NEXT_STEP, AutoresetMode.NEXT_STEP),
        ("next_step", AutoresetMode.NEXT_STEP),
        ("NextStep", AutoresetMode.NEXT_STEP),
        ("SAME_STEP", AutoresetMode.SAME_STEP),
        ("disabled", AutoresetMode.DISABLED),
    ],
)
def test_autoreset_mode_by_member_or_name(given: Any, mode: AutoresetMode) -> None:
    assert autoreset_mode(given) is mode
    env = Toy2DAvoidanceVecEnv(2, autoreset_mode=given)
    assert env.metadata["autoreset_mode"] is mode
    assert SafetyWrapper(env, DualBarrierCBF()).metadata["autoreset_mode"] is mode
    assert Toy2DAvoidanceVecEnv(2).metadata["autoreset_mode"] is AutoresetMode.SAME_STEP


@pytest.mark.parametrize("bad", ["sometimes", 3, None])
def test_a_bad_autoreset_mode_names_the_field(bad: Any) -> None:
    with pytest.raises(ValueError, match="autoreset_mode must be one of NEXT_STEP, SAME_STEP"):
        Toy2DAvoidanceVecEnv(2, autoreset_mode=bad)


@pytest.mark.parametrize("simulator", sorted(SIMULATORS))
def test_next_step_restarts_each_env_one_step_after_it_ends(simulator: str) -> None:
    n, steps = 8, 260 if simulator == "toy2d" else 200
    env = SIMULATORS[simulator](n, autoreset_mode="next_step")
    world = env.world
    obs, _ = env.reset(seed=5)
    ended_last = torch.zeros(n, dtype=torch.bool)
    length = torch.zeros(n, dtype=torch.long)
    finished = restarts = 0
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(goal_seeking(env, obs))
        done = terminated | truncated
        assert "final_obs" not in info
        assert torch.equal(obs, world.observation())  # the observation is the world's state
        if ended_last.any():
            restarts += int(ended_last.sum())
            assert not done[ended_last].any()
            assert torch.all(reward[ended_last] == 0)
            assert torch.all(world.t[ended_last] == 0)  # a fresh episode, not yet stepped
            assert torch.equal(info["scene"][ended_last], world.scene_id[ended_last])
        length = torch.where(ended_last, 0, length + 1)
        if done.any():
            finished += int(done.sum())
            assert torch.equal(world.t[done].long(), length[done])  # not respawned yet
            reasons = info["termination_reason"][done]
            assert torch.all(reasons != int(TerminationReason.RUNNING))
        ended_last = done
    assert finished >= n and restarts >= n - 1
    assert world.counts["episodes"] == finished


def test_next_step_with_the_filter_is_never_run_down_and_counts_no_restart() -> None:
    n = 256
    env = SafetyWrapper(
        Toy2DAvoidanceVecEnv(n, scene="dynamic", seed=11, autoreset_mode="next_step"),
        DualBarrierCBF(),
    )
    env.reset()
    collisions = 0
    for _ in range(300):
        env.step(toward_nearest_obstacle(env.safety_state()))
        collisions += int(env.hard_constraint_violations().collision.sum())
    metrics = env.safety_metrics()
    assert collisions == 0 and metrics["collision"] == 0
    assert metrics["episodes"] > 0 and metrics["h_hard_min"] >= 0


def test_disabled_waits_for_a_masked_reset() -> None:
    env = Toy2DAvoidanceVecEnv(4, scene="open", seed=2, autoreset_mode="disabled")
    obs, _ = env.reset()
    done = torch.zeros(4, dtype=torch.bool)
    for _ in range(400):
        obs, _, terminated, truncated, _ = env.step(goal_seeking(env, obs))
        done = terminated | truncated
        if done.any():
            break
    assert done.any()
    with pytest.raises(ValueError, match=r"autoreset_mode DISABLED: envs \["):
        env.step(torch.zeros(4, 2))
    kept = env.world.position[~done].clone()
    obs, _ = env.reset(options={"reset_mask": done.numpy()})
    assert torch.all(env.world.t[done] == 0)
    assert torch.equal(env.world.position[~done], kept)  # the others are untouched
    env.step(torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"options\['reset_mask'\] must be a bool array"):
        env.reset(options={"reset_mask": np.ones(3, dtype=bool)})


def gymnasium_stack(env: Any) -> Any:
    env = vw.ArrayConversion(env, env_xp=torch, target_xp=np)
    env = vw.ClipAction(env)
    env = vw.RecordEpisodeStatistics(env)
    env = vw.NormalizeObservation(env)
    return vw.NormalizeReward(env)


@pytest.mark.parametrize("simulator", sorted(SIMULATORS))
def test_gymnasiums_vector_wrappers_over_the_filtered_env(simulator: str) -> None:
    n = 16 if simulator == "toy2d" else 8
    filtered = SafetyWrapper(SIMULATORS[simulator](n, autoreset_mode="next_step"),
                             DualBarrierCBF())
    env = gymnasium_stack(filtered)
    obs, _ = env.reset(seed=0)
    assert isinstance(obs, np.ndarray) and obs.shape == (n, filtered.env.world.obs_dim)
    episodes: list[float] = []
    rng = np.random.default_rng(0)
    world = filtered.env.world
    for _ in range(300 if simulator == "toy2d" else 220):
        nominal = goal_seeking(filtered, world.observation()).numpy()
        nominal += rng.normal(0, 0.3, (n, world.dim))
        obs, reward, _, _, info = env.step(3.0 * nominal)  # ClipAction clips it into the box
        assert isinstance(reward, np.ndarray) and np.isfinite(obs).all()
        assert isinstance(info["safety"]["intervened"], np.ndarray)
        if "episode" in info:
            episodes += list(info["episode"]["l"][info["_episode"]])
    assert len(episodes) >= n // 2
    assert filtered.safety_metrics()["collision"] == 0
    assert abs(float(np.mean(obs))) < 3.0  # normalised


def test_record_episode_statistics_over_same_step_autoreset() -> None:
    filtered = SafetyWrapper(Toy2DAvoidanceVecEnv(16, scene="open", seed=1), DualBarrierCBF())
    env = vw.RecordEpisodeStatistics(vw.ArrayConversion(filtered, env_xp=torch, target_xp=np))
    env.reset(seed=0)
    lengths: list[int] = []
    for _ in range(260):
        obs_t = filtered.env.world.observation()
        _, _, _, _, info = env.step(goal_seeking(filtered, obs_t).numpy())
        if "episode" in info:
            lengths += list(info["episode"]["l"][info["_episode"]])
    assert lengths and min(lengths) >= 1
    assert len(lengths) == filtered.safety_metrics()["episodes"]
