"""The safety invariant, property-tested: from any certified state, for any nominal action, the
executed action keeps every ``h_soft >= 0`` and ``h_hard > 0`` at the next step.

States come from ``random_certified_states`` (half of them within 1 mm of the boundary, speeds
up to the fastest the arena can brake from, up to 8 obstacles); Hypothesis picks the seed, the
batch size (1..4096), the obstacle count, the speed range, the dtype and the nominal action
mix, and shrinks any counterexample. The next state is stepped with the environment's own
dynamics and its barriers recomputed independently of the filter's report.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from budget import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from parallelcbf_core.algorithms import random_actions, toward_nearest_obstacle, toward_nearest_wall
from parallelcbf_core.dynamics import double_integrator_step
from parallelcbf_core.safety import DualBarrierCBF, barrier_minima
from parallelcbf_core.safety.sampling import random_certified_states
from parallelcbf_core.types import SafetyState

#: float32 rounding of positions in a 6 m arena is ~2.4e-7 m; 10 um is far above it and far
#: below the 1 mm numerical buffer inside h_soft, which keeps h_hard strictly positive.
TOL = {torch.float32: 1e-5, torch.float64: 1e-9}
NOMINALS = ("random", "obstacle", "wall", "non_finite", "huge")
#: CI runs four times as many examples as a local run.


def _nominal(kind: str, state: SafetyState, gen: torch.Generator) -> torch.Tensor:
    if kind == "random":
        return random_actions(state, gen)
    if kind == "obstacle":
        return toward_nearest_obstacle(state)
    if kind == "wall":
        return toward_nearest_wall(state)
    if kind == "huge":  # far outside the actuator box, toward the obstacle
        return toward_nearest_obstacle(state) * 1e3
    bad = torch.tensor([float("nan"), float("inf"), -float("inf")], dtype=state.position.dtype)
    pick = torch.randint(0, 3, state.position.shape, generator=gen)
    return bad[pick]


def _mixed_nominal(kinds: list[str], state: SafetyState, gen: torch.Generator) -> torch.Tensor:
    """Each env gets one of ``kinds`` (env i uses kinds[i % len(kinds)])."""
    parts = torch.stack([_nominal(k, state, gen) for k in kinds])
    which = torch.arange(state.num_envs) % len(kinds)
    return parts[which, torch.arange(state.num_envs)]


def _only_certified(state: SafetyState) -> SafetyState:
    keep = (barrier_minima(state)["h_soft"] >= 0).nonzero().squeeze(-1)
    return replace(
        state,
        position=state.position[keep],
        velocity=state.velocity[keep],
        obstacle_position=state.obstacle_position[keep],
        obstacle_velocity=state.obstacle_velocity[keep],
        obstacle_radius=state.obstacle_radius[keep],
        obstacle_mask=state.obstacle_mask[keep],
    )


def _check_invariant(
    state: SafetyState,
    kinds: list[str],
    gen: torch.Generator,
    backend: str = "torch",
    native: bool | None = None,
) -> None:
    state = _only_certified(state)
    if state.num_envs == 0:
        return
    nominal = _mixed_nominal(kinds, state, gen)
    cbf = DualBarrierCBF(backend=backend, native=native)  # type: ignore[arg-type]
    result = cbf.filter_action(None, nominal, state)
    assert bool(torch.isfinite(result.action).all())
    assert bool((result.action.abs() <= state.accel_limit).all())
    position, velocity = double_integrator_step(
        state.position, state.velocity, result.action, state.dt
    )
    after = barrier_minima(replace(state, position=position, velocity=velocity))
    tol = TOL[state.position.dtype]
    worst = int(after["h_soft"].argmin())
    assert float(after["h_soft"][worst]) >= -tol, (
        f"h_soft {float(after['h_soft'][worst]):.3e} at env {worst}: "
        f"p={state.position[worst].tolist()} v={state.velocity[worst].tolist()} "
        f"u_nom={nominal[worst].tolist()} u={result.action[worst].tolist()}"
    )
    assert bool((after["h_hard"] > 0).all())
    # The filter's own report is the same next state.
    assert torch.allclose(result.barriers["h_soft"], after["h_soft"], atol=tol, rtol=0)
    non_finite = ~torch.isfinite(nominal).all(-1)
    assert bool(result.fallback[non_finite].all())


@settings(max_examples=examples(40))
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.one_of(st.integers(1, 16), st.sampled_from([64, 257, 1024, 4096])),
    m=st.integers(1, 8),
    max_speed=st.sampled_from([0.0, 0.5, 2.0, None]),
    boundary=st.sampled_from([0.0, 0.5, 1.0]),
    kinds=st.lists(st.sampled_from(NOMINALS), min_size=1, max_size=4),
    double=st.booleans(),
    native=st.booleans(),
)
def test_certified_states_stay_certified(
    seed: int,
    n: int,
    m: int,
    max_speed: float | None,
    boundary: float,
    kinds: list[str],
    double: bool,
    native: bool,
) -> None:
    """Both CPU paths: the C kernel (float32 only; float64 always takes the torch path) and
    the batched torch ops."""
    gen = torch.Generator().manual_seed(seed)
    dtype = torch.float64 if double else torch.float32
    state = random_certified_states(
        n, m, generator=gen, dtype=dtype, max_speed=max_speed, boundary_fraction=boundary
    )
    _check_invariant(state, kinds, gen, native=None if native else False)


@settings(max_examples=examples(15))
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 24), m=st.integers(1, 4))
def test_osqp_backend_keeps_the_invariant_too(seed: int, n: int, m: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    state = random_certified_states(n, m, generator=gen, dtype=torch.float64)
    _check_invariant(state, ["random", "obstacle", "wall"], gen, backend="osqp")


@settings(max_examples=examples(8))
@given(seed=st.integers(0, 2**31 - 1), steps=st.integers(5, 60), native=st.booleans())
def test_invariant_holds_along_whole_trajectories(seed: int, steps: int, native: bool) -> None:
    """Chained steps: the state the filter produces is again certified, step after step."""
    gen = torch.Generator().manual_seed(seed)
    state = _only_certified(random_certified_states(256, 6, generator=gen))
    cbf = DualBarrierCBF(native=None if native else False)
    for _ in range(steps):
        nominal = _mixed_nominal(["obstacle", "random", "wall"], state, gen)
        result = cbf.filter_action(None, nominal, state)
        position, velocity = double_integrator_step(
            state.position, state.velocity, result.action, state.dt
        )
        state = replace(state, position=position, velocity=velocity)
        after = barrier_minima(state)
        assert float(after["h_soft"].min()) >= -TOL[torch.float32]
        assert bool((after["h_hard"] > 0).all())
