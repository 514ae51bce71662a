"""The float32 CPU kernel of ``DualBarrierCBF``: ``dual_barrier.c``, compiled once per machine.

The batched torch path is bound by the number of tensor operations it issues, not by
arithmetic; the kernel runs the same algorithm in registers (per env; with one obstacle in the
plane, the corrected envs 16 at a time across vector lanes, with the same answers bit for bit)
and is what the filter uses on CPU float32 by default. It is built with the system C compiler
(``$CC``, else ``cc``) into ``$PARALLELCBF_CACHE_DIR`` (default ``~/.cache/parallelcbf``),
keyed by the SHA-256 of its source and flags, and written atomically so concurrent processes
cannot see a half-written library; processes that start at once (test workers, Dask workers)
take turns on a lock file beside it, so the first compiles (about 30 s of CPU) and the others
load its library. Without a compiler, or with ``PARALLELCBF_NATIVE=0``,
``available()`` is False and the filter stays on the torch path; ``unavailable_reason()`` says
why.

A batch is split across ``torch.get_num_threads()`` threads. The kernel is built with OpenMP
where the compiler has it, and then runs on the process's OpenMP runtime: torch's own (its
``libgomp.so.1`` is loaded first, and the kernel's dependency resolves to it), so torch's warm
thread team does the work instead of spinning beside it (on threads of another pool, a call
right after a torch op took 1.7x as long). Without OpenMP, or in a forked child (whose inherited
OpenMP team has no threads), Python threads run the slices (ctypes releases the GIL).
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import functools
import hashlib
import operator
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from itertools import pairwise
from pathlib import Path
from typing import Any, NamedTuple

import torch
from torch import Tensor

from parallelcbf_core.safety.validation import raise_motion_errors
from parallelcbf_core.types import SafetyState

SOURCE = Path(__file__).with_name("dual_barrier.c")
#: Every source compiled into the library: the static filter, the backup gate and the Toy2D
#: env's step (``toy2d.c``, bound in ``envs.native_step``).
SOURCES = (SOURCE, Path(__file__).with_name("backup.c"), Path(__file__).with_name("toy2d.c"))
#: No -ffast-math and no FMA contraction: the kernel's float32 barrier values must round as
#: eager torch's do. (-fno-math-errno and -fno-trapping-math change no result; they let the
#: obstacle loops vectorise.)
CFLAGS = ("-O3", "-std=c11", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math",
          "-fno-math-errno", "-fno-trapping-math")
#: Tried first; a compiler without OpenMP builds the kernel without it.
OPENMP_FLAGS = ("-fopenmp",)
#: Barrier rows the kernel holds per env, 2 (M + 2 D); more obstacle slots use the torch path.
MAX_ROWS = 256
#: Envs the kernel checks at once across SIMD lanes (its LANES): threads get whole blocks.
LANES = 16
#: Below this many envs a call runs on the calling thread (threads cost more than they save).
PARALLEL_MIN_ENVS = 4096

_lock = threading.Lock()
_library: ctypes.CDLL | None = None
_reason: str | None = None
#: The process that loaded the kernel: only it may use the OpenMP entry (a forked child's
#: OpenMP runtime is a copy whose team threads do not exist).
_loaded_pid: int | None = None
#: Whether the loaded kernel was built with OpenMP.
_openmp = False
#: Thread pools by (process id, size): a forked child must not inherit its parent's pool, whose
#: threads it does not have.
_pools: dict[tuple[int, int], ThreadPoolExecutor] = {}


class NativeResult(NamedTuple):
    """The kernel's answer; ``invalid_envs`` > 0 means some state value is NaN/inf or a radius
    is negative (the caller raises, naming the field)."""

    action: Tensor
    intervened: Tensor
    fallback: Tensor
    h_hard: Tensor
    h_soft: Tensor
    invalid_envs: int
    #: how many envs intervened and how many fell back, as the kernel counted them while it
    #: filtered (None where they were not counted)
    flag_counts: tuple[int, int] | None = None


def supports(num_obstacles: int, dim: int) -> bool:
    """Whether the kernel holds this many barrier rows per env."""
    return 2 * (num_obstacles + 2 * dim) <= MAX_ROWS


def cache_dir() -> Path:
    """Where compiled kernels are kept."""
    configured = os.environ.get("PARALLELCBF_CACHE_DIR")
    if configured:
        return Path(configured)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "parallelcbf"


def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "cc"))


def _cpu_flags() -> tuple[str, ...]:
    """``-mavx2`` where this CPU has AVX2 (the obstacle loops run 8 floats wide and the
    obstacle slots are gathered into lanes with AVX2 gathers: about 30 % fewer instructions,
    the same results), with ``-mfma`` where it has FMA too; nothing elsewhere. Part of the
    cache key, so a cache shared between machines never hands one a library its CPU cannot
    run."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return ()
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:
        return ()
    flags = next((line.split(":", 1)[1].split() for line in cpuinfo.splitlines()
                  if line.startswith("flags")), [])
    if "avx2" not in flags:
        return ()
    # -mfma for the explicit fmaf() of toy2d.c (a libm call without it); -ffp-contract=off
    # keeps the compiler from fusing anything else
    return ("-mavx2", "-mfma") if "fma" in flags else ("-mavx2",)


def _build(compiler: str) -> Path:
    """The compiled library, from the cache or built into it (the user's temp dir when the
    cache directory cannot be written); with OpenMP if the compiler has it."""
    try:
        return _build_with(cache_dir(), compiler)
    except PermissionError:
        return _build_with(Path(tempfile.gettempdir()) / f"parallelcbf-{os.getuid()}", compiler)


def _build_with(directory: Path, compiler: str) -> Path:
    flags = (*CFLAGS, *_cpu_flags())
    try:
        return _build_in(directory, compiler, (*flags, *OPENMP_FLAGS))
    except PermissionError:
        raise
    except OSError:  # a compiler without OpenMP
        return _build_in(directory, compiler, flags)


def _build_in(directory: Path, compiler: str, flags: tuple[str, ...]) -> Path:
    source = b"".join(path.read_bytes() for path in SOURCES)
    key = hashlib.sha256(source + " ".join((compiler, *flags)).encode()).hexdigest()[:16]
    target = directory / f"dual_barrier-{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with _build_lock(target):
        if target.exists():  # another process built it while this one waited
            return target
        _compile(compiler, flags, target)
    return target


@contextlib.contextmanager
def _build_lock(target: Path) -> Iterator[None]:
    """An exclusive lock on ``<target>.lock`` for the duration of one build (released by the
    kernel if the process dies). Where the file system has no locks, no lock: the atomic
    rename still keeps every reader from a half-written library."""
    try:
        handle = open(target.with_name(target.name + ".lock"), "a")  # noqa: SIM115
    except OSError:
        yield
        return
    with handle:
        with contextlib.suppress(OSError):
            fcntl.flock(handle, fcntl.LOCK_EX)
        yield  # closing the file releases the lock


def _compile(compiler: str, flags: tuple[str, ...], target: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=target.parent, suffix=".so.tmp")
    os.close(fd)
    try:
        proc = subprocess.run(
            [compiler, *flags, *(str(path) for path in SOURCES), "-o", tmp, "-lm"],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            raise OSError(f"{compiler} failed: {proc.stderr.strip()[-500:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _declare(lib: ctypes.CDLL) -> None:
    fn = lib.dual_barrier_filter_f32
    i64, i32, f64, ptr = ctypes.c_int64, ctypes.c_int, ctypes.c_double, ctypes.c_void_p
    fn.restype = i64
    fn.argtypes = [i64, i64, i32, i32, i32, *([ptr] * 9), i32, ptr, f64, f64, f64, i32, f64,
                   *([ptr] * 6)]
    gate = lib.backup_gate_f32
    gate.restype = i64
    gate.argtypes = [i64, i64, i32, i32, i32, *([ptr] * 8), ptr, ptr, i32, ptr, ptr, i32, ptr,
                     i32, i64, i64, ptr, f64, f64, i32, f64, f64, ptr, i32, i32,
                     *([ptr] * 7), f64, *([ptr] * 8)]
    scan = lib.backup_any_nonzero_f32
    scan.restype = i64
    scan.argtypes = [i64, ptr]
    cut = lib.backup_split_f32
    cut.restype = i64
    cut.argtypes = [i64, i32, i32, *([ptr] * 4)]
    lib.dual_barrier_openmp.restype = i32
    lib.dual_barrier_openmp.argtypes = []
    qp = lib.dual_barrier_box_qp
    qp.restype = i64
    qp.argtypes = [i64, i32, i32, ptr, ptr, ptr, f64, f64, ptr, ptr]
    norms = lib.toy2d_norms_f32
    norms.restype = i64
    norms.argtypes = [i64, i32, i32, ptr, ptr]
    physics = lib.toy2d_physics_f32
    physics.restype = i64
    physics.argtypes = [i64, i64, i32, i32, i32, i32, *([ptr] * 11), f64, f64, f64, f64, i32,
                        f64, *([ptr] * 19)]
    observe = lib.toy2d_observe_f32
    observe.restype = i64
    observe.argtypes = [i64, i64, i32, i32, i32, *([ptr] * 9), f64, ptr]
    uniform = lib.toy2d_uniform_f32
    uniform.restype = i64
    uniform.argtypes = [ctypes.c_uint64, ctypes.c_uint64, i64, ptr]
    layouts = lib.toy2d_layouts_f32
    layouts.restype = i64
    layouts.argtypes = [i64, i32, i32, *([ptr] * 29)]
    spawn = lib.toy2d_spawn_f32
    spawn.restype = i64
    spawn.argtypes = [i64, i32, i32, ptr, ctypes.c_uint64, ctypes.c_uint64, ptr, ptr, i64,
                      *([ptr] * 15), f64]
    horizon = lib.toy2d_horizon_i32
    horizon.restype = i64
    horizon.argtypes = [i64, ctypes.c_int32, ptr, ptr]
    draws = lib.toy2d_spawn_draws
    draws.restype = i64
    draws.argtypes = [i64, i32, i32]


def library() -> ctypes.CDLL | None:
    """The loaded kernel, building it on first use; None if it cannot be had."""
    global _library, _reason, _loaded_pid, _openmp
    loaded = _library
    if loaded is not None:  # (set once, under the lock: no need to take it again)
        return loaded
    with _lock:
        if _library is not None or _reason is not None:
            return _library
        if os.environ.get("PARALLELCBF_NATIVE", "1") == "0":
            _reason = "disabled by PARALLELCBF_NATIVE=0"
            return None
        compiler = _compiler()
        if compiler is None:
            _reason = f"no C compiler ({os.environ.get('CC', 'cc')!r} not found)"
            return None
        try:
            lib = ctypes.CDLL(str(_build(compiler)))
            _declare(lib)
        except OSError as exc:
            _reason = f"could not build the kernel: {exc}"
            return None
        _library = lib
        _loaded_pid = os.getpid()
        _openmp = bool(lib.dual_barrier_openmp())
        return lib


def available() -> bool:
    """Whether the kernel is built (or can be) and loaded."""
    return library() is not None


def unavailable_reason() -> str | None:
    """Why ``available()`` is False; None when it is True."""
    library()
    return _reason


def openmp_team() -> bool:
    """Whether a kernel call may run on the OpenMP team (the kernel has OpenMP and this is the
    process that loaded it, not a forked child)."""
    return library() is not None and _openmp and os.getpid() == _loaded_pid


def _pool(threads: int) -> ThreadPoolExecutor:
    key = (os.getpid(), threads)
    if key not in _pools:
        _pools[key] = ThreadPoolExecutor(threads, thread_name_prefix="parallelcbf-filter")
    return _pools[key]


class Recycler:
    """Output tensors of a kernel, reused once nothing but the recycler holds them (the
    Toy2D env's step, ``envs.native_step``, and the filter's answers, ``dual_barrier_filter``).

    A step hands out fresh tensors (the next state, the observation, reward, flags; the
    filter's action, flags and barriers): the caller may keep any of them. Fresh multi-megabyte
    tensors cost page faults: glibc returns the freed heap top to the system between steps and
    every page of the next step's outputs faults in again (on the 2-core VM the benchmarks ran
    on, 65,536 envs stepped in 30 ms instead of 7 for that alone). So ``empty`` hands out a
    tensor it made before when no Python reference, no other tensor (a view, an autograd
    graph's saved tensor) and no storage object or array export holds it any more, and a
    fresh one otherwise; its contents are overwritten by the kernel, its version counter
    bumped. ``depth`` tensors are kept per
    shape and dtype (a step's outputs are still held during the next one: the caller's
    variables, the wrapper's last observation, the world's last flags). Each kept tensor keeps
    its storage object beside it, so the check is four integer reads (~0.2 us).
    """

    def __init__(self, depth: int = 8):
        self.depth = depth
        #: per (shape, dtype): [tensor, its storage object, the storage's handle]
        self._held: dict[tuple[tuple[int, ...], torch.dtype], list[list[Any]]] = {}
        #: per (count, shape, dtype): [buffer, its rows, its storage object, its handle]
        self._rows: dict[tuple[int, tuple[int, ...], torch.dtype], list[list[Any]]] = {}

    def empty(self, *shape: int, dtype: torch.dtype = torch.float32) -> Tensor:
        key = (shape, dtype)
        held = self._held.get(key)
        if held is None:
            held = self._held[key] = []
        if _KEPT is not None:
            refs, uses, storage_refs, storage_uses = _KEPT
            for entry in held:
                # the Python references first: they rule out a held tensor cheaply
                tensor = entry[0]
                if (sys.getrefcount(tensor) == refs and tensor._use_count() == uses
                        and sys.getrefcount(entry[1]) == storage_refs
                        and _storage_use_count(entry[2]) == storage_uses):
                    _increment_version((tensor,))
                    return tensor  # type: ignore[no-any-return]
        tensor = torch.empty(shape, dtype=dtype)
        if _KEPT is not None:
            if len(held) >= self.depth:
                held.pop(0)
            storage = tensor.untyped_storage()
            held.append([tensor, storage, storage._cdata])
        return tensor

    def rows(self, count: int, *shape: int, dtype: torch.dtype = torch.float32
             ) -> tuple[Tensor, ...]:
        """``empty(count, *shape).unbind()``: ``count`` tensors of ``shape``, the rows of one
        buffer (the fewer to recycle), handed out again together, as the same tensors, once
        nothing but the recycler holds any of them or the buffer (making the views afresh
        costs more than the check)."""
        key = (count, shape, dtype)
        held = self._rows.get(key)
        if held is None:
            held = self._rows[key] = []
        baseline = _rows_baseline(count)
        if baseline is not None:
            for entry in held:
                if tuple(_rows_reading(entry)) == baseline:
                    _increment_version(entry[1])
                    return entry[1]  # type: ignore[no-any-return]
        base = torch.empty((count, *shape), dtype=dtype)
        views = base.unbind()
        if baseline is not None:
            if len(held) >= self.depth:
                held.pop(0)
            storage = base.untyped_storage()
            held.append([base, views, storage, storage._cdata])
        return views


def _kept_baseline() -> tuple[int, int, int, int] | None:
    """What ``Recycler.empty`` reads of a kept tensor that nothing else holds (its Python
    references, its uses, its storage object's Python references, the storage's uses); None
    where this torch has no way to tell (then nothing is recycled)."""
    try:
        tensor = torch.empty(1)
        storage = tensor.untyped_storage()
        entry = [tensor, storage, storage._cdata]
        del tensor, storage
        held: list[list[Any]] = [entry]
        for kept in held:
            t = kept[0]
            found = (sys.getrefcount(t), t._use_count(), sys.getrefcount(kept[1]),
                     _storage_use_count(kept[2]))
            del t
            return found
    except (AttributeError, RuntimeError, TypeError):  # pragma: no cover (another torch)
        return None
    return None  # pragma: no cover


def _no_storage_count(cdata: int) -> int:  # pragma: no cover (another torch)
    raise AttributeError("this torch cannot count a storage's uses")


_storage_use_count: Callable[[int], int] = getattr(torch._C, "_storage_Use_Count",
                                                   _no_storage_count)
#: ``torch.autograd.graph.increment_version`` of a sequence of tensors, without its frame
_increment_version: Callable[[Sequence[Tensor]], None] = getattr(
    torch._C, "_increment_version", torch.autograd.graph.increment_version)
_KEPT = _kept_baseline()


def fresh_rows(count: int, *shape: int, dtype: torch.dtype = torch.float32
               ) -> tuple[Tensor, ...]:
    """``Recycler.rows`` without a recycler: the rows of a new buffer."""
    return torch.empty((count, *shape), dtype=dtype).unbind()


def _rows_reading(entry: list[Any]) -> list[int]:
    """What ``Recycler.rows`` reads of a kept entry (``[buffer, rows, storage, handle]``):
    the Python references and uses of the buffer, its storage object and storage, and of
    each row."""
    base, views, storage, handle = entry
    reading = [sys.getrefcount(base), base._use_count(), sys.getrefcount(storage),
               _storage_use_count(handle)]
    for view in views:
        reading.append(sys.getrefcount(view))
        reading.append(view._use_count())
    return reading


@functools.cache
def _rows_baseline(count: int) -> tuple[int, ...] | None:
    """``_rows_reading`` of an entry of ``count`` rows that nothing else holds; None where
    this torch cannot tell (then nothing is recycled)."""
    if _KEPT is None:  # pragma: no cover (another torch)
        return None
    base = torch.empty(count, 1)
    views = base.unbind()
    storage = base.untyped_storage()
    held = [[base, views, storage, storage._cdata]]
    del base, views, storage
    return tuple(_rows_reading(held[0]))


def dual_barrier_filter(
    position: Tensor,
    velocity: Tensor,
    obstacle_position: Tensor,
    obstacle_velocity: Tensor,
    obstacle_radius: Tensor,
    obstacle_mask: Tensor,
    arena_low: Tensor,
    arena_high: Tensor,
    nominal: Tensor,
    accel_limit: float,
    dt: float,
    gamma: float,
    refinements: int,
    feas_tol: float,
    obstacle_planar: Tensor | None = None,
    recycler: Recycler | None = None,
) -> NativeResult:
    """Run the kernel on a float32 CPU batch (shapes as ``SafetyState``; arena bounds (D,) or
    (N, D); ``nominal`` (N, D) float32; ``obstacle_planar`` (N, M) bool or None); the answer's
    tensors from ``recycler`` (default: fresh ones)."""
    lib = library()
    if lib is None:
        raise RuntimeError(f"the native filter kernel is unavailable: {_reason}")
    n, d = position.shape
    m = obstacle_position.shape[1]
    if not supports(m, d):
        raise ValueError(f"the native kernel holds at most {MAX_ROWS} barrier rows, got M = {m}")
    inputs = [t.contiguous() for t in (position, velocity, obstacle_position, obstacle_velocity,
                                       obstacle_radius, obstacle_mask, arena_low, arena_high,
                                       nominal)]
    arena_stride = d if inputs[6].dim() == 2 else 0
    if inputs[7].dim() != inputs[6].dim():
        inputs[6], inputs[7] = (x.expand(n, d).contiguous() for x in inputs[6:8])
        arena_stride = d
    empty, rows = (torch.empty, fresh_rows) if recycler is None else (recycler.empty,
                                                                      recycler.rows)
    action = empty(n, d, dtype=torch.float32)
    # the two flags and the two barriers as rows of one buffer each (fewer to recycle)
    intervened, fallback = rows(2, n, dtype=torch.bool)
    h_hard, h_soft = rows(2, n, dtype=torch.float32)
    pointers: list[int | None] = [t.data_ptr() for t in inputs[:8]]
    if obstacle_planar is not None:
        planar = obstacle_planar.contiguous()  # kept alive beside the call
        pointers.insert(6, planar.data_ptr())
    else:
        pointers.insert(6, None)
    outputs = [t.data_ptr() for t in (action, intervened, fallback, h_hard, h_soft)]

    args = (m, d, *pointers, arena_stride, inputs[8].data_ptr(), accel_limit, dt, gamma,
            refinements, feas_tol, *outputs)

    def run(start: int, end: int, threads: int = 1) -> tuple[int, int, int]:
        counts = (ctypes.c_int64 * 2)()
        invalid = int(lib.dual_barrier_filter_f32(start, end, threads, *args, counts))
        return invalid, counts[0], counts[1]

    threads = max(1, min(torch.get_num_threads(), n // (PARALLEL_MIN_ENVS // 2)))
    if n < PARALLEL_MIN_ENVS or threads == 1:
        invalid, intervened_count, fallback_count = run(0, n)
    elif _openmp and os.getpid() == _loaded_pid:
        invalid, intervened_count, fallback_count = run(0, n, threads)
    else:  # slices of whole blocks of LANES envs
        blocks = -(-n // LANES)
        bounds = [blocks * k // threads * LANES for k in range(threads + 1)]
        bounds[-1] = n
        jobs = [_pool(threads).submit(run, lo, hi) for lo, hi in pairwise(bounds)]
        results = [job.result() for job in jobs]
        verdicts = [r[0] for r in results]
        invalid = min(verdicts) if min(verdicts) < 0 else sum(verdicts)
        intervened_count, fallback_count = (sum(r[k] for r in results) for k in (1, 2))
    if invalid == -2:
        raise MemoryError("the native filter kernel could not allocate its working block")
    if invalid < 0:
        raise ValueError(f"the native kernel cannot filter M = {m} obstacles in D = {d}")
    return NativeResult(action, intervened, fallback, h_hard, h_soft, invalid,
                        (intervened_count, fallback_count))


#: ``Split.moving`` where nothing moves (never read: ``gated_envs`` is 0)
_NOTHING = torch.zeros(0, dtype=torch.bool)


class Split(NamedTuple):
    """``split``'s answer: the moving slots, the static layer's mask, and how many envs have a
    moving obstacle (where none has, ``moving`` is empty and the mask the state's own)."""

    moving: Tensor
    static_mask: Tensor
    gated_envs: int


def split(state: SafetyState) -> Split:
    """The moving slots and the static layer's mask of a float32 CPU batch
    (``backup.moving_slots``, ``backup.static_view``) in one serial pass of the kernel: no
    torch op on the batch, so it is as cheap as a check and safe in a forked child."""
    lib = _loaded()
    n, d = state.position.shape
    m = state.obstacle_position.shape[1]
    ov = state.obstacle_velocity.contiguous()
    if not lib.backup_any_nonzero_f32(ov.numel(), ov.data_ptr()):  # nothing moves
        return Split(_NOTHING, state.obstacle_mask, 0)
    mask = state.obstacle_mask.contiguous()
    moving = torch.empty(n, m, dtype=torch.bool)
    static_mask = torch.empty(n, m, dtype=torch.bool)
    gated = lib.backup_split_f32(n, m, d, ov.data_ptr(), mask.data_ptr(), moving.data_ptr(),
                                 static_mask.data_ptr())
    return Split(moving, static_mask, int(gated))


class GateMemory(NamedTuple):
    """What the gate commits to for the next call (``backup.GateMemory``): per env the
    maneuver index (-1: none) and the state the executed action leads to."""

    hint: Tensor  # (N,) int32
    position: Tensor  # (N, D)
    velocity: Tensor  # (N, D)
    horizon: Tensor  # (N,) int64


def backup_gate(state: SafetyState, moving: Tensor, default_horizon: int, max_horizon: int,
                dodge_steps: int, margin_eps: float, margin_growth: float,
                blends: tuple[float, ...], nominal: Tensor | None = None,
                result: NativeResult | None = None, slack: float = 0.0,
                memory: GateMemory | None = None) -> tuple[Tensor, Tensor, GateMemory | None]:
    """The backup gate kernel (``native/backup.c``, ``safety.backup.backup_gate`` per env) on a
    float32 CPU batch, ``moving`` (N, M) from ``split``. With ``result`` (the static layer's
    answer) and ``nominal``: the gate runs and overwrites ``result``'s tensors in place where
    it ran, as ``DualBarrierCBF`` merges them, starting from ``memory`` (the last call's
    commitments, or None); returns ``(changed, uncertified, memory for the next call)``.
    Without: returns ``(Cert(x, k), uncertified, None)`` per env. ``ValueError`` names a field
    that breaks the contract (``validation.MOTION_ERRORS``)."""
    lib = _loaded()
    n, d = state.position.shape
    m = state.obstacle_position.shape[1]
    fields = [t.contiguous() for t in (state.position, state.velocity,
                                       state.obstacle_position, state.obstacle_velocity,
                                       state.obstacle_radius)]
    mask = state.obstacle_mask.contiguous()
    moving_u8 = moving.contiguous()
    planar = None if state.obstacle_planar is None else state.obstacle_planar.contiguous()
    low, high = state.arena_low, state.arena_high
    arena_stride = d if low.dim() == 2 else 0
    if high.dim() != low.dim():
        low, high = low.expand(n, d), high.expand(n, d)
        arena_stride = d
    low, high = low.contiguous(), high.contiguous()
    box_low, box_high, box_mode = None, None, 0
    if state.obstacle_low is not None and state.obstacle_high is not None:
        box_low, box_high = state.obstacle_low, state.obstacle_high
        if box_low.shape != box_high.shape:
            box_low, box_high = (x.expand(n, m, d) for x in (box_low, box_high))
        box_mode = box_low.dim()
        box_low, box_high = box_low.contiguous(), box_high.contiguous()
    horizon, horizon_bytes = state.horizon, 8
    if horizon is not None:
        if horizon.dtype not in (torch.int32, torch.int64) or tuple(horizon.shape) != (n,):
            raise ValueError(f"safety_state.horizon must be an int32 or int64 tensor of shape "
                             f"({n},), got {horizon.dtype} {tuple(horizon.shape)}")
        horizon = horizon.contiguous()
        horizon_bytes = horizon.element_size()
    blend = torch.tensor(blends, dtype=torch.float64)
    changed = torch.empty(n, dtype=torch.bool)
    uncertified = torch.empty(n, dtype=torch.bool)
    gate = result is not None and nominal is not None
    io: list[int | None] = [None] * 5
    if gate:
        assert result is not None and nominal is not None
        io = [result.action.data_ptr(), result.intervened.data_ptr(),
              result.fallback.data_ptr(), result.h_hard.data_ptr(), result.h_soft.data_ptr()]
        nominal = nominal.detach().to(device="cpu", dtype=torch.float32).contiguous()
    remembered = memory is not None and memory.hint.shape[0] == n and gate
    out_memory = GateMemory(torch.empty(n, dtype=torch.int32), torch.empty(n, d),
                            torch.empty(n, d), torch.empty(n, dtype=torch.int64)) if gate else None
    memory_ptrs: list[int | None] = [None] * 4
    if remembered:
        assert memory is not None
        memory_ptrs = [memory.hint.data_ptr(), memory.position.data_ptr(),
                       memory.velocity.data_ptr(), memory.horizon.data_ptr()]
    out_ptrs: list[int | None] = [None] * 4
    if out_memory is not None:
        out_ptrs = [t.data_ptr() for t in out_memory]
    args = (m, d, *(t.data_ptr() for t in fields), mask.data_ptr(), moving_u8.data_ptr(),
            None if planar is None else planar.data_ptr(), low.data_ptr(), high.data_ptr(),
            arena_stride, None if box_low is None else box_low.data_ptr(),
            None if box_high is None else box_high.data_ptr(), box_mode,
            None if horizon is None else horizon.data_ptr(), horizon_bytes, default_horizon,
            max_horizon, None if nominal is None else nominal.data_ptr(),
            float(state.accel_limit), float(state.dt), dodge_steps, margin_eps, margin_growth,
            blend.data_ptr(), len(blends), 0 if gate else 1, *io, changed.data_ptr(),
            uncertified.data_ptr(), slack, *memory_ptrs, *out_ptrs)
    threads = max(1, min(torch.get_num_threads(), n // 64))

    def run(start: int, end: int, team: int = 1) -> int:
        return int(lib.backup_gate_f32(start, end, team, *args))

    if threads == 1:
        status = run(0, n)
    elif _openmp and os.getpid() == _loaded_pid:
        status = run(0, n, threads)
    else:  # without OpenMP, or in a forked child: Python threads (ctypes releases the GIL)
        bounds = [n * t // threads for t in range(threads + 1)]
        results = [job.result() for job in [_pool(threads).submit(run, lo, hi)
                                            for lo, hi in pairwise(bounds)]]
        status = min(results) if min(results) < 0 else functools.reduce(operator.or_, results)
    if status == -2:
        raise MemoryError("the backup gate kernel could not allocate its working memory")
    if status < 0:
        raise ValueError(f"the backup gate kernel cannot take M = {m} obstacles in D = {d}")
    if status & 8:
        raise ValueError(f"safety_state.horizon must be in [0, {max_horizon}]")
    raise_motion_errors(status)
    return changed, uncertified, out_memory


def _loaded() -> ctypes.CDLL:
    lib = library()
    if lib is None:
        raise RuntimeError(f"the native filter kernel is unavailable: {_reason}")
    return lib


def solve_box_qp(u0: Tensor, G: Tensor, b: Tensor, accel_limit: float,
                 feas_tol: float = 1e-6) -> tuple[Tensor, Tensor]:
    """The kernel's QP alone (what the filter solves per env), for testing it against OSQP and
    ``qp.solve_box_qp``: ``min ½||u - u0||²`` s.t. ``G u >= b``, ``|u_i| <= a``. G (N, K, D)
    and b (N, K) are float32 (the linearisation's dtype), u0 (N, D); returns ``(u, feasible)``,
    u float64 and u0 where infeasible."""
    lib = library()
    if lib is None:
        raise RuntimeError(f"the native filter kernel is unavailable: {_reason}")
    n, k, d = G.shape
    if k > MAX_ROWS or d not in (2, 3):
        raise ValueError(f"G must be (N, K <= {MAX_ROWS}, D in (2, 3)), got {tuple(G.shape)}")
    start = u0.detach().to(torch.float64).contiguous()
    rows = G.detach().to(torch.float32).contiguous()
    rhs = b.detach().to(torch.float32).contiguous()
    u = torch.empty(n, d, dtype=torch.float64)
    feasible = torch.empty(n, dtype=torch.bool)
    lib.dual_barrier_box_qp(n, k, d, start.data_ptr(), rows.data_ptr(), rhs.data_ptr(),
                            accel_limit, feas_tol, u.data_ptr(), feasible.data_ptr())
    return u, feasible
