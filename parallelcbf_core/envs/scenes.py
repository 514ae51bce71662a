"""Batched, seeded scene sampling: start, goal and obstacle layouts for many episodes at once.

Every spawn is certified: the robot starts at rest, far enough from every obstacle and wall that
all predictive barriers are non-negative. Rejection sampling uses a fixed number of candidates
per slot (vectorised, no loop over envs): the first valid candidate wins, and a slot with no
valid candidate is masked off rather than placed unsafely. Slot 0 of `single` and `multi` is
constructed, never rejected; for the other slots 16 failed candidates in a row are rare enough
that `multi` kept 3-6 obstacles in every one of the tests' 2,048 draws.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, NamedTuple

import torch
from pydantic import BeforeValidator, Field, model_validator
from torch import Tensor

from parallelcbf_core.settings import Settings

SCENES: tuple[str, ...] = ("open", "single", "multi", "dynamic", "dynamic_fast")
#: Scenes with moving obstacles; ``dynamic_fast`` lies outside the filter's guarantee (its
#: obstacles move at 2-3.5 m/s, speeds the robot needs 2-3.5 s of full acceleration to reach,
#: and its spawns are not certified: about 3 % admit no backup maneuver): it measures what the
#: filter does there.
MOVING_SCENES: tuple[str, ...] = ("dynamic", "dynamic_fast")
SCENE_IDS: dict[str, int] = {name: i for i, name in enumerate(SCENES)}

_CANDIDATES = 16
#: candidates per slot checked first (``_place``)
_HEAD = 4


def _pair(value: Any) -> Any:
    """YAML and JSON give a list where a (low, high) tuple belongs."""
    return tuple(value) if isinstance(value, list) else value


#: a ``(low, high)`` range, low <= high
Range = Annotated[tuple[float, float], BeforeValidator(_pair)]


class SpawnSettings(Settings):
    """How a scene's obstacles, start and goal are drawn (lengths in metres, speeds in m/s,
    radii physical): the part of ``SceneConfig`` every simulator takes from its spec (the
    quadrotor's ``environment.scene``; its plane, arena, slots and radius are its model's)."""

    spawn_half_width: float = Field(default=2.4, gt=0, le=1e3,
                                    description="starts and goals lie in [-s, s]^D")
    min_goal_distance: float = Field(default=2.0, ge=0, le=1e3,
                                     description="least start-to-goal distance")
    static_radius: Range = Field(default=(0.2, 0.45), description="static obstacles' radii")
    moving_radius: Range = Field(default=(0.15, 0.3), description="moving obstacles' radii")
    moving_speed: Range = Field(default=(0.2, 0.6),
                                description="moving obstacles' speeds in dynamic")
    fast_moving_speed: Range = Field(default=(2.0, 3.5),
                                     description="moving obstacles' speeds in dynamic_fast")
    clearance: float = Field(default=0.3, ge=0, le=1e2,
                             description="extra clearance between a static obstacle's surface "
                                         "and the start or goal")
    moving_clearance: float = Field(default=1.2, ge=0, le=1e2,
                                    description="extra clearance between a moving obstacle and "
                                                "the start")

    @model_validator(mode="after")
    def _ranges(self) -> SpawnSettings:
        for name in ("static_radius", "moving_radius", "moving_speed", "fast_moving_speed"):
            low, high = getattr(self, name)
            if not 0 <= low <= high:
                raise ValueError(f"{name}: expected 0 <= low <= high, got {(low, high)}")
        return self


class SceneConfig(SpawnSettings):
    """Geometry and speeds shared by the scenes of one environment family: Toy2D's
    ``environment.scene`` (``SpawnSettings`` and the arena, the slots and the robot)."""

    dim: int = Field(default=2, ge=2, le=3, description="spatial dimension D")
    arena_half_width: float = Field(default=3.0, gt=0, le=1e3,
                                    description="the arena is [-w, w]^D")
    robot_radius: float = Field(default=0.1, gt=0, le=1e2, description="the robot's radius")
    max_obstacles: int = Field(default=6, ge=1, le=64,
                               description="obstacle slots per env (sets the observation size)")

    @model_validator(mode="after")
    def _fits(self) -> SceneConfig:
        if self.spawn_half_width + self.robot_radius > self.arena_half_width:
            raise ValueError(f"spawn_half_width {self.spawn_half_width} + robot_radius "
                             f"{self.robot_radius} must fit in arena_half_width "
                             f"{self.arena_half_width}")
        return self


@dataclass(frozen=True)
class Layout:
    """Sampled episode layouts for n envs. Radii are physical (robot radius not added)."""

    start: Tensor  # (n, D)
    goal: Tensor  # (n, D)
    obstacle_position: Tensor  # (n, M, D)
    obstacle_velocity: Tensor  # (n, M, D)
    obstacle_radius: Tensor  # (n, M)
    obstacle_mask: Tensor  # (n, M)


def scene_weights(scene: str | Mapping[str, float]) -> Tensor:
    """Normalised weights over ``SCENES`` from a scene name or a curriculum dict."""
    if isinstance(scene, str):
        if scene not in SCENE_IDS:
            raise ValueError(f"scene must be one of {SCENES} or a dict of weights, got {scene!r}")
        weights = torch.zeros(len(SCENES), dtype=torch.float64)
        weights[SCENE_IDS[scene]] = 1.0
        return weights
    unknown = set(scene) - set(SCENES)
    if unknown:
        raise ValueError(f"scene weights name unknown scenes {sorted(unknown)}; known: {SCENES}")
    weights = torch.tensor([float(scene.get(name, 0.0)) for name in SCENES], dtype=torch.float64)
    if not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()) or weights.sum() <= 0:
        raise ValueError(f"scene weights must be finite, >= 0 and not all zero, got {dict(scene)}")
    return weights / weights.sum()


def sample_scene_ids(weights: Tensor, n: int, generator: torch.Generator) -> Tensor:
    """(n,) scene ids drawn from ``weights`` (on the generator's device)."""
    device = generator.device
    if int((weights > 0).sum()) == 1:
        return torch.full((n,), int(weights.argmax()), dtype=torch.long, device=device)
    return torch.multinomial(weights.to(device), n, replacement=True, generator=generator)


class SpawnDraws(NamedTuple):
    """The random draws of one ``sample_layouts`` call for n envs, in the order they are
    drawn: ``uniform`` holds the first seven (uniform in [0, 1)) end to end, flat
    (``uniforms`` cuts them); ``layouts_from_draws`` maps them to the layouts (and so does the
    Toy2D env's C kernel, ``envs.native_step``, from the flat tensor)."""

    uniform: Tensor  # start (n, D), goal (n, C, D), along (n, 1), offset (n, 1),
    #                  static radius (n, M), moving radius (n, M), candidates (n, M, C, D)
    heading: Tensor  # (n, M, D) standard normal
    speed: Tensor  # (n, M, 1) uniform
    multi_count: Tensor  # (n, 1) int64 in [3, M]
    moving_count: Tensor  # (n, 1) int64 in [1, 3]
    static_count: Tensor  # (n, 1) int64 in [0, 2]

    def uniforms(self, cfg: SceneConfig) -> list[Tensor]:
        """The seven uniform draws, shaped (views of ``uniform``)."""
        shapes = _uniform_shapes(self.heading.shape[0], cfg)
        sizes = [math.prod(shape) for shape in shapes]
        offsets = [sum(sizes[:i]) for i in range(len(sizes))]
        return [self.uniform[offset:offset + size].view(shape)
                for offset, size, shape in zip(offsets, sizes, shapes, strict=True)]


def _uniform_shapes(n: int, cfg: SceneConfig) -> tuple[tuple[int, ...], ...]:
    d, m = cfg.dim, cfg.max_obstacles
    return ((n, d), (n, _CANDIDATES, d), (n, 1), (n, 1), (n, m), (n, m), (n, m, _CANDIDATES, d))


_MASK64 = (1 << 64) - 1
#: splitmix64's increment and multipliers
_GOLDEN = 0x9E3779B97F4A7C15
_MIX1, _MIX2 = 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
#: xor-ed into a world's seed for its stream's key (the torch generator takes the seed as is)
_STREAM_SALT = 0x746F793264737061


def _signed(value: int) -> int:
    """A 64-bit pattern as the int64 that holds it (torch's integer scalars are signed)."""
    value &= _MASK64
    return value - (1 << 64) if value >> 63 else value


def _mix64(z: int) -> int:
    """splitmix64's output function on a Python int (mod 2^64)."""
    z = ((z ^ (z >> 30)) * _MIX1) & _MASK64
    z = ((z ^ (z >> 27)) * _MIX2) & _MASK64
    return z ^ (z >> 31)


def _shr(z: Tensor, bits: int) -> Tensor:
    """Logical right shift of int64 bit patterns (torch's ``>>`` is arithmetic)."""
    return (z >> bits) & ((1 << (64 - bits)) - 1)


def counter_uniforms(key: int, counter: int, count: int, device: torch.device | str = "cpu",
                     dtype: torch.dtype = torch.float32) -> Tensor:
    """(count,) uniform draws in [0, 1): draw i is splitmix64's output for the state
    ``key + golden * (counter + i + 1)`` (mod 2^64), its top 24 bits times 2^-24, exact in
    float32. The reference of ``CounterStream``; the Toy2D env's C kernel draws the same
    numbers (``toy2d_uniform_f32``), bit for bit. Int64 tensor arithmetic wraps mod 2^64 on
    every torch backend, so the bit patterns are those of unsigned 64-bit arithmetic."""
    i = torch.arange(count, dtype=torch.int64, device=device) + _signed(counter + 1)
    z = i * _signed(_GOLDEN) + _signed(key)
    z = (z ^ _shr(z, 30)) * _signed(_MIX1)
    z = (z ^ _shr(z, 27)) * _signed(_MIX2)
    z = z ^ _shr(z, 31)
    return _shr(z, 40).to(dtype) * 2.0**-24


class CounterStream:
    """A counter-based stream of uniform draws (``counter_uniforms``): the spawns' bulk draws
    in the Toy2D env. Each draw is a hash of (key, position in the stream), so the C kernel
    makes a batch of them in one pass (~1 ns a draw, where torch's Mersenne Twister takes ~7)
    and the torch path makes the same ones in a few tensor ops; ``seed`` restarts it, so the
    draws are reproducible from the seed."""

    def __init__(self, seed: int):
        self.key = 0
        self.counter = 0
        self.seed(seed)

    def seed(self, seed: int) -> None:
        """Restart the stream at the key of ``seed``."""
        self.key = _mix64((int(seed) ^ _STREAM_SALT) & _MASK64)
        self.counter = 0

    def take(self, count: int) -> int:
        """Advance the stream by ``count`` draws; returns the counter they start at."""
        start = self.counter
        self.counter = (start + count) & _MASK64
        return start

    def uniforms(self, count: int, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float32) -> Tensor:
        """The next ``count`` draws, in torch."""
        return counter_uniforms(self.key, self.take(count), count, device, dtype)


def draw_spawns(n: int, cfg: SceneConfig, generator: torch.Generator, dtype: torch.dtype,
                device: torch.device, uniforms: Callable[[int], Tensor] | None = None
                ) -> SpawnDraws:
    """The random draws ``sample_layouts`` makes for n envs (the same calls of the generator,
    in the same order, whatever the scenes). ``uniforms``: where the seven uniform draws come
    from, a function of their total count returning them flat (a ``CounterStream``'s, as the
    Toy2D env draws them); default the generator."""
    d, m = cfg.dim, cfg.max_obstacles
    shapes = _uniform_shapes(n, cfg)
    if uniforms is not None:
        flat = uniforms(sum(math.prod(shape) for shape in shapes))
        if flat.dtype != dtype or flat.device != torch.device(device):
            flat = flat.to(device=device, dtype=dtype)
    elif generator.device.type == "cpu":
        # Torch's CPU generator fills a float tensor element by element, one draw each, so
        # consecutive rand calls are one call of their total size: the same numbers, six
        # calls fewer (a respawn of a few envs is mostly fixed costs)
        flat = torch.rand(sum(math.prod(shape) for shape in shapes), generator=generator,
                          device=device, dtype=dtype)
    else:  # other generators count their calls (CUDA's Philox offsets): one call each
        flat = torch.cat([torch.rand(*shape, generator=generator, device=device,
                                     dtype=dtype).flatten() for shape in shapes])
    heading = torch.randn(n, m, d, generator=generator, device=device, dtype=dtype)
    speed = torch.rand(n, m, 1, generator=generator, device=device, dtype=dtype)
    multi_count = torch.randint(3, m + 1, (n, 1), generator=generator, device=device)
    moving_count = torch.randint(1, 4, (n, 1), generator=generator, device=device)
    static_count = torch.randint(0, 3, (n, 1), generator=generator, device=device)
    return SpawnDraws(flat, heading, speed, multi_count, moving_count, static_count)


def sample_layouts(
    scene_ids: Tensor, cfg: SceneConfig, generator: torch.Generator, dtype: torch.dtype
) -> Layout:
    """Sample one layout per env for the given scene ids; every scene's draws are made for all
    n envs and selected per env, so the random stream does not depend on the scene mix."""
    draws = draw_spawns(scene_ids.shape[0], cfg, generator, dtype, scene_ids.device)
    return layouts_from_draws(scene_ids, cfg, draws)


def layouts_from_draws(scene_ids: Tensor, cfg: SceneConfig, draws: SpawnDraws) -> Layout:
    """The layouts ``sample_layouts`` makes of its draws."""
    n, m = scene_ids.shape[0], cfg.max_obstacles
    device = scene_ids.device

    def uniform(u: Tensor, low: float = 0.0, high: float = 1.0) -> Tensor:
        return low + (high - low) * u

    u_start, u_goal, u_along, u_offset, u_static_r, u_moving_r, raw_cands = draws.uniforms(cfg)
    half = cfg.spawn_half_width
    start = uniform(u_start, low=-half, high=half)
    goal_cands = uniform(u_goal, low=-half, high=half)
    goal_sq = _squared_distance(goal_cands, start.unsqueeze(1))
    goal_ok = goal_sq >= cfg.min_goal_distance**2
    pick = torch.where(goal_ok.any(-1), _first_true(goal_ok), goal_sq.argmax(-1))
    goal = goal_cands[torch.arange(n, device=device), pick]

    # Slot 0 of single and multi: near the start-goal line, 40-60 % along, small lateral offset.
    # Along-line distance >= 0.4 * 2.0 m from start and goal exceeds the largest clearance radius.
    line = goal - start
    along = uniform(u_along, low=0.4, high=0.6)
    perp = _perpendicular(line)
    offset = uniform(u_offset, low=-0.25, high=0.25)
    near_line = start + along * line + offset * perp

    static_r = uniform(u_static_r, low=cfg.static_radius[0], high=cfg.static_radius[1])
    moving_r = uniform(u_moving_r, low=cfg.moving_radius[0], high=cfg.moving_radius[1])
    # Drawn for every env (the stream), scaled to the arena only in the envs that place them.
    heading = draws.heading
    heading = heading / torch.linalg.vector_norm(heading, dim=-1, keepdim=True).clamp_min(1e-6)
    unit_speed = draws.speed
    speed = cfg.moving_speed[0] + (cfg.moving_speed[1] - cfg.moving_speed[0]) * unit_speed
    # dynamic_fast: the same draw mapped to its own range (no draw of its own: adding a scene
    # leaves every other scene's stream as it was)
    fast = cfg.fast_moving_speed[0] + (
        cfg.fast_moving_speed[1] - cfg.fast_moving_speed[0]) * unit_speed
    multi_count, moving_count, static_count = (draws.multi_count, draws.moving_count,
                                               draws.static_count)

    slot = torch.arange(m, device=device).unsqueeze(0)
    sid = scene_ids.unsqueeze(1)
    is_single, is_multi = sid == 1, sid == 2
    is_fast = sid == SCENE_IDS["dynamic_fast"]
    is_dyn = (sid == SCENE_IDS["dynamic"]) | is_fast  # the same layouts, faster in fast
    speed = torch.where(is_fast.unsqueeze(-1), fast, speed)
    static_pos, static_ok = _place_in(
        (is_multi | is_dyn).squeeze(1), raw_cands, static_r, start, goal, cfg, cfg.clearance
    )
    moving_pos, moving_ok = _place_in(
        is_dyn.squeeze(1), raw_cands, moving_r, start, goal, cfg, cfg.moving_clearance
    )
    first_slot = (slot == 0) & (is_single | is_multi)
    pos = torch.where(first_slot.unsqueeze(-1), near_line.unsqueeze(1), static_pos)
    moving = is_dyn & (slot < moving_count)
    pos = torch.where((is_dyn & (slot < 3)).unsqueeze(-1), moving_pos, pos)
    radius = torch.where(is_dyn & (slot < 3), moving_r, static_r)
    mask = (
        (is_single & (slot == 0))
        | (is_multi & (slot < multi_count) & ((slot == 0) | static_ok))
        | (moving & moving_ok)
        | (is_dyn & (slot >= 3) & (slot < 3 + static_count) & static_ok)
    )
    velocity = torch.where(moving.unsqueeze(-1), heading * speed, torch.zeros_like(heading))
    velocity = torch.where(mask.unsqueeze(-1), velocity, torch.zeros_like(velocity))
    pos = torch.where(mask.unsqueeze(-1), pos, torch.zeros_like(pos))
    radius = torch.where(mask, radius, torch.zeros_like(radius))
    return Layout(start, goal, pos, velocity, radius, mask)


def _squared_distance(a: Tensor, b: Tensor) -> Tensor:
    """Squared distance over the last dim, as a sum of per-axis squares: a reduction over a
    dim of size 2 or 3 is slow in eager torch (the candidates' distances are a large part of
    a respawn's cost)."""
    diffs = [a[..., i] - b[..., i] for i in range(a.shape[-1])]
    total = diffs[0] * diffs[0]
    for diff in diffs[1:]:
        total = total + diff * diff
    return total


def _first_true(flags: Tensor) -> Tensor:
    """Index of the first True along the last dim (0 where none)."""
    first: Tensor = flags.to(torch.int8).argmax(-1)
    return first


def _perpendicular(v: Tensor) -> Tensor:
    """A unit vector perpendicular to each row of v (2-D: rotate; 3-D: cross with an axis)."""
    if v.shape[-1] == 2:
        perp: Tensor = torch.stack([-v[:, 1], v[:, 0]], dim=-1)
    else:
        axis = torch.zeros_like(v)
        axis[:, 2] = 1.0
        perp = torch.linalg.cross(v, axis)
    unit: Tensor = perp / torch.linalg.vector_norm(perp, dim=-1, keepdim=True).clamp_min(1e-6)
    return unit


def _place_in(
    rows: Tensor,
    raw_cands: Tensor,
    radius: Tensor,
    start: Tensor,
    goal: Tensor,
    cfg: SceneConfig,
    start_gap: float,
) -> tuple[Tensor, Tensor]:
    """``_place`` in the envs flagged by ``rows`` (n,) only, from candidates drawn in [0, 1);
    the other envs get zeros and no valid slot. Placing in every env was most of a respawn's
    cost, and a `single` or `open` episode places nothing; each env's result is that of
    placing all."""
    n, m, _, d = raw_cands.shape
    count = int(rows.sum())
    if count == n:
        return _place(raw_cands, radius, start, goal, cfg, start_gap)
    position = raw_cands.new_zeros(n, m, d)
    ok = torch.zeros(n, m, dtype=torch.bool, device=raw_cands.device)
    if count:
        sel = rows.nonzero().squeeze(1)
        position[sel], ok[sel] = _place(raw_cands[sel], radius[sel], start[sel], goal[sel], cfg,
                                        start_gap)
    return position, ok


def _place(
    raw_cands: Tensor, radius: Tensor, start: Tensor, goal: Tensor, cfg: SceneConfig,
    start_gap: float
) -> tuple[Tensor, Tensor]:
    """First candidate per slot clear of start (by ``start_gap``) and goal; (n, M, D), (n, M).

    Candidates are drawn in [0, 1) and scaled to the arena. Most slots take one of their first
    ``_HEAD`` candidates, so those are checked first and the rest only for the slots none of
    them fits: the same choice as checking all, at a fraction of the arithmetic.
    """
    arena = cfg.arena_half_width - 0.3

    def clear(raw: Tensor, radius: Tensor, start: Tensor, goal: Tensor) -> Tensor:
        """Whether each candidate (drawn in [0, 1)) is clear of start and goal."""
        cands = raw * (2 * arena) - arena
        clear_r = (radius + cfg.robot_radius).unsqueeze(-1)
        to_start = _squared_distance(cands, start.unsqueeze(-2))
        to_goal = _squared_distance(cands, goal.unsqueeze(-2))
        far_from_goal = to_goal >= (clear_r + cfg.clearance) ** 2
        return (to_start >= (clear_r + start_gap) ** 2) & far_from_goal

    fits = clear(raw_cands[:, :, :_HEAD], radius, start[:, None], goal[:, None])
    found, first = fits.any(-1), _first_true(fits)
    if not bool(found.all()):
        env, slot = (~found).nonzero(as_tuple=True)
        fits_all = clear(raw_cands[env, slot], radius[env, slot], start[env], goal[env])
        found[env, slot], first[env, slot] = fits_all.any(-1), _first_true(fits_all)
    index = first[..., None, None].expand(-1, -1, 1, raw_cands.shape[-1])
    return torch.gather(raw_cands, 2, index).squeeze(2) * (2 * arena) - arena, found
