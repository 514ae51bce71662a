"""Seeded whole-episode sweeps: at least 10^6 filtered env-steps per scene.

Static scenes (open, single, multi) must see 0 collisions and 0 exits under adversarial,
wall-seeking, random and goal-seeking nominal policies. Dynamic obstacles carry no braking
guarantee: their collision rate is measured and held below a regression ceiling.
"""

from __future__ import annotations

import pytest

from parallelcbf_core.evaluation import filtered_rollout

POLICIES = ("adversarial", "wall", "random", "goal_seeking")
NUM_ENVS, STEPS = 1024, 250  # 256k env-steps per policy (whole 200-step episodes), 1.02 M per scene

#: Per-episode collision-rate ceilings in the dynamic scene, about 1.5x the rates measured at
#: this seed and size (adversarial 27 %, the others 3-5 %): a regression fails, noise does not.
DYNAMIC_CEILING = {"adversarial": 0.40, "wall": 0.08, "random": 0.09, "goal_seeking": 0.07}


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["open", "single", "multi"])
def test_static_scenes_never_collide_or_leave(scene: str) -> None:
    total = 0
    for i, policy in enumerate(POLICIES):
        stats = filtered_rollout(scene, policy, NUM_ENVS, STEPS, seed=1000 + i)
        total += stats.env_steps
        assert stats.collision == 0, stats
        assert stats.out_of_arena == 0, stats
        assert stats.min_h_hard > 0, stats
        assert stats.min_h_soft >= -1e-5, stats
    assert total >= 1_000_000


@pytest.mark.slow
def test_dynamic_collision_rate_does_not_regress() -> None:
    total = 0
    for i, policy in enumerate(POLICIES):
        stats = filtered_rollout("dynamic", policy, NUM_ENVS, STEPS, seed=2000 + i)
        total += stats.env_steps
        assert stats.out_of_arena == 0, stats
        assert stats.collision_rate <= DYNAMIC_CEILING[policy], stats
    assert total >= 1_000_000


def test_short_sweep_smoke() -> None:
    """A quick run of the same path for local test runs."""
    for scene in ("single", "multi"):
        stats = filtered_rollout(scene, "adversarial", 256, 60, seed=3)
        assert stats.collision == 0 and stats.out_of_arena == 0
        assert stats.interventions > 0
