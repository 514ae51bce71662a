"""Shared helpers for the benchmark scripts: timing, thread control, machine info, JSON output."""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

BENCH_DIR = Path(__file__).resolve().parent
RESULTS_DIR = BENCH_DIR / "results"


@dataclass(frozen=True)
class Timing:
    """Per-call wall-clock statistics of one benchmarked callable (seconds)."""

    median_s: float
    min_s: float
    max_s: float
    repeats: int
    warmup_calls: int
    warmup_s: list[float]

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def time_call(
    fn: Callable[[], object],
    *,
    warmup: int = 1,
    min_time_s: float = 0.5,
    max_repeats: int = 50,
    min_repeats: int = 1,
) -> Timing:
    """Call ``fn`` ``warmup`` times untimed, then time single calls until their total reaches
    ``min_time_s`` (at least ``min_repeats``, at most ``max_repeats`` calls).

    The warm-up calls are timed too (``warmup_s``). The reported figure is the median of the
    timed calls, which is robust to the odd preempted call on a shared machine.
    """
    warm: list[float] = []
    for _ in range(warmup):
        start = time.perf_counter()
        fn()
        warm.append(time.perf_counter() - start)
    samples: list[float] = []
    total = 0.0
    while len(samples) < max_repeats and (len(samples) < min_repeats or total < min_time_s):
        start = time.perf_counter()
        fn()
        elapsed = time.perf_counter() - start
        samples.append(elapsed)
        total += elapsed
    return Timing(
        median_s=statistics.median(samples),
        min_s=min(samples),
        max_s=max(samples),
        repeats=len(samples),
        warmup_calls=warmup,
        warmup_s=warm,
    )


def time_interleaved(
    fns: Mapping[str, Callable[[], object]], *, warmup: int, rounds: int, per_round: int
) -> dict[str, Timing]:
    """Time several callables side by side: ``warmup`` untimed calls of each, then ``rounds``
    rounds in which each callable in turn makes ``per_round`` timed single calls.

    A shared machine changes speed over seconds (by +-30 % here); interleaved, every
    callable sees the same phases, so the figures of one run compare like for like. Each
    ``Timing`` is the median of its ``rounds * per_round`` calls.
    """
    warm: dict[str, list[float]] = {name: [] for name in fns}
    for name, fn in fns.items():
        for _ in range(warmup):
            start = time.perf_counter()
            fn()
            warm[name].append(time.perf_counter() - start)
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            for _ in range(per_round):
                start = time.perf_counter()
                fn()
                samples[name].append(time.perf_counter() - start)
    return {
        name: Timing(
            median_s=statistics.median(times),
            min_s=min(times),
            max_s=max(times),
            repeats=len(times),
            warmup_calls=warmup,
            warmup_s=warm[name],
        )
        for name, times in samples.items()
    }


def set_threads(n: int) -> int:
    """Set torch's intra-op thread count; returns the previous value."""
    previous = torch.get_num_threads()
    torch.set_num_threads(int(n))
    return previous


@contextmanager
def threads(n: int) -> Iterator[None]:
    """``set_threads(n)`` for the duration of a ``with`` block."""
    previous = set_threads(n)
    try:
        yield
    finally:
        set_threads(previous)


def available_cpus() -> int:
    """CPUs this process may run on (affinity-aware where the platform supports it)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def thread_counts(quick: bool) -> tuple[int, ...]:
    """The thread counts to benchmark: 1 and 2 (capped by the CPUs), or just 1 with ``quick``."""
    if quick:
        return (1,)
    return tuple(sorted({1, min(2, available_cpus())}))


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def load1() -> float | None:
    """The 1-minute load average (other jobs on the machine skew the timings)."""
    load = _load_average()
    return None if load is None else load[0]


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(
            ["git", *args],
            cwd=BENCH_DIR,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.rstrip()


@functools.cache
def code_version() -> dict[str, Any]:
    """The git commit measured, the files that differ from it outside ``benchmarks/``, and a
    digest of the library sources (Python and the C kernel's). Cached: call it once before
    measuring, so that it describes the code that was imported even if the tree changes
    during the run."""
    import parallelcbf_core

    digest = hashlib.sha256()
    package = Path(parallelcbf_core.__file__).resolve().parent
    sources = [*package.rglob("*.py"), *package.rglob("*.c")]
    for source in sorted(sources):
        digest.update(source.relative_to(package).as_posix().encode())
        digest.update(source.read_bytes())
    status = _git("status", "--porcelain", "--untracked-files=no")
    dirty = (
        []
        if status is None
        else [line[3:] for line in status.splitlines() if not line[3:].startswith("benchmarks/")]
    )
    return {
        "git_commit": (_git("rev-parse", "HEAD") or "").strip() or None,
        "modified_files": dirty,
        "library_sha256": digest.hexdigest(),
    }


def machine_info() -> dict[str, Any]:
    """What the numbers were measured on (the load average hints at concurrent jobs)."""
    return {
        "cpu_count": os.cpu_count(),
        "cpus_available": available_cpus(),
        "cpu_model": _cpu_model(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch_version": torch.__version__,
        "torch_num_threads": torch.get_num_threads(),
        "torch_parallel_backend": _parallel_backend(),
        "cuda_available": torch.cuda.is_available(),
        "load_average_1_5_15min": _load_average(),
    }


def _parallel_backend() -> str:
    for line in torch.__config__.parallel_info().splitlines():
        if line.startswith("ATen parallel backend"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def _jsonable(value: Any) -> Any:
    """Strict JSON: non-finite floats become ``None``; tuples become lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def write_result(name: str, payload: dict[str, Any]) -> Path:
    """Write ``results/<name>.json`` atomically (temp file in the same folder + ``os.replace``),
    adding the benchmark name, a UTC timestamp and ``machine_info()``. A ``--quick`` run's
    payload (``"quick": true``) goes to the git-ignored ``results/quick/<name>.json`` instead,
    so a smoke test never overwrites the committed figures."""
    directory = RESULTS_DIR / "quick" if payload.get("quick") else RESULTS_DIR
    directory.mkdir(parents=True, exist_ok=True)
    document = {
        "benchmark": name,
        "timestamp": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "code": code_version(),
        **payload,
    }
    target = directory / f"{name}.json"
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".json.tmp", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(_jsonable(document), fh, indent=2, allow_nan=False)
            fh.write("\n")
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def format_table(headers: list[str], rows: list[list[str]]) -> str:
    """A plain fixed-width text table (right-aligned cells)."""
    widths = [len(h) for h in headers]
    for row in rows:
        widths = [max(w, len(cell)) for w, cell in zip(widths, row, strict=True)]
    line = "  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True))
    rule = "  ".join("-" * w for w in widths)
    body = ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join([line, rule, *body])


def si(value: float | None, unit: str = "") -> str:
    """Compact engineering notation: 3.2M, 450k, 12.0."""
    if value is None or not math.isfinite(value):
        return "-"
    for scale, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(value) >= scale:
            return f"{value / scale:.3g}{prefix}{unit}"
    return f"{value:.3g}{unit}"
