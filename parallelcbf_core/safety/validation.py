"""Input checks at the filter's edge: wrong shapes, dtypes or non-finite state raise ValueError.

A non-finite *nominal action* is not an error: the filter answers it with the backup action.
"""

from __future__ import annotations

import torch
from torch import Tensor

from parallelcbf_core.types import SafetyState


def validate_inputs(nominal_action: Tensor, state: SafetyState) -> None:
    """Raise ``ValueError`` naming the first field whose shape, dtype or values are wrong."""
    position = _tensor("safety_state.position", state.position)
    if position.dim() != 2 or position.shape[1] not in (2, 3):
        raise ValueError(
            f"safety_state.position must have shape (N, D) with D in (2, 3), "
            f"got {tuple(position.shape)}"
        )
    n, d = position.shape
    obstacles = _tensor("safety_state.obstacle_position", state.obstacle_position)
    if obstacles.dim() != 3:
        raise ValueError(
            f"safety_state.obstacle_position must have shape (N, M, D) = ({n}, M, {d}), "
            f"got {tuple(obstacles.shape)}"
        )
    m = obstacles.shape[1]
    expected = {
        "safety_state.velocity": (state.velocity, (n, d)),
        "safety_state.obstacle_position": (state.obstacle_position, (n, m, d)),
        "safety_state.obstacle_velocity": (state.obstacle_velocity, (n, m, d)),
        "safety_state.obstacle_radius": (state.obstacle_radius, (n, m)),
    }
    for name, (value, shape) in expected.items():
        _tensor(name, value)
        if tuple(value.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")
        if value.dtype != position.dtype:
            raise ValueError(f"{name} must have dtype {position.dtype}, got {value.dtype}")
    mask = _tensor("safety_state.obstacle_mask", state.obstacle_mask)
    if mask.dtype != torch.bool or tuple(mask.shape) != (n, m):
        raise ValueError(
            f"safety_state.obstacle_mask must be a bool tensor of shape {(n, m)}, "
            f"got {mask.dtype} {tuple(mask.shape)}"
        )
    for name in ("arena_low", "arena_high"):
        value = _tensor(f"safety_state.{name}", getattr(state, name))
        if tuple(value.shape) not in ((d,), (n, d)):
            raise ValueError(
                f"safety_state.{name} must have shape ({d},) or ({n}, {d}), "
                f"got {tuple(value.shape)}"
            )
    for name in ("accel_limit", "dt"):
        scalar = getattr(state, name)
        if not isinstance(scalar, (int, float)) or not scalar > 0 or scalar == float("inf"):
            raise ValueError(f"safety_state.{name} must be a finite number > 0, got {scalar!r}")
    nominal = _tensor("nominal_action", nominal_action)
    if tuple(nominal.shape) != (n, d):
        raise ValueError(f"nominal_action must have shape {(n, d)}, got {tuple(nominal.shape)}")
    fields = (
        "position",
        "velocity",
        "obstacle_position",
        "obstacle_velocity",
        "obstacle_radius",
        "arena_low",
        "arena_high",
    )
    # One reduction per field and a single host sync: a NaN or inf anywhere makes its sum
    # non-finite. Only then look field by field, to name the culprit.
    sums = torch.stack([getattr(state, name).sum().double() for name in fields])
    if not bool(torch.isfinite(sums).all()):
        for name in fields:
            if not bool(torch.isfinite(getattr(state, name)).all()):
                raise ValueError(f"safety_state.{name} must be finite (found NaN or inf)")
    if bool((state.obstacle_radius < 0).any()):
        raise ValueError("safety_state.obstacle_radius must be >= 0")


def _tensor(name: str, value: object) -> Tensor:
    if not isinstance(value, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if name != "safety_state.obstacle_mask" and not value.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {value.dtype}")
    return value
