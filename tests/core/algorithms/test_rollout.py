"""Filtered rollouts of a PolicyNetwork, GAE and the Gaussian helpers."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
import torch
from rollout_envs import ShortEpisodes

from parallelcbf_core.algorithms.policies import PolicyAlgorithm
from parallelcbf_core.algorithms.rollout import (
    Rollout,
    collect_rollout,
    explained_variance,
    finished_mask,
    gae,
    gaussian_entropy,
    gaussian_kl,
    gaussian_log_prob,
    recompute,
    reset_rollout_inputs,
    scene_split,
)
from parallelcbf_core.rollouts import filtered_env

TINY = {
    "mlp": {"hidden_sizes": (16, 16)},
    "gru": {"backbone": "gru", "hidden_size": 16},
    "transformer": {"backbone": "transformer", "d_model": 16, "num_heads": 2, "context": 8},
    "ssm": {"backbone": "ssm", "d_model": 16, "d_state": 8, "context": 8},
}


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """Six envs are far too few for intra-op threads; on a loaded machine they only wait."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _policy(name: str, seed: int = 0) -> PolicyAlgorithm:
    torch.manual_seed(seed)
    return PolicyAlgorithm(obs_dim=42, action_dim=2, **TINY[name])


def _rollout(policy: PolicyAlgorithm, steps: int = 12, seed: int = 3, envs: int = 6) -> Rollout:
    env = filtered_env(ShortEpisodes, envs, {"open": 0.5, "single": 0.5}, seed)
    obs, start, state = reset_rollout_inputs(policy.network, env, seed)
    noise = torch.Generator().manual_seed(seed)
    return collect_rollout(policy.network, env, obs, start, state, steps, noise)


@pytest.mark.parametrize("backbone", sorted(TINY))
def test_rollout_threads_state_and_episode_starts(backbone: str) -> None:
    policy = _policy(backbone)
    rollout = _rollout(policy)
    horizon = ShortEpisodes.horizon
    # episodes of 5 steps, all envs in lockstep: done at t = 4, 9; new episodes at 0, 5, 10
    done_steps = rollout.dones.all(dim=1).nonzero().flatten().tolist()
    assert done_steps == [horizon - 1, 2 * horizon - 1]
    assert not rollout.dones[~rollout.dones.all(dim=1)].any()
    assert torch.equal(rollout.episode_start[1:], rollout.dones[:-1])
    assert bool(rollout.episode_start[0].all())
    assert torch.equal(rollout.next_episode_start, rollout.dones[-1])
    assert rollout.outcomes["timeout"] == 2 * rollout.num_envs
    assert rollout.episodes == 2 * rollout.num_envs and rollout.success_rate == 0.0

    # every time-limit truncation is bootstrapped, nothing else is
    assert bool((rollout.truncation_values[rollout.dones] != 0).all())
    assert not bool(rollout.truncation_values[~rollout.dones].any())

    # what PPO recomputes from the stored sequences is what the rollout saw step by step
    mean, log_std, value = recompute(
        policy.network,
        rollout.obs.transpose(0, 1),
        rollout.episode_start.transpose(0, 1),
        rollout.initial_state,
    )
    torch.testing.assert_close(mean.transpose(0, 1), rollout.means, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(value.transpose(0, 1), rollout.values, atol=1e-5, rtol=1e-5)
    logprob = gaussian_log_prob(rollout.actions, mean.transpose(0, 1), log_std)
    torch.testing.assert_close(logprob, rollout.logprobs, atol=1e-5, rtol=1e-5)


def test_rollout_keeps_the_pre_clamp_sample_and_is_deterministic() -> None:
    policy = _policy("mlp")
    policy.network.log_std.data.fill_(0.5)  # std 1.6: many samples leave the box
    first, second = _rollout(policy), _rollout(policy)
    assert bool((first.actions.abs() > 1.0).any())  # stored before the clamp
    for name in ("obs", "actions", "logprobs", "values", "rewards", "dones"):
        assert torch.equal(getattr(first, name), getattr(second, name)), name
    # the policy itself is untouched by a rollout
    assert not any(p.grad is not None for p in policy.network.parameters())


def test_gae_by_hand() -> None:
    """Two envs, three steps: env 0 terminates at t = 1, env 1 is truncated at t = 1."""
    gamma, lam = 0.9, 0.5
    values = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    rewards = torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    dones = torch.tensor([[False, False], [True, True], [False, False]])
    trunc = torch.tensor([[0.0, 0.0], [0.0, 7.0], [0.0, 0.0]])
    last = torch.tensor([8.0, 9.0])
    empty = torch.zeros(3, 2)
    rollout = Rollout(
        obs=empty, episode_start=empty.bool(), actions=empty, logprobs=empty, means=empty,
        log_std=torch.zeros(2), values=values, rewards=rewards, dones=dones,
        truncation_values=trunc, last_value=last, initial_state=None,  # type: ignore[arg-type]
        next_obs=last, next_episode_start=last.bool(), next_state=None,  # type: ignore[arg-type]
        outcomes={}, interventions=0, fallbacks=0, seconds=1.0,
    )  # fmt: skip
    advantages, returns = gae(rollout, gamma, lam)
    for env, v_trunc in ((0, 0.0), (1, 7.0)):
        v = values[:, env].tolist()
        r = rewards[:, env].tolist()
        a2 = r[2] + gamma * last[env].item() - v[2]
        a1 = r[1] + gamma * v_trunc - v[1]  # the episode ended: no V_2, no A_2
        a0 = r[0] + gamma * v[1] - v[0] + gamma * lam * a1
        expected = torch.tensor([a0, a1, a2])
        torch.testing.assert_close(advantages[:, env], expected)
        torch.testing.assert_close(returns[:, env], expected + values[:, env])
    # finished steps: those at or before each env's last done
    assert finished_mask(rollout).tolist() == [[True, True], [True, True], [False, False]]


def test_gaussian_helpers_match_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    mean_p, mean_q = torch.randn(5, 2, generator=g), torch.randn(5, 2, generator=g)
    log_std_p, log_std_q = torch.tensor([-1.0, 0.3]), torch.tensor([0.2, -0.5])
    p = torch.distributions.Normal(mean_p, log_std_p.exp())
    q = torch.distributions.Normal(mean_q, log_std_q.exp())
    x = torch.randn(5, 2, generator=g)
    torch.testing.assert_close(gaussian_log_prob(x, mean_p, log_std_p), p.log_prob(x).sum(-1))
    torch.testing.assert_close(gaussian_entropy(log_std_p), p.entropy()[0].sum())
    expected_kl = torch.distributions.kl_divergence(p, q).sum(-1)
    torch.testing.assert_close(gaussian_kl(mean_p, log_std_p, mean_q, log_std_q), expected_kl)
    assert float(gaussian_kl(mean_p, log_std_p, mean_p, log_std_p).abs().max()) == 0.0


def test_small_helpers() -> None:
    assert scene_split({"open": 0.5, "single": 0.5}, 7) in (
        {"open": 4, "single": 3},
        {"open": 3, "single": 4},
    )
    assert scene_split("multi", 5) == {"multi": 5}
    assert scene_split({"open": 0.18, "single": 0.82, "multi": 0.0}, 100) == {
        "open": 18,
        "single": 82,
    }
    assert math.isnan(explained_variance(torch.ones(4), torch.ones(4)))
    target = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(target, target) == 1.0
    assert explained_variance(torch.full((4,), 2.5), target) == 0.0
