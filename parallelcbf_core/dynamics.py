"""The double-integrator model shared by the environments and the safety filter.

The environment steps with exactly this function and the filter predicts with it, so the
filter's verification of the next state is bit-identical to what the environment will do.
Zero-order hold: the acceleration is constant over a step, integrated exactly.
"""

from __future__ import annotations

import torch
from torch import Tensor


def double_integrator_step(
    position: Tensor, velocity: Tensor, accel: Tensor, dt: float
) -> tuple[Tensor, Tensor]:
    """Exact ZOH step: ``p' = p + v dt + a dt^2 / 2``, ``v' = v + a dt``."""
    next_position = position + velocity * dt + accel * (0.5 * dt * dt)
    next_velocity = velocity + accel * dt
    return next_position, next_velocity


def braking_action(velocity: Tensor, accel_limit: float, dt: float) -> Tensor:
    """The backup action: per-axis full braking that stops exactly, never reverses.

    Each axis decelerates at the actuator limit until its speed is below one step of braking,
    then takes exactly the acceleration that brings it to rest. Per axis the displacement is
    monotone, so the whole braking path stays inside the box spanned by the per-axis braking
    distances; the predictive margin of the barriers is built on that bound.
    """
    return torch.clamp(-velocity / dt, -accel_limit, accel_limit)


def step_obstacles(obstacle_position: Tensor, obstacle_velocity: Tensor, dt: float) -> Tensor:
    """Constant-velocity prediction of the obstacles over one step (what the filter assumes)."""
    return obstacle_position + obstacle_velocity * dt
