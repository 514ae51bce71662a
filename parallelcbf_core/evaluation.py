"""Filtered rollouts with naive nominal policies: the safety layer's end-to-end check.

Used by the demo, the seeded sweeps in the tests and the benchmarks. Counts are per finished
episode, taken from ``info["termination_reason"]``; interventions and fallbacks per env-step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from torch import Tensor

from parallelcbf_core.algorithms.nominal import (
    goal_seeking_pd,
    random_actions,
    toward_nearest_obstacle,
    toward_nearest_wall,
)
from parallelcbf_core.envs.toy2d import Scene, Toy2DAvoidanceVecEnv
from parallelcbf_core.safety.base import SafetyFilter
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.safety.wrapper import VectorSafetyWrapper
from parallelcbf_core.types import SafetyState, TerminationReason

Policy = Callable[[Tensor, SafetyState, torch.Generator], Tensor]

POLICIES: dict[str, Policy] = {
    "adversarial": lambda obs, st, g: toward_nearest_obstacle(st),
    "wall": lambda obs, st, g: toward_nearest_wall(st),
    "random": lambda obs, st, g: random_actions(st, g),
    "goal_seeking": lambda obs, st, g: goal_seeking_pd(obs[:, 2 * st.dim : 3 * st.dim], st),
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
    counts = torch.zeros(len(TerminationReason), dtype=torch.long, device=env.device)
    interventions = fallbacks = 0
    min_hard = min_soft = float("inf")
    act = POLICIES[policy]
    for _ in range(steps):
        nominal = act(obs, env.safety_state(), generator)
        obs, _, _, _, info = wrapped.step(nominal)
        counts += torch.bincount(info["termination_reason"], minlength=len(TerminationReason))
        safety = info["safety"]
        interventions += int(safety["intervened"].sum())
        fallbacks += int(safety["fallback"].sum())
        min_hard = min(min_hard, float(safety["h_hard"].min()))
        min_soft = min(min_soft, float(safety["h_soft"].min()))
    c = counts.tolist()
    return RolloutStats(
        scene=scene if isinstance(scene, str) else "curriculum",
        policy=policy,
        env_steps=num_envs * steps,
        episodes=sum(c[1:]),
        success=c[TerminationReason.SUCCESS],
        collision=c[TerminationReason.COLLISION],
        out_of_arena=c[TerminationReason.OUT_OF_ARENA],
        timeout=c[TerminationReason.TIMEOUT],
        interventions=interventions,
        fallbacks=fallbacks,
        min_h_hard=min_hard,
        min_h_soft=min_soft,
    )
