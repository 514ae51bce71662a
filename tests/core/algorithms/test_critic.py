"""Critic warmup: the value of a frozen policy is learned, the actor never moves."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch
from rollout_envs import CountingFilter

from parallelcbf_core.algorithms.critic import CriticConfig, CriticResult, warmup_critic
from parallelcbf_core.algorithms.policies import PolicyAlgorithm
from parallelcbf_core.data.collection import collect_episodes
from parallelcbf_core.data.schema import action_columns, obs_columns

#: open scenes: the cloned policy reaches every goal, so a return follows from the observation
#: (on "single" it sometimes stalls behind the obstacle, which no critic can foresee)
FIT = {
    "num_envs": 64, "rollout_steps": 200, "iterations": 2, "epochs": 10, "batch_size": 256,
    "scenes": {"open": 1.0},
}  # fmt: skip


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """Batches of 64 envs are far too small for intra-op threads; on a loaded machine the
    threads only wait for each other."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def cloned() -> PolicyAlgorithm:
    """An MLP whose actor regressed for a second on the teacher's filtered actions (open
    scenes); it reaches the goal of every open scene."""
    table = collect_episodes("open", 32, seed=100).table
    x = torch.from_numpy(np.stack([table[c].to_numpy() for c in obs_columns(42)], 1))
    y = torch.from_numpy(np.stack([table[c].to_numpy() for c in action_columns(2)], 1))
    torch.manual_seed(0)
    policy = PolicyAlgorithm(obs_dim=42, action_dim=2, hidden_sizes=(64, 64))
    optimizer = torch.optim.Adam(policy.network.actor_parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    start = torch.zeros(512, dtype=torch.bool)
    for _ in range(200):
        idx = torch.randint(0, x.shape[0], (512,), generator=g)
        loss = ((policy.network.step(x[idx], start, None).mean - y[idx]) ** 2).mean()
        optimizer.zero_grad()
        torch.autograd.backward(loss)
        optimizer.step()
    return policy


def _snapshot(params: list[torch.nn.Parameter]) -> list[torch.Tensor]:
    return [p.detach().clone() for p in params]


def _unchanged(before: list[torch.Tensor], params: list[torch.nn.Parameter]) -> bool:
    return all(torch.equal(b, p) for b, p in zip(before, params, strict=True))


def test_critic_explains_the_returns_and_the_actor_is_untouched(cloned: PolicyAlgorithm) -> None:
    policy = copy.deepcopy(cloned)
    actor, critic = policy.network.actor_parameters(), policy.network.critic_parameters()
    actor_before, critic_before = _snapshot(actor), _snapshot(critic)
    seen: list[dict[str, float]] = []

    result = warmup_critic(policy, CriticConfig(**FIT), progress=seen.append)

    assert result.explained_variance > 0.5, result
    assert _unchanged(actor_before, actor)  # bit for bit
    assert all(p.requires_grad for p in actor)  # and trainable again afterwards
    assert not _unchanged(critic_before, critic)
    assert len(result.value_loss) == FIT["iterations"] * FIT["epochs"]
    assert all(math.isfinite(v) for v in result.value_loss)
    assert result.env_steps == FIT["num_envs"] * FIT["rollout_steps"] * FIT["iterations"]
    metrics = result.metrics()
    assert metrics["critic/explained_variance"] == result.explained_variance
    assert metrics["critic/value_loss"] == result.value_loss[-1]
    assert [m["critic/iteration"] for m in seen] == [0.0, 1.0]


def test_an_unfitted_critic_does_not_pass(cloned: PolicyAlgorithm) -> None:
    """The explained variance is measured against Monte Carlo returns: a critic that barely
    moves cannot explain them (against its own bootstrapped lambda-returns it would)."""
    policy = copy.deepcopy(cloned)
    config = CriticConfig(**{**FIT, "iterations": 1, "epochs": 2, "learning_rate": 1e-9})
    result = warmup_critic(policy, config)
    assert result.explained_variance < 0.2, result


@pytest.mark.parametrize(
    "sizes",
    [
        {"backbone": "gru", "hidden_size": 16},
        {"backbone": "transformer", "d_model": 16, "num_heads": 2, "context": 8},
        {"backbone": "ssm", "d_model": 16, "d_state": 8, "context": 8},
    ],
)
def test_recurrent_critics_fit_and_no_finished_episode_fails_closed(
    sizes: dict[str, object],
) -> None:
    torch.manual_seed(0)
    policy = PolicyAlgorithm(obs_dim=42, action_dim=2, **sizes)
    actor = policy.network.actor_parameters()
    before = _snapshot(actor)
    config = CriticConfig(
        num_envs=16, rollout_steps=32, iterations=2, epochs=3, batch_size=128
    )
    result: CriticResult = warmup_critic(policy, config, seed=2)
    assert _unchanged(before, actor)
    assert len(result.value_loss) == 6 and all(math.isfinite(v) for v in result.value_loss)
    assert result.value_loss[-1] < result.value_loss[0]
    # 32 steps are too few to reach a goal 2 m away: no held-out return is known
    assert math.isnan(result.explained_variance)


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="holdout"):
        CriticConfig(num_envs=2, holdout_fraction=0.1)
    with pytest.raises(ValueError, match="epochs"):
        CriticConfig(epochs=0)


def test_the_given_filter_runs_the_rollouts() -> None:
    torch.manual_seed(0)
    policy = PolicyAlgorithm(obs_dim=42, action_dim=2, hidden_sizes=(16,))
    shield = CountingFilter(gamma=0.2, dodge_steps=4)
    config = CriticConfig(num_envs=8, rollout_steps=6, iterations=2, epochs=1, batch_size=32)
    warmup_critic(policy, config, safety_filter=shield, seed=3)
    assert shield.calls == 2 * 6 and shield.batch_sizes == {8}  # every step of both rollouts
