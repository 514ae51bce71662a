"""Filtered on-policy rollouts of a ``PolicyNetwork``, and GAE: shared by critic warmup and PPO.

``collect_rollout`` steps a vector env wrapped in ``SafetyWrapper`` for ``steps`` steps, with
the policy's inference batched over all envs (``network.step``) and its recurrent state threaded
through and reset where an episode starts. The env autoresets on the same step, so the
observation returned after a done step is the next episode's first one; ``episode_start`` of the
following step says so. The loop is the rollout layer's (``rollouts.run_steps``); this module
says what the policy does at a step and writes it into preallocated (T, N, ...) tensors.

The action the env sees is the policy's sample clamped to the actuator box; the buffers keep the
sample itself (pre-clamp), whose log-probability is what PPO's ratio needs. The safety filter
then turns the clamped nominal action into the executed one (``info["safety"]["action"]``).

Episodes cut by the time limit (``truncated``, not ``terminated``) are bootstrapped: the value
of ``info["final_obs"]`` is kept in ``truncation_values`` and ``gae`` adds ``gamma`` times it to
that step's reward, as if the episode went on. Episodes cut by the end of the rollout are
bootstrapped with ``last_value``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from gymnasium.vector import VectorEnv
from torch import Tensor

from parallelcbf_core.algorithms.policies import PolicyNetwork, PolicyState, select_state
from parallelcbf_core.envs.factory import SceneArg
from parallelcbf_core.rollouts import Act, Step, run_steps

_LOG_SQRT_2PI = 0.5 * float(np.log(2.0 * np.pi))


# --------------------------------------------------------------------- diagonal Gaussians


def gaussian_log_prob(action: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """log N(action; mean, exp(log_std)^2), summed over the last (action) axis."""
    z = (action - mean) * torch.exp(-log_std)
    return (-0.5 * z * z - log_std - _LOG_SQRT_2PI).sum(-1)


def gaussian_entropy(log_std: Tensor) -> Tensor:
    """Entropy of a diagonal Gaussian (it depends on the std only), summed over actions."""
    return (0.5 + _LOG_SQRT_2PI + log_std).sum(-1)


def gaussian_kl(mean_p: Tensor, log_std_p: Tensor, mean_q: Tensor, log_std_q: Tensor) -> Tensor:
    """KL(p || q) of two diagonal Gaussians in closed form, summed over the action axis:
    ``log(s_q / s_p) + (s_p^2 + (m_p - m_q)^2) / (2 s_q^2) - 1/2`` per dimension."""
    var_p = torch.exp(2.0 * log_std_p)
    var_q = torch.exp(2.0 * log_std_q)
    per_dim = log_std_q - log_std_p + (var_p + (mean_p - mean_q) ** 2) / (2.0 * var_q) - 0.5
    return per_dim.sum(-1)


# --------------------------------------------------------------------- the rollout


@dataclass
class Rollout:
    """T steps of N envs. (T, N, ...) tensors, step-major, as collected."""

    #: observation the policy acted on (T, N, obs_dim)
    obs: Tensor
    #: True where obs[t] is the first observation of an episode (T, N)
    episode_start: Tensor
    #: the policy's sampled action before clamping to the box (T, N, A)
    actions: Tensor
    #: log-probability of ``actions`` under the rollout policy (T, N)
    logprobs: Tensor
    #: the rollout policy's mean action (T, N, A)
    means: Tensor
    #: the rollout policy's log std (A,)
    log_std: Tensor
    #: critic value of obs[t] (T, N)
    values: Tensor
    #: reward of the step (T, N)
    rewards: Tensor
    #: True where the episode ended at this step, terminated or truncated (T, N)
    dones: Tensor
    #: value of the final observation where the episode was truncated (time limit), else 0
    truncation_values: Tensor
    #: value of the observation after the last step (N,)
    last_value: Tensor
    #: the recurrent state before obs[0] (for recomputing whole sequences)
    initial_state: PolicyState
    #: continuation: the observation after the last step, its episode_start, the state before it
    next_obs: Tensor
    next_episode_start: Tensor
    next_state: PolicyState
    #: finished episodes per TerminationReason name (lower case; "running" is never counted)
    outcomes: dict[str, int]
    #: env-steps where the filter changed the nominal action
    interventions: int
    #: env-steps where the filter used the braking fallback
    fallbacks: int
    #: wall-clock seconds of the collection loop (policy, filter and env)
    seconds: float

    @property
    def num_steps(self) -> int:
        return int(self.obs.shape[0])

    @property
    def num_envs(self) -> int:
        return int(self.obs.shape[1])

    @property
    def env_steps(self) -> int:
        return self.num_steps * self.num_envs

    @property
    def episodes(self) -> int:
        """Episodes that finished inside the rollout."""
        return sum(self.outcomes.values())

    @property
    def success_rate(self) -> float:
        """Successes over finished episodes (0 when none finished)."""
        return self.outcomes["success"] / max(self.episodes, 1)

    @property
    def intervention_rate(self) -> float:
        return self.interventions / max(self.env_steps, 1)

    @property
    def env_steps_per_s(self) -> float:
        return self.env_steps / max(self.seconds, 1e-9)


def collect_rollout(
    network: PolicyNetwork,
    env: VectorEnv,
    obs: Tensor,
    episode_start: Tensor,
    state: PolicyState,
    steps: int,
    generator: torch.Generator,
    deterministic: bool = False,
) -> Rollout:
    """Run ``steps`` filtered steps of ``network`` in ``env`` (a ``SafetyWrapper`` vector env).

    Args:
        network: the policy; run under ``no_grad``, its parameters are not touched.
        env: the filtered vector env, already reset; ``obs`` is its current observation.
        episode_start: (N,) bool, True where ``obs`` is the first observation of an episode.
        state: the recurrent state before ``obs`` (``network.initial_state(N)`` after a reset).
        steps: T, the number of steps.
        generator: draws the action noise (the only randomness of the policy).
        deterministic: act with the mean instead of a sample.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    n, obs_dim = int(obs.shape[0]), int(obs.shape[1])
    action_dim = network.config.action_dim
    limit = network.config.accel_limit
    device = obs.device
    f32 = torch.float32

    obs_buf = torch.zeros(steps, n, obs_dim, dtype=f32, device=device)
    start_buf = torch.zeros(steps, n, dtype=torch.bool, device=device)
    action_buf = torch.zeros(steps, n, action_dim, dtype=f32, device=device)
    logprob_buf = torch.zeros(steps, n, dtype=f32, device=device)
    mean_buf = torch.zeros(steps, n, action_dim, dtype=f32, device=device)
    value_buf = torch.zeros(steps, n, dtype=f32, device=device)
    reward_buf = torch.zeros(steps, n, dtype=f32, device=device)
    done_buf = torch.zeros(steps, n, dtype=torch.bool, device=device)
    trunc_value_buf = torch.zeros(steps, n, dtype=f32, device=device)

    log_std = network.log_std.detach().clone()

    def act(obs: Tensor, episode_start: Tensor, state: PolicyState) -> Act:
        obs = torch.as_tensor(obs, dtype=f32, device=device)
        out = network.step(obs, episode_start, state)
        if deterministic:
            action = out.mean
        else:
            noise = torch.randn(out.mean.shape, generator=generator, device=device)
            action = out.mean + torch.exp(out.log_std) * noise
        return Act(action.clamp(-limit, limit), out.state, extras=(out, action))

    def record(step: Step) -> None:
        t = step.t
        out, action = step.act.extras
        obs_buf[t] = step.obs
        start_buf[t] = step.episode_start
        action_buf[t] = action
        logprob_buf[t] = gaussian_log_prob(action, out.mean, out.log_std)
        mean_buf[t] = out.mean
        value_buf[t] = out.value
        reward_buf[t] = torch.as_tensor(step.reward, dtype=f32, device=device)
        done_buf[t] = step.done
        # bootstrap time-limit truncations from the value of the episode's final observation
        cut = (step.truncated & ~step.terminated).nonzero().flatten()
        if cut.numel():
            final_obs = torch.as_tensor(step.info["final_obs"], dtype=f32, device=device)[cut]
            no_start = torch.zeros(cut.numel(), dtype=torch.bool, device=device)
            tail = network.step(final_obs, no_start, select_state(out.state, cut))
            trunc_value_buf[t, cut] = tail.value

    begin = time.perf_counter()
    run = run_steps(env, act, obs, episode_start, state, steps, record=record)
    next_obs = torch.as_tensor(run.obs, dtype=f32, device=device)
    with torch.no_grad():
        last_value = network.step(next_obs, run.episode_start, run.state).value
    seconds = time.perf_counter() - begin

    return Rollout(
        obs=obs_buf,
        episode_start=start_buf,
        actions=action_buf,
        logprobs=logprob_buf,
        means=mean_buf,
        log_std=log_std,
        values=value_buf,
        rewards=reward_buf,
        dones=done_buf,
        truncation_values=trunc_value_buf,
        last_value=last_value,
        initial_state=state,
        next_obs=next_obs,
        next_episode_start=run.episode_start,
        next_state=run.state,
        outcomes=run.outcomes,
        interventions=int(run.tally.interventions),
        fallbacks=int(run.tally.fallbacks),
        seconds=seconds,
    )


def reset_rollout_inputs(
    network: PolicyNetwork, env: VectorEnv, seed: int
) -> tuple[Tensor, Tensor, PolicyState]:
    """Reset ``env`` with ``seed``: its first observation, all-True episode starts, and the
    network's initial state (the inputs of ``collect_rollout`` for fresh episodes)."""
    obs, _ = env.reset(seed=seed)
    obs_t = torch.as_tensor(obs, dtype=torch.float32)
    n = int(obs_t.shape[0])
    start = torch.ones(n, dtype=torch.bool, device=obs_t.device)
    return obs_t, start, network.initial_state(n)


def recompute(
    network: PolicyNetwork,
    obs: Tensor,
    episode_start: Tensor,
    state: PolicyState,
    chunk_envs: int = 256,
) -> tuple[Tensor, Tensor, Tensor]:
    """No-grad ``forward_sequence`` over whole env-major sequences, ``chunk_envs`` envs at a
    time (bounds peak memory): obs (N, T, obs_dim), episode_start (N, T), ``state`` before
    ``obs[:, 0]`` -> mean (N, T, A), log_std (A,), value (N, T)."""
    means, values = [], []
    with torch.no_grad():
        for begin in range(0, int(obs.shape[0]), chunk_envs):
            part = slice(begin, begin + chunk_envs)
            out = network.forward_sequence(
                obs[part], episode_start[part], select_state(state, part)
            )
            means.append(out.mean)
            values.append(out.value)
    return torch.cat(means), network.log_std.detach().clone(), torch.cat(values)


def recompute_means(
    network: PolicyNetwork,
    obs: Tensor,
    episode_start: Tensor,
    state: PolicyState,
    chunk_envs: int = 256,
) -> tuple[Tensor, Tensor]:
    """``recompute`` without the critic (``actor_sequence``): mean (N, T, A), log_std (A,)."""
    with torch.no_grad():
        means = [
            network.actor_sequence(obs[part], episode_start[part], select_state(state, part))
            for part in (slice(b, b + chunk_envs) for b in range(0, int(obs.shape[0]), chunk_envs))
        ]
    return torch.cat(means), network.log_std.detach().clone()


# --------------------------------------------------------------------- advantages


def gae(
    rollout: Rollout, gamma: float, gae_lambda: float, values: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Generalised advantage estimates and lambda-returns, both (T, N).

    ``delta_t = r_t + gamma * V_trunc_t + gamma * (1 - done_t) * V_{t+1} - V_t`` where
    ``V_trunc_t`` is the bootstrap of a time-limit truncation (0 elsewhere) and ``V_T`` is
    ``last_value``; ``A_t = delta_t + gamma * lambda * (1 - done_t) * A_{t+1}``;
    returns = A + V. ``values`` (T, N) replaces the rollout's (a refitted critic's values;
    the bootstraps of truncations and of the rollout's end stay the rollout's).
    """
    values = rollout.values if values is None else values
    dones = rollout.dones
    rewards = rollout.rewards + gamma * rollout.truncation_values
    advantages = torch.zeros_like(values)
    next_advantage = torch.zeros_like(rollout.last_value)
    next_value = rollout.last_value
    for t in reversed(range(rollout.num_steps)):
        not_done = (~dones[t]).to(values.dtype)
        delta = rewards[t] + gamma * not_done * next_value - values[t]
        next_advantage = delta + gamma * gae_lambda * not_done * next_advantage
        advantages[t] = next_advantage
        next_value = values[t]
    return advantages, advantages + values


def finished_mask(rollout: Rollout) -> Tensor:
    """(T, N) True for the steps of episodes that ended inside the rollout (at or before the
    env's last done step): their discounted return is known, up to a time-limit bootstrap."""
    done = rollout.dones.flip(0).to(torch.uint8)
    return torch.cummax(done, dim=0).values.flip(0).bool()


def explained_variance(prediction: Tensor, target: Tensor) -> float:
    """``1 - Var(target - prediction) / Var(target)``; NaN when the target has no variance
    (fewer than two values, or all equal)."""
    if target.numel() < 2:
        return float("nan")
    var = float(target.var(unbiased=False))
    if not var > 0:
        return float("nan")
    return 1.0 - float((target - prediction).var(unbiased=False)) / var


def scene_split(scenes: SceneArg, total: int) -> dict[str, int]:
    """``total`` episodes over ``scenes`` (a name, or weights) by weight: largest remainder,
    scenes with no episode dropped."""
    items = {scenes: 1.0} if isinstance(scenes, str) else scenes
    weights = {k: float(v) for k, v in items.items() if float(v) > 0}
    norm = sum(weights.values())
    if norm <= 0:
        raise ValueError(f"scene weights must have a positive entry, got {items}")
    exact = {k: total * w / norm for k, w in weights.items()}
    counts = {k: int(np.floor(x)) for k, x in exact.items()}
    for k in sorted(exact, key=lambda k: counts[k] - exact[k])[: total - sum(counts.values())]:
        counts[k] += 1
    return {k: c for k, c in counts.items() if c > 0}
