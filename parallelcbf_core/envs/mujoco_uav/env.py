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

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from torch import Tensor

from parallelcbf_core.envs.base import SafeEnv, SafetyAPI, SafeVectorEnv
from parallelcbf_core.envs.mujoco_uav.world import (
    ACCEL_LIMIT,
    MAX_STEPS,
    OBS_DIM,
    ContactFlags,
    Scene,
    UAVWorld,
)
from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.types import ConstraintViolations, SafetyState, TerminationReason


def _as_action(action: Any, world: UAVWorld) -> Tensor:
    """The (N, 3) float32 command; a wrong shape or a non-real dtype raises ``ValueError``."""
    dtype = getattr(action, "dtype", None)
    if dtype is not None and not _is_real(dtype):
        raise ValueError(f"action must hold real numbers, got dtype {dtype}")
    try:
        tensor = torch.as_tensor(action, dtype=world.dtype)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"action must be a numeric array, got {type(action).__name__}") from err
    expected = (world.num_envs, world.dim)
    if tuple(tensor.shape) != expected and tensor.numel() == world.num_envs * world.dim:
        tensor = tensor.reshape(expected)
    if tuple(tensor.shape) != expected:
        raise ValueError(f"action must have shape {expected}, got {tuple(tensor.shape)}")
    # A non-finite command cannot be executed: the reference holds its velocity.
    return torch.nan_to_num(tensor, nan=0.0, posinf=0.0, neginf=0.0)


def _is_real(dtype: Any) -> bool:
    if isinstance(dtype, torch.dtype):
        return dtype.is_floating_point or not (dtype.is_complex or dtype == torch.bool)
    kind = np.dtype(dtype).kind
    return kind in "fiu"


def _contacts_info(flags: ContactFlags) -> dict[str, Tensor]:
    return {"obstacle": flags.obstacle, "floor": flags.floor, "walls": flags.walls}


class _WorldSafety(SafetyAPI):
    """The SafetyAPI of an env backed by a ``UAVWorld``, plus its MuJoCo ground truth."""

    world: UAVWorld

    def safety_state(self) -> SafetyState:
        return self.world.safety_state()

    def safety_metrics(self) -> dict[str, float]:
        return self.world.safety_metrics()

    def hard_constraint_violations(self) -> ConstraintViolations:
        return self.world.last_violations

    def contact_collision(self) -> ContactFlags:
        """MuJoCo's contacts of the last step (any substep), per class: the ground truth."""
        return self.world.last_contacts

    def tracking_error(self) -> Tensor:
        """(N,) distance between each drone and the reference the filter certifies, metres."""
        return self.world.tracking_error()


class MuJoCoUAVVecEnv(_WorldSafety, SafeVectorEnv):
    """N quadrotors in 3-D scenes, stepped as one ``mujoco.batch.Batch``, same-step autoreset.

    Args:
        num_envs: batch size N.
        scene: ``open``, ``single``, ``multi``, ``dynamic``, or a dict of weights over them.
        seed: seed of the env's torch generator (``reset(seed=...)`` reseeds it).
        nthread: threads of the MuJoCo batch (default: the CPUs this process may use).

    ``step`` takes the commanded acceleration (N, 3) in ``[-1, 1]^3`` m/s^2 and returns torch
    tensors; ``info`` holds ``termination_reason`` and ``scene`` (N,), ``contacts`` (per class,
    (N,) bool) and, where an episode ended, ``final_obs`` with its mask ``_final_obs``.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 (gymnasium declares it per instance)
        "autoreset_mode": AutoresetMode.SAME_STEP,
        "render_modes": [],
    }
    #: every episode ends (timeout) after at most this many steps
    max_episode_steps: int = MAX_STEPS

    def __init__(
        self,
        num_envs: int,
        scene: Scene = "single",
        seed: int | None = None,
        nthread: int | None = None,
    ):
        self.world = UAVWorld(num_envs, scene=scene, seed=seed, nthread=nthread)
        self.num_envs = num_envs
        self.device = self.world.device
        self.scene = scene
        self.single_observation_space = spaces.Box(
            -np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32
        )
        self.single_action_space = spaces.Box(
            -ACCEL_LIMIT, ACCEL_LIMIT, shape=(self.world.dim,), dtype=np.float32
        )
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.world.respawn()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Tensor, dict[str, Any]]:
        if seed is not None:
            if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
                raise ValueError(f"seed must be an int or None, got {type(seed).__name__}")
            self.world.seed(int(seed))
        self.world.respawn()
        return self.world.observation(), {"scene": self.world.scene_id.clone()}

    def step(self, actions: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Any]]:
        world = self.world
        scene = world.scene_id.clone()
        reward, reason = world.advance(_as_action(actions, world))
        terminated = (
            (reason == TerminationReason.SUCCESS)
            | (reason == TerminationReason.COLLISION)
            | (reason == TerminationReason.OUT_OF_ARENA)
        )
        truncated = reason == TerminationReason.TIMEOUT
        done = terminated | truncated
        info: dict[str, Any] = {
            "termination_reason": reason,
            "scene": scene,
            "contacts": _contacts_info(world.last_contacts),
        }
        if bool(done.any()):
            info["final_obs"] = world.observation()
            info["_final_obs"] = done
            world.record(reason)
            world.respawn(done.nonzero().squeeze(-1))
        return world.observation(), reward, terminated, truncated, info


class MuJoCoUAVEnv(_WorldSafety, SafeEnv):
    """One quadrotor episode with the gymnasium single-env API (numpy in and out, no autoreset).

    ``safety_state()`` is the batch of one, as for the vector env.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium: per instance)
    max_episode_steps: int = MAX_STEPS

    def __init__(self, scene: Scene = "single", seed: int | None = None):
        self.world = UAVWorld(1, scene=scene, seed=seed, nthread=1)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Box(
            -ACCEL_LIMIT, ACCEL_LIMIT, shape=(self.world.dim,), dtype=np.float32
        )
        self.world.respawn()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.world.seed(seed)
        self.world.respawn()
        return self._obs(), {"scene": SCENES[int(self.world.scene_id[0])]}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        scene = SCENES[int(self.world.scene_id[0])]
        reward, reason = self.world.advance(_as_action(action, self.world))
        code = TerminationReason(int(reason[0]))
        if code is not TerminationReason.RUNNING:
            self.world.record(reason)
        terminated = code in (
            TerminationReason.SUCCESS,
            TerminationReason.COLLISION,
            TerminationReason.OUT_OF_ARENA,
        )
        contacts = self.world.last_contacts
        info = {
            "termination_reason": code,
            "scene": scene,
            "contacts": {k: bool(v[0]) for k, v in _contacts_info(contacts).items()},
        }
        return self._obs(), float(reward[0]), terminated, code is TerminationReason.TIMEOUT, info

    def _obs(self) -> np.ndarray:
        obs: np.ndarray = self.world.observation()[0].numpy()
        return obs
