"""The Toy2D env's C step (``envs.native_step``) against the torch functions it replaces.

``physics_step``, ``observe`` and ``scenes.layouts_from_draws`` are the reference: the kernel
must give their results bit for bit (property-tested over states, batch sizes, slot counts and
dimensions, NaN and infinities included), and so must its counter-based spawn draws
(``scenes.counter_uniforms``); whole rollouts must be the ones the torch env ran before the
kernel existed (recorded digests, with the spawns' uniforms from the torch generator as then)
and those recorded since the counter stream, and what the env hands out must never be
overwritten by a later step (the kernel's outputs are recycled).
"""

from __future__ import annotations

import hashlib
import os
import random
import subprocess
import sys
from pathlib import Path
from typing import Any, NamedTuple

import pytest
import torch
from budget import examples
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import Tensor

from parallelcbf_core.envs import Toy2DAvoidanceEnv, Toy2DAvoidanceVecEnv, native_step, scenes
from parallelcbf_core.envs.scenes import (
    CounterStream,
    SceneConfig,
    counter_uniforms,
    draw_spawns,
    layouts_from_draws,
)
from parallelcbf_core.envs.toy2d import (
    ACCEL_LIMIT,
    DT,
    GOAL_RADIUS,
    MAX_STEPS,
    Toy2DWorld,
    observe,
    physics_step,
)
from parallelcbf_core.safety import DualBarrierCBF
from parallelcbf_core.safety.wrapper import SafetyWrapper

DISABLED = os.environ.get("PARALLELCBF_NATIVE") == "0"
needs_kernel = pytest.mark.skipif(DISABLED, reason="PARALLELCBF_NATIVE=0")
ROOT = Path(__file__).resolve().parents[3]


def same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal dtype, shape and values bit for bit (any NaN equals any NaN; -0 is not +0)."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if not a.dtype.is_floating_point:
        return torch.equal(a, b)
    nan = torch.isnan(a)
    if not torch.equal(nan, torch.isnan(b)):
        return False
    return torch.equal(a.view(torch.int32)[~nan], b.view(torch.int32)[~nan])


def test_kernel_is_available() -> None:
    """Fails where the env kernel cannot run (no compiler, or torch's norm rounds as neither
    form): the default env's speed relies on it."""
    if DISABLED:
        assert not native_step.available()
        return
    assert native_step.available(), native_step.unavailable_reason()
    assert native_step.norm_mode() in (0, 1)
    assert Toy2DAvoidanceVecEnv(4).world.native  # the default on CPU


def _state(seed: int, n: int, m: int, d: int, specials: bool) -> tuple[Any, ...]:
    """A random batched state of ``physics_step``'s arguments: positions near and past the
    walls, obstacles moving fast enough to reflect, random masks, clocks near the horizon,
    actions beyond the limits; with ``specials``, some NaN and infinities too."""
    g = torch.Generator().manual_seed(seed)

    def u(*shape: int, scale: float = 1.0) -> torch.Tensor:
        return (torch.rand(*shape, generator=g) * 2 - 1) * scale

    position, velocity, goal = u(n, d, scale=3.3), u(n, d, scale=2.0), u(n, d, scale=2.4)
    obstacle_position, obstacle_velocity = u(n, m, d, scale=3.0), u(n, m, d, scale=4.0)
    obstacle_velocity *= torch.rand(n, m, 1, generator=g) < 0.5  # half the slots static
    obstacle_radius = torch.rand(n, m, generator=g) * 0.5
    obstacle_mask = torch.rand(n, m, generator=g) < 0.6
    t = torch.randint(MAX_STEPS - 4, MAX_STEPS, (n,), generator=g, dtype=torch.int32)
    t[: n // 2] = torch.randint(0, MAX_STEPS, (n // 2,), generator=g, dtype=torch.int32)
    action = u(n, d, scale=1.5)
    # some robots on the goal and next to an obstacle
    goal[::5] = position[::5]
    obstacle_position[1::7, 0] = position[1::7] + 0.01
    if specials:
        for tensor in (position, velocity, obstacle_position, obstacle_velocity, action):
            flat = tensor.view(-1)
            picks = torch.randint(0, flat.numel(), (max(1, flat.numel() // 50),), generator=g)
            values = torch.tensor([float("nan"), float("inf"), -float("inf"), -0.0])
            flat[picks] = values[torch.randint(0, 4, picks.shape, generator=g)]
    low, high = torch.full((d,), -3.0), torch.full((d,), 3.0)
    return (position, velocity, goal, obstacle_position, obstacle_velocity, obstacle_radius,
            obstacle_mask, t, action, low, high, 0.1)


@needs_kernel
@settings(max_examples=examples(40), deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300), m=st.integers(1, 9),
       d=st.sampled_from([2, 3]), specials=st.booleans())
def test_physics_is_physics_step_bit_for_bit(seed: int, n: int, m: int, d: int,
                                             specials: bool) -> None:
    """The kernel's step is ``physics_step`` of the action ``as_action`` makes (non-finite
    entries 0, which the kernel does itself), and its running minimum of ``h_hard`` over the
    envs not idle is ``amin``'s (NaN wins)."""
    state = _state(seed, n, m, d, specials)
    action = state[8]
    finite = torch.nan_to_num(action, nan=0.0, posinf=0.0, neginf=0.0)
    expected = physics_step(*state[:8], finite, *state[9:])
    idle = torch.rand(n, generator=torch.Generator().manual_seed(seed)) < 0.3
    step = native_step.physics(*state, DT, ACCEL_LIMIT, MAX_STEPS, GOAL_RADIUS, observe=True,
                               flags=True, idle=idle if seed % 2 else None)
    kept = expected[9][~idle] if seed % 2 else expected[9]
    assert step.kept == kept.numel()
    if kept.numel():
        assert same_bits(torch.tensor([step.kept_h_min]), kept.amin().reshape(1))
    else:
        assert step.kept_h_min == float("inf")
    for name, want, got in zip(("position", "velocity", "obstacle_position",
                                "obstacle_velocity", "t", "reward", "reason", "collision",
                                "out_of_arena", "h_hard_min"), expected, step.outputs,
                               strict=True):
        assert same_bits(got, want), name
    reason = expected[6]
    assert step.counts == torch.bincount(reason, minlength=5).tolist()
    assert step.flags is not None
    done, terminated, truncated, ended = step.flags
    assert torch.equal(done, reason != 0) and torch.equal(truncated, reason == 4)
    assert torch.equal(terminated, (reason != 0) & (reason != 4))
    assert torch.equal(ended, (reason != 0).nonzero().squeeze(-1))
    # the observation of the next state, from the same pass
    observed = observe(*expected[:2], state[2], *expected[2:4], *state[5:7], 0.1)
    assert step.obs is not None and same_bits(step.obs, observed)


@needs_kernel
@settings(max_examples=examples(30), deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 200), m=st.integers(1, 9),
       d=st.sampled_from([2, 3]), specials=st.booleans(), rows=st.booleans())
def test_observe_is_observe_bit_for_bit(seed: int, n: int, m: int, d: int, specials: bool,
                                        rows: bool) -> None:
    state = _state(seed, n, m, d, specials)
    observed = state[:7]
    if not rows:
        assert same_bits(native_step.observe(*observed, 0.1), observe(*observed, 0.1))
        return
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(n, generator=g)[: max(1, n // 3)]
    want = observe(*(x[idx] for x in observed), 0.1)
    assert same_bits(native_step.observe(*observed, 0.1, rows=idx), want)
    out = torch.full((n, want.shape[1]), 7.0)
    native_step.observe(*observed, 0.1, rows=idx, out=out, out_rows=idx)
    assert same_bits(out[idx], want)
    untouched = torch.ones(n, dtype=torch.bool)
    untouched[idx] = False
    assert bool((out[untouched] == 7.0).all())


def _world_tensors(n: int, cfg: SceneConfig) -> tuple[torch.Tensor, ...]:
    m, d = cfg.max_obstacles, cfg.dim
    return (torch.full((n, d), 9.0), torch.full((n, d), 9.0), torch.full((n, d), 9.0),
            torch.full((n, m, d), 9.0), torch.full((n, m, d), 9.0), torch.full((n, m), 9.0),
            torch.ones(n, m, dtype=torch.bool))


def _spawn_config(m: int, d: int, tight: bool) -> SceneConfig:
    """``tight`` crowds the arena so that goals and obstacle slots run out of candidates."""
    extra: dict[str, Any] = ({"spawn_half_width": 1.2, "arena_half_width": 1.4,
                              "min_goal_distance": 2.5, "static_radius": (0.3, 0.6),
                              "clearance": 0.5} if tight else {})
    return SceneConfig(dim=d, max_obstacles=m, **extra)


def _scene_ids(n: int, weights: list[int], g: torch.Generator) -> Tensor:
    weights = weights if sum(weights) else [1, 1, 1, 1, 1]
    table = dict(zip(scenes.SCENES, map(float, weights), strict=True))
    return scenes.sample_scene_ids(scenes.scene_weights(table), n, g)


class _Targets(NamedTuple):
    """The world tensors a spawn writes into: ``rows`` of them; the others must stay."""

    rows: Tensor
    state: tuple[Tensor, ...]
    derived: tuple[Tensor, Tensor, Tensor]
    low: Tensor
    high: Tensor
    scene_id: Tensor
    t: Tensor


def _targets(n: int, cfg: SceneConfig, g: torch.Generator) -> _Targets:
    total, m, d, half = n + 5, cfg.max_obstacles, cfg.dim, cfg.arena_half_width
    return _Targets(
        rows=torch.randperm(total, generator=g)[:n],
        state=_world_tensors(total, cfg),
        derived=(torch.full((total, m), 9.0), torch.full((total, m, d), 9.0),
                 torch.full((total, m, d), 9.0)),
        low=torch.full((d,), -half), high=torch.full((d,), half),
        scene_id=torch.full((total,), -1, dtype=torch.long),
        t=torch.full((total,), 5, dtype=torch.int32),
    )


def _assert_laid_out(out: _Targets, want: Any, ids: Tensor, moving: int,
                     cfg: SceneConfig) -> None:
    """``out``'s rows hold the layouts ``want`` bit for bit, its other rows are untouched, and
    ``moving`` counts the rows with a moving obstacle (outside ``dynamic_fast``)."""
    rows, derived = out.rows, out.derived
    position, velocity, goal, obstacle_position, obstacle_velocity, radius, mask = out.state
    assert same_bits(position[rows], want.start) and same_bits(goal[rows], want.goal)
    assert bool((velocity[rows] == 0).all())
    assert same_bits(obstacle_position[rows], want.obstacle_position)
    assert same_bits(obstacle_velocity[rows], want.obstacle_velocity)
    assert same_bits(radius[rows], want.obstacle_radius)
    assert torch.equal(mask[rows], want.obstacle_mask)
    clearance = torch.where(want.obstacle_mask, want.obstacle_radius + cfg.robot_radius, 0.0)
    r = want.obstacle_radius.unsqueeze(-1)
    assert same_bits(derived[0][rows], clearance)
    assert same_bits(derived[1][rows], out.low + r)
    assert same_bits(derived[2][rows], out.high - r)
    assert torch.equal(out.scene_id[rows], ids) and bool((out.t[rows] == 0).all())
    others = torch.ones(position.shape[0], dtype=torch.bool)
    others[rows] = False
    assert bool((position[others] == 9.0).all()) and bool((out.t[others] == 5).all())
    moves = ((want.obstacle_velocity != 0).any(-1) & want.obstacle_mask).any(1)
    assert moving == int((moves & (ids != scenes.SCENE_IDS["dynamic_fast"])).sum())


@needs_kernel
@settings(max_examples=examples(40), deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 120), m=st.integers(3, 9),
       d=st.sampled_from([2, 3]), weights=st.lists(st.integers(0, 3), min_size=5, max_size=5),
       tight=st.booleans())
def test_layouts_are_layouts_from_draws_bit_for_bit(seed: int, n: int, m: int, d: int,
                                                    weights: list[int], tight: bool) -> None:
    """Every scene, any slot count and dimension; ``tight`` crowds the arena so that goals
    and obstacle slots run out of candidates (the fallbacks)."""
    cfg = _spawn_config(m, d, tight)
    g = torch.Generator().manual_seed(seed)
    ids = _scene_ids(n, weights, g)
    draws = draw_spawns(n, cfg, g, torch.float32, torch.device("cpu"))
    out = _targets(n, cfg, g)
    consts = native_step.layout_consts(cfg, native_step.norm_mode() or 0)
    moving = native_step.place_layouts(out.rows, ids, draws, consts, out.state, out.derived,
                                       out.low, out.high, out.scene_id, out.t)
    _assert_laid_out(out, layouts_from_draws(ids, cfg, draws), ids, moving, cfg)


@needs_kernel
@settings(max_examples=examples(30), deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 120), m=st.integers(3, 9),
       d=st.sampled_from([2, 3]), weights=st.lists(st.integers(0, 3), min_size=5, max_size=5),
       tight=st.booleans(), one_scene=st.booleans())
def test_spawns_from_the_stream_are_torchs_bit_for_bit(seed: int, n: int, m: int, d: int,
                                                       weights: list[int], tight: bool,
                                                       one_scene: bool) -> None:
    """``native_step.spawn`` (the kernel drawing from the counter stream where it uses a
    draw) lays out what ``layouts_from_draws(draw_spawns(uniforms=stream.uniforms))`` does,
    bit for bit, in every scene (one scene for all rows too), and leaves the stream where
    the torch draws leave it."""
    cfg = _spawn_config(m, d, tight)
    g = torch.Generator().manual_seed(seed)
    scene = seed % len(scenes.SCENES)
    ids = (torch.full((n,), scene, dtype=torch.long) if one_scene else
           _scene_ids(n, weights, g))
    reference, kernel = CounterStream(seed), CounterStream(seed)
    reference.counter = kernel.counter = seed * 977
    draws = draw_spawns(n, cfg, g, torch.float32, torch.device("cpu"),
                        uniforms=reference.uniforms)
    out = _targets(n, cfg, g)
    consts = native_step.layout_consts(cfg, native_step.norm_mode() or 0)
    moving = native_step.spawn(out.rows, None if one_scene else ids, scene, kernel, consts,
                               out.state, out.derived, out.low, out.high, out.scene_id, out.t)
    assert kernel.counter == reference.counter == seed * 977 + scenes.spawn_draw_count(n, cfg)
    _assert_laid_out(out, layouts_from_draws(ids, cfg, draws), ids, moving, cfg)


def test_stream_headings_and_counts_are_uniform() -> None:
    """The stream's headings point in a uniform direction (in the plane: the angle's
    histogram flat; in space: the mean direction near 0) and its counts cover their ranges
    uniformly (those of the generator's ``randint``)."""
    n = 20_000
    for d in (2, 3):
        cfg = SceneConfig(dim=d)
        draws = draw_spawns(n, cfg, torch.Generator(), torch.float32, torch.device("cpu"),
                            uniforms=CounterStream(d).uniforms)
        unit = draws.heading / torch.linalg.vector_norm(draws.heading, dim=-1, keepdim=True)
        assert float(unit.mean((0, 1)).norm()) < 0.01
        if d == 2:
            angle = torch.atan2(unit[..., 1], unit[..., 0]).flatten()
            counts = torch.histc(angle, bins=12, min=-torch.pi, max=torch.pi)
            expected = angle.numel() / 12
            assert float(((counts - expected) ** 2 / expected).sum()) < 32.9  # chi2(11) .9995
        assert float(draws.speed.min()) >= 0 and float(draws.speed.max()) < 1
        m = cfg.max_obstacles
        for count, low, high in ((draws.multi_count, 3, m), (draws.moving_count, 1, 3),
                                 (draws.static_count, 0, 2)):
            seen = torch.bincount(count.flatten() - low, minlength=high - low + 1)
            assert seen.numel() == high - low + 1 and int(count.min()) == low
            assert float((seen.float() / n - 1 / (high - low + 1)).abs().max()) < 0.02


@pytest.mark.parametrize("n", [1, 3, 16, 17, 250, 4096])
def test_spawn_draws_are_the_stream_of_separate_calls(n: int) -> None:
    """``draw_spawns`` draws its seven uniform tensors in one call on CPU: the same numbers
    as the seven calls ``sample_layouts`` made before, and the same stream after them."""
    cfg = SceneConfig()
    d, m, c = cfg.dim, cfg.max_obstacles, 16
    g = torch.Generator().manual_seed(n)
    separate = [torch.rand(*shape, generator=g) for shape in
                ((n, d), (n, c, d), (n, 1), (n, 1), (n, m), (n, m), (n, m, c, d))]
    rest = (torch.randn(n, m, d, generator=g), torch.rand(n, m, 1, generator=g),
            torch.randint(3, m + 1, (n, 1), generator=g), torch.randint(1, 4, (n, 1), generator=g),
            torch.randint(0, 3, (n, 1), generator=g))
    draws = draw_spawns(n, cfg, torch.Generator().manual_seed(n), torch.float32,
                        torch.device("cpu"))
    for got, want in zip(draws.uniforms(cfg), separate, strict=True):
        assert torch.equal(got, want)
    for got, want in zip(draws[1:], rest, strict=True):
        assert torch.equal(got, want)


def _rollout_digest(scene: Any, autoreset: str, native: bool) -> str:
    """SHA-256 (16 hex digits) of a filtered rollout: every step's outputs, the final state
    and the metrics."""
    n = 96
    env = Toy2DAvoidanceVecEnv(n, scene=scene, seed=11, autoreset_mode=autoreset, native=native)
    wrapper: Any = SafetyWrapper(env, DualBarrierCBF())
    obs, _ = wrapper.reset(seed=11)
    g = torch.Generator().manual_seed(7)
    digest = hashlib.sha256(obs.numpy().tobytes())
    for _ in range(250):
        action = (torch.rand(n, 2, generator=g) * 2 - 1) * 2
        obs, reward, terminated, truncated, info = wrapper.step(action)
        for x in (obs, reward, terminated, truncated, info["termination_reason"],
                  info["safety"]["action"], info.get("final_obs", torch.zeros(1))):
            digest.update(x.numpy().tobytes())
    state = env.safety_state()
    for x in (state.position, state.velocity, state.obstacle_position,
              state.obstacle_velocity, state.obstacle_radius, state.obstacle_mask):
        digest.update(x.numpy().tobytes())
    digest.update(repr(sorted(wrapper.safety_metrics().items())).encode())
    return digest.hexdigest()[:16]


#: ``_rollout_digest`` of the torch env as it was before the kernel (commit 27358a9), torch
#: 2.13.0 on an AVX2 CPU, whose spawns drew every number from the torch generator: with the
#: spawns' uniforms drawn from the generator again (``stream="generator"``), both paths still
#: run those rollouts, so the arithmetic is unchanged. Other CPU kernels of torch (default,
#: AVX-512) may round a norm or a normal draw differently, so the digests are checked on AVX2
#: only; everywhere the native and torch paths are checked against each other.
GOLDEN = {
    ("single", "SAME_STEP"): "7792401c4b3474a3",
    ("single", "NEXT_STEP"): "f53ccee06454e2c3",
    ("multi", "SAME_STEP"): "3834ab99615335dc",
    ("multi", "NEXT_STEP"): "dde7419da434dab1",
    ("dynamic", "SAME_STEP"): "67547ad7be38d55a",
    ("dynamic", "NEXT_STEP"): "5e78430ee7f52488",
    ("curriculum", "SAME_STEP"): "59ac2abaa3fd720b",
    ("curriculum", "NEXT_STEP"): "b7306016f588de9c",
}
#: The same rollouts with every spawn draw from the world's ``CounterStream`` (the default
#: since commit "envfast3": the uniforms since "envfast2", the headings, speeds and counts
#: too), from the torch path (``native=False``).
GOLDEN_COUNTER = {
    ("single", "SAME_STEP"): "eb5cc00db0c5ee60",
    ("single", "NEXT_STEP"): "8bfc9891e699937b",
    ("multi", "SAME_STEP"): "cbd1078f6a025626",
    ("multi", "NEXT_STEP"): "98241ed91fe703ce",
    ("dynamic", "SAME_STEP"): "66dc4f5e93286b14",
    ("dynamic", "NEXT_STEP"): "c3d46c8f30c7c6f0",
    ("curriculum", "SAME_STEP"): "1db72c9b5419644b",
    ("curriculum", "NEXT_STEP"): "0b6b800042484d60",
}
CURRICULUM = {"open": 1, "single": 1, "multi": 2, "dynamic": 2}


@pytest.mark.parametrize("stream", ["counter", "generator"])
@pytest.mark.parametrize(("scene", "autoreset"), sorted(GOLDEN))
def test_rollouts_are_the_torch_envs_of_before(scene: str, autoreset: str, stream: str,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """The default env (the kernel, where available) and ``native=False`` (torch) run the
    same rollouts, bit for bit, through autoresets, respawns of every scene, the filter and
    both autoreset modes: with the spawns' uniforms from the torch generator, the rollouts
    the torch env ran before the kernel; from the counter stream, those recorded since."""
    if stream == "generator":  # draw_spawns(uniforms=None): the generator, as before
        monkeypatch.setattr(Toy2DWorld, "_spawn_uniforms", None)
    layout = CURRICULUM if scene == "curriculum" else scene
    digests = {native: _rollout_digest(layout, autoreset, native)
               for native in ((False, True) if native_step.available() else (False,))}
    assert len(set(digests.values())) == 1, digests
    golden = GOLDEN if stream == "generator" else GOLDEN_COUNTER
    if (torch.__version__.split("+")[0] == "2.13.0"
            and torch.backends.cpu.get_cpu_capability() == "AVX2"):
        assert digests[False] == golden[(scene, autoreset)]


@pytest.mark.parametrize("count", [1, 7, 240, 4099])
def test_counter_uniforms_in_the_kernel_are_torchs(count: int) -> None:
    """The spawns' counter-based draws: the kernel's are the torch reference's bit for bit,
    at any key and counter (across the 2^64 wrap too); reproducible from the seed; a stream
    advances by what it drew; and they are uniform on [0, 1)."""
    rng = random.Random(count)
    for counter in (0, 1, rng.getrandbits(64), 2**64 - 3, 2**63 - 1):
        key = rng.getrandbits(64)
        want = counter_uniforms(key, counter, count)
        assert want.dtype == torch.float32 and tuple(want.shape) == (count,)
        assert bool((want >= 0).all()) and bool((want < 1).all())
        if native_step.available():
            stream = CounterStream(0)
            stream.key, stream.counter = key, counter
            got = native_step.uniforms(stream, count)
            assert same_bits(got, want)
            assert stream.counter == (counter + count) % 2**64
    a, b = CounterStream(5), CounterStream(5)
    first = a.uniforms(count)
    assert torch.equal(first, b.uniforms(count))
    assert not torch.equal(a.uniforms(count), first)  # the stream moved on
    a.seed(5)
    assert torch.equal(a.uniforms(count), first)
    assert not torch.equal(CounterStream(6).uniforms(count), first)
    many = counter_uniforms(12345, 0, 200_000)
    assert abs(float(many.mean()) - 0.5) < 0.005 and abs(float(many.var()) - 1 / 12) < 0.002
    # 10 bins, chi-squared well below its 0.999 quantile (27.9 with 9 degrees of freedom)
    counts = torch.histc(many, bins=10, min=0.0, max=1.0)
    assert float(((counts - 20_000) ** 2 / 20_000).sum()) < 27.9


@needs_kernel
def test_perception_noise_and_single_env_step_alike() -> None:
    """With perception noise (no fused observation: the noise is drawn after the physics)
    and in the one-env view, the kernel's env steps as the torch one."""
    def run(native: bool) -> list[torch.Tensor]:
        env = Toy2DAvoidanceVecEnv(64, scene="dynamic", seed=5, perception_noise=0.05,
                                   native=native)
        out = [env.reset(seed=5)[0]]
        g = torch.Generator().manual_seed(1)
        for _ in range(120):
            obs, reward, *_ = env.step(torch.rand(64, 2, generator=g) * 2 - 1)
            out += [obs, reward, env.safety_state().obstacle_position]
        one = Toy2DAvoidanceEnv(scene="multi", seed=2, native=native)
        out.append(torch.as_tensor(one.reset(seed=2)[0]))
        for _ in range(60):
            out.append(torch.as_tensor(one.step([0.7, -0.3])[0]))
        return out

    for got, want in zip(run(True), run(False), strict=True):
        assert same_bits(got, want)


@needs_kernel
def test_what_a_step_hands_out_is_never_overwritten() -> None:
    """The kernel's outputs are recycled only once nothing holds them: tensors, views,
    arrays and an autograd graph's saved tensors of earlier steps keep their values."""
    env = Toy2DAvoidanceVecEnv(256, scene="single", seed=0)
    env.reset(seed=0)
    g = torch.Generator().manual_seed(0)
    kept: list[tuple[torch.Tensor, torch.Tensor]] = []
    weight = torch.ones(42, requires_grad=True)
    loss = None
    for k in range(40):
        obs, reward, _, _, info = env.step(torch.rand(256, 2, generator=g))
        state = env.safety_state()
        if k % 3 == 0:
            kept.append((obs, obs.clone()))
            kept.append((state.position, state.position.clone()))
            kept.append((reward[10:20], reward[10:20].clone()))  # a view
            array = info["termination_reason"].numpy()
            kept.append((torch.from_numpy(array), torch.from_numpy(array.copy())))
        if k == 5:
            loss = (obs * weight).sum()  # autograd saves obs
            saved = obs.clone()
    for tensor, copy in kept:
        assert torch.equal(tensor, copy)
    assert loss is not None
    loss.backward()
    assert weight.grad is not None and torch.equal(weight.grad, saved.sum(0))


@needs_kernel
def test_edits_between_step_and_observation_are_seen() -> None:
    """The observation computed with the step is handed out only while the state it observed
    is unchanged (an edit in place, or a respawn, makes the world observe again)."""
    env = Toy2DAvoidanceVecEnv(8, scene="multi", seed=1)
    env.reset(seed=1)
    world = env.world
    world.advance(torch.zeros(8, 2))
    world.position[3] = torch.tensor([0.5, -0.25])
    assert torch.equal(world.observation(), observe(
        world.position, world.velocity, world.goal, world.obstacle_position,
        world.obstacle_velocity, world.obstacle_radius, world.obstacle_mask, 0.1))
    world.advance(torch.zeros(8, 2))
    world.respawn(torch.tensor([2, 6]))
    assert torch.equal(world.observation(), observe(
        world.position, world.velocity, world.goal, world.obstacle_position,
        world.obstacle_velocity, world.obstacle_radius, world.obstacle_mask, 0.1))


@needs_kernel
def test_threads_split_the_batch_alike() -> None:
    """On the OpenMP team (2 threads, batches above the threshold) the kernel's answers and
    the ended envs' order are those of one thread."""
    n = 2 * native_step.PARALLEL_MIN_ENVS + 37
    state = _state(3, n, 6, 2, specials=False)
    saved = torch.get_num_threads()
    answers = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            step = native_step.physics(*state, DT, ACCEL_LIMIT, MAX_STEPS, GOAL_RADIUS,
                                       observe=True, flags=True)
            answers.append(step)
    finally:
        torch.set_num_threads(saved)
    one, two = answers
    for a, b in zip((*one.outputs, one.obs, *(one.flags or ())),
                    (*two.outputs, two.obs, *(two.flags or ())), strict=True):
        assert a is not None and b is not None and same_bits(a, b)
    assert one.counts == two.counts


def test_native_option(monkeypatch: pytest.MonkeyPatch) -> None:
    """``native=False`` is the torch path; ``native=True`` fails loudly where the kernel
    cannot run: off the CPU, with more slots than it holds, or where it is unavailable."""
    assert not Toy2DAvoidanceVecEnv(4, native=False).world.native
    with pytest.raises(ValueError, match="native=True"):
        Toy2DAvoidanceVecEnv(4, device="meta", native=True)
    monkeypatch.setattr(native_step, "MAX_SLOTS", 4)
    with pytest.raises(ValueError, match="native=True"):
        Toy2DAvoidanceVecEnv(4, native=True)
    assert not Toy2DAvoidanceVecEnv(4).world.native  # the default falls back to torch
    monkeypatch.undo()
    monkeypatch.setattr(native_step, "available", lambda: False)
    monkeypatch.setattr(native_step, "unavailable_reason", lambda: "no compiler (test)")
    with pytest.raises(RuntimeError, match="no compiler"):
        Toy2DAvoidanceVecEnv(4, native=True)
    assert not Toy2DAvoidanceVecEnv(4).world.native


def test_without_the_kernel_the_env_runs_on_torch() -> None:
    """``PARALLELCBF_NATIVE=0``: no kernel, the default env steps on torch; ``native=True``
    raises, naming why."""
    code = (
        "import torch\n"
        "from parallelcbf_core.envs import Toy2DAvoidanceVecEnv, native_step\n"
        "env = Toy2DAvoidanceVecEnv(16, scene='multi', seed=0)\n"
        "assert not env.world.native and not native_step.available()\n"
        "env.reset(seed=0)\n"
        "for _ in range(30): env.step(torch.rand(16, 2) * 2 - 1)\n"
        "try:\n"
        "    Toy2DAvoidanceVecEnv(4, native=True)\n"
        "except RuntimeError as err:\n"
        "    assert 'PARALLELCBF_NATIVE=0' in str(err), err\n"
        "else:\n"
        "    raise AssertionError('native=True without the kernel did not raise')\n"
    )
    env = {**os.environ, "PARALLELCBF_NATIVE": "0", "PYTHONPATH": str(ROOT)}
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                            text=True, timeout=300, check=False)
    assert result.returncode == 0, result.stderr[-2000:]


@needs_kernel
def test_large_same_step_batches_step_alike() -> None:
    """From ``SAME_STEP_COPY_MIN_ENVS`` envs the kernel writes each observation twice (the
    final observations and the copy the respawned rows are written into): the same outputs
    as the torch env, with episodes ending at every step."""
    n = 1100

    def run(native: bool) -> list[torch.Tensor]:
        env = Toy2DAvoidanceVecEnv(n, scene="multi", seed=4, native=native)
        env.reset(seed=4)
        env.world.t = torch.randint(0, MAX_STEPS, (n,), generator=torch.Generator()
                                    .manual_seed(4), dtype=torch.int32)
        assert env.world.observation_copies is native or not native
        g = torch.Generator().manual_seed(2)
        out = []
        for _ in range(40):
            obs, reward, terminated, truncated, info = env.step(
                torch.rand(n, 2, generator=g) * 2 - 1)
            out += [obs, reward, terminated, truncated, info["final_obs"], info["_final_obs"]]
        return out

    for got, want in zip(run(True), run(False), strict=True):
        assert same_bits(got, want)


@given(t=st.lists(st.integers(-2**31, 2**31 - 1), min_size=0, max_size=300),
       max_steps=st.integers(-2**31, 2**31 - 1))
@settings(max_examples=examples(50))
def test_the_horizon_is_torchs_int32_subtraction_overflow_included(t: list[int],
                                                                   max_steps: int) -> None:
    steps = torch.tensor(t, dtype=torch.int32)
    assert torch.equal(native_step.horizon(steps, max_steps), max_steps - steps)
