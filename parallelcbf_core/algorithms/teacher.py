"""``ScriptedTeacher``: a goal-seeking controller that goes around obstacles.

A CBF filter in front of plain goal attraction deadlocks: when robot, obstacle and goal line up,
the filter cancels exactly the component that would move the robot, and it stalls in front of the
obstacle until the episode times out. The teacher avoids that before the filter has to act: an
obstacle that blocks the straight path within a look-ahead distance bends the desired direction
onto the obstacle's tangent, on the side away from it. The side is chosen from the obstacle's
lateral offset plus the robot's own lateral velocity (hysteresis), so once it starts passing on
one side it keeps to it instead of dithering on the centre line.

It reads only the observation (never the simulator), so it can relabel any visited state (DAgger),
and it is deterministic. Its output is a nominal action; safety remains the filter's job, and the
collection flow always runs it through ``SafetyWrapper``.

Observation layout (as the envs document it)::

    [position (D), velocity (D), goal - position (D),
     per slot: obstacle - position (D), obstacle velocity (D), clearance radius R, mask,
               then any env-specific extras (``slot_size`` counts them; they are ignored)]
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor

from parallelcbf_core.algorithms.base import Algorithm


@dataclass(frozen=True)
class TeacherConfig:
    """Gains of the scripted teacher (the defaults are what the campaigns pre-register)."""

    #: spatial dimension D of the environment (2 for Toy2D, 3 for the UAV)
    dim: int = 2
    #: actuator box |a_i| <= accel_limit
    accel_limit: float = 1.0
    #: desired cruising speed (m/s); slowed near the goal to stop on it
    cruise_speed: float = 1.0
    #: deceleration used to plan the approach to the goal (m/s^2), below the actuator limit
    approach_decel: float = 0.5
    #: velocity-tracking gain: action = gain * (v_desired - v)
    velocity_gain: float = 3.0
    #: obstacles whose surface is closer than this along the path bend it (m)
    lookahead: float = 0.9
    #: an obstacle blocks the path if its centre is within R + margin of the path line (m)
    margin: float = 0.25
    #: moving obstacles are judged at their position this far ahead (s)
    prediction_horizon: float = 0.6
    #: weight of the tangential detour relative to the goal direction
    tangent_gain: float = 2.0
    #: weight of the radial push away from a blocking obstacle
    repulsion_gain: float = 0.5
    #: weight of the robot's lateral velocity when choosing the side to pass on (s)
    hysteresis: float = 0.5
    #: observation entries per obstacle slot (default 2 D + 2: no extras)
    slot_size: int | None = None


class ScriptedTeacher(Algorithm):
    """Goal seeking with tangential obstacle detours, batched over envs and obstacle slots."""

    algorithm_name = "scripted_teacher"

    def __init__(self, **config: Any) -> None:
        self.settings = TeacherConfig(**config)
        if self.settings.dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {self.settings.dim}")
        base = 2 * self.settings.dim + 2
        if self.settings.slot_size is not None and self.settings.slot_size < base:
            raise ValueError(f"slot_size must be >= 2 D + 2 = {base}, got "
                             f"{self.settings.slot_size}")

    @classmethod
    def for_environment(cls, name: str, **config: Any) -> ScriptedTeacher:
        """The teacher for a simulator by name (``toy2d``, ``mujoco_uav``): its D, actuator
        box and observation layout."""
        from parallelcbf_core.envs.factory import environment

        info = environment(name)
        return cls(dim=info.dim, accel_limit=info.accel_limit, slot_size=info.slot_size,
                   **config)

    def config(self) -> dict[str, Any]:
        return asdict(self.settings)

    def predict(
        self,
        observation: Tensor,
        state: Any = None,
        episode_start: Tensor | None = None,
        deterministic: bool = False,
    ) -> tuple[Tensor, Any]:
        return self.act(observation), state

    def act(self, observation: Tensor) -> Tensor:
        """(N, obs_dim) observations -> (N, D) nominal actions inside the actuator box."""
        c = self.settings
        d = c.dim
        slot = c.slot_size or 2 * d + 2
        if observation.ndim != 2 or (observation.shape[1] - 3 * d) % slot:
            raise ValueError(
                f"observation must be (N, {3 * d} + {slot} * M) for D = {d}, "
                f"got {tuple(observation.shape)}"
            )
        obs = observation.float() if not observation.is_floating_point() else observation
        velocity = obs[:, d : 2 * d]
        goal = obs[:, 2 * d : 3 * d]
        slots = obs[:, 3 * d :].reshape(obs.shape[0], -1, slot)
        rel, obstacle_velocity = slots[..., :d], slots[..., d : 2 * d]
        radius, mask = slots[..., 2 * d], slots[..., 2 * d + 1] > 0.5

        goal_distance = torch.linalg.vector_norm(goal, dim=-1, keepdim=True).clamp_min(1e-9)
        heading = goal / goal_distance
        speed = torch.minimum(
            torch.full_like(goal_distance, c.cruise_speed),
            torch.sqrt(2.0 * c.approach_decel * goal_distance),
        )

        predicted = rel + obstacle_velocity * c.prediction_horizon
        distance = torch.linalg.vector_norm(predicted, dim=-1).clamp_min(1e-9)
        gap = distance - radius
        along = (predicted * heading.unsqueeze(1)).sum(-1)
        offset = predicted - along.unsqueeze(-1) * heading.unsqueeze(1)  # lateral offset
        lateral = torch.linalg.vector_norm(offset, dim=-1)
        blocking = (
            mask
            & (along > -0.05)
            & (along < goal_distance + radius)
            & (lateral < radius + c.margin)
            & (gap < c.lookahead)
        )
        weight = ((c.lookahead - gap) / c.lookahead).clamp(0.0, 1.0) * blocking

        normal = predicted / distance.unsqueeze(-1)
        lateral_velocity = velocity - (velocity * heading).sum(-1, keepdim=True) * heading
        away = (
            -offset
            + c.hysteresis * lateral_velocity.unsqueeze(1)
            + 1e-3 * _fixed_perpendicular(heading).unsqueeze(1)  # tie-break on the centre line
        )
        tangent = away - (away * normal).sum(-1, keepdim=True) * normal
        tangent = tangent / torch.linalg.vector_norm(tangent, dim=-1, keepdim=True).clamp_min(1e-9)

        w = weight.unsqueeze(-1)
        direction = (
            heading
            + c.tangent_gain * (w * tangent).sum(1)
            - c.repulsion_gain * (w * normal).sum(1)
        )
        norm = torch.linalg.vector_norm(direction, dim=-1, keepdim=True).clamp_min(1e-9)
        action: Tensor = c.velocity_gain * (direction / norm * speed - velocity)
        return action.clamp(-c.accel_limit, c.accel_limit).to(observation.dtype)


def _fixed_perpendicular(heading: Tensor) -> Tensor:
    """A unit vector perpendicular to each heading: its left normal in 2-D, and in 3-D the
    horizontal one (``e_z x heading``; pillars are vertical, so detours go sideways)."""
    if heading.shape[-1] == 2:
        return torch.stack([-heading[:, 1], heading[:, 0]], dim=-1)
    up = torch.zeros_like(heading)
    up[:, 2] = 1.0
    side: Tensor = torch.linalg.cross(up, heading)
    fallback = torch.zeros_like(heading)
    fallback[:, 0] = 1.0
    norm = torch.linalg.vector_norm(side, dim=-1, keepdim=True)
    return torch.where(norm > 1e-6, side / norm.clamp_min(1e-9), fallback)
