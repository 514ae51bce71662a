"""The rollout layer: one stepping loop over a filtered vector env, shared by every rollout.

Every rollout of the library is a thin caller of this module; each says only what it acts with
(an ``Actor``) and what it records (a ``Recorder``, called once per step with the ``Step``):

* ``data.collection.collect_episodes``: ``run_episodes``, the teacher acts, shard buffers record.
* ``algorithms.dagger.relabelled_rollout``: ``run_episodes``, the learner acts (the teacher
  labels), shard buffers record.
* ``evaluation.evaluate_policy``: ``run_episodes``, any ``Algorithm`` acts, nothing recorded
  beyond the outcome counts and the filter tally.
* ``evaluation.filtered_rollout``: ``run_steps``, a naive nominal policy acts, counts only.
* ``algorithms.rollout.collect_rollout``: ``run_steps``, a ``PolicyNetwork`` acts, PPO buffers
  (and truncation bootstraps) record.

Two drivers share one per-step core (act, ``env.step``, read ``info``, tally the filter, call
the recorder):

* ``run_episodes``: exactly one episode per env, the first (same-step autoreset starts another,
  which is ignored); an env's episode ends where ``terminated | truncated | reason != RUNNING``;
  its length and final reason are kept, and ``max_episode_steps`` guards the loop.
* ``run_steps``: a fixed number of steps with autoreset; every reason of every step is counted.

The layer threads the actor's recurrent state and ``episode_start`` (True where the observation
is an episode's first: everywhere at the start, then where the previous step was done), runs
under ``torch.no_grad`` and, given ``rng_seed``, under ``seeded_rng`` (torch's global RNG seeded
for the loop and restored afterwards). Both drivers take an env that is already reset and its
observation; ``filtered_env`` builds one from an ``EnvFactory`` (``envs.factory``, the only
factory type) and a ``SafetyFilter``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from torch import Tensor

from parallelcbf_core.envs.factory import EnvFactory, SceneArg
from parallelcbf_core.safety.base import SafetyFilter
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.safety.wrapper import SafetyWrapper, VectorSafetyWrapper
from parallelcbf_core.seeding import seeded_rng
from parallelcbf_core.types import TerminationReason

_NUM_REASONS = len(TerminationReason)


def filtered_env(
    make_env: EnvFactory,
    num_envs: int,
    scenes: SceneArg,
    seed: int,
    safety_filter: SafetyFilter | None = None,
) -> VectorSafetyWrapper:
    """``SafetyWrapper(make_env(num_envs, scenes, seed), safety_filter or DualBarrierCBF())``;
    ``make_env`` must build a vector env (a ``SafeVectorEnv``)."""
    wrapped = SafetyWrapper(make_env(num_envs, scenes, seed), safety_filter or DualBarrierCBF())
    if not isinstance(wrapped, VectorSafetyWrapper):
        raise TypeError(f"make_env must build a vector env, got {type(wrapped.env).__name__}")
    return wrapped


def episode_horizon(env: Any) -> int:
    """The env's ``max_episode_steps`` (of ``env.unwrapped``); ValueError if it has none."""
    horizon = int(getattr(env.unwrapped, "max_episode_steps", 0))
    if horizon < 1:
        raise ValueError("the env must declare max_episode_steps (episodes must end)")
    return horizon


def reason_names(counts: Tensor) -> dict[str, int]:
    """Counts per ``TerminationReason`` (a bincount) -> {lower-case name: count}, RUNNING
    left out."""
    values = counts.tolist()
    return {r.name.lower(): int(values[r]) for r in TerminationReason if r}


class Act(NamedTuple):
    """What an actor decided at one step."""

    #: the nominal action handed to ``env.step`` (the wrapper filters it)
    action: Tensor
    #: the actor's state after this step, handed back to it at the next one
    state: Any = None
    #: anything the recorder needs from the decision (``Step.act.extras``)
    extras: Any = None


#: ``(obs, episode_start, state) -> Act``: obs (N, obs_dim), episode_start (N,) bool, the state
#: the previous ``Act`` returned (the driver's ``state`` argument at the first step)
Actor = Callable[[Tensor, Tensor, Any], Act]


@dataclass(frozen=True)
class Step:
    """One step of the loop, as the recorder sees it."""

    #: the step's index in this run (0-based)
    t: int
    #: the observation acted on, and whether it is an episode's first (N,)
    obs: Tensor
    episode_start: Tensor
    #: the actor's decision (``act.state`` is the state after the step)
    act: Act
    #: what ``env.step`` returned (after same-step autoreset: the next episode's first obs)
    next_obs: Any
    reward: Any
    terminated: Tensor
    truncated: Tensor
    #: ``info["termination_reason"]`` (N,)
    reason: Tensor
    info: dict[str, Any]
    #: ``run_episodes``: True where the env's (first) episode ended at this step;
    #: ``run_steps``: ``terminated | truncated``
    ended: Tensor

    @property
    def safety(self) -> dict[str, Any]:
        """``info["safety"]``: the filter's action, intervened, fallback and barriers."""
        safety: dict[str, Any] = self.info["safety"]
        return safety

    @property
    def done(self) -> Tensor:
        return self.terminated | self.truncated


#: called once per step, after ``env.step`` (``Step.ended`` says which episodes ended at it)
Recorder = Callable[[Step], None]


@dataclass
class SafetyTally:
    """What the filter did over the counted env-steps (those of the one recorded episode per
    env in ``run_episodes``, every env-step in ``run_steps``)."""

    interventions: Tensor
    fallbacks: Tensor
    env_steps: Tensor
    #: smallest barrier after any counted step, in the barrier's dtype (inf before any)
    min_h_hard: Tensor
    min_h_soft: Tensor

    @classmethod
    def zeros(cls, device: torch.device) -> SafetyTally:
        def zero() -> Tensor:
            return torch.zeros((), dtype=torch.long, device=device)

        inf = torch.full((), float("inf"), device=device)
        return cls(zero(), zero(), zero(), inf, inf.clone())

    def add(self, safety: dict[str, Any], counted: Tensor | None, device: torch.device) -> None:
        """Count one step; ``counted`` (N,) bool masks the env-steps that count (None: all)."""
        intervened = torch.as_tensor(safety["intervened"], device=device)
        fallback = torch.as_tensor(safety["fallback"], device=device)
        if counted is not None:
            intervened, fallback = intervened & counted, fallback & counted
            self.env_steps += counted.sum()
        else:
            self.env_steps += intervened.numel()
        self.interventions += intervened.sum()
        self.fallbacks += fallback.sum()
        self.min_h_hard = self._min(self.min_h_hard, safety["h_hard"], counted, device)
        if "h_soft" in safety:
            self.min_h_soft = self._min(self.min_h_soft, safety["h_soft"], counted, device)

    @staticmethod
    def _min(current: Tensor, value: Any, counted: Tensor | None, device: torch.device) -> Tensor:
        h = torch.as_tensor(value, device=device)
        if not h.is_floating_point():
            h = h.float()
        if counted is not None:
            h = torch.where(counted, h, float("inf"))
        return torch.minimum(current.to(h.dtype), h.min())


@dataclass(frozen=True)
class EpisodeRun:
    """What ``run_episodes`` saw: one episode per env."""

    #: steps the loop ran (the longest episode)
    steps: int
    #: (N,) steps of each env's episode
    length: Tensor
    #: (N,) long, the ``TerminationReason`` each episode ended with
    final_reason: Tensor
    tally: SafetyTally

    @property
    def reason_counts(self) -> Tensor:
        return torch.bincount(self.final_reason, minlength=_NUM_REASONS)

    @property
    def outcomes(self) -> dict[str, int]:
        """Episodes per termination reason name (lower case)."""
        return reason_names(self.reason_counts)


@dataclass(frozen=True)
class StepsRun:
    """What ``run_steps`` saw, and where to continue from."""

    steps: int
    #: (len(TerminationReason),) ``info["termination_reason"]`` of every env-step, counted
    reason_counts: Tensor
    tally: SafetyTally
    #: continuation: the observation after the last step, its episode_start, the actor's state
    obs: Any
    episode_start: Tensor
    state: Any

    @property
    def outcomes(self) -> dict[str, int]:
        """Finished episodes per termination reason name (lower case)."""
        return reason_names(self.reason_counts)


@dataclass
class _Loop:
    """The per-step core both drivers run: act, step the env, tally, record, thread the state."""

    env: Any
    actor: Actor
    obs: Any
    episode_start: Tensor
    state: Any
    record: Recorder | None
    device: torch.device = field(init=False)
    tally: SafetyTally = field(init=False)

    def __post_init__(self) -> None:
        self.device = torch.as_tensor(self.obs).device
        self.episode_start = torch.as_tensor(self.episode_start, device=self.device)
        self.tally = SafetyTally.zeros(self.device)

    def step(self, t: int, active: Tensor | None) -> Step:
        """One step; ``active`` (N,) marks the envs still in their recorded episode (None: a
        fixed-steps run, where every env-step counts and ``ended`` is ``done``)."""
        device = self.device
        act = self.actor(self.obs, self.episode_start, self.state)
        next_obs, reward, terminated, truncated, info = self.env.step(act.action)
        terminated = torch.as_tensor(terminated, device=device)
        truncated = torch.as_tensor(truncated, device=device)
        reason = torch.as_tensor(info["termination_reason"], device=device)
        done = terminated | truncated
        running = reason == TerminationReason.RUNNING
        ended = done if active is None else active & (done | ~running)
        self.tally.add(info["safety"], active, device)
        step = Step(t=t, obs=self.obs, episode_start=self.episode_start, act=act,
                    next_obs=next_obs, reward=reward, terminated=terminated,
                    truncated=truncated, reason=reason, info=info, ended=ended)
        if self.record is not None:
            self.record(step)
        self.obs, self.episode_start, self.state = next_obs, done, act.state
        return step


@contextmanager
def _rollout_context(rng_seed: int | None, device: torch.device) -> Iterator[None]:
    """``no_grad``, and torch's global RNG seeded with ``rng_seed`` (if given) and restored."""
    with torch.no_grad():
        if rng_seed is None:
            yield
        else:
            with seeded_rng(rng_seed, device):
                yield


def run_episodes(
    env: Any,
    actor: Actor,
    obs: Any,
    state: Any = None,
    *,
    record: Recorder | None = None,
    rng_seed: int | None = None,
    progress: Callable[[int], None] | None = None,
) -> EpisodeRun:
    """Step every env of ``env`` (filtered, just reset; ``obs`` its observation) until its
    first episode has ended.

    Args:
        env: the filtered vector env; it must declare ``max_episode_steps``.
        actor: acts at every step (every env, also those whose episode already ended).
        obs: the observation ``env.reset`` returned (episode_start is all True at step 0).
        state: the actor's state before ``obs``.
        record: called with every ``Step``.
        rng_seed: run the loop with torch's global RNG seeded with it (restored afterwards).
        progress: called after each step with the number of episodes that ended at it.

    Raises RuntimeError if an episode runs past ``max_episode_steps``.
    """
    horizon = episode_horizon(env)
    n = int(torch.as_tensor(obs).shape[0])
    loop = _Loop(env, actor, obs, torch.ones(n, dtype=torch.bool), state, record)
    active = torch.ones(n, dtype=torch.bool, device=loop.device)
    length = torch.zeros(n, dtype=torch.long, device=loop.device)
    final_reason = torch.zeros(n, dtype=torch.long, device=loop.device)
    t = 0
    with _rollout_context(rng_seed, loop.device):
        while bool(active.any()):
            if t >= horizon:
                raise RuntimeError(f"episodes ran past max_episode_steps={horizon}")
            step = loop.step(t, active)
            ended = step.ended
            length[ended] = t + 1
            final_reason[ended] = step.reason[ended].long()
            active &= ~ended
            t += 1
            if progress is not None:
                progress(int(ended.sum()))
    return EpisodeRun(steps=t, length=length, final_reason=final_reason, tally=loop.tally)


def run_steps(
    env: Any,
    actor: Actor,
    obs: Any,
    episode_start: Tensor,
    state: Any,
    steps: int,
    *,
    record: Recorder | None = None,
    rng_seed: int | None = None,
) -> StepsRun:
    """Step ``env`` (filtered, autoresetting) ``steps`` times from ``obs``.

    Args:
        env: the filtered vector env; ``obs`` is its current observation.
        actor: acts at every step.
        obs, episode_start, state: where to start (``episode_start`` (N,) bool: True where
            ``obs`` is an episode's first; ``state``: the actor's state before ``obs``).
        steps: the number of steps (>= 1).
        record: called with every ``Step``.
        rng_seed: run the loop with torch's global RNG seeded with it (restored afterwards).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    loop = _Loop(env, actor, obs, episode_start, state, record)
    reason_counts = torch.zeros(_NUM_REASONS, dtype=torch.long, device=loop.device)
    with _rollout_context(rng_seed, loop.device):
        for t in range(steps):
            step = loop.step(t, None)
            reason_counts += torch.bincount(step.reason.long(), minlength=_NUM_REASONS)
    return StepsRun(steps=steps, reason_counts=reason_counts, tally=loop.tally,
                    obs=loop.obs, episode_start=loop.episode_start, state=loop.state)
