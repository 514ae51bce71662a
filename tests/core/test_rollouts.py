"""The rollout layer (parallelcbf_core.rollouts) through its public interface: the one-episode
driver, the fixed-steps driver, the horizon guard, the seeded RNG and the filter tally."""

from __future__ import annotations

import itertools
from typing import Any

import pytest
import torch
from torch import Tensor

from parallelcbf_core.envs.factory import toy2d_factory
from parallelcbf_core.envs.toy2d import Toy2DAvoidanceVecEnv
from parallelcbf_core.rollouts import (
    Act,
    Step,
    episode_horizon,
    filtered_env,
    run_episodes,
    run_steps,
)
from parallelcbf_core.types import TerminationReason


def _zero(obs: Tensor, episode_start: Tensor, state: Any) -> Act:
    """Never moves; the state counts the steps since the episode started (per env)."""
    count = torch.zeros(obs.shape[0], dtype=torch.long) if state is None else state
    count = torch.where(episode_start, 0, count) + 1
    return Act(torch.zeros(obs.shape[0], 2), count)


def _toward_obstacle(env: Any) -> Any:
    def act(obs: Tensor, episode_start: Tensor, state: Any) -> Act:
        st = env.safety_state()
        nearest = st.obstacle_position[:, 0] - st.position
        return Act(nearest * 10.0, state)

    return act


class _ReasonWithoutFlags(Toy2DAvoidanceVecEnv):
    """Toy2D that reports COLLISION for env 0 at its third step but sets neither flag: the
    one-episode driver must end that episode on the reason alone."""

    def __init__(self, num_envs: int, scene: Any, seed: int) -> None:
        super().__init__(num_envs, scene=scene, seed=seed)
        self.calls = 0

    def step(self, actions: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(actions)
        self.calls += 1
        if self.calls == 3:
            reason = info["termination_reason"].clone()
            reason[0] = TerminationReason.COLLISION
            info["termination_reason"] = reason
        return obs, reward, terminated, truncated, info


class _NeverEnds(Toy2DAvoidanceVecEnv):
    """Toy2D whose episodes never end (no flag, no reason), with a 5-step horizon."""

    def __init__(self, num_envs: int, scene: Any, seed: int) -> None:
        super().__init__(num_envs, scene=scene, seed=seed)
        self.max_episode_steps = 5

    def step(self, actions: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Any]]:
        obs, reward, terminated, _, info = super().step(actions)
        info["termination_reason"] = torch.zeros_like(info["termination_reason"])
        never = torch.zeros_like(terminated)
        return obs, reward, never, never.clone(), info


def test_run_episodes_ends_every_env_exactly_once() -> None:
    n = 6
    env = filtered_env(toy2d_factory, n, "multi", 3)
    obs, _ = env.reset(seed=3)
    steps: list[Step] = []
    active = torch.ones(n, dtype=torch.bool)
    counted = {"interventions": 0, "env_steps": 0, "min_h_hard": float("inf")}

    def record(step: Step) -> None:
        steps.append(step)
        counted["interventions"] += int((step.safety["intervened"] & active).sum())
        counted["env_steps"] += int(active.sum())
        h = step.safety["h_hard"][active]
        counted["min_h_hard"] = min(counted["min_h_hard"], float(h.min()))
        active.copy_(active & ~step.ended)

    reported: list[int] = []
    run = run_episodes(env, _toward_obstacle(env), obs, record=record, progress=reported.append)

    ended = torch.stack([s.ended for s in steps])  # (T, N)
    assert ended.sum(0).tolist() == [1] * n  # every env's episode ends exactly once
    assert run.steps == len(steps) == int(run.length.max())
    assert (ended.int().argmax(0) + 1).tolist() == run.length.tolist()
    for i in range(n):
        assert int(run.final_reason[i]) == int(steps[int(run.length[i]) - 1].reason[i]) != 0
    assert sum(run.outcomes.values()) == n
    assert reported == ended.sum(1).tolist()
    # the tally counts the env-steps of the recorded episodes only
    assert int(run.tally.env_steps) == int(run.length.sum()) == counted["env_steps"]
    assert int(run.tally.interventions) == counted["interventions"]
    assert float(run.tally.min_h_hard) == counted["min_h_hard"]
    # episode_start: all True at step 0, then where the previous step was done
    assert bool(steps[0].episode_start.all())
    for prev, cur in itertools.pairwise(steps):
        assert torch.equal(cur.episode_start, prev.done)
        assert cur.obs is prev.next_obs


def test_run_episodes_ends_an_episode_on_its_reason_alone() -> None:
    n = 3
    env = filtered_env(_ReasonWithoutFlags, n, "open", 1)
    obs, _ = env.reset(seed=1)
    run = run_episodes(env, _zero, obs)
    assert int(run.length[0]) == 3
    assert int(run.final_reason[0]) == TerminationReason.COLLISION
    assert run.outcomes["collision"] >= 1 and sum(run.outcomes.values()) == n
    assert bool((run.length[1:] > 3).all())


def test_run_episodes_threads_the_actor_state() -> None:
    env = filtered_env(toy2d_factory, 2, "open", 0)
    obs, _ = env.reset(seed=0)
    states: list[Tensor] = []
    run = run_episodes(env, _zero, obs, record=lambda s: states.append(s.act.state))
    # the state counts steps since the episode start: 1, 2, 3, ... until the env's end
    for i in range(2):
        length = int(run.length[i])
        assert [int(s[i]) for s in states[:length]] == list(range(1, length + 1))


def test_horizon_guard() -> None:
    env = filtered_env(_NeverEnds, 2, "open", 0)
    obs, _ = env.reset(seed=0)
    calls: list[int] = []
    with pytest.raises(RuntimeError, match="ran past max_episode_steps=5"):
        run_episodes(env, _zero, obs, record=lambda s: calls.append(s.t))
    assert calls == [0, 1, 2, 3, 4]
    env.unwrapped.max_episode_steps = 0
    with pytest.raises(ValueError, match="must declare max_episode_steps"):
        episode_horizon(env)


def test_run_steps_autoresets_and_threads_episode_start() -> None:
    n = 3
    env = filtered_env(toy2d_factory, n, "open", 5)
    horizon = episode_horizon(env)
    steps = horizon + 3  # every env ends at least one episode (the horizon guarantees it)
    obs, _ = env.reset(seed=5)
    obs_buf: list[Tensor] = []
    start_buf: list[Tensor] = []
    done_buf: list[Tensor] = []
    reasons = torch.zeros(len(TerminationReason), dtype=torch.long)

    def record(step: Step) -> None:
        obs_buf.append(step.obs)
        start_buf.append(step.episode_start)
        done_buf.append(step.done)
        reasons.add_(torch.bincount(step.reason.long(), minlength=len(TerminationReason)))

    start = torch.ones(n, dtype=torch.bool)
    run = run_steps(env, _zero, obs, start, None, steps, record=record)
    obs_t, starts, dones = torch.stack(obs_buf), torch.stack(start_buf), torch.stack(done_buf)
    assert tuple(obs_t.shape) == (steps, n, int(obs.shape[1]))
    assert tuple(starts.shape) == tuple(dones.shape) == (steps, n)
    assert bool(dones.any(0).all())  # the run crossed an autoreset in every env
    assert bool(starts[0].all())
    assert torch.equal(starts[1:], dones[:-1])
    assert torch.equal(run.episode_start, dones[-1])
    assert torch.equal(run.reason_counts, reasons)
    assert sum(run.outcomes.values()) == int(dones.sum())
    assert int(run.tally.env_steps) == steps * n
    # the actor's state was reset where an episode started: it counts steps since the start
    ends = dones.int().argmax(0)
    assert (run.state == steps - 1 - ends).tolist() == [True] * n


def test_run_steps_rejects_no_steps() -> None:
    env = filtered_env(toy2d_factory, 1, "open", 0)
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        run_steps(env, _zero, obs, torch.ones(1, dtype=torch.bool), None, 0)


def test_seeded_rng_and_no_grad() -> None:
    """With ``rng_seed`` a global-RNG actor is reproducible and the caller's stream untouched;
    the loop runs without autograd."""
    grad: list[bool] = []

    def noisy(obs: Tensor, episode_start: Tensor, state: Any) -> Act:
        grad.append(torch.is_grad_enabled())
        return Act(torch.randn(obs.shape[0], 2), state)

    def actions(rng_seed: int) -> Tensor:
        env = filtered_env(toy2d_factory, 2, "single", 0)
        obs, _ = env.reset(seed=0)
        recorded: list[Tensor] = []
        start = torch.ones(2, dtype=torch.bool)
        run_steps(env, noisy, obs, start, None, 6, rng_seed=rng_seed,
                  record=lambda s: recorded.append(s.act.action))
        return torch.stack(recorded)

    torch.manual_seed(123)
    before = torch.get_rng_state()
    first, again, other = actions(7), actions(7), actions(8)
    assert torch.equal(torch.get_rng_state(), before)
    assert torch.equal(first, again) and not torch.equal(first, other)
    assert grad and not any(grad)


def test_filtered_env_needs_a_vector_env() -> None:
    from parallelcbf_core.envs.toy2d import Toy2DAvoidanceEnv

    with pytest.raises(TypeError, match="vector env"):
        filtered_env(lambda n, scene, seed: Toy2DAvoidanceEnv(scene=scene, seed=seed), 1,
                     "open", 0)
