"""The Toy2D env's step in C for float32 CPU batches: ``safety/native/toy2d.c``, bound here.

``Toy2DWorld`` runs its per-step work (``toy2d.physics_step`` and ``toy2d.observe``) and the
arithmetic of its respawns (``scenes.layouts_from_draws``, after torch has made the random
draws, so the random stream is the torch path's) through these functions by default on CPU
float32 (``native=None``): a Toy2D step is ~60 tensor operations in eager torch, and a respawn
of a few envs ~100 more, each a fixed cost of microseconds; in C each is one loop over the
envs. The kernel lives in the filter's library (``safety.native``: built once per machine
with the system compiler, cached by source hash, OpenMP, the same fallbacks), and computes
every value as the torch functions do, bit for bit (``toy2d.c`` says how; the tests in
``tests/core/envs/test_native_step.py`` hold it to that).

One value of torch's depends on its build: ``torch.linalg.vector_norm`` over 2 or 3 floats is
a sum of squares that torch's AVX2 / AVX-512 kernels fuse into multiply-adds and its default
kernel does not. ``norm_mode()`` probes torch once per process on vectors where the two
differ and the kernel follows; if torch matches neither, ``available()`` is False and the env
stays on the torch path (``unavailable_reason()`` says why).
"""

from __future__ import annotations

import ctypes
import threading
from typing import NamedTuple

import torch
from torch import Tensor

from parallelcbf_core.envs.scenes import (
    _CANDIDATES,
    SCENE_IDS,
    CounterStream,
    SceneConfig,
    SpawnDraws,
)
from parallelcbf_core.safety import native

#: Below this many envs per thread a call runs on the calling thread alone.
PARALLEL_MIN_ENVS = 8192
#: Obstacle slots and dimensions the kernel holds.
MAX_SLOTS = 64
DIMS = (2, 3)

_lock = threading.Lock()
_mode: int | None = None
_reason: str | None = None

Tensors = tuple[Tensor, ...]


class LayoutConsts(ctypes.Structure):
    """``toy2d.c``'s ``LayoutConsts``: the scenes' constants as ``layouts_from_draws`` rounds
    them (a Python float to float32, after the arithmetic between Python floats in double)."""

    _fields_ = [(name, ctypes.c_float) for name in (
        "spawn_low", "spawn_span", "along_low", "along_span", "offset_low", "offset_span",
        "static_low", "static_span", "moving_low", "moving_span", "speed_low", "speed_span",
        "fast_low", "fast_span", "min_goal_sq", "arena2", "arena", "robot_radius", "clearance",
        "moving_clearance")] + [("fused", ctypes.c_int32)]


def layout_consts(cfg: SceneConfig, fused: int) -> LayoutConsts:
    """The constants of ``cfg``'s layouts (``scenes.layouts_from_draws``)."""
    half, arena = cfg.spawn_half_width, cfg.arena_half_width - 0.3

    def span(low: float, high: float) -> tuple[float, float]:
        return low, high - low

    return LayoutConsts(
        *span(-half, half), *span(0.4, 0.6), *span(-0.25, 0.25), *span(*cfg.static_radius),
        *span(*cfg.moving_radius), *span(*cfg.moving_speed), *span(*cfg.fast_moving_speed),
        cfg.min_goal_distance**2, 2 * arena, arena, cfg.robot_radius, cfg.clearance,
        cfg.moving_clearance, fused)


def _probe_vectors(d: int) -> Tensor:
    """Rows of d floats whose norm rounds differently fused and unfused (some of them)."""
    gen = torch.Generator().manual_seed(20261222 + d)
    return (torch.randn(512, d, generator=gen) * 3).contiguous()


def norm_mode() -> int | None:
    """1 where torch's ``vector_norm`` over the last dim is a fused multiply-add sum, 0 where
    it is a plain one, None where it is neither (or the kernel is unavailable)."""
    global _mode, _reason
    if _mode is not None:  # probed already (the step's fast path: no lock)
        return _mode
    with _lock:
        if _mode is not None or _reason is not None:
            return _mode
        lib = native.library()
        if lib is None:
            _reason = native.unavailable_reason()
            return None
        modes = []
        for d in DIMS:
            x = _probe_vectors(d)
            expected = torch.linalg.vector_norm(x, dim=-1)
            fits = []
            for fused in (1, 0):
                got = torch.empty(x.shape[0])
                lib.toy2d_norms_f32(x.shape[0], d, fused, x.data_ptr(), got.data_ptr())
                if torch.equal(got, expected):
                    fits.append(fused)
            modes.append(fits[0] if fits else None)
        if modes[0] is None or modes[0] != modes[1]:
            _reason = "torch's vector_norm rounds as neither form of the kernel's norm"
            return None
        _mode = modes[0]
        return _mode


def available() -> bool:
    """Whether the env kernel can run here (built, loaded, and its norm matches torch's)."""
    return norm_mode() is not None


def unavailable_reason() -> str | None:
    """Why ``available()`` is False; None when it is True."""
    norm_mode()
    return _reason


def supports(num_obstacles: int, dim: int) -> bool:
    """Whether the kernel holds this many obstacle slots in this dimension."""
    return 1 <= num_obstacles <= MAX_SLOTS and dim in DIMS


def _threads(n: int) -> int:
    """Threads for a batch of n envs: torch's count, where the OpenMP team may be used."""
    threads = min(torch.get_num_threads(), n // PARALLEL_MIN_ENVS)
    return threads if threads > 1 and native.openmp_team() else 1


#: the kernel's output tensors, reused once no one holds them (the filter's kernel shares it)
Recycler = native.Recycler


def _ptr(t: Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


class Step(NamedTuple):
    """``physics``'s answer: ``physics_step``'s outputs (``h_hard_min`` None unless asked
    for), the envs per ``TerminationReason`` code, and the extras asked for (else None): the
    observation of the next state, the gymnasium flags (done, terminated, truncated) and the
    ended envs, ascending (int64); ``kept`` and ``kept_h_min``: the envs not ``idle`` and
    the smallest ``h_hard`` among them (``amin``'s: NaN wins; +inf where none is kept)."""

    outputs: Tensors
    counts: list[int]
    obs: Tensor | None
    flags: tuple[Tensor, Tensor, Tensor, Tensor] | None
    obs_copy: Tensor | None = None
    kept: int = 0
    kept_h_min: float = float("inf")


def physics(position: Tensor, velocity: Tensor, goal: Tensor, obstacle_position: Tensor,
            obstacle_velocity: Tensor, obstacle_radius: Tensor, obstacle_mask: Tensor,
            t: Tensor, action: Tensor, arena_low: Tensor, arena_high: Tensor,
            robot_radius: float, dt: float, accel_limit: float, max_steps: int,
            goal_radius: float, recycler: Recycler | None = None, observe: bool = False,
            flags: bool = False, observe_twice: bool = False, idle: Tensor | None = None,
            h_min: bool = True) -> Step:
    """``toy2d.physics_step`` in the kernel (same arguments, the module's constants passed in;
    a non-finite action entry counts as 0, as ``batched.as_action`` makes it), its output
    tensors from ``recycler`` (default: fresh ones); with ``observe``,
    also ``toy2d.observe`` of the next state (true obstacles; with ``observe_twice`` into a
    second tensor too), with ``flags`` the flags of the reasons, in the same pass, and always
    the smallest ``h_hard`` of the envs not ``idle`` ((N,) bool; ``h_min=False``: without
    the (N,) tensor of every env's)."""
    lib = native._loaded()
    mode = norm_mode()
    assert mode is not None
    n, d = position.shape
    m = obstacle_position.shape[1]
    inputs = [x.contiguous() for x in (position, velocity, goal, obstacle_position,
                                       obstacle_velocity, obstacle_radius, obstacle_mask, t,
                                       action, arena_low, arena_high)]
    empty, rows = (torch.empty, native.fresh_rows) if recycler is None else (recycler.empty,
                                                                             recycler.rows)
    # tensors of one shape and dtype come as rows of one (the fewer buffers to recycle)
    robots, obstacles = rows(2, n, d), rows(2, n, m, d)
    bools = rows(5 if flags else 2, n, dtype=torch.bool)
    outputs = (robots[0], robots[1], obstacles[0], obstacles[1],
               empty(n, dtype=torch.int32), empty(n), empty(n, dtype=torch.long), bools[0],
               bools[1], empty(n) if h_min else None)
    width = 3 * d + (2 * d + 2) * m
    obs = empty(n, width) if observe else None
    obs_copy = empty(n, width) if observe and observe_twice else None
    flag_tensors = ((bools[2], bools[3], bools[4], empty(n, dtype=torch.long))
                    if flags else None)
    idle_mask = None if idle is None else idle.contiguous()
    threads = _threads(n)
    counts = (ctypes.c_int64 * (5 * threads))()
    summary = (ctypes.c_double * 2)()
    ended = int(lib.toy2d_physics_f32(
        0, n, threads, m, d, mode, *(x.data_ptr() for x in inputs), robot_radius, dt,
        0.5 * dt * dt, accel_limit, max_steps, goal_radius,
        *(_ptr(x) for x in outputs), counts, _ptr(obs), _ptr(obs_copy),
        *((None,) * 4 if flag_tensors is None else (x.data_ptr() for x in flag_tensors)),
        _ptr(idle_mask), summary))
    if ended < 0:
        raise ValueError(f"the env kernel cannot step M = {m} obstacles in D = {d}")
    if flag_tensors is not None:
        done, terminated, truncated, ended_envs = flag_tensors
        flag_tensors = (done, terminated, truncated, ended_envs[:ended])
    per_code = ([sum(counts[c::5]) for c in range(5)] if threads > 1 else
                [counts[0], counts[1], counts[2], counts[3], counts[4]])
    return Step(outputs, per_code, obs, flag_tensors, obs_copy,  # type: ignore[arg-type]
                int(summary[0]), summary[1])


def observe(position: Tensor, velocity: Tensor, goal: Tensor, obstacle_position: Tensor,
            obstacle_velocity: Tensor, obstacle_radius: Tensor, obstacle_mask: Tensor,
            robot_radius: float, rows: Tensor | None = None, out: Tensor | None = None,
            out_rows: Tensor | None = None, recycler: Recycler | None = None) -> Tensor:
    """``toy2d.observe`` in the kernel: of every env, or of the envs ``rows`` (int64); into
    ``out`` (rows ``out_rows``, or in order) when given, else an (N or len(rows), obs_dim)
    tensor from ``recycler`` (default: a fresh one)."""
    lib = native._loaded()
    n, d = position.shape
    m = obstacle_position.shape[1]
    count = n if rows is None else int(rows.numel())
    width = 3 * d + (2 * d + 2) * m
    if out is None:
        out = (torch.empty if recycler is None else recycler.empty)(count, width)
    elif (out.dtype != torch.float32 or out.dim() != 2 or out.shape[1] != width
          or not out.is_contiguous() or (out_rows is None and out.shape[0] < count)):
        raise ValueError(f"out must be a contiguous float32 (*, {width}) tensor, got "
                         f"{out.dtype} {tuple(out.shape)}")
    inputs = [x.contiguous() for x in (position, velocity, goal, obstacle_position,
                                       obstacle_velocity, obstacle_radius, obstacle_mask)]
    index = None if rows is None else rows.to(torch.long).contiguous()
    out_index = None if out_rows is None else out_rows.to(torch.long).contiguous()
    status = lib.toy2d_observe_f32(0, count, _threads(count), m, d, _ptr(index),
                                   _ptr(out_index), *(x.data_ptr() for x in inputs),
                                   robot_radius, out.data_ptr())
    if status < 0:
        raise ValueError(f"the env kernel cannot observe M = {m} obstacles in D = {d}")
    return out


def horizon(t: Tensor, max_steps: int, recycler: Recycler | None = None) -> Tensor:
    """``max_steps - t`` of the (N,) int32 step counts ``t`` in the kernel (the same int32
    values as torch's, overflow included), into a tensor from ``recycler`` (default: a
    fresh one)."""
    out = (torch.empty if recycler is None else recycler.empty)(t.shape[0], dtype=torch.int32)
    native._loaded().toy2d_horizon_i32(t.shape[0], max_steps, t.contiguous().data_ptr(),
                                       out.data_ptr())
    return out


def uniforms(stream: CounterStream, count: int) -> Tensor:
    """``stream.uniforms(count)`` in the kernel (float32, the same numbers bit for bit)."""
    out = torch.empty(count)
    native._loaded().toy2d_uniform_f32(stream.key, stream.take(count), count, out.data_ptr())
    return out


def place_layouts(rows: Tensor, scene_ids: Tensor, draws: SpawnDraws, consts: LayoutConsts,
                  state: Tensors, derived: Tensors | None, arena_low: Tensor,
                  arena_high: Tensor, scene_id: Tensor, t: Tensor) -> int:
    """``scenes.layouts_from_draws`` of ``draws`` for the envs ``rows`` (int64), written in
    place into ``state`` = (position, velocity, goal, obstacle_position, obstacle_velocity,
    obstacle_radius, obstacle_mask), the world's (N, ...) tensors, into ``derived`` =
    (clearance radii, reflection box low, high) when given, and the rows' ``scene_id``
    (int64) and step count ``t`` (int32, set to 0). Returns how many of the rows have
    a moving obstacle outside ``dynamic_fast`` (the spawns to certify)."""
    lib = native._loaded()
    n = int(rows.numel())
    m, d = state[3].shape[1], state[3].shape[2]
    for x in (*state, *(derived or ()), scene_id, t):
        if not x.is_contiguous():
            raise ValueError("place_layouts writes into contiguous tensors only")
    inputs = [x.contiguous() for x in (rows.to(torch.long), scene_ids.to(torch.long), *draws)]
    # the seven uniform draws, at their offsets in the flat tensor (``SpawnDraws``)
    sizes = (n * d, n * _CANDIDATES * d, n, n, n * m, n * m)
    offsets = [sum(sizes[:i]) for i in range(len(sizes) + 1)]
    uniform = inputs[2]
    if uniform.dtype != torch.float32 or uniform.numel() != offsets[-1] + n * m * _CANDIDATES * d:
        raise ValueError("draws.uniform does not hold the draws of these envs")
    base = uniform.data_ptr()
    draw_ptrs = [*(base + 4 * offset for offset in offsets), *(x.data_ptr() for x in inputs[3:])]
    low, high = arena_low.contiguous(), arena_high.contiguous()
    derived_ptrs = [None, None, None] if derived is None else [x.data_ptr() for x in derived]
    status = int(lib.toy2d_layouts_f32(
        n, m, d, ctypes.byref(consts), inputs[0].data_ptr(), inputs[1].data_ptr(), *draw_ptrs,
        *(x.data_ptr() for x in state), *derived_ptrs, low.data_ptr(), high.data_ptr(),
        scene_id.data_ptr(), t.data_ptr()))
    if status < 0:
        raise ValueError(f"the env kernel cannot lay out M = {m} obstacles in D = {d}")
    return status


def spawn(rows: Tensor, scene_ids: Tensor | None, scene: int, stream: CounterStream,
          consts: LayoutConsts, state: Tensors, derived: Tensors | None, arena_low: Tensor,
          arena_high: Tensor, scene_id: Tensor, t: Tensor, obs: Tensor | None = None,
          robot_radius: float = 0.0) -> int:
    """``place_layouts`` of ``scenes.draw_spawns(len(rows), ..., uniforms=stream.uniforms)``
    in one call: the kernel makes each draw of the stream where the layout uses it (the same
    numbers, at the same positions of the stream) and advances ``stream`` by the spawn's
    draws (``scenes.spawn_draw_count``). ``scene_ids`` (int64, one per row), or None: every
    row's scene is ``scene``. With ``obs`` (a contiguous float32 (N, obs_dim) tensor), the
    new rows are then observed into their rows of it (``observe`` with ``robot_radius``, the
    true obstacles), in the same call. Arguments and answer otherwise ``place_layouts``'s."""
    lib = native._loaded()
    n = int(rows.numel())
    m, d = state[3].shape[1], state[3].shape[2]
    for x in (*state, *(derived or ()), scene_id, t, *(() if obs is None else (obs,))):
        if not x.is_contiguous():
            raise ValueError("spawn writes into contiguous tensors only")
    if obs is not None and (obs.dtype != torch.float32 or obs.dim() != 2
                            or obs.shape[1] != 3 * d + (2 * d + 2) * m):
        raise ValueError(f"obs must be a float32 (N, {3 * d + (2 * d + 2) * m}) tensor, got "
                         f"{obs.dtype} {tuple(obs.shape)}")
    index = rows if rows.dtype == torch.long and rows.is_contiguous() else \
        rows.to(torch.long).contiguous()
    ids = None if scene_ids is None else scene_ids.to(torch.long).contiguous()
    counter = stream.take(int(lib.toy2d_spawn_draws(n, m, d)))
    derived_ptrs = [None, None, None] if derived is None else [x.data_ptr() for x in derived]
    status = int(lib.toy2d_spawn_f32(
        n, m, d, ctypes.byref(consts), stream.key, counter, index.data_ptr(), _ptr(ids), scene,
        *(x.data_ptr() for x in state), *derived_ptrs, arena_low.data_ptr(),
        arena_high.data_ptr(), scene_id.data_ptr(), t.data_ptr(), _ptr(obs), robot_radius))
    if status < 0:
        raise ValueError(f"the env kernel cannot lay out M = {m} obstacles in D = {d}")
    return status


#: the scene ids toy2d.c's layouts know
_KERNEL_SCENES = {"open": 0, "single": 1, "multi": 2, "dynamic": 3, "dynamic_fast": 4}
if SCENE_IDS != _KERNEL_SCENES:  # pragma: no cover (a new scene needs the kernel taught it)
    raise ImportError(f"toy2d.c's layouts know the scenes {_KERNEL_SCENES}, not {SCENE_IDS}")
