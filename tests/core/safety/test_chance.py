"""ChanceConstrainedDualBarrierCBF: the tightening, its settings, its reduction to
DualBarrierCBF at sigma = 0, the static backup, and the Monte Carlo of its per-step guarantee
against the true state under noisy perception (``safety.monte_carlo``)."""

from __future__ import annotations

import math
from dataclasses import replace
from statistics import NormalDist

import pytest
import torch

from parallelcbf_core.dynamics import braking_action, double_integrator_step
from parallelcbf_core.envs import Toy2DAvoidanceVecEnv
from parallelcbf_core.evaluation import POLICIES
from parallelcbf_core.safety import (
    ChanceConstrainedDualBarrierCBF,
    DualBarrierCBF,
    SafetyFilter,
)
from parallelcbf_core.safety.chance import chi_cdf, chi_quantile, tightening_quantile
from parallelcbf_core.safety.config import ChanceConstrainedSettings
from parallelcbf_core.safety.monte_carlo import (
    chance_rollout,
    clopper_pearson_upper,
    judge_step,
    slot_barriers,
    true_next_state,
)
from parallelcbf_core.types import SafetyState

SIGMA = 0.02
NEAR = 8 * SIGMA
DELTAS = (0.1, 0.01, 0.001)


# --- the quantiles --------------------------------------------------------------------------


def test_kappa_values() -> None:
    for delta in DELTAS:  # 2-D: closed form
        assert chi_quantile(1 - delta, 2) == pytest.approx(math.sqrt(-2 * math.log(delta)),
                                                           rel=1e-12)
    # 3-D: the chi distribution with 3 degrees of freedom (reference values)
    for delta, value in ((0.1, 2.5002777108), (0.01, 3.3682141752), (0.001, 4.0331422237)):
        assert chi_quantile(1 - delta, 3) == pytest.approx(value, abs=1e-9)
    assert chi_quantile(0.99, 1) == pytest.approx(NormalDist().inv_cdf(0.995), rel=1e-12)
    for dim in range(1, 7):
        for p in (0.5, 0.9, 0.999):
            assert chi_cdf(chi_quantile(p, dim), dim) == pytest.approx(p, abs=1e-10)
    assert tightening_quantile(0.01, 3, "gaussian") == pytest.approx(2.3263478740, abs=1e-9)
    flt = ChanceConstrainedDualBarrierCBF(delta=0.001, sigma=SIGMA)
    assert flt.kappa(2) == pytest.approx(3.7169221888, abs=1e-9)
    assert flt.kappa(3) == pytest.approx(4.0331422237, abs=1e-9)
    with pytest.raises(ValueError, match="bound"):
        tightening_quantile(0.01, 2, "student")


def test_kappa_against_scipy() -> None:
    stats = pytest.importorskip("scipy.stats")
    for dim in (2, 3, 5):
        for delta in DELTAS:
            assert chi_quantile(1 - delta, dim) == pytest.approx(
                float(stats.chi.ppf(1 - delta, dim)), rel=1e-9)
    for k, n in ((0, 1000), (3, 1000), (40, 10**6), (25249, 225658)):
        expected = float(stats.beta.ppf(0.99, k + 1, n - k))
        assert clopper_pearson_upper(k, n) == pytest.approx(expected, rel=1e-7)


def test_clopper_pearson() -> None:
    assert clopper_pearson_upper(0, 4605) == pytest.approx(1 - 0.01 ** (1 / 4605), rel=1e-12)
    assert clopper_pearson_upper(0, 4605) < 1e-3 < clopper_pearson_upper(0, 4600)
    assert clopper_pearson_upper(5, 0) == 1.0 and clopper_pearson_upper(7, 7) == 1.0
    a, b = clopper_pearson_upper(10, 10_000), clopper_pearson_upper(10, 10_000, 0.999)
    assert 1e-3 < a < b


# --- settings -------------------------------------------------------------------------------


def test_settings_forms_and_defaults() -> None:
    a = ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=0.02)
    b = ChanceConstrainedDualBarrierCBF(ChanceConstrainedSettings(delta=0.01, sigma=0.02))
    assert a.settings == b.settings
    assert a.sigma_velocity == 0.02 and a.bound == "norm" and a.gamma == 0.25
    c = ChanceConstrainedDualBarrierCBF(ChanceConstrainedSettings(delta=0.1), delta=0.001,
                                        sigma_velocity=0.5, gamma=0.5)
    assert (c.delta, c.sigma, c.sigma_velocity, c.gamma) == (0.001, 0.0, 0.5, 0.5)


@pytest.mark.parametrize(("field", "value"), [
    ("delta", 0.0), ("delta", 0.5), ("delta", -0.1), ("delta", float("nan")),
    ("sigma", -0.01), ("sigma", float("inf")), ("sigma", float("nan")),
    ("sigma_velocity", -1.0), ("sigma_velocity", float("inf")), ("bound", "student"),
    ("gamma", 0.0), ("gammma", 0.3),
])
def test_bad_settings_raise_one_line_naming_the_setting(field: str, value: object) -> None:
    kwargs: dict[str, object] = {"delta": 0.01, "sigma": 0.02, field: value}
    with pytest.raises(ValueError, match=rf"^{field}: ") as err:
        ChanceConstrainedDualBarrierCBF(**kwargs)
    assert "\n" not in str(err.value)


# --- sigma = 0 is DualBarrierCBF -------------------------------------------------------------


def _rollout_states(scene: str, n: int, steps: int, noise: float = 0.0,
                    seed: int = 3) -> list[tuple[torch.Tensor, SafetyState]]:
    """(nominal, perceived state) pairs along an adversarial rollout filtered by
    DualBarrierCBF (states near the boundaries, moving obstacles in ``dynamic``)."""
    env = Toy2DAvoidanceVecEnv(n, scene=scene, seed=seed, perception_noise=noise)
    obs, _ = env.reset(seed=seed)
    gen = torch.Generator().manual_seed(seed)
    flt = DualBarrierCBF()
    out = []
    for k in range(steps):
        st = env.safety_state()
        nominal = POLICIES["adversarial" if k % 3 else "random"](obs, st, gen)
        out.append((nominal, st))
        obs, *_ = env.step(flt.filter_action(obs, nominal, st).action)
    return out


@pytest.mark.slow
@pytest.mark.parametrize(("native", "n"), [(None, 256), (False, 32)])
def test_sigma_zero_is_dual_barrier_cbf_bit_for_bit(native: bool | None, n: int) -> None:
    ref = DualBarrierCBF(native=native)
    zero = ChanceConstrainedDualBarrierCBF(delta=0.001, sigma=0.0, native=native)
    for scene in ("multi", "dynamic"):
        for nominal, st in _rollout_states(scene, n, 40)[::4]:
            a, b = ref.filter_action(None, nominal, st), zero.filter_action(None, nominal, st)
            assert torch.equal(a.action, b.action)
            assert torch.equal(a.intervened, b.intervened)
            assert torch.equal(a.fallback, b.fallback)
            for key in ("h_hard", "h_soft"):
                assert torch.equal(a.barriers[key], b.barriers[key])


# --- the tightening -------------------------------------------------------------------------


def test_margins_per_slot_kind() -> None:
    """Static: kappa sigma; moving: kappa sigma_1; planar pillars in 3-D: kappa of 2-D noise;
    padding: 0."""
    flt = ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=0.02, sigma_velocity=0.4)
    pos = torch.tensor([[[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [2.0, 2.0, 1.0], [0.0, 0.0, 0.0]]])
    vel = torch.zeros_like(pos)
    vel[0, 1] = torch.tensor([0.3, 0.0, 0.0])
    mask = torch.tensor([[True, True, True, False]])
    st = SafetyState(
        position=torch.zeros(1, 3), velocity=torch.zeros(1, 3), obstacle_position=pos,
        obstacle_velocity=vel, obstacle_radius=torch.tensor([[0.3, 0.3, 0.3, 0.0]]),
        obstacle_mask=mask, arena_low=torch.full((3,), -3.0), arena_high=torch.full((3,), 3.0),
        accel_limit=1.0, dt=0.05, obstacle_planar=torch.tensor([[False, False, True, False]]))
    margin = flt.margins(st)[0]
    k3, k2 = chi_quantile(0.99, 3), chi_quantile(0.99, 2)
    sigma_1 = math.hypot(0.02, 0.4 * 0.05)
    expected = torch.tensor([k3 * 0.02, k3 * sigma_1, k2 * 0.02, 0.0])
    assert torch.allclose(margin, expected, rtol=1e-6, atol=0)
    tight = flt.tightened(st)
    assert torch.allclose(tight.obstacle_radius[0], st.obstacle_radius[0] + expected)
    assert torch.equal(tight.obstacle_position, st.obstacle_position)
    gauss = ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=0.02, bound="gaussian")
    z = NormalDist().inv_cdf(0.99)
    assert torch.allclose(gauss.margins(st)[0, [0, 2]], torch.tensor([z, z]) * 0.02)


def test_bad_states_raise_naming_the_field() -> None:
    _, st = _rollout_states("single", 4, 1)[0]
    flt = ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=0.05)
    bad = st.obstacle_radius.clone()
    bad[0, 0] = -0.01  # the inflation would lift it above 0: still an error
    with pytest.raises(ValueError, match="obstacle_radius"):
        flt.filter_action(None, torch.zeros(4, 2), replace(st, obstacle_radius=bad))
    with pytest.raises(ValueError, match="obstacle_position"):
        flt.filter_action(None, torch.zeros(4, 2),
                          replace(st, obstacle_position=st.obstacle_position[:, :, :1]))
    with pytest.raises(ValueError, match="nominal_action"):
        flt.filter_action(None, torch.zeros(3, 2), st)


def test_static_backup_brakes_where_the_perceived_state_looks_uncertified() -> None:
    """The robot at rest, truly clear of the obstacle but 2 mm inside its inflated radius:
    the parent on the tightened state retreats a little (it only asks the negative barrier to
    grow), the chance filter brakes (here: stays), which keeps every true static barrier from
    decreasing."""
    flt = ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=SIGMA)
    margin = flt.kappa(2) * SIGMA
    r, eps = 0.4, 1e-3
    gap = r + eps + margin - 2e-3
    st = SafetyState(
        position=torch.zeros(2, 2), velocity=torch.tensor([[0.0, 0.0], [0.0, 0.2]]),
        obstacle_position=torch.tensor([[[gap, 0.0]], [[gap, 0.0]]]),
        obstacle_velocity=torch.zeros(2, 1, 2), obstacle_radius=torch.full((2, 1), r),
        obstacle_mask=torch.ones(2, 1, dtype=torch.bool), arena_low=torch.full((2,), -3.0),
        arena_high=torch.full((2,), 3.0), accel_limit=1.0, dt=0.05)
    nominal = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    result = flt.filter_action(None, nominal, st)
    brake = braking_action(st.velocity, 1.0, 0.05)
    assert torch.equal(result.action, brake)
    assert bool(result.fallback.all()) and bool(result.intervened.all())
    parent = DualBarrierCBF().filter_action(None, nominal, flt.tightened(st))
    assert not bool(parent.fallback.any())
    assert bool((parent.action != brake).any(1).all())
    assert bool((parent.barriers["h_soft"] < 0).all())
    p1, v1 = double_integrator_step(st.position, st.velocity, result.action, 0.05)
    soft_now, _ = slot_barriers(st)
    soft_next, _ = slot_barriers(replace(st, position=p1, velocity=v1))
    assert bool((soft_next >= soft_now).all())
    assert torch.allclose(result.barriers["h_soft"], soft_next.amin(1) - margin, atol=1e-6)


def test_native_and_torch_paths_agree() -> None:
    """The tightening and the static backup sit on either path of the parent (whose QP
    answers agree to float32 rounding, not bit for bit)."""
    native = ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=SIGMA, native=None)
    torch_path = ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=SIGMA, native=False)
    total = same_fallback = close = 0
    for nominal, st in _rollout_states("multi", 512, 60, noise=SIGMA)[10::10]:
        a = native.filter_action(None, nominal, st)
        b = torch_path.filter_action(None, nominal, st)
        total += st.num_envs
        same_fallback += int((a.fallback == b.fallback).sum())
        close += int(((a.action - b.action).abs() <= 1e-4).all(1).sum())
    assert same_fallback >= 0.995 * total and close >= 0.995 * total


# --- the Monte Carlo harness ----------------------------------------------------------------


def test_judge_uses_the_envs_own_next_state() -> None:
    """The true next state the violations are judged on is the one the env then reaches (the
    envs that did not end in the step), bit for bit."""
    env = Toy2DAvoidanceVecEnv(512, scene="dynamic", seed=4, perception_noise=SIGMA)
    obs, _ = env.reset(seed=4)
    gen = torch.Generator().manual_seed(0)
    flt = ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=SIGMA)
    for _ in range(30):
        st = env.safety_state()
        action = flt.filter_action(obs, POLICIES["adversarial"](obs, st, gen), st).action
        predicted = true_next_state(env.world.true_safety_state(), action)
        obs, _, term, trunc, _ = env.step(action)
        live = ~(term | trunc)
        world = env.world
        assert torch.equal(predicted.position[live], world.position[live])
        assert torch.equal(predicted.velocity[live], world.velocity[live])
        assert torch.equal(predicted.obstacle_position[live], world.obstacle_position[live])


def test_judge_flags_a_violation_and_nothing_else() -> None:
    _, st = _rollout_states("single", 64, 1)[0]
    _, s_bad, _, m_bad = judge_step(st, torch.zeros(64, 2), NEAR)
    assert not bool(s_bad.any()) and not bool(m_bad.any())
    # put env 0 at its obstacle's boundary, heading in at 1 m/s
    o, r = st.obstacle_position[0, 0], st.obstacle_radius[0, 0]
    position = st.position.clone()
    velocity = st.velocity.clone()
    brake = 1.0**2 / 2 + 1.0 * 0.05 / 2
    position[0] = o - torch.tensor([r + 1e-3 + brake + 1e-4, 0.0])
    velocity[0] = torch.tensor([1.0, 0.0])
    at = replace(st, position=position, velocity=velocity)
    assert float(slot_barriers(at)[0][0, 0]) >= 0
    s_near, s_bad, _, _ = judge_step(at, torch.tensor([[1.0, 0.0]]).expand(64, 2), NEAR)
    assert bool(s_bad[0, 0]) and bool(s_near[0, 0]) and int(s_bad.sum()) == 1


def _mc(flt: SafetyFilter, scene: str, n: int, steps: int,
        noise: float = SIGMA) -> dict[str, float]:
    env = Toy2DAvoidanceVecEnv(n, scene=scene, seed=0, perception_noise=noise)
    counts = chance_rollout(env, flt, "adversarial", steps, near=NEAR, seed=0)
    return counts.summary(0.99)


@pytest.mark.slow
def test_per_step_violation_bound_holds_and_the_deterministic_filter_breaks_it() -> None:
    """The claim, measured through the public interface: in ``single`` under the adversarial
    nominal, the one-sided 99 % upper bound of the near-active violation rate is <= delta for
    each delta; the deterministic filter under the same noise violates about 1 in 10 and
    collides, and without noise (the reference) never violates."""
    n, steps = 1024, 150
    deterministic = _mc(DualBarrierCBF(), "single", n, steps)
    clean = _mc(DualBarrierCBF(), "single", n, steps, noise=0.0)
    assert clean["near_violations"] == 0 and clean["near"] > 50_000
    low = 0.05  # separates the two: 5 delta for delta = 0.01; measured 0.11 against 3e-4
    assert deterministic["near_violation_rate"] > low
    assert deterministic["near"] > 10_000 and deterministic["collisions"] > n
    for delta in DELTAS:
        flt = ChanceConstrainedDualBarrierCBF(delta=delta, sigma=SIGMA)
        s = _mc(flt, "single", n, steps)
        assert s["near"] > 50_000  # enough for the bound to reach delta = 0.001
        assert s["near_violation_upper"] <= delta, (delta, s)
        assert s["env_step_violation_upper"] <= delta
        assert s["near_violation_upper"] < low < deterministic["near_violation_rate"]
        if delta <= 0.01:
            assert s["collisions"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["multi", "dynamic"])
def test_per_step_violation_bound_in_multi_and_dynamic(scene: str) -> None:
    """Many obstacles and moving ones: the static conditions' bound and, for moving
    obstacles, the violations in certified steps (the covered ones) stay below delta."""
    for delta in (0.01, 0.001):
        flt = ChanceConstrainedDualBarrierCBF(delta=delta, sigma=SIGMA)
        s = _mc(flt, scene, 2048, 250)
        assert s["static_violations_far"] == 0
        assert s["static_near"] > 100_000
        assert s["static_violation_upper"] <= delta, s
        if scene == "dynamic":
            assert s["moving_near"] > 10_000
            assert s["moving_certified_violation_upper"] <= delta, s


@pytest.mark.slow
def test_uav_pillars_keep_the_bound() -> None:
    """3-D: pillars are planar (their noise counts in 2-D); the MuJoCo UAV's ``multi``."""
    from parallelcbf_core.envs import MuJoCoUAVVecEnv

    results = {}
    for name, flt in (("det", DualBarrierCBF()),
                      ("chance", ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=SIGMA))):
        env = MuJoCoUAVVecEnv(256, scene="multi", seed=0, perception_noise=SIGMA)
        results[name] = chance_rollout(env, flt, "adversarial", 60, near=NEAR,
                                       seed=0).summary(0.99)
    assert results["chance"]["near"] > 5_000
    assert results["chance"]["near_violation_upper"] <= 0.01
    assert results["det"]["near_violation_rate"] > 0.05
