"""The 3-D MuJoCo quadrotor env: ``MuJoCoUAVVecEnv`` (batched) and ``MuJoCoUAVEnv`` (one env).

The same scenes as Toy2D in 3-D (``open``; ``single`` pillar near the start-goal line;
``multi`` pillar forest; ``dynamic`` moving spheres plus pillars; or a dict of weights), the same
``SafetyState`` contract with D = 3, the same termination codes and same-step autoreset, so the
unchanged ``SafetyWrapper`` and ``DualBarrierCBF`` serve it. Tensors are torch, on the CPU.

Observation (float32, length ``3 D + 9 M = 63`` with D = 3, M = 6 obstacle slots), of the
physical drone::

    [position (3), velocity (3), goal - position (3),
     per slot: obstacle - position (3; horizontal for pillars), obstacle velocity (3),
               clearance radius (obstacle + drone bounding radius), mask, is_pillar]

Reward: progress toward the goal per step, +1 on success, -1 on collision or leaving the arena.
Episodes end on success (within ``GOAL_RADIUS`` of the goal), on any MuJoCo contact with an
obstacle (``COLLISION``), with the floor, walls or ceiling (``OUT_OF_ARENA``), or after
``MAX_STEPS`` (``TIMEOUT``). ``info["contacts"]`` has the step's contact flags per class.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from gymnasium.vector import AutoresetMode
from torch import Tensor

from parallelcbf_core.envs.batched import WorldEnv, WorldVecEnv
from parallelcbf_core.envs.mujoco_uav.world import (
    ACCEL_LIMIT,
    MAX_STEPS,
    ContactFlags,
    Scene,
    UAVWorld,
)


class _GroundTruth:
    """MuJoCo's view of the last step beside the filter's: contacts and tracking error."""

    world: UAVWorld

    def contact_collision(self) -> ContactFlags:
        """MuJoCo's contacts of the last step (any substep), per class: the ground truth."""
        return self.world.last_contacts

    def tracking_error(self) -> Tensor:
        """(N,) distance between each drone and the reference the filter certifies, metres."""
        return self.world.tracking_error()


class MuJoCoUAVVecEnv(_GroundTruth, WorldVecEnv):
    """N quadrotors in 3-D scenes, stepped as one ``mujoco.batch.Batch`` (``WorldVecEnv``).

    Args:
        num_envs: batch size N.
        scene: ``open``, ``single``, ``multi``, ``dynamic``, or a dict of weights over them.
        seed: seed of the env's torch generator (``reset(seed=...)`` reseeds it).
        nthread: threads of the MuJoCo batch (default: the CPUs this process may use).
        perception_noise: std (m) of the Gaussian noise on the obstacle positions reported in
            the observation and ``safety_state()`` (``envs.perception``); 0: exact.
        perception_noise_velocity: std (m/s) of the noise on moving spheres' velocities;
            None: the same number as ``perception_noise``.
        scene_settings: ``SceneConfig`` fields for the spawn sampler (obstacle radii and
            speeds, clearances, spawn box: ``envs.scenes.SpawnSettings``); the plane, the
            arena, the slots and the drone's radius are the MJCF model's.
        autoreset_mode: ``SAME_STEP`` (default), ``NEXT_STEP`` or ``DISABLED``
            (``WorldVecEnv``).

    ``step`` takes the commanded acceleration (N, 3) in ``[-1, 1]^3`` m/s^2 and returns torch
    tensors; besides ``WorldVecEnv``'s, ``info["contacts"]`` holds the step's contact flags per
    class (``obstacle``, ``floor``, ``walls``; (N,) bool).
    """

    world: UAVWorld

    def __init__(
        self,
        num_envs: int,
        scene: Scene = "single",
        seed: int | None = None,
        nthread: int | None = None,
        perception_noise: float = 0.0,
        perception_noise_velocity: float | None = None,
        scene_settings: Mapping[str, Any] | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
    ):
        world = UAVWorld(num_envs, scene=scene, seed=seed, nthread=nthread,
                         perception_noise=perception_noise,
                         perception_noise_velocity=perception_noise_velocity,
                         scene_settings=scene_settings)
        super().__init__(world, scene, accel_limit=ACCEL_LIMIT, max_episode_steps=MAX_STEPS,
                         autoreset=autoreset_mode)

    def step_info(self) -> dict[str, Any]:
        flags = self.world.last_contacts
        return {"contacts": {"obstacle": flags.obstacle, "floor": flags.floor,
                             "walls": flags.walls}}


class MuJoCoUAVEnv(_GroundTruth, WorldEnv):
    """One quadrotor episode with the gymnasium single-env API (``WorldEnv``);
    ``info["contacts"]`` holds the step's contact flags per class as bools. The perception
    arguments are those of ``MuJoCoUAVVecEnv``."""

    world: UAVWorld

    def __init__(self, scene: Scene = "single", seed: int | None = None,
                 perception_noise: float = 0.0, perception_noise_velocity: float | None = None):
        super().__init__(UAVWorld(1, scene=scene, seed=seed, nthread=1,
                                  perception_noise=perception_noise,
                                  perception_noise_velocity=perception_noise_velocity),
                         accel_limit=ACCEL_LIMIT, max_episode_steps=MAX_STEPS)

    def step_info(self) -> dict[str, Any]:
        flags = self.world.last_contacts
        return {"contacts": {"obstacle": bool(flags.obstacle[0]), "floor": bool(flags.floor[0]),
                             "walls": bool(flags.walls[0])}}
