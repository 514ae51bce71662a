"""Gymnasium envs composed over a batched world: vectorisation and autoreset live here, once,
not in each simulator.

A *world* (``Toy2DWorld``, ``UAVWorld``) holds N episodes as tensors and knows only physics,
scenes and termination: ``advance`` one step, ``respawn`` some envs, ``observation`` (of all
envs, or of some rows), ``record`` finished episodes. ``WorldVecEnv`` turns one into a
``gymnasium.vector.VectorEnv`` with any of gymnasium's autoreset modes (same-step by default),
and ``WorldEnv`` into the single-env view (the batch of one).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from torch import Tensor

from parallelcbf_core.envs.base import SafeEnv, SafetyAPI, SafeVectorEnv
from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.types import ConstraintViolations, SafetyState, TerminationReason

#: From this many envs a same-step vector env asks the world (where it can) for each step's
#: observation twice, the copy it needs when episodes end: about N / 200 of them end at
#: every step of a long rollout, so from here on a step without any is rare.
SAME_STEP_COPY_MIN_ENVS = 1024

_ENDS_EPISODE = (TerminationReason.SUCCESS, TerminationReason.COLLISION,
                 TerminationReason.OUT_OF_ARENA)


class World(Protocol):
    """What the env wrappers need from a batched simulator."""

    num_envs: int
    dim: int
    dtype: torch.dtype
    device: torch.device
    scene_id: Tensor
    last_violations: ConstraintViolations

    @property
    def obs_dim(self) -> int: ...
    def seed(self, seed: int) -> None: ...
    def respawn(self, idx: Tensor | None = None) -> None: ...
    def observation(self, idx: Tensor | None = None) -> Tensor: ...
    def advance(self, action: Tensor, idle: Tensor | None = None) -> tuple[Tensor, Tensor]: ...
    def record(self, reason: Tensor) -> None: ...
    def safety_state(self) -> SafetyState: ...
    def safety_metrics(self) -> dict[str, float]: ...


def termination_reason(timeout: Tensor, success: Tensor, out_of_arena: Tensor,
                       collision: Tensor) -> Tensor:
    """(N,) ``TerminationReason`` codes from the step's flags, one precedence for every
    simulator: collision over out-of-arena over success over timeout (what happened to the
    robot outranks when)."""
    reason = torch.full(timeout.shape, int(TerminationReason.RUNNING), dtype=torch.long,
                        device=timeout.device)
    for code, flag in ((TerminationReason.TIMEOUT, timeout), (TerminationReason.SUCCESS, success),
                       (TerminationReason.OUT_OF_ARENA, out_of_arena),
                       (TerminationReason.COLLISION, collision)):  # later entries win
        reason = torch.where(flag, torch.full_like(reason, int(code)), reason)
    return reason


def new_counts() -> dict[str, int]:
    """Running episode counts, by termination reason."""
    return {"episodes": 0, **{m.name.lower(): 0 for m in TerminationReason
                              if m is not TerminationReason.RUNNING}}


def count_finished(counts: dict[str, int], reason: Tensor) -> None:
    """Add the episodes that ``reason`` (N,) says ended to ``counts``."""
    count_codes(counts, torch.bincount(reason, minlength=len(TerminationReason)).tolist())


def count_codes(counts: dict[str, int], per_reason: list[int]) -> None:
    """Add to ``counts`` the episodes of ``per_reason``: how many envs have each
    ``TerminationReason`` code (its index)."""
    counts["episodes"] += sum(per_reason[1:])
    for member in TerminationReason:
        if member is not TerminationReason.RUNNING:
            counts[member.name.lower()] += per_reason[member]


def episode_rates(counts: dict[str, int]) -> dict[str, float]:
    """The counts, and each outcome's rate per finished episode."""
    episodes = max(counts["episodes"], 1)
    metrics: dict[str, float] = {k: float(v) for k, v in counts.items()}
    for name in ("success", "collision", "out_of_arena", "timeout"):
        metrics[f"{name}_rate"] = counts[name] / episodes
    return metrics


def _is_real(dtype: Any) -> bool:
    if isinstance(dtype, torch.dtype):
        return dtype.is_floating_point or not (dtype.is_complex or dtype == torch.bool)
    return np.dtype(dtype).kind in "fiu"


def as_action(action: Any, world: World, finite: bool = True) -> Tensor:
    """The (N, D) command in the world's dtype and device; a wrong shape or a non-real dtype
    raises ``ValueError`` naming the action. A non-finite entry becomes 0 (no acceleration):
    an actuator cannot execute it (``finite=False``: left for the world's step, where it
    does that itself: ``world.zeroes_nonfinite_actions``)."""
    expected = (world.num_envs, world.dim)
    if (isinstance(action, Tensor) and action.dtype == world.dtype
            and action.shape == expected and action.device == world.device):
        # already the command (the filter's action): nothing to convert
        return action if not finite else torch.nan_to_num(action, nan=0.0, posinf=0.0,
                                                          neginf=0.0)
    dtype = getattr(action, "dtype", None)
    if dtype is not None and not _is_real(dtype):
        raise ValueError(f"action must hold real numbers, got dtype {dtype}")
    try:
        tensor = torch.as_tensor(action, dtype=world.dtype, device=world.device)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"action must be a numeric array, got {type(action).__name__}") from err
    if tuple(tensor.shape) != expected and tensor.numel() == world.num_envs * world.dim:
        tensor = tensor.reshape(expected)
    if tuple(tensor.shape) != expected:
        raise ValueError(f"action must have shape {expected}, got {tuple(tensor.shape)}")
    if not finite:
        return tensor
    return torch.nan_to_num(tensor, nan=0.0, posinf=0.0, neginf=0.0)


def world_action(action: Any, world: World) -> Tensor:
    """``as_action`` as ``world.advance`` takes it: non-finite entries zeroed here unless the
    world's step zeroes them itself (``zeroes_nonfinite_actions``)."""
    return as_action(action, world, finite=not getattr(world, "zeroes_nonfinite_actions", False))


def autoreset_mode(value: AutoresetMode | str) -> AutoresetMode:
    """``value`` as an ``AutoresetMode``: a member, or its name or value in any case
    (``"next_step"``, ``"NextStep"``); anything else raises ``ValueError`` naming the field."""
    if isinstance(value, AutoresetMode):
        return value
    if isinstance(value, str):
        key = value.replace("_", "").replace("-", "").lower()
        for mode in AutoresetMode:
            if key in (mode.name.replace("_", "").lower(), mode.value.lower()):
                return mode
    names = ", ".join(mode.name for mode in AutoresetMode)
    raise ValueError(f"autoreset_mode must be one of {names} (gymnasium.vector.AutoresetMode), "
                     f"got {value!r}")


def single_spaces(world: World, accel_limit: float) -> tuple[spaces.Box, spaces.Box]:
    """One env's observation and action spaces: real vectors, the action in the actuator box."""
    return (spaces.Box(-np.inf, np.inf, shape=(world.obs_dim,), dtype=np.float32),
            spaces.Box(-accel_limit, accel_limit, shape=(world.dim,), dtype=np.float32))


class WorldSafety(SafetyAPI):
    """The SafetyAPI of an env backed by a world."""

    world: World

    def safety_state(self) -> SafetyState:
        return self.world.safety_state()

    def safety_metrics(self) -> dict[str, float]:
        return self.world.safety_metrics()

    def hard_constraint_violations(self) -> ConstraintViolations:
        return self.world.last_violations

    def certify_spawns_for(self, dodge_steps: int) -> None:
        """Certify every later spawn with moving obstacles for a backup library of
        ``dodge_steps`` (the filter's in the loop: ``SafetyWrapper`` calls this when it
        wraps the env, so the spawn certificate is the one the filter's gate verifies)."""
        if hasattr(self.world, "spawn_dodge_steps"):
            self.world.spawn_dodge_steps = int(dodge_steps)


class WorldVecEnv(WorldSafety, SafeVectorEnv):
    """N episodes of a world stepped as one batch.

    ``step`` returns torch tensors; ``info["termination_reason"]`` is (N,) ``TerminationReason``
    codes and ``info["scene"]`` the (N,) scene ids of the step's episodes (of the new ones in a
    ``NEXT_STEP`` restart).
    Subclasses build the world and may add to ``info`` in ``step_info``.

    ``autoreset_mode`` (``metadata["autoreset_mode"]``, gymnasium's names,
    https://farama.org/Vector-Autoreset-Mode):

    * ``SAME_STEP`` (default; what the pipeline runs): an episode that ends is respawned in the
      same step; ``obs`` holds the new episode's first observation and
      ``info["final_obs"]`` the last one of the episode that ended (``info["_final_obs"]``
      the mask).
    * ``NEXT_STEP`` (what ``NormalizeObservation`` and most gymnasium wrappers expect): the step
      an episode ends returns its last observation; the next ``step`` respawns it, ignores its
      action, and returns the first observation, reward 0 and neither flag. The envs in that
      step are left out of the world's running counts and margins.
    * ``DISABLED``: an ended env stays ended until ``reset(options={"reset_mask": mask})``;
      stepping it first raises ``ValueError``.

    ``reset(options={"reset_mask": mask})`` ((N,) bool) respawns only the masked envs, in any
    mode.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 (gymnasium declares it per instance)
        "autoreset_mode": AutoresetMode.SAME_STEP,
        "render_modes": [],
    }

    def __init__(self, world: World, scene: Any, accel_limit: float, max_episode_steps: int,
                 autoreset: AutoresetMode | str = AutoresetMode.SAME_STEP):
        self.world = world
        self.num_envs = world.num_envs
        self.device = world.device
        self.autoreset_mode = autoreset_mode(autoreset)
        self.metadata = {**type(self).metadata, "autoreset_mode": self.autoreset_mode}
        #: envs whose episode ended and that are not respawned yet (NEXT_STEP, DISABLED)
        self._ended = torch.zeros(world.num_envs, dtype=torch.bool, device=world.device)
        self.scene = scene
        #: every episode ends (timeout) after at most this many steps
        self.max_episode_steps = max_episode_steps
        self.single_observation_space, self.single_action_space = single_spaces(world,
                                                                                accel_limit)
        self.observation_space = batch_space(self.single_observation_space, world.num_envs)
        self.action_space = batch_space(self.single_action_space, world.num_envs)
        if self.autoreset_mode is AutoresetMode.SAME_STEP and hasattr(world,
                                                                     "observation_copies"):
            world.observation_copies = world.num_envs >= SAME_STEP_COPY_MIN_ENVS
        world.respawn()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Tensor, dict[str, Any]]:
        if seed is not None:
            if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
                raise ValueError(f"seed must be an int or None, got {type(seed).__name__}")
            self.world.seed(int(seed))
        mask = (options or {}).get("reset_mask")
        if mask is None:
            self.world.respawn()
            self._ended.zero_()
        else:
            chosen = self._reset_mask(mask)
            self.world.respawn(chosen.nonzero().squeeze(-1))
            self._ended &= ~chosen
        return self.world.observation(), {"scene": self.world.scene_id.clone()}

    def _reset_mask(self, mask: Any) -> Tensor:
        chosen = torch.as_tensor(np.asarray(mask) if not isinstance(mask, Tensor) else mask,
                                 device=self.device)
        if chosen.dtype != torch.bool or tuple(chosen.shape) != (self.num_envs,):
            raise ValueError(f"options['reset_mask'] must be a bool array of shape "
                             f"({self.num_envs},), got {chosen.dtype} {tuple(chosen.shape)}")
        return chosen

    def step(self, actions: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Any]]:
        world = self.world
        mode = self.autoreset_mode
        idle = self._ended if mode is AutoresetMode.NEXT_STEP and bool(self._ended.any()) \
            else None
        if mode is AutoresetMode.DISABLED and bool(self._ended.any()):
            ended_envs = self._ended.nonzero().squeeze(-1).tolist()
            more = "..." if len(ended_envs) > 8 else ""
            raise ValueError(
                f"autoreset_mode DISABLED: envs {ended_envs[:8]}{more} ended; reset them with "
                "reset(options={'reset_mask': mask}) before stepping")
        scene = world.scene_id.clone()
        reward, reason = world.advance(world_action(actions, world), idle=idle)
        if idle is not None:  # the envs that ended last step: this step restarts them
            reason = reason.masked_fill(idle, int(TerminationReason.RUNNING))
            reward = reward.masked_fill(idle, 0.0)
            violations = world.last_violations
            world.last_violations = ConstraintViolations(
                collision=violations.collision & ~idle,
                out_of_arena=violations.out_of_arena & ~idle)
        flags = getattr(world, "step_flags", None)
        given = None if flags is None else flags(reason)
        if given is not None:  # computed with the step (Toy2DWorld's kernel)
            done, terminated, truncated, ended = given
        else:
            done = reason != TerminationReason.RUNNING  # every other reason ends the episode
            truncated = reason == TerminationReason.TIMEOUT
            terminated = done & ~truncated
        info: dict[str, Any] = {"termination_reason": reason, "scene": scene, **self.step_info()}
        obs = world.observation()
        if given is None:
            ended = done.nonzero().squeeze(-1)
        if ended.numel():
            world.record(reason)
        if mode is AutoresetMode.SAME_STEP:
            if ended.numel():
                # One full observation per step: the ended episodes' rows are observed again
                # after their respawn, into a copy (the original is their final observation).
                info["final_obs"] = obs
                info["_final_obs"] = done
                obs = _respawn_observed(world, obs, ended)
            return obs, reward, terminated, truncated, info
        if idle is not None:
            restart = idle.nonzero().squeeze(-1)
            obs = _respawn_observed(world, obs, restart)
            scene[restart] = world.scene_id[restart]
        self._ended = done
        return obs, reward, terminated, truncated, info

    def step_info(self) -> dict[str, Any]:
        """Extra ``info`` entries about the step just taken (before any autoreset)."""
        return {}


def _respawn_observed(world: World, obs: Tensor, idx: Tensor) -> Tensor:
    """Respawn the envs ``idx``; return a copy of ``obs`` whose rows ``idx`` observe the new
    episodes (``obs`` itself unchanged: it holds their final observations). In one call where
    the world can (``respawn_into``)."""
    copy = _copy_observation(world, obs)
    into = getattr(world, "respawn_into", None)
    if into is not None:
        into(idx, copy)
    else:
        world.respawn(idx)
        _observe_rows(world, copy, idx)
    return copy


def _copy_observation(world: World, obs: Tensor) -> Tensor:
    """``obs.clone()``, by the world where it can (``copy_observation``: a reused buffer)."""
    copy = getattr(world, "copy_observation", None)
    return obs.clone() if copy is None else copy(obs)


def _observe_rows(world: World, obs: Tensor, idx: Tensor) -> None:
    """``obs[idx] = world.observation(idx)``, in place where the world can
    (``observe_rows_into``)."""
    into = getattr(world, "observe_rows_into", None)
    if into is not None:
        into(obs, idx)
    else:
        obs[idx] = world.observation(idx)


class WorldEnv(WorldSafety, SafeEnv):
    """One episode of a world with the gymnasium single-env API (numpy in and out, no
    autoreset). ``safety_state()`` is the batch of one, as for the vector env."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium: per instance)

    def __init__(self, world: World, accel_limit: float, max_episode_steps: int):
        self.world = world
        self.max_episode_steps = max_episode_steps
        self.observation_space, self.action_space = single_spaces(world, accel_limit)
        world.respawn()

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
        reward, reason = self.world.advance(world_action(action, self.world))
        code = TerminationReason(int(reason[0]))
        if code is not TerminationReason.RUNNING:
            self.world.record(reason)
        info = {"termination_reason": code, "scene": scene, **self.step_info()}
        return (self._obs(), float(reward[0]), code in _ENDS_EPISODE,
                code is TerminationReason.TIMEOUT, info)

    def step_info(self) -> dict[str, Any]:
        """Extra ``info`` entries about the step just taken."""
        return {}

    def _obs(self) -> np.ndarray:
        obs: np.ndarray = self.world.observation()[0].cpu().numpy()
        return obs
