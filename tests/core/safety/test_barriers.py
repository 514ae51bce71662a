"""The barrier functions: the walls' exact soft-row bound against the barrier it bounds."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from parallelcbf_core.dynamics import double_integrator_step
from parallelcbf_core.safety.barriers import MARGIN_EPS, barrier_rows, wall_soft_limit

ACCEL, DT, HIGH = 1.0, 0.05, 3.0


def _upper_wall_soft_next(position: float, velocity: float, u: torch.Tensor) -> torch.Tensor:
    """The upper wall's h_soft after one step under each action in ``u`` (1-D, float64)."""
    n = u.shape[0]
    p = torch.full((n, 1), position, dtype=torch.float64)
    v = torch.full((n, 1), velocity, dtype=torch.float64)
    p1, v1 = double_integrator_step(p, v, u.unsqueeze(1), DT)
    none = torch.zeros(n, 0, 1, dtype=torch.float64)
    bound = torch.full((n, 1), HIGH, dtype=torch.float64)
    _, soft = barrier_rows(p1, v1, none, none, torch.zeros(n, 0, dtype=torch.float64),
                           torch.zeros(n, 0, dtype=torch.bool), -bound, bound, ACCEL, DT)
    return soft[:, 0]  # rows: [upper wall, lower wall]


@settings(max_examples=300, deadline=None)
@given(
    position=st.floats(-2.99, 2.99),
    velocity=st.floats(-3.0, 3.0),
    target=st.floats(-0.5, 0.5),
)
def test_wall_soft_limit_is_where_the_next_soft_barrier_meets_the_target(
    position: float, velocity: float, target: float
) -> None:
    """At the limit the upper wall's next h_soft equals the target; beyond it, it is below;
    short of it, above (the barrier decreases in the action toward the wall)."""
    room = torch.tensor([HIGH - position - MARGIN_EPS - target], dtype=torch.float64)
    limit = float(wall_soft_limit(room, torch.tensor([velocity], dtype=torch.float64),
                                  ACCEL, DT)[0])
    u = torch.tensor([limit - 1e-3, limit, limit + 1e-3], dtype=torch.float64)
    below, at, above = _upper_wall_soft_next(position, velocity, u).tolist()
    assert abs(at - target) <= 1e-9 * (1.0 + abs(target))
    assert below > target > above
