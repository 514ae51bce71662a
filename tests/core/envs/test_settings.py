"""The environment's settings (``envs.settings``): what a spec's ``environment`` commits reaches
the env every stage builds, and the fixed constants it writes out are the simulators' own."""

from __future__ import annotations

import pytest
import torch

from parallelcbf_core.envs import toy2d
from parallelcbf_core.envs.factory import environment
from parallelcbf_core.envs.scenes import SceneConfig, SpawnSettings
from parallelcbf_core.envs.settings import (
    FIXED,
    UAV_ARENA_HALF_WIDTH,
    Toy2DSettings,
    UAVSettings,
    environment_section,
)


def test_the_fixed_constants_are_the_simulators_own() -> None:
    from parallelcbf_core.envs.mujoco_uav import world

    assert FIXED["toy2d"] == {"dt": toy2d.DT, "episode_steps": toy2d.MAX_STEPS,
                              "accel_limit": toy2d.ACCEL_LIMIT}
    assert FIXED["mujoco_uav"] == {"dt": world.DT, "episode_steps": world.MAX_STEPS,
                                   "accel_limit": world.ACCEL_LIMIT}
    assert UAV_ARENA_HALF_WIDTH == world.ARENA_HALF_WIDTH
    for name in FIXED:  # each simulator's env reports what its settings write out
        info = environment(name)
        env = info.make(2, "open", 0)
        assert env.max_episode_steps == FIXED[name]["episode_steps"]
        assert info.accel_limit == FIXED[name]["accel_limit"]
        assert float(env.safety_state().dt) == pytest.approx(FIXED[name]["dt"])


def test_toy2d_settings_reach_the_env() -> None:
    scene = SceneConfig(arena_half_width=2.0, spawn_half_width=1.5, min_goal_distance=1.0,
                        static_radius=(0.3, 0.3), max_obstacles=4)
    settings = Toy2DSettings(name="toy2d", scene=scene, perception_noise=0.02)
    env = environment(settings).make(16, "multi", 1)
    env.reset(seed=1)
    world = env.unwrapped.world
    assert world.config == scene and world.perception.active
    assert env.single_observation_space.shape == (3 * 2 + 4 * (2 * 2 + 2),)  # 4 slots
    assert float(world.arena_high[0]) == 2.0
    radii = world.obstacle_radius[world.obstacle_mask]
    assert torch.allclose(radii, torch.full_like(radii, 0.3))


def test_uav_spawn_settings_reach_the_sampler() -> None:
    settings = UAVSettings(name="mujoco_uav", scene=SpawnSettings(moving_speed=(0.5, 0.55)))
    env = environment(settings).make(32, "dynamic", 3)
    env.reset(seed=3)
    world = env.unwrapped.world
    planar = world.obstacle_velocity[..., :2].norm(dim=-1)
    moving = planar > 0
    assert bool(moving.any())
    assert float(planar[moving].min()) >= 0.5 - 1e-6 and float(planar[moving].max()) <= 0.55 + 1e-6
    assert world.scene_config.arena_half_width == UAV_ARENA_HALF_WIDTH  # the model's


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ({"name": "toy2d", "dt": 0.1}, "dt = 0.05 \\(fixed in this version\\)"),
        ({"name": "toy2d", "scene": {"robot_radius": 0}}, "environment.scene.robot_radius"),
        ({"name": "toy2d", "scene": {"spawn_half_width": 2.95}}, "must fit in arena"),
        ({"name": "mujoco_uav", "scene": {"robot_radius": 0.3}},
         "environment.scene.robot_radius: Extra inputs"),  # the drone's radius is its model's
        ({"name": "mujoco_uav", "scene": {"spawn_half_width": 3.5}}, "inside the arena"),
        ({"name": "gazebo"}, "environment"),
        ({"name": "toy2d", "perception_noise": "0.1"}, "perception_noise"),
    ],
)
def test_bad_settings_are_one_line_naming_the_field(section: dict[str, object],
                                                    message: str) -> None:
    with pytest.raises(ValueError, match=message) as err:
        environment_section(section)
    assert "\n" not in str(err.value)


def test_a_name_means_the_defaults() -> None:
    assert environment_section("toy2d") == Toy2DSettings(name="toy2d")
    assert environment("toy2d").settings == Toy2DSettings(name="toy2d")
    with pytest.raises(ValueError, match="environment must be one of"):
        environment("gazebo")
