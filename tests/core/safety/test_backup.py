"""The guarantee around moving obstacles (``safety.backup``), property-tested.

The invariant: from any state the backup certificate holds in (``certify``: some maneuver of
the library keeps clear of every obstacle and inside the arena until the horizon ends), for
any nominal action, the executed action leads to a state where it holds again, with the
horizon one step shorter, and that next state is collision-free and inside the arena. The
next state is stepped independently of the filter, with the environments' own laws
(``dynamics.double_integrator_step`` and ``dynamics.reflect_obstacles``, in float32), and the
certificate re-evaluated from scratch on it.

States come from two places: raw random states (``random_moving_states``: robots at any
speed, obstacles anywhere in their boxes, 2-D and 3-D, with and without boxes, random
horizons), of which the certified ones are kept; and states visited by rollouts of the
environments under adversarial nominals, which sit at the certificate's boundary. Hypothesis
picks the seeds, sizes, speeds and nominal mixes, and shrinks any counterexample.
"""

from __future__ import annotations

import os
from dataclasses import replace

import pytest
import torch
from budget import examples
from forking import assert_a_forked_child_answers_alike
from hypothesis import given, settings
from hypothesis import strategies as st

from parallelcbf_core.algorithms.nominal import (
    held_direction,
    random_actions,
    toward_nearest_obstacle,
    toward_predicted_obstacle,
)
from parallelcbf_core.dynamics import double_integrator_step, reflect_obstacles
from parallelcbf_core.envs import SceneConfig, Toy2DAvoidanceVecEnv
from parallelcbf_core.envs.mujoco_uav import MuJoCoUAVVecEnv
from parallelcbf_core.evaluation import POLICIES
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper, native
from parallelcbf_core.safety import backup as B
from parallelcbf_core.safety.barriers import planar_view
from parallelcbf_core.safety.sampling import random_moving_states
from parallelcbf_core.types import SafetyState

NOMINALS = ("obstacle", "predicted", "grazing", "random", "held", "zero", "non_finite", "huge")
needs_kernel = pytest.mark.skipif(not native.available(), reason="no C kernel")


def nominal(kind: str, state: SafetyState, gen: torch.Generator) -> torch.Tensor:
    """The adversarial nominals the issue names: full strength at the nearest obstacle, at its
    predicted position, grazing past it (at right angles), uniform random, a held direction,
    standing still, non-finite, and far outside the actuator box."""
    if kind == "obstacle":
        return toward_nearest_obstacle(state)
    if kind == "predicted":
        return toward_predicted_obstacle(state, lead=float(torch.rand((), generator=gen)) * 2)
    if kind == "grazing":
        at = toward_nearest_obstacle(state)
        graze = torch.stack([-at[:, 1], at[:, 0], *([at[:, 2]] if state.dim == 3 else [])], 1)
        return graze
    if kind == "random":
        return random_actions(state, gen)
    if kind == "held":
        return held_direction(state)
    if kind == "zero":
        return torch.zeros_like(state.position)
    if kind == "huge":
        return toward_predicted_obstacle(state) * 1e3
    bad = torch.tensor([float("nan"), float("inf"), -float("inf")])
    return bad[torch.randint(0, 3, state.position.shape, generator=gen)]


def mixed_nominal(kinds: list[str], state: SafetyState, gen: torch.Generator) -> torch.Tensor:
    parts = torch.stack([nominal(k, state, gen) for k in kinds])
    which = torch.arange(state.num_envs) % len(kinds)
    return parts[which, torch.arange(state.num_envs)]


def rows(state: SafetyState, keep: torch.Tensor) -> SafetyState:
    """The envs ``keep`` (indices) of a state."""
    n = state.num_envs
    fields = {}
    for name in state.__dataclass_fields__:
        value = getattr(state, name)
        batched = (isinstance(value, torch.Tensor) and value.dim() >= 1 and value.shape[0] == n
                   and not (name in ("arena_low", "arena_high") and value.dim() == 1))
        fields[name] = value[keep] if batched else value
    return SafetyState(**fields)


def step_truth(state: SafetyState, action: torch.Tensor) -> SafetyState:
    """The next state by the environments' laws, independently of the filter."""
    position, velocity = double_integrator_step(state.position, state.velocity, action, state.dt)
    low, high = state.obstacle_low, state.obstacle_high
    if low is not None and high is not None:
        d = state.dim
        low = low.view(-1, 1, d) if low.dim() < 3 else low
        high = high.view(-1, 1, d) if high.dim() < 3 else high
    obstacles, obstacle_velocity = reflect_obstacles(
        state.obstacle_position, state.obstacle_velocity, state.dt, low, high)
    assert state.horizon is not None
    return replace(state, position=position, velocity=velocity, obstacle_position=obstacles,
                   obstacle_velocity=obstacle_velocity, horizon=state.horizon - 1)


def clearance(state: SafetyState) -> torch.Tensor:
    """(N,) the smallest true clearance: distance to an obstacle surface less its clearance
    radius (planar ones horizontally), or to a wall."""
    view = planar_view(state)
    gap = torch.linalg.vector_norm(view.position.unsqueeze(1) - view.obstacle_position, dim=-1)
    obstacles = torch.where(state.obstacle_mask, gap - state.obstacle_radius, torch.inf)
    walls = torch.cat([state.position - state.arena_low, state.arena_high - state.position], 1)
    return torch.minimum(obstacles.amin(1) if obstacles.shape[1] else walls.amin(1),
                         walls.amin(1))


def check_invariant(state: SafetyState, kinds: list[str], gen: torch.Generator,
                    native_path: bool | None) -> None:
    keep = B.certify(state).nonzero().squeeze(1)
    state = rows(state, keep)
    if state.num_envs == 0:
        return
    u = mixed_nominal(kinds, state, gen)
    result = DualBarrierCBF(native=native_path).filter_action(None, u, state)
    assert bool(torch.isfinite(result.action).all())
    assert bool((result.action.abs() <= state.accel_limit).all())
    after = step_truth(state, result.action)
    gap = clearance(after)
    worst = int(gap.argmin())
    assert float(gap[worst]) > 0, (f"collision or exit at env {worst}: clearance "
                                   f"{float(gap[worst]):.3e}, u_nom={u[worst].tolist()}")
    certified = B.certify(after)
    if not bool(certified.all()):
        bad = int((~certified).nonzero()[0])
        raise AssertionError(
            f"env {bad} left the certified set: p={state.position[bad].tolist()} "
            f"v={state.velocity[bad].tolist()} u_nom={u[bad].tolist()} "
            f"u={result.action[bad].tolist()} horizon={int(state.horizon[bad])}")  # type: ignore[index]
    non_finite = ~torch.isfinite(u).all(-1)
    assert bool(result.intervened[non_finite].all())


def _states_reached(env: Toy2DAvoidanceVecEnv | MuJoCoUAVVecEnv, steps: int, policy: str,
                    seed: int) -> SafetyState:
    """A copy of the safety state ``env`` reaches after ``steps`` filtered steps of
    ``policy``."""
    wrapped = SafetyWrapper(env, DualBarrierCBF())
    gen = torch.Generator().manual_seed(seed + 1)
    obs, _ = wrapped.reset(seed=seed)
    for _ in range(steps):
        obs, *_ = wrapped.step(POLICIES[policy](obs, env.safety_state(), gen))
    state = env.safety_state()
    return SafetyState(**{f: v.clone() if isinstance(v, torch.Tensor) else v
                          for f, v in state.__dict__.items()})


def rollout_states(n: int, steps: int, policy: str, seed: int,
                   config: SceneConfig | None = None) -> SafetyState:
    """The states a dynamic-scene rollout under ``policy`` reaches after ``steps`` steps."""
    env = Toy2DAvoidanceVecEnv(n, scene="dynamic", seed=seed, config=config)
    return _states_reached(env, steps, policy, seed)


def uav_rollout_states(n: int, steps: int, policy: str, seed: int) -> SafetyState:
    """The states the UAV's dynamic scene reaches under ``policy`` after ``steps`` steps."""
    return _states_reached(MuJoCoUAVVecEnv(n, scene="dynamic", seed=seed), steps, policy, seed)


@settings(max_examples=examples(40))
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.one_of(st.integers(1, 16), st.sampled_from([64, 257, 1024])),
    m=st.integers(1, 8),
    dim=st.sampled_from([2, 3]),
    obstacle_speed=st.sampled_from([0.3, 0.8, 2.0]),
    boxed=st.booleans(),
    kinds=st.lists(st.sampled_from(NOMINALS), min_size=1, max_size=4),
    native_path=st.booleans(),
)
def test_certified_states_stay_certified(seed: int, n: int, m: int, dim: int,
                                         obstacle_speed: float, boxed: bool, kinds: list[str],
                                         native_path: bool) -> None:
    """Random states, both paths (the torch path on small batches: it is the slow one)."""
    if not native_path:
        n = min(n, 32)
    gen = torch.Generator().manual_seed(seed)
    state = random_moving_states(n, m, dim=dim, generator=gen, boxed=boxed,
                                 max_obstacle_speed=obstacle_speed)
    check_invariant(state, kinds, gen, None if native_path else False)


@settings(max_examples=examples(10))
@given(
    seed=st.integers(0, 2**31 - 1),
    policy=st.sampled_from(["adversarial", "intercept", "held", "zero", "goal_seeking"]),
    warmup=st.integers(1, 180),
    fast=st.sampled_from([(0.2, 0.6), (0.6, 1.2), (1.0, 2.0)]),
    kinds=st.lists(st.sampled_from(NOMINALS), min_size=1, max_size=3),
)
def test_states_at_the_boundary_stay_certified(seed: int, policy: str, warmup: int,
                                               fast: tuple[float, float],
                                               kinds: list[str]) -> None:
    """States a rollout under an adversarial nominal reaches: pressed against the boundary.
    The scene's obstacles move at up to 2 m/s here (spawns certified)."""
    state = rollout_states(512, warmup, policy, seed, SceneConfig(moving_speed=fast))
    check_invariant(state, kinds, torch.Generator().manual_seed(seed), None)


@settings(max_examples=examples(8))
@given(seed=st.integers(0, 2**31 - 1), steps=st.integers(20, 80), dim=st.sampled_from([2, 3]))
def test_the_invariant_holds_along_whole_trajectories(seed: int, steps: int, dim: int) -> None:
    """Chained steps of the filter under adversarial nominals: every state on the way is
    certified and collision-free, down to the last step of each env's horizon (some horizons
    end exactly with the run)."""
    gen = torch.Generator().manual_seed(seed)
    state = random_moving_states(256, 6, dim=dim, generator=gen)
    state = replace(state, horizon=steps + torch.randint(0, 60, (256,), generator=gen))
    state = rows(state, B.certify(state).nonzero().squeeze(1))
    cbf = DualBarrierCBF()
    for _ in range(steps):
        u = mixed_nominal(["obstacle", "predicted", "held", "random"], state, gen)
        state = step_truth(state, cbf.filter_action(None, u, state).action)
        assert float(clearance(state).min()) > 0
        assert bool(B.certify(state).all())


@pytest.mark.slow
@needs_kernel
@pytest.mark.parametrize("dim", [2, 3])
def test_the_kernel_answers_as_the_torch_gate_bit_for_bit(dim: int) -> None:
    """The C gate (``native/backup.c``) against ``backup.backup_gate``, given the same static
    action: the same actions, the same flags, the same moving barrier; and the same
    certificate. Random states and rollout states, every nominal kind."""
    gen = torch.Generator().manual_seed(5 + dim)
    size = 96 if dim == 2 else 48  # the torch reference tries every maneuver: keep it small
    states = [random_moving_states(size, 6, dim=dim, generator=gen, max_obstacle_speed=1.0)]
    if dim == 2:
        states.append(rows(rollout_states(512, 60, "adversarial", 17), torch.arange(0, 512, 6)))
    else:
        states.append(uav_rollout_states(48, 60, "intercept", 17))
    kinds = ("obstacle", "predicted", "random", "non_finite") if dim == 2 else (
        "obstacle", "held", "non_finite")
    cbf = DualBarrierCBF(native=False)
    changed_any = 0
    for state in states:
        cut = native.split(state)
        moving = B.moving_slots(state)
        assert torch.equal(cut.moving, moving)
        certified = B.certify(state)
        assert torch.equal(certified, B.certify(state, native=False))
        for kind in kinds:
            u = nominal(kind, state, gen)
            u_static = torch.clamp(torch.nan_to_num(u, nan=0.0, posinf=0.0, neginf=0.0), -1, 1)
            # two calls each: the second continues the first with its commitments (memory)
            native_memory, torch_memory, current = None, None, state
            for call in range(2):
                n = current.num_envs
                result = native.NativeResult(
                    action=u_static.clone(), intervened=torch.zeros(n, dtype=torch.bool),
                    fallback=torch.zeros(n, dtype=torch.bool), h_hard=torch.full((n,), torch.inf),
                    h_soft=torch.full((n,), torch.inf), invalid_envs=0)
                moving = B.moving_slots(current)
                changed, _, native_memory = native.backup_gate(
                    current, moving, cbf.horizon, B.MAX_HORIZON, cbf.dodge_steps, B.MARGIN_EPS,
                    B.MARGIN_GROWTH, B.BLENDS, nominal=u, result=result,
                    slack=cbf.backup_slack(current), memory=native_memory)
                horizon = B.resolve_horizon(current, cbf.horizon)
                hint = torch_memory.hint_for(current, horizon) if torch_memory else None
                action, t_changed, t_fallback, t_hard, commit = cbf._gate_torch(
                    current, moving, moving.any(1), horizon, u_static, hint)
                assert native_memory is not None
                assert torch.equal(changed, t_changed), (kind, call)
                assert torch.equal(result.action, action), (kind, call)
                assert torch.equal(result.fallback[changed], t_fallback[changed]), (kind, call)
                assert torch.equal(native_memory.hint.long(), commit), (kind, call)
                kept = moving.any(1) & ~changed  # elsewhere the static barriers are recomputed
                assert torch.equal(result.h_hard[kept], t_hard[kept]), (kind, call)
                assert bool((result.h_hard[changed] <= t_hard[changed]).all()), (kind, call)
                changed_any += int(changed.sum())
                p1, v1 = double_integrator_step(current.position, current.velocity, action,
                                                current.dt)
                torch_memory = B.GateMemory(commit, p1, v1, horizon - 1)
                live = native_memory.hint >= 0  # the kernel writes the rest only where gated
                assert torch.equal(native_memory.position[live], p1[live])
                assert torch.equal(native_memory.velocity[live], v1[live])
                current = step_truth(current, action)
    assert changed_any > 0  # the comparison covered the gate's own decisions too


def test_far_moving_obstacles_leave_the_static_filter_alone() -> None:
    """The gate only acts where a moving obstacle matters: with moving obstacles that cannot
    reach the robot within the horizon, the filter answers exactly as the static filter does
    on the state without them (and when nothing moves it is the static filter)."""
    gen = torch.Generator().manual_seed(3)
    state = random_moving_states(256, 4, generator=gen, moving_fraction=0.0)
    state = rows(state, B.certify(state).nonzero().squeeze(1))
    n = state.num_envs
    far = torch.tensor([[100.0, 100.0]]).expand(n, 1, 2)
    slow = torch.full((n, 1, 2), 1e-3)
    with_far = replace(
        state,
        obstacle_position=torch.cat([state.obstacle_position, far], 1),
        obstacle_velocity=torch.cat([state.obstacle_velocity, slow], 1),
        obstacle_radius=torch.cat([state.obstacle_radius, torch.full((n, 1), 0.3)], 1),
        obstacle_mask=torch.cat([state.obstacle_mask, torch.ones(n, 1, dtype=torch.bool)], 1),
        obstacle_low=None, obstacle_high=None)
    u = toward_nearest_obstacle(state) * 0.7 + random_actions(state, gen) * 0.3
    for native_path in (None, False):
        cbf = DualBarrierCBF(native=native_path)
        alone = cbf.filter_action(None, u, replace(state, obstacle_low=None, obstacle_high=None))
        gated = cbf.filter_action(None, u, with_far)
        assert torch.equal(alone.action, gated.action)
        assert torch.equal(alone.fallback, gated.fallback)
        assert torch.equal(alone.barriers["h_soft"], gated.barriers["h_soft"])


def test_a_robot_standing_still_is_not_run_down() -> None:
    """The issue's own case: a robot that does nothing, an obstacle coming straight at it.
    The filter dodges; the episode ends with clearance to spare, and braking alone (the
    earlier filter) is hit."""
    def scene() -> SafetyState:
        return SafetyState(
            position=torch.tensor([[0.0, 0.0]]), velocity=torch.zeros(1, 2),
            obstacle_position=torch.tensor([[[2.0, 0.0]]]),
            obstacle_velocity=torch.tensor([[[-0.6, 0.0]]]),
            obstacle_radius=torch.tensor([[0.4]]), obstacle_mask=torch.ones(1, 1, dtype=bool),
            arena_low=torch.tensor([-3.0, -3.0]), arena_high=torch.tensor([3.0, 3.0]),
            accel_limit=1.0, dt=0.05, obstacle_low=torch.tensor([-2.7, -2.7]),
            obstacle_high=torch.tensor([2.7, 2.7]), horizon=torch.tensor([200]))

    for mode, collides in (("backup", False), ("relative", True)):
        state = scene()
        cbf, reference = (DualBarrierCBF(native=native, moving_obstacles=mode)
                          for native in (None, False))
        worst = float("inf")
        for t in range(200):
            action = cbf.filter_action(None, torch.zeros(1, 2), state).action
            if t % 25 == 0:  # the torch path answers the same along the way
                expected = reference.filter_action(None, torch.zeros(1, 2), state).action
                assert torch.allclose(action, expected, atol=1e-5), (mode, t)
            state = step_truth(state, action)
            worst = min(worst, float(clearance(state)[0]))
        assert (worst < 0) == collides, (mode, worst)


def test_pillars_count_horizontally() -> None:
    """A planar obstacle (a vertical cylinder) blocks at every height: the same filter answer
    whether the robot flies at its middle or near its top."""
    def state(z: float) -> SafetyState:
        return SafetyState(
            position=torch.tensor([[0.0, 0.0, z]]), velocity=torch.tensor([[0.8, 0.0, 0.0]]),
            obstacle_position=torch.tensor([[[1.0, 0.0, 1.5], [-2.0, -2.0, 1.5]]]),
            obstacle_velocity=torch.tensor([[[0.0, 0.0, 0.0], [0.3, 0.2, 0.1]]]),
            obstacle_radius=torch.tensor([[0.4, 0.3]]),
            obstacle_mask=torch.ones(1, 2, dtype=torch.bool),
            arena_low=torch.tensor([-3.0, -3.0, 0.0]), arena_high=torch.tensor([3.0, 3.0, 3.0]),
            accel_limit=1.0, dt=0.05, obstacle_low=torch.tensor([-2.7, -2.7, 0.3]),
            obstacle_high=torch.tensor([2.7, 2.7, 2.7]),
            obstacle_planar=torch.tensor([[True, False]]), horizon=torch.tensor([150]))

    u = torch.tensor([[1.0, 0.0, 0.0]])
    for native_path in (None, False):
        cbf = DualBarrierCBF(native=native_path)
        low, high = cbf.filter_action(None, u, state(1.5)), cbf.filter_action(None, u, state(2.8))
        assert bool(low.intervened[0]) and bool(high.intervened[0])
        assert torch.allclose(low.action[:, :2], high.action[:, :2])


@pytest.mark.parametrize("native_path", [None, False])
def test_contract_violations_name_the_field(native_path: bool | None) -> None:
    gen = torch.Generator().manual_seed(0)
    state = random_moving_states(32, 3, generator=gen, moving_fraction=1.0)
    u = torch.zeros(32, 2)
    cbf = DualBarrierCBF(native=native_path)
    assert state.obstacle_low is not None and state.obstacle_high is not None
    cases = {
        "obstacle_low": replace(state, obstacle_low=state.obstacle_high + 0.1),
        "obstacle_velocity": replace(state, obstacle_velocity=state.obstacle_velocity * 1e3),
        "horizon": replace(state, horizon=state.horizon * 0 - 1),  # type: ignore[operator]
    }
    for field, bad in cases.items():
        with pytest.raises(ValueError, match=field):
            cbf.filter_action(None, u, bad)
    with pytest.raises(ValueError, match="horizon"):
        cbf.filter_action(None, u, replace(state, horizon=torch.ones(32)))
    with pytest.raises(ValueError, match="obstacle_high"):
        cbf.filter_action(None, u, replace(state, obstacle_high=None))
    planar = random_moving_states(8, 3, dim=3, generator=gen, moving_fraction=1.0)
    with pytest.raises(ValueError, match="obstacle_planar"):
        cbf.filter_action(None, torch.zeros(8, 3), replace(
            planar, obstacle_planar=torch.ones(8, 3, dtype=torch.bool)))


def test_without_a_horizon_the_filter_looks_its_own_horizon_ahead() -> None:
    """A state that carries no horizon gets the filter's ``horizon`` setting, afresh at every
    call (a rolling lookahead, not a guarantee): a robot standing still in an obstacle's path
    dodges in time looking 200 steps ahead, and is hit looking 3 steps ahead (too late to
    get out of the way)."""
    def run(horizon: int, native_path: bool | None) -> float:
        state = SafetyState(
            position=torch.tensor([[0.0, 0.0]]), velocity=torch.zeros(1, 2),
            obstacle_position=torch.tensor([[[2.5, 0.0]]]),
            obstacle_velocity=torch.tensor([[[-0.3, 0.0]]]),
            obstacle_radius=torch.tensor([[0.4]]), obstacle_mask=torch.ones(1, 1, dtype=bool),
            arena_low=torch.tensor([-3.0, -3.0]), arena_high=torch.tensor([3.0, 3.0]),
            accel_limit=1.0, dt=0.05)
        cbf = DualBarrierCBF(native=native_path, horizon=horizon)
        worst = float("inf")
        for _ in range(240):
            action = cbf.filter_action(None, torch.zeros(1, 2), state).action
            state = step_truth(replace(state, horizon=torch.tensor([1])), action)
            state = replace(state, horizon=None)
            worst = min(worst, float(clearance(state)[0]))
        return worst

    assert run(200, None) > 0
    assert run(3, None) < 0


@needs_kernel
@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_child_gates_too() -> None:
    """The whole gated filter runs in C kernels, with no torch op on the batch: a forked
    child (whose torch OpenMP team is gone) answers, and answers the same."""
    state = rollout_states(8192, 30, "adversarial", 4)
    assert_a_forked_child_answers_alike(DualBarrierCBF(native=True), toward_predicted_obstacle(
        state), state)


def _noisy_collisions(safety_filter: DualBarrierCBF, sigma: float, policy: str = "adversarial",
                      n: int = 1024, steps: int = 250) -> int:
    """Collisions in ``dynamic`` episodes whose obstacle positions are perceived with Gaussian
    noise of ``sigma`` metres (velocities exact): the filter sees the noisy state, the truth
    decides collisions."""
    env = Toy2DAvoidanceVecEnv(n, scene="dynamic", seed=5, perception_noise=sigma,
                               perception_noise_velocity=0.0)
    wrapped = SafetyWrapper(env, safety_filter)
    obs, _ = wrapped.reset(seed=5)
    gen = torch.Generator().manual_seed(6)
    collisions = 0
    for _ in range(steps):
        obs, *_, info = wrapped.step(POLICIES[policy](obs, env.safety_state(), gen))
        collisions += int((info["termination_reason"] == 2).sum())
    return collisions


def test_commitments_survive_estimate_errors_below_half_the_slack() -> None:
    """The filter commits to the backup maneuver that certified its action and re-verifies it
    with the committed margin: an estimate of the obstacles that errs by less than half
    ``backup_slack`` per step cannot lose it. Position noise of 0.1 mm, a robot driven at the
    nearest obstacle: 0 collisions with the default 1 mm slack; without slack the same noise
    breaks the certificate at its boundary and robots are hit."""
    assert _noisy_collisions(DualBarrierCBF(), 1e-4) == 0
    assert _noisy_collisions(DualBarrierCBF(backup_slack=0.0), 1e-4) > 0


def test_the_chance_constrained_filter_keeps_its_commitments_under_position_noise() -> None:
    """2 cm position noise: the chance-constrained filter (slack 2 kappa sigma above the
    committed margin) has no collision, where the deterministic filter is hit in most
    episodes."""
    from parallelcbf_core.safety import ChanceConstrainedDualBarrierCBF

    chance = ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=0.02, sigma_velocity=0.0)
    assert _noisy_collisions(chance, 0.02) == 0
    assert _noisy_collisions(DualBarrierCBF(), 0.02, n=256, steps=100) > 100
