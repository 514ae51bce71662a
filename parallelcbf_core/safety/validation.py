"""Input checks at the filter's edge: wrong shapes, dtypes or non-finite state raise ValueError.

A non-finite *nominal action* is not an error: the filter answers it with the backup action.
"""

from __future__ import annotations

import torch
from torch import Tensor

from parallelcbf_core.types import SafetyState


def validate_structure(nominal_action: Tensor, state: SafetyState) -> None:
    """Raise ``ValueError`` naming the first field whose type, shape or dtype is wrong (no
    tensor data is read: no host sync)."""
    if not _structure_ok(nominal_action, state):
        _explain_structure(nominal_action, state)


def _structure_ok(nominal: object, state: SafetyState) -> bool:
    """Whether every check of ``_explain_structure`` passes, in one pass with no messages (the
    filter runs it at every call: about half the cost)."""
    p, o = state.position, state.obstacle_position
    if not (isinstance(p, Tensor) and isinstance(o, Tensor) and p.dim() == 2 and o.dim() == 3
            and p.is_floating_point()):
        return False
    shape, dtype = p.shape, p.dtype
    n, d = shape
    obstacles = o.shape
    m = obstacles[1]
    if d not in (2, 3) or obstacles[0] != n or obstacles[2] != d or o.dtype != dtype:
        return False
    v, w, r, mask = (state.velocity, state.obstacle_velocity, state.obstacle_radius,
                     state.obstacle_mask)
    if not (isinstance(v, Tensor) and isinstance(w, Tensor) and isinstance(r, Tensor)
            and isinstance(mask, Tensor) and isinstance(nominal, Tensor)):
        return False
    if (v.shape != shape or v.dtype != dtype or w.shape != obstacles or w.dtype != dtype
            or r.shape != (n, m) or r.dtype != dtype or mask.dtype != torch.bool
            or mask.shape != (n, m) or nominal.shape != shape
            or not nominal.is_floating_point()):
        return False
    for bound in (state.arena_low, state.arena_high):
        if not (isinstance(bound, Tensor) and bound.is_floating_point()
                and bound.shape in ((d,), (n, d))):
            return False
    for scalar in (state.accel_limit, state.dt):
        if not (isinstance(scalar, (int, float)) and 0 < scalar < float("inf")):
            return False
    low, high = state.obstacle_low, state.obstacle_high
    if low is not None or high is not None:
        for box in (low, high):
            if not (isinstance(box, Tensor) and box.is_floating_point()
                    and box.shape in ((d,), (n, d), (n, m, d))):
                return False
    horizon = state.horizon
    return state.obstacle_planar is None and (horizon is None or isinstance(horizon, Tensor))


def _explain_structure(nominal_action: Tensor, state: SafetyState) -> None:
    """``validate_structure``'s checks in order, each with its message."""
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
    validate_motion_structure(state)


def validate_motion_structure(state: SafetyState) -> None:
    """The optional fields of the moving-obstacle contract: shapes and dtypes (no data read)."""
    n, d = state.position.shape
    m = state.obstacle_position.shape[1]
    boxes = (state.obstacle_low, state.obstacle_high)
    if (boxes[0] is None) != (boxes[1] is None):
        raise ValueError("safety_state.obstacle_low and obstacle_high must be given together")
    for name, box in zip(("obstacle_low", "obstacle_high"), boxes, strict=True):
        if box is None:
            continue
        value = _tensor(f"safety_state.{name}", box)
        if tuple(value.shape) not in ((d,), (n, d), (n, m, d)):
            raise ValueError(f"safety_state.{name} must have shape ({d},), ({n}, {d}) or "
                             f"({n}, {m}, {d}), got {tuple(value.shape)}")
    planar = state.obstacle_planar
    if planar is not None:
        if not isinstance(planar, Tensor) or planar.dtype != torch.bool or tuple(
                planar.shape) != (n, m):
            raise ValueError(f"safety_state.obstacle_planar must be a bool tensor of shape "
                             f"{(n, m)}, got {getattr(planar, 'dtype', type(planar).__name__)}")
        if d != 3:
            raise ValueError("safety_state.obstacle_planar is for D = 3 (vertical cylinders)")
    horizon = state.horizon
    if horizon is not None and not isinstance(horizon, Tensor):
        raise ValueError(f"safety_state.horizon must be a torch.Tensor, got "
                         f"{type(horizon).__name__}")


#: The motion-contract errors ``validate_motion_values`` raises, by the bit the C gate kernel
#: reports them with.
MOTION_ERRORS = {
    1: "safety_state.obstacle_low / obstacle_high must be finite and obstacle_low < "
       "obstacle_high for every moving obstacle",
    2: "safety_state.obstacle_velocity: a moving obstacle crosses its box "
       "(obstacle_low..obstacle_high) in one step",
    4: "safety_state.obstacle_planar obstacles must be static (zero obstacle_velocity)",
}


def validate_motion_values(state: SafetyState, moving: Tensor) -> None:
    """Raise ``ValueError`` naming the field where the moving obstacles (``moving`` (N, M))
    leave the contract: a non-finite or empty box, a moving obstacle that crosses its box in
    one step (the law reflects once per axis and step), or a planar obstacle that moves."""
    raise_motion_errors(motion_errors(state, moving))


def raise_motion_errors(bits: int) -> None:
    """Raise the first of ``MOTION_ERRORS`` whose bit is set in ``bits``."""
    for bit, message in MOTION_ERRORS.items():
        if bits & bit:
            raise ValueError(message)


def motion_errors(state: SafetyState, moving: Tensor) -> int:
    """The ``MOTION_ERRORS`` bits of ``state`` (0: none)."""
    bits = 0
    if state.obstacle_planar is not None and bool((state.obstacle_planar & moving).any()):
        bits |= 4
    if state.obstacle_low is None or state.obstacle_high is None:
        return bits
    d = state.obstacle_position.shape[2]
    low, high = state.obstacle_low, state.obstacle_high
    if low.dim() < 3:
        low, high = low.view(-1, 1, d), high.view(-1, 1, d)
    width = high - low
    real = moving.unsqueeze(-1)
    if bool((real & ~(torch.isfinite(width) & (width > 0))).any()):
        bits |= 1
    if bool((real & (state.obstacle_velocity.abs() * state.dt >= width)).any()):
        bits |= 2
    return bits


#: the float fields of a SafetyState whose values must be finite
VALUE_FIELDS = ("position", "velocity", "obstacle_position", "obstacle_velocity",
                "obstacle_radius", "arena_low", "arena_high")


def state_values_ok(state_fields: tuple[Tensor, ...], obstacle_radius: Tensor) -> Tensor:
    """A 0-d bool tensor: every value finite and every radius >= 0. Cheap (one reduction per
    field, no host sync) so the filter can fuse it into its first pass and look closer, with
    ``validate_values``, only when it is False."""
    finite = torch.stack([torch.isfinite(f).all() for f in state_fields]).all()
    return finite & (obstacle_radius >= 0).all()


def validate_values(state: SafetyState) -> None:
    """Raise ``ValueError`` naming the first field with a NaN, an inf or a negative radius."""
    for name in VALUE_FIELDS:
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
