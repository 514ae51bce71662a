"""evaluate_policy: one filtered episode per env and scene, for any Algorithm."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import torch
from torch import Tensor

from parallelcbf_core.algorithms import Algorithm, ScriptedTeacher
from parallelcbf_core.algorithms.policies import PolicyAlgorithm
from parallelcbf_core.data.collection import collect_episodes
from parallelcbf_core.evaluation import EpisodeOutcomes, evaluate_policy, evaluation_seed
from parallelcbf_core.seeding import derive_seed

OBS_DIM, ACTION_DIM = 42, 2


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """Batches of a few dozen envs run up to 10x faster on one thread than on two busy cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _total(o: EpisodeOutcomes) -> int:
    return o.success + o.collision + o.out_of_arena + o.timeout


class _Zero(Algorithm):
    """Never moves: every episode must run to the timeout."""

    algorithm_name = "test_zero"

    def config(self) -> dict[str, Any]:
        return {}

    def predict(
        self,
        observation: Tensor,
        state: Any = None,
        episode_start: Tensor | None = None,
        deterministic: bool = False,
    ) -> tuple[Tensor, Any]:
        return torch.zeros(observation.shape[0], ACTION_DIM), state


class _Spy(ScriptedTeacher):
    """The teacher, with a per-env step counter as its recurrent state; records every call."""

    algorithm_name = "test_spy_teacher"

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[Tensor | None, Tensor, Tensor]] = []  # state in, starts, out

    def predict(
        self,
        observation: Tensor,
        state: Any = None,
        episode_start: Tensor | None = None,
        deterministic: bool = False,
    ) -> tuple[Tensor, Any]:
        assert episode_start is not None and episode_start.dtype == torch.bool
        counter = torch.zeros(observation.shape[0], dtype=torch.long) if state is None else state
        counter = torch.where(episode_start, 0, counter) + 1
        self.calls.append((state, episode_start.clone(), counter))
        return self.act(observation), counter


def test_teacher_succeeds_without_collisions() -> None:
    results = evaluate_policy(ScriptedTeacher(), {"open": 48, "single": 64}, seed=777)
    assert set(results) == {"open", "single"}
    for scene, n in (("open", 48), ("single", 64)):
        o = results[scene]
        assert o.scene == scene
        assert o.episodes == n
        assert _total(o) == n
        assert o.success_rate >= 0.95, o
        assert o.collision == 0 and o.out_of_arena == 0
        assert o.min_h_hard >= 0.0
        assert n * 2 <= o.env_steps <= n * 200
        assert 0 <= o.fallbacks <= o.interventions <= o.env_steps


def test_counts_only_first_episodes_of_each_env() -> None:
    """The same env seed as a collection batch: same outcomes, and one row per env-step."""
    seed = 4242
    collected = collect_episodes("single", 32, seed=evaluation_seed(seed, "single"))
    o = evaluate_policy(ScriptedTeacher(), {"single": 32}, seed=seed)["single"]
    assert o.success == collected.outcomes["success"]
    assert o.collision == collected.outcomes["collision"]
    assert o.timeout == collected.outcomes["timeout"]
    assert o.env_steps == collected.table.num_rows


def test_a_policy_that_never_moves_times_out_once_per_env() -> None:
    o = evaluate_policy(_Zero(), {"open": 8}, seed=3)["open"]
    assert (o.episodes, o.timeout, o.success) == (8, 8, 0)
    assert o.env_steps == 8 * 200
    assert _total(o) == 8


def test_deterministic_per_seed_and_seeds_differ() -> None:
    episodes = {"open": 16, "multi": 16}
    a = evaluate_policy(ScriptedTeacher(), episodes, seed=11)
    b = evaluate_policy(ScriptedTeacher(), episodes, seed=11)
    c = evaluate_policy(ScriptedTeacher(), episodes, seed=12)
    assert a == b
    assert a["multi"].env_steps != c["multi"].env_steps


def test_scene_seed_does_not_depend_on_the_other_scenes() -> None:
    alone = evaluate_policy(ScriptedTeacher(), {"multi": 12}, seed=5)["multi"]
    together = evaluate_policy(ScriptedTeacher(), {"open": 4, "multi": 12}, seed=5)["multi"]
    assert alone == together
    assert evaluation_seed(5, "multi") == derive_seed(5, "multi")


def test_recurrent_state_is_threaded_and_reset_at_episode_starts() -> None:
    spy = _Spy()
    o = evaluate_policy(spy, {"open": 6}, seed=1)["open"]
    first_state, first_start, _ = spy.calls[0]
    assert first_state is None and bool(first_start.all())
    for (_, _, returned), (passed, start, _) in zip(spy.calls, spy.calls[1:], strict=False):
        assert passed is returned  # the state the policy returned is what it gets next
        assert not bool(start.all())
    # episodes ended at different steps, and each new one was signalled with episode_start
    restarted = torch.stack([start for _, start, _ in spy.calls[1:]]).any(0)
    assert int(restarted.sum()) >= 5
    assert o.episodes == 6 and _total(o) == 6


@pytest.mark.parametrize("deterministic", [True, False])
def test_tiny_gru_policy_runs_and_is_reproducible(deterministic: bool) -> None:
    torch.manual_seed(0)
    policy = PolicyAlgorithm(obs_dim=OBS_DIM, action_dim=ACTION_DIM, backbone="gru", hidden_size=8)
    episodes = {"open": 4, "single": 4}
    a = evaluate_policy(policy, episodes, seed=9, deterministic=deterministic)
    torch.manual_seed(123)  # the global RNG before the call must not matter
    b = evaluate_policy(policy, episodes, seed=9, deterministic=deterministic)
    assert a == b
    for scene, o in a.items():
        assert o.episodes == episodes[scene] and _total(o) == episodes[scene]
        assert o.collision == 0  # the filter is in the loop, whatever the policy does


def test_callers_rng_is_left_untouched() -> None:
    policy = PolicyAlgorithm(obs_dim=OBS_DIM, action_dim=ACTION_DIM, hidden_sizes=(8,))
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    evaluate_policy(policy, {"open": 2}, seed=1, deterministic=False)
    assert torch.equal(torch.rand(3), expected)


def test_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="unknown scene"):
        evaluate_policy(ScriptedTeacher(), {"maze": 4}, seed=0)
    with pytest.raises(ValueError, match="int >= 0"):
        evaluate_policy(ScriptedTeacher(), {"open": -1}, seed=0)


def test_scenes_with_no_episodes_are_left_out() -> None:
    results = evaluate_policy(ScriptedTeacher(), {"open": 2, "dynamic": 0}, seed=0)
    assert list(results) == ["open"]


def test_outcomes_rates() -> None:
    o = EpisodeOutcomes("open", 4, 3, 1, 0, 0, 0, 0, 10, 0.5)
    assert o.success_rate == 0.75 and o.collision_rate == 0.25
    assert o.as_dict()["scene"] == "open"
