"""Toy2D avoidance: a 2-D double integrator reaching a goal among obstacles, batched in torch.

``Toy2DWorld`` holds the batched state and does the physics, termination and respawning as
tensor operations. ``Toy2DAvoidanceVecEnv`` composes it with same-step autoreset into a
``gymnasium.vector.VectorEnv``; ``Toy2DAvoidanceEnv`` is the one-env view without autoreset.

Observation (float32, length ``3 D + 6 M`` with D = 2, M = 6 obstacle slots)::

    [position (D), velocity (D), goal - position (D),
     per slot: obstacle - position (D), obstacle velocity (D), clearance radius R, mask]

Reward: progress toward the goal per step, +1 on success, -1 on collision or leaving the arena.
"""

from __future__ import annotations

import secrets
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from torch import Tensor

from parallelcbf_core.dynamics import double_integrator_step, step_obstacles
from parallelcbf_core.envs.base import SafeEnv, SafetyAPI, SafeVectorEnv
from parallelcbf_core.envs.scenes import (
    SCENES,
    SceneConfig,
    sample_layouts,
    sample_scene_ids,
    scene_weights,
)
from parallelcbf_core.types import ConstraintViolations, SafetyState, TerminationReason

DT = 0.05
ACCEL_LIMIT = 1.0
MAX_STEPS = 200
GOAL_RADIUS = 0.15

Scene = str | Mapping[str, float]


class Toy2DWorld:
    """Batched state and physics of N Toy2D episodes; no gymnasium API, no autoreset policy."""

    def __init__(
        self,
        num_envs: int,
        scene: Scene = "single",
        seed: int | None = None,
        device: str | torch.device = "cpu",
        config: SceneConfig | None = None,
    ):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.num_envs = num_envs
        self.config = config or SceneConfig()
        self.dim = self.config.dim
        self.device = torch.device(device)
        self.dtype = torch.float32
        self.weights = scene_weights(scene)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(secrets.randbits(63) if seed is None else int(seed))
        half = self.config.arena_half_width
        self.arena_low = torch.full((self.dim,), -half, dtype=self.dtype, device=self.device)
        self.arena_high = torch.full((self.dim,), half, dtype=self.dtype, device=self.device)
        n, m, d = num_envs, self.config.max_obstacles, self.dim
        zeros = torch.zeros
        self.position = zeros(n, d, dtype=self.dtype, device=self.device)
        self.velocity = zeros(n, d, dtype=self.dtype, device=self.device)
        self.goal = zeros(n, d, dtype=self.dtype, device=self.device)
        self.obstacle_position = zeros(n, m, d, dtype=self.dtype, device=self.device)
        self.obstacle_velocity = zeros(n, m, d, dtype=self.dtype, device=self.device)
        self.obstacle_radius = zeros(n, m, dtype=self.dtype, device=self.device)
        self.obstacle_mask = zeros(n, m, dtype=torch.bool, device=self.device)
        self.scene_id = zeros(n, dtype=torch.long, device=self.device)
        self.t = zeros(n, dtype=torch.int32, device=self.device)
        self.last_violations = ConstraintViolations(
            collision=zeros(n, dtype=torch.bool, device=self.device),
            out_of_arena=zeros(n, dtype=torch.bool, device=self.device),
        )
        self.counts = {
            name: 0 for name in ("episodes", "success", "collision", "out_of_arena", "timeout")
        }
        self.h_hard_min = float("inf")

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))

    def respawn(self, idx: Tensor | None = None) -> None:
        """New episodes in the envs ``idx`` (all when None), drawn from the scene weights."""
        if idx is None:
            idx = torch.arange(self.num_envs, device=self.device)
        n = int(idx.numel())
        if n == 0:
            return
        ids = sample_scene_ids(self.weights, n, self.generator)
        layout = sample_layouts(ids, self.config, self.generator, self.dtype)
        self.position[idx] = layout.start
        self.velocity[idx] = 0.0
        self.goal[idx] = layout.goal
        self.obstacle_position[idx] = layout.obstacle_position
        self.obstacle_velocity[idx] = layout.obstacle_velocity
        self.obstacle_radius[idx] = layout.obstacle_radius
        self.obstacle_mask[idx] = layout.obstacle_mask
        self.scene_id[idx] = ids
        self.t[idx] = 0

    def advance(self, action: Tensor) -> tuple[Tensor, Tensor]:
        """One physics step of every env; returns ``(reward, termination_reason)``, each (N,)."""
        action = torch.clamp(action, -ACCEL_LIMIT, ACCEL_LIMIT)
        dist_before = torch.linalg.vector_norm(self.goal - self.position, dim=-1)
        self.position, self.velocity = double_integrator_step(
            self.position, self.velocity, action, DT
        )
        self._move_obstacles()
        self.t += 1

        clearance = self.obstacle_radius + self.config.robot_radius
        gap = torch.linalg.vector_norm(self.position.unsqueeze(1) - self.obstacle_position, dim=-1)
        h_hard = torch.where(self.obstacle_mask, gap * gap - clearance * clearance, torch.inf)
        collision = (h_hard < 0).any(-1)
        out = ((self.position < self.arena_low) | (self.position > self.arena_high)).any(-1)
        dist = torch.linalg.vector_norm(self.goal - self.position, dim=-1)
        success = dist <= GOAL_RADIUS
        timeout = self.t >= MAX_STEPS
        reason = torch.full_like(self.t, TerminationReason.RUNNING, dtype=torch.long)
        for code, flag in (
            (TerminationReason.TIMEOUT, timeout),
            (TerminationReason.SUCCESS, success),
            (TerminationReason.OUT_OF_ARENA, out),
            (TerminationReason.COLLISION, collision),
        ):  # later entries take precedence
            reason = torch.where(flag, torch.full_like(reason, code), reason)
        self.last_violations = ConstraintViolations(collision=collision, out_of_arena=out)
        if h_hard.numel():
            self.h_hard_min = min(self.h_hard_min, float(h_hard.min()))
        reward = (dist_before - dist) + success.to(self.dtype) - (collision | out).to(self.dtype)
        return reward, reason

    def record(self, reason: Tensor) -> None:
        """Add finished episodes to the running counts."""
        counts = torch.bincount(reason, minlength=len(TerminationReason)).tolist()
        self.counts["episodes"] += sum(counts[1:])
        for member in TerminationReason:
            if member is not TerminationReason.RUNNING:
                self.counts[member.name.lower()] += counts[member]

    def _move_obstacles(self) -> None:
        """Constant velocity, reflecting off the arena walls (moving obstacles only)."""
        pos = step_obstacles(self.obstacle_position, self.obstacle_velocity, DT)
        r = self.obstacle_radius.unsqueeze(-1)
        high = self.arena_high - r
        low = self.arena_low + r
        vel = self.obstacle_velocity
        vel = torch.where(((pos > high) & (vel > 0)) | ((pos < low) & (vel < 0)), -vel, vel)
        self.obstacle_position, self.obstacle_velocity = pos, vel

    def observation(self) -> Tensor:
        rel = self.obstacle_position - self.position.unsqueeze(1)
        clearance = torch.where(
            self.obstacle_mask, self.obstacle_radius + self.config.robot_radius, 0.0
        )
        slots = torch.cat(
            [
                rel * self.obstacle_mask.unsqueeze(-1),
                self.obstacle_velocity,
                clearance.unsqueeze(-1),
                self.obstacle_mask.unsqueeze(-1).to(self.dtype),
            ],
            dim=-1,
        )
        return torch.cat(
            [self.position, self.velocity, self.goal - self.position, slots.flatten(1)], dim=-1
        )

    @property
    def obs_dim(self) -> int:
        return 3 * self.dim + (2 * self.dim + 2) * self.config.max_obstacles

    def safety_state(self) -> SafetyState:
        return SafetyState(
            position=self.position,
            velocity=self.velocity,
            obstacle_position=self.obstacle_position,
            obstacle_velocity=self.obstacle_velocity,
            obstacle_radius=torch.where(
                self.obstacle_mask, self.obstacle_radius + self.config.robot_radius, 0.0
            ),
            obstacle_mask=self.obstacle_mask,
            arena_low=self.arena_low,
            arena_high=self.arena_high,
            accel_limit=ACCEL_LIMIT,
            dt=DT,
        )

    def safety_metrics(self) -> dict[str, float]:
        episodes = max(self.counts["episodes"], 1)
        metrics: dict[str, float] = {k: float(v) for k, v in self.counts.items()}
        for name in ("success", "collision", "out_of_arena", "timeout"):
            metrics[f"{name}_rate"] = self.counts[name] / episodes
        metrics["h_hard_min"] = self.h_hard_min
        return metrics


def _as_action(action: Any, world: Toy2DWorld) -> Tensor:
    tensor = torch.as_tensor(action, dtype=world.dtype, device=world.device)
    expected = (world.num_envs, world.dim)
    if tuple(tensor.shape) != expected:
        tensor = (
            tensor.reshape(expected) if tensor.numel() == world.num_envs * world.dim else tensor
        )
    if tuple(tensor.shape) != expected:
        raise ValueError(f"action must have shape {expected}, got {tuple(tensor.shape)}")
    # A non-finite command cannot be executed: the actuator holds still (zero acceleration).
    return torch.nan_to_num(tensor, nan=0.0, posinf=0.0, neginf=0.0)


class _WorldSafety(SafetyAPI):
    """The SafetyAPI of an env backed by a ``Toy2DWorld``."""

    world: Toy2DWorld

    def safety_state(self) -> SafetyState:
        return self.world.safety_state()

    def safety_metrics(self) -> dict[str, float]:
        return self.world.safety_metrics()

    def hard_constraint_violations(self) -> ConstraintViolations:
        return self.world.last_violations


class Toy2DAvoidanceVecEnv(_WorldSafety, SafeVectorEnv):
    """N Toy2D episodes stepped as one batch, with same-step autoreset.

    Args:
        num_envs: batch size N.
        scene: ``open``, ``single``, ``multi``, ``dynamic``, or a dict of weights over them.
        seed: seed of the env's torch generator (``reset(seed=...)`` reseeds it).
        device: torch device of every tensor the env returns.

    ``step`` returns torch tensors; ``info["termination_reason"]`` is (N,) ``TerminationReason``
    codes, ``info["scene"]`` the (N,) scene ids of the step's episodes, and where an episode ended
    ``info["final_obs"]`` holds its last observation (``info["_final_obs"]`` the mask).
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
        device: str | torch.device = "cpu",
    ):
        self.world = Toy2DWorld(num_envs, scene=scene, seed=seed, device=device)
        self.num_envs = num_envs
        self.device = self.world.device
        self.scene = scene
        self.single_observation_space = spaces.Box(
            -np.inf, np.inf, shape=(self.world.obs_dim,), dtype=np.float32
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
            if not isinstance(seed, (int, np.integer)):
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
        info: dict[str, Any] = {"termination_reason": reason, "scene": scene}
        if bool(done.any()):
            info["final_obs"] = world.observation()
            info["_final_obs"] = done
            world.record(reason)
            world.respawn(done.nonzero().squeeze(-1))
        return world.observation(), reward, terminated, truncated, info


class Toy2DAvoidanceEnv(_WorldSafety, SafeEnv):
    """One Toy2D episode with the gymnasium single-env API (numpy in and out, no autoreset).

    ``safety_state()`` is the batch of one, as for the vector env.
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium: per instance)

    def __init__(
        self, scene: Scene = "single", seed: int | None = None, device: str | torch.device = "cpu"
    ):
        self.world = Toy2DWorld(1, scene=scene, seed=seed, device=device)
        self.observation_space = spaces.Box(
            -np.inf, np.inf, shape=(self.world.obs_dim,), dtype=np.float32
        )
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
        info = {"termination_reason": code, "scene": scene}
        return self._obs(), float(reward[0]), terminated, code is TerminationReason.TIMEOUT, info

    def _obs(self) -> np.ndarray:
        obs: np.ndarray = self.world.observation()[0].cpu().numpy()
        return obs
