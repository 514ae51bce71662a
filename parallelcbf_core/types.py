"""Public data types shared by environments, safety filters and algorithms.

Every batched quantity is a torch tensor with the batch first, on the env's device. A single
(unbatched) environment is the batch of one at this edge.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from torch import Tensor


class TerminationReason(IntEnum):
    """Why an episode ended. Kept separate on purpose: the seed conflated collision and exit."""

    RUNNING = 0
    SUCCESS = 1
    COLLISION = 2
    OUT_OF_ARENA = 3
    TIMEOUT = 4


@dataclass(frozen=True)
class SafetyState:
    """Everything a safety filter needs to know about a batch of robots and their obstacles.

    ``obstacle_radius`` is the clearance radius R: obstacle radius plus robot radius, so the robot
    centre must stay at distance >= R from the obstacle centre. Padding slots are masked out.

    Moving obstacles (a real slot with a non-zero velocity) move by the law of
    ``dynamics.reflect_obstacles``: constant velocity, reflecting specularly inside the box
    ``[obstacle_low, obstacle_high]`` of each obstacle centre (None: no box, straight lines).
    That law is the filter's prediction of their future (``safety.backup``). The optional
    fields, all None by default:

    * ``obstacle_low`` / ``obstacle_high``: (D,), (N, D) or (N, M, D), the reflection box;
    * ``obstacle_planar``: (N, M) bool, True for a static vertical cylinder spanning the whole
      height (3-D pillars): only the horizontal distance to its axis counts;
    * ``horizon``: (N,) int, the number of future steps over which this env must be kept safe
      and the obstacles' predicted motion holds (the episode's remaining steps); None: the
      filter's own ``horizon`` setting, applied afresh at every call.
    """

    position: Tensor  # (N, D)
    velocity: Tensor  # (N, D)
    obstacle_position: Tensor  # (N, M, D)
    obstacle_velocity: Tensor  # (N, M, D), zeros for static obstacles
    obstacle_radius: Tensor  # (N, M)
    obstacle_mask: Tensor  # (N, M) bool, False = padding slot
    arena_low: Tensor  # (D,) or (N, D): keep-in box for the robot centre
    arena_high: Tensor  # (D,) or (N, D)
    accel_limit: float  # actuator box |a_i| <= accel_limit
    dt: float
    obstacle_low: Tensor | None = None  # (D,), (N, D) or (N, M, D): reflection box
    obstacle_high: Tensor | None = None
    obstacle_planar: Tensor | None = None  # (N, M) bool: vertical cylinder (3-D pillars)
    horizon: Tensor | None = None  # (N,) int: future steps to keep safe

    @property
    def num_envs(self) -> int:
        return int(self.position.shape[0])

    @property
    def dim(self) -> int:
        return int(self.position.shape[1])


@dataclass(frozen=True)
class SafetyFilterResult:
    """What a safety filter decided for one batch of nominal actions."""

    action: Tensor  # (N, D) the action to execute
    nominal_action: Tensor  # (N, D) as given
    intervened: Tensor  # (N,) bool: action differs from nominal
    fallback: Tensor  # (N,) bool: the backup (braking) action was used
    barriers: dict[str, Tensor]  # at least "h_hard" and "h_soft": (N,) minima at the next state
    #: (interventions, fallbacks): how many of ``intervened`` and ``fallback`` are set, where
    #: the filter counted them as it filtered; None: count the flags
    flag_counts: tuple[int, int] | None = None


@dataclass(frozen=True)
class ConstraintViolations:
    """Hard-constraint violations of the current state, one flag per env."""

    collision: Tensor  # (N,) bool
    out_of_arena: Tensor  # (N,) bool
