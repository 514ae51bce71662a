"""DualBarrierCBF behaviour: the seed's failure beaten, backends agree, bad input, fallback."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from parallelcbf_core.algorithms import toward_nearest_obstacle
from parallelcbf_core.dynamics import braking_action, double_integrator_step
from parallelcbf_core.safety import DualBarrierCBF, barrier_minima
from parallelcbf_core.safety.sampling import random_certified_states
from parallelcbf_core.types import SafetyState


def _head_on(speed: float, distance: float, dtype: torch.dtype = torch.float32) -> SafetyState:
    """One robot at the origin moving at ``speed`` along +x toward an obstacle at ``distance``."""
    t = lambda x: torch.tensor(x, dtype=dtype)  # noqa: E731
    return SafetyState(
        position=t([[-2.0, 0.0]]),
        velocity=t([[speed, 0.0]]),
        obstacle_position=t([[[-2.0 + distance, 0.0]]]),
        obstacle_velocity=t([[[0.0, 0.0]]]),
        obstacle_radius=t([[0.4]]),
        obstacle_mask=torch.tensor([[True]]),
        arena_low=t([-3.0, -3.0]),
        arena_high=t([3.0, 3.0]),
        accel_limit=1.0,
        dt=0.05,
    )


def _seed_style_filter(state: SafetyState, nominal: torch.Tensor) -> torch.Tensor:
    """The public package's filter, reimplemented from REFERENCE.md: project the action so the
    *next position* alone stays outside the obstacle (one step, no braking margin), then clamp.
    """
    dt = state.dt
    rel = state.position - state.obstacle_position[:, 0]
    p_next = state.position + state.velocity * dt + 0.5 * nominal * dt * dt
    gap = (p_next - state.obstacle_position[:, 0]).norm(dim=-1) - state.obstacle_radius[:, 0]
    normal = rel / rel.norm(dim=-1, keepdim=True)
    push = torch.clamp(-gap, min=0.0).unsqueeze(-1) / (0.5 * dt * dt) * normal
    return torch.clamp(nominal + push, -state.accel_limit, state.accel_limit)


def _drive(state: SafetyState, step_fn, steps: int = 200) -> tuple[float, SafetyState]:  # type: ignore[no-untyped-def]
    """Run full-strength-at-the-obstacle nominal actions through ``step_fn``; min h_hard seen."""
    worst = float("inf")
    for _ in range(steps):
        nominal = toward_nearest_obstacle(state)
        action = step_fn(state, nominal)
        p, v = double_integrator_step(state.position, state.velocity, action, state.dt)
        state = replace(state, position=p, velocity=v)
        worst = min(worst, float(barrier_minima(state)["h_hard"].min()))
    return worst, state


def test_seed_failure_reproduced_and_beaten() -> None:
    """Head-on at 2 m/s, full-strength nominal at the obstacle: the seed's one-step projection
    collides (1 step of braking moves the next position by 1.25 mm while the robot covers 10 cm);
    DualBarrierCBF stops clear and stays clear."""
    start = _head_on(speed=2.0, distance=3.0)
    assert float(barrier_minima(start)["h_soft"][0]) >= 0  # certified: 2 m/s brakes in 2.05 m
    seed_worst, _ = _drive(start, _seed_style_filter)
    assert seed_worst < 0, "the seed-style filter should collide in this scenario"
    cbf = DualBarrierCBF()
    ours_worst, end = _drive(start, lambda s, u: cbf.filter_action(None, u, s).action)
    assert ours_worst > 0
    gap = float((end.position - end.obstacle_position[:, 0]).norm()) - 0.4
    assert gap > 0 and float(end.velocity.norm()) < 1e-6  # stopped, clear of the obstacle


def test_nominal_that_is_safe_passes_unchanged() -> None:
    state = _head_on(speed=0.0, distance=3.0)
    nominal = torch.tensor([[-0.3, 0.2]])  # away from the obstacle
    result = DualBarrierCBF().filter_action(None, nominal, state)
    assert torch.equal(result.action, nominal)
    assert not bool(result.intervened[0]) and not bool(result.fallback[0])


def test_out_of_box_nominal_is_clipped_and_flagged() -> None:
    state = _head_on(speed=0.0, distance=3.0)
    result = DualBarrierCBF().filter_action(None, torch.tensor([[-5.0, 0.0]]), state)
    assert torch.allclose(result.action, torch.tensor([[-1.0, 0.0]]))
    assert bool(result.intervened[0]) and not bool(result.fallback[0])


@pytest.mark.parametrize("seed", range(4))
def test_torch_and_osqp_backends_choose_the_same_action(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    state = random_certified_states(200, 4, generator=gen, dtype=torch.float64)
    nominal = toward_nearest_obstacle(state)
    a = DualBarrierCBF(backend="torch").filter_action(None, nominal, state)
    b = DualBarrierCBF(backend="osqp").filter_action(None, nominal, state)
    same_path = a.fallback == b.fallback
    assert float(same_path.double().mean()) >= 0.95
    both_qp = same_path & ~a.fallback
    assert float((a.action - b.action)[both_qp].abs().max()) <= 1e-5
    assert bool(a.intervened[both_qp].any())  # the comparison covers real interventions


def test_non_finite_nominal_gives_braking_without_crashing_the_batch() -> None:
    gen = torch.Generator().manual_seed(1)
    state = random_certified_states(6, 2, generator=gen, max_speed=1.0)
    nominal = torch.zeros(6, 2)
    nominal[1, 0] = float("nan")
    nominal[3, 1] = float("inf")
    nominal[4] = -float("inf")
    result = DualBarrierCBF().filter_action(None, nominal, state)
    bad = torch.tensor([False, True, False, True, True, False])
    assert result.fallback[bad].all() and result.intervened[bad].all()
    brake = braking_action(state.velocity, state.accel_limit, state.dt)
    assert torch.equal(result.action[bad], brake[bad])
    assert bool(torch.isfinite(result.action).all())
    assert torch.equal(result.nominal_action, nominal.clone()) or bool(
        torch.isnan(result.nominal_action[1, 0])
    )


def _state(**overrides: object) -> SafetyState:
    base = random_certified_states(4, 2, generator=torch.Generator().manual_seed(0))
    return replace(base, **overrides)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"position": torch.zeros(4, 5)}, "safety_state.position"),
        ({"velocity": torch.zeros(3, 2)}, "safety_state.velocity"),
        ({"obstacle_position": torch.zeros(4, 2)}, "safety_state.obstacle_position"),
        ({"obstacle_radius": torch.zeros(4, 3)}, "safety_state.obstacle_radius"),
        ({"obstacle_mask": torch.ones(4, 2)}, "safety_state.obstacle_mask"),
        ({"velocity": torch.zeros(4, 2, dtype=torch.float64)}, "safety_state.velocity"),
        ({"position": torch.zeros(4, 2, dtype=torch.int64)}, "safety_state.position"),
        ({"arena_low": torch.zeros(3)}, "safety_state.arena_low"),
        ({"accel_limit": -1.0}, "safety_state.accel_limit"),
        ({"dt": float("nan")}, "safety_state.dt"),
        ({"position": torch.full((4, 2), float("nan"))}, "safety_state.position"),
        ({"velocity": torch.full((4, 2), float("inf"))}, "safety_state.velocity"),
        (
            {"obstacle_position": torch.full((4, 2, 2), float("nan"))},
            "safety_state.obstacle_position",
        ),
        ({"obstacle_radius": -torch.ones(4, 2)}, "safety_state.obstacle_radius"),
        ({"position": [[0.0, 0.0]] * 4}, "safety_state.position"),
    ],
)
def test_bad_state_raises_value_error_naming_the_field(
    overrides: dict[str, object], field: str
) -> None:
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        DualBarrierCBF().filter_action(None, torch.zeros(4, 2), _state(**overrides))


def test_bad_nominal_shape_raises() -> None:
    with pytest.raises(ValueError, match="nominal_action"):
        DualBarrierCBF().filter_action(None, torch.zeros(4, 3), _state())
    with pytest.raises(ValueError, match="nominal_action"):
        DualBarrierCBF().filter_action(None, torch.zeros(4, 2, dtype=torch.int32), _state())


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match="gamma"):
        DualBarrierCBF(gamma=0.0)
    with pytest.raises(ValueError, match="backend"):
        DualBarrierCBF(backend="cvxpy")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="refinements"):
        DualBarrierCBF(refinements=-1)


def test_three_dimensional_states_work_unchanged() -> None:
    gen = torch.Generator().manual_seed(2)
    state = random_certified_states(300, 5, dim=3, generator=gen)
    keep = barrier_minima(state)["h_soft"] >= 0
    result = DualBarrierCBF().filter_action(None, toward_nearest_obstacle(state), state)
    p, v = double_integrator_step(state.position, state.velocity, result.action, state.dt)
    after = barrier_minima(replace(state, position=p, velocity=v))
    assert result.action.shape == (300, 3)
    assert float(after["h_soft"][keep].min()) >= -1e-5
    assert bool(result.intervened.any())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_filter_runs_on_cuda() -> None:
    gen = torch.Generator().manual_seed(0)
    state = random_certified_states(4096, 8, generator=gen)
    cuda = SafetyState(
        **{  # type: ignore[arg-type]
            k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in vars(state).items()
        }
    )
    nominal = toward_nearest_obstacle(cuda)
    on_gpu = DualBarrierCBF().filter_action(None, nominal, cuda)
    on_cpu = DualBarrierCBF().filter_action(None, nominal.cpu(), state)
    assert on_gpu.action.device.type == "cuda"
    assert float((on_gpu.action.cpu() - on_cpu.action).abs().max()) <= 1e-3


@pytest.mark.slow
def test_compiled_filter_matches_eager() -> None:
    """``compile=True`` fuses the same arithmetic: same decisions, actions equal to rounding."""
    gen = torch.Generator().manual_seed(0)
    state = random_certified_states(512, 8, generator=gen)
    nominal = toward_nearest_obstacle(state)
    nominal[::7] = float("nan")
    eager = DualBarrierCBF(native=False).filter_action(None, nominal, state)
    fused = DualBarrierCBF(compile=True, native=False).filter_action(None, nominal, state)
    same = (eager.fallback == fused.fallback) & (
        (eager.action - fused.action).abs().amax(-1) <= 1e-4
    )
    assert float(same.float().mean()) >= 0.98  # fused arithmetic may round differently
    assert bool(fused.fallback[::7].all())
    p, v = double_integrator_step(state.position, state.velocity, fused.action, state.dt)
    keep = barrier_minima(state)["h_soft"] >= 0
    after = barrier_minima(replace(state, position=p, velocity=v))
    assert float(after["h_soft"][keep].min()) >= -1e-5


def _structure_variants() -> list[tuple[str, SafetyState, object]]:
    """Valid states (2-D and 3-D, with and without boxes, horizon, planar slots) and, for each
    field, states with it of a wrong shape, dtype or type, with their nominals."""
    gen = torch.Generator().manual_seed(3)
    plain = random_certified_states(4, 2, generator=gen)
    boxed = replace(plain, obstacle_low=torch.full((2,), -3.0), obstacle_high=torch.full((2,), 3.0),
                    horizon=torch.full((4,), 7))
    solid = random_certified_states(4, 2, dim=3, generator=gen)
    planar = replace(solid, obstacle_planar=torch.zeros(4, 2, dtype=torch.bool))
    variants: list[tuple[str, SafetyState, object]] = []
    for name, state in (("2-D", plain), ("boxed", boxed), ("3-D", solid), ("planar", planar)):
        n, d = state.position.shape
        variants.append((name, state, torch.zeros(n, d)))
        variants += [(f"{name} nominal {i}", state, bad) for i, bad in enumerate(
            (torch.zeros(n, d + 1), torch.zeros(n + 1, d), torch.zeros(n, d, dtype=torch.int32),
             [[0.0] * d] * n))]
        for field in ("position", "velocity", "obstacle_position", "obstacle_velocity",
                      "obstacle_radius", "obstacle_mask", "arena_low", "arena_high",
                      "obstacle_low", "obstacle_high", "obstacle_planar", "horizon"):
            value = getattr(state, field)
            if value is None:
                continue
            bad_values = [value[:-1], value.unsqueeze(0), value.to(torch.float64),
                          value.to(torch.int64), value.to(torch.bool), value.tolist()]
            if value.dim() > 1:
                bad_values.append(value[..., :-1])
            variants += [(f"{name} {field} {i}", replace(state, **{field: bad}),
                          torch.zeros(n, d)) for i, bad in enumerate(bad_values)]
        for field in ("accel_limit", "dt"):
            variants += [(f"{name} {field} {bad!r}", replace(state, **{field: bad}),
                          torch.zeros(n, d)) for bad in (0.0, -1.0, float("nan"), float("inf"),
                                                         "1")]
    return variants


def test_the_one_pass_structure_check_agrees_with_the_checks_that_explain() -> None:
    """``validate_structure``'s fast pass (``_structure_ok``) accepts exactly what its checks
    with messages (``_explain_structure``) accept, over every variant of
    ``_structure_variants`` (one test: 300 items would cost the suite more than the checks): it
    may send a valid state (a planar one) to them, never let an invalid one through."""
    from parallelcbf_core.safety.validation import _explain_structure, _structure_ok

    variants = _structure_variants()
    assert len(variants) > 250
    for name, state, nominal in variants:
        try:
            _explain_structure(nominal, state)  # type: ignore[arg-type]
            valid = True
        except ValueError:
            valid = False
        if _structure_ok(nominal, state):
            assert valid, f"{name}: the fast pass accepts a state the checks refuse"
        elif state.obstacle_planar is None:
            assert not valid, f"{name}: the fast pass refuses a state the checks accept"
