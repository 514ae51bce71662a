"""Filtered rollouts: the safety layer's end-to-end check, and closed-loop policy evaluation.

``filtered_rollout`` runs a naive nominal policy (``POLICIES``) for a fixed number of steps; the
demo, the seeded sweeps in the tests and the benchmarks use it. Counts are per finished episode,
taken from ``info["termination_reason"]``; interventions and fallbacks per env-step.

``evaluate_policy`` runs any ``Algorithm`` for exactly one episode per env and scene (Stage-0,
DAgger's before/after figures): the first episode of every env is counted, nothing else.

Both are callers of the rollout layer (``rollouts.run_steps``, ``rollouts.run_episodes``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any

import torch
from pydantic import Field, model_validator
from torch import Tensor

from parallelcbf_core.algorithms.base import Algorithm
from parallelcbf_core.algorithms.nominal import (
    goal_seeking_pd,
    held_direction,
    random_actions,
    toward_nearest_obstacle,
    toward_nearest_wall,
    toward_predicted_obstacle,
)
from parallelcbf_core.envs.factory import EnvFactory, toy2d_factory
from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.envs.toy2d import Scene, Toy2DAvoidanceVecEnv
from parallelcbf_core.limits import MAX_EPISODES
from parallelcbf_core.rollouts import Act, filtered_env, run_episodes, run_steps
from parallelcbf_core.safety.base import SafetyFilter
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.safety.wrapper import VectorSafetyWrapper
from parallelcbf_core.seeding import derive_seed
from parallelcbf_core.settings import Settings
from parallelcbf_core.types import SafetyState, TerminationReason

Policy = Callable[[Tensor, SafetyState, torch.Generator], Tensor]

POLICIES: dict[str, Policy] = {
    "adversarial": lambda obs, st, g: toward_nearest_obstacle(st),
    "wall": lambda obs, st, g: toward_nearest_wall(st),
    "random": lambda obs, st, g: random_actions(st, g),
    "goal_seeking": lambda obs, st, g: goal_seeking_pd(obs[:, 2 * st.dim : 3 * st.dim], st),
    "zero": lambda obs, st, g: torch.zeros_like(st.position),
    "intercept": lambda obs, st, g: toward_predicted_obstacle(st),
    "held": lambda obs, st, g: held_direction(st),
}


@dataclass
class RolloutStats:
    """Outcome counts of a filtered rollout."""

    scene: str
    policy: str
    env_steps: int
    episodes: int
    success: int
    collision: int
    out_of_arena: int
    timeout: int
    interventions: int
    fallbacks: int
    min_h_hard: float
    min_h_soft: float

    @property
    def collision_rate(self) -> float:
        return self.collision / max(self.episodes, 1)

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def filtered_rollout(
    scene: Scene,
    policy: str,
    num_envs: int,
    steps: int,
    seed: int = 0,
    safety_filter: SafetyFilter | None = None,
    device: str = "cpu",
) -> RolloutStats:
    """Run ``steps`` batched steps of ``policy`` through the filter and count outcomes."""
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {sorted(POLICIES)}, got {policy!r}")
    env = Toy2DAvoidanceVecEnv(num_envs, scene=scene, seed=seed, device=device)
    wrapped = VectorSafetyWrapper(env, safety_filter or DualBarrierCBF())
    generator = torch.Generator(device=env.device)
    generator.manual_seed(seed + 1)
    obs, _ = wrapped.reset(seed=seed)
    nominal_policy = POLICIES[policy]

    def act(obs: Tensor, episode_start: Tensor, state: Any) -> Act:
        return Act(nominal_policy(obs, env.safety_state(), generator))

    start = torch.ones(num_envs, dtype=torch.bool, device=env.device)
    run = run_steps(wrapped, act, obs, start, None, steps)
    tally = run.tally
    c = run.reason_counts.tolist()
    return RolloutStats(
        scene=scene if isinstance(scene, str) else "curriculum",
        policy=policy,
        env_steps=num_envs * steps,
        episodes=sum(c[1:]),
        success=c[TerminationReason.SUCCESS],
        collision=c[TerminationReason.COLLISION],
        out_of_arena=c[TerminationReason.OUT_OF_ARENA],
        timeout=c[TerminationReason.TIMEOUT],
        interventions=int(tally.interventions),
        fallbacks=int(tally.fallbacks),
        min_h_hard=float(tally.min_h_hard),
        min_h_soft=float(tally.min_h_soft),
    )


@dataclass(frozen=True)
class EpisodeOutcomes:
    """How ``evaluate_policy``'s episodes of one scene ended, and what the filter did in them.

    Every env contributes exactly one episode, so ``success + collision + out_of_arena +
    timeout == episodes``. ``interventions``, ``fallbacks`` and ``env_steps`` count env-steps
    of those episodes only (not of the episodes autoreset starts after them); ``min_h_hard`` is
    the smallest hard barrier after any of those steps (negative would mean a collision).
    """

    scene: str
    episodes: int
    success: int
    collision: int
    out_of_arena: int
    timeout: int
    interventions: int
    fallbacks: int
    env_steps: int
    min_h_hard: float

    @property
    def success_rate(self) -> float:
        return self.success / max(self.episodes, 1)

    @property
    def collision_rate(self) -> float:
        return self.collision / max(self.episodes, 1)

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def evaluation_seed(seed: int, scene: str) -> int:
    """The env seed of ``scene``'s episodes: ``derive_seed(seed, scene)``."""
    return derive_seed(seed, scene)


class Stage0Config(Settings):
    """The settings of Stage-0, the final evaluation (a campaign spec's ``stages.stage0``): the
    trained policy, deterministic, filter in the loop, on seeds no training stage used
    (``derive_seed(spec.seed, "stage0", "gated" | "reported")``)."""

    episodes: dict[str, int] = Field(description="gated evaluation episodes per scene")
    report_episodes: dict[str, int] = Field(
        default={"multi": 100, "dynamic": 100}, description="evaluated and reported, not gated")

    @model_validator(mode="after")
    def _check(self) -> Stage0Config:
        for what, table in (("episodes", self.episodes),
                            ("report_episodes", self.report_episodes)):
            unknown = sorted(set(table) - set(SCENES))
            if unknown:
                raise ValueError(f"{what}: unknown scene(s) {unknown}; expected some of {SCENES}")
            if any(n < 0 or n > MAX_EPISODES for n in table.values()):
                raise ValueError(f"{what}: episode counts must be in [0, {MAX_EPISODES}]")
        if sum(self.episodes.values()) == 0:
            raise ValueError("episodes must be non-negative and not all zero")
        return self


def evaluate_policy(
    policy: Algorithm,
    episodes: Mapping[str, int],
    seed: int,
    deterministic: bool = True,
    safety_filter: SafetyFilter | None = None,
    make_env: EnvFactory = toy2d_factory,
) -> dict[str, EpisodeOutcomes]:
    """Closed-loop evaluation: ``episodes[scene]`` filtered episodes of ``policy`` per scene.

    For each scene, ``episodes[scene]`` envs run side by side for exactly one episode each (the
    first; same-step autoreset starts another one, which is ignored), the policy's actions
    batched over all envs through ``policy.predict(obs, state, episode_start, deterministic)``
    with its recurrent state threaded and reset where an episode starts, and every action
    filtered by ``SafetyWrapper`` (``safety_filter``, default ``DualBarrierCBF()``; Stage-0
    passes its spec's, ``ops.safety_spec.build_filter(spec.safety)``).

    The env of ``scene`` is seeded with ``evaluation_seed(seed, scene)``
    (``derive_seed(seed, scene)``): pick a ``seed`` no training stage used, so that Stage-0
    runs on fresh episodes. Torch's global RNG is seeded the same way for the duration (and restored
    afterwards), so a stochastic policy (``deterministic=False``) is reproducible too: the same
    arguments give the same outcomes.

    Works for any ``Algorithm``: the scripted teacher, a saved policy of any backbone.
    Scenes asked for 0 episodes are left out of the result.
    """
    results: dict[str, EpisodeOutcomes] = {}
    for scene, count in episodes.items():
        if scene not in SCENES:
            raise ValueError(f"unknown scene {scene!r}; scenes are {SCENES}")
        if isinstance(count, bool) or not isinstance(count, int) or count < 0:
            raise ValueError(f"episodes[{scene!r}] must be an int >= 0, got {count!r}")
        if count == 0:
            continue
        results[scene] = _evaluate_scene(
            policy,
            scene,
            count,
            evaluation_seed(seed, scene),
            deterministic,
            safety_filter or DualBarrierCBF(),
            make_env,
        )
    return results


def _evaluate_scene(
    policy: Algorithm,
    scene: str,
    num_envs: int,
    seed: int,
    deterministic: bool,
    safety_filter: SafetyFilter,
    make_env: EnvFactory,
) -> EpisodeOutcomes:
    """One episode per env of one scene; see ``evaluate_policy``."""
    env = filtered_env(make_env, num_envs, scene, seed, safety_filter)
    obs, _ = env.reset(seed=seed)

    def act(obs: Tensor, episode_start: Tensor, state: Any) -> Act:
        action, state = policy.predict(obs, state, episode_start, deterministic)
        return Act(action, state)

    run = run_episodes(env, act, obs, rng_seed=seed)
    tally = run.tally
    counts = run.reason_counts.tolist()
    return EpisodeOutcomes(
        scene=scene,
        episodes=num_envs,
        success=counts[TerminationReason.SUCCESS],
        collision=counts[TerminationReason.COLLISION],
        out_of_arena=counts[TerminationReason.OUT_OF_ARENA],
        timeout=counts[TerminationReason.TIMEOUT],
        interventions=int(tally.interventions),
        fallbacks=int(tally.fallbacks),
        env_steps=int(tally.env_steps),
        min_h_hard=float(tally.min_h_hard.float()),  # float32, whatever the barrier's dtype
    )
