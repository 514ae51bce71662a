"""Failure forensics: what a run looked like just before it went wrong, frozen in one file.

When a gate halts a stage or training diverges, the metrics that explain it are the last few
hundred steps, which the run is about to throw away. :class:`FailureForensics` keeps them in a
rolling buffer and :meth:`FailureForensics.dump` writes them, with everything needed to
reproduce the run (pre-registration and dataset hashes, config, package versions, host, the
traceback) to one JSON file, atomically and durably, before anyone is notified. The file's
SHA-256 is returned so the ledger can record exactly what was dumped.

Metric values that are NaN or infinite are the usual reason for a dump, and JSON has no spelling
for them: they are written as the strings ``"nan"``, ``"inf"`` and ``"-inf"`` (the document says
so in ``nonfinite_floats``), so the file is strict JSON that any parser reads.
"""

from __future__ import annotations

import logging
import math
import os
import platform
import re
import secrets
import socket
import sys
import threading
import traceback
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any, SupportsFloat

from parallelcbf_core.data.integrity import canonical_json, fsync_directory, sha256_bytes

__all__ = ["FailureForensics", "ForensicsDump", "json_safe", "package_versions"]

logger = logging.getLogger(__name__)

FORMAT = "parallelcbf.forensics"
FORMAT_VERSION = 1

#: distributions whose versions every dump records (read from metadata: nothing is imported,
#: so the core library still never imports prefect or duckdb)
TRACKED_DISTRIBUTIONS: tuple[str, ...] = (
    "parallelcbf",
    "torch",
    "numpy",
    "pyarrow",
    "pandas",
    "pandera",
    "gymnasium",
    "mujoco",
    "osqp",
    "pydantic",
    "prefect",
    "duckdb",
)
NOT_INSTALLED = "not installed"
_SLUG_MAX = 40


@dataclass(frozen=True)
class ForensicsDump:
    """A written dump: where it is, the SHA-256 of its bytes, when and why."""

    path: Path
    sha256: str
    created_at: str
    reason: str
    bytes: int


def json_safe(obj: Any) -> Any:
    """``obj`` as strict JSON values: non-finite floats become ``"nan"``/``"inf"``/``"-inf"``,
    tensors and numpy values their Python values, mapping keys strings, anything else its repr.

    Forensics must never fail because of what it is asked to record.
    """
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, Mapping):
        return {str(key): json_safe(value) for key, value in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset | deque):
        return [json_safe(value) for value in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    tolist = getattr(obj, "tolist", None)  # torch tensors, numpy arrays and scalars
    if callable(tolist):
        try:
            return json_safe(tolist())
        except Exception:
            pass
    return repr(obj)


def package_versions() -> dict[str, str]:
    """Python and the tracked distributions' versions, ``"not installed"`` where absent."""
    versions = {"python": platform.python_version()}
    for name in TRACKED_DISTRIBUTIONS:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = NOT_INSTALLED
    return versions


def _platform_info() -> dict[str, Any]:
    info: dict[str, Any] = {
        "hostname": socket.gethostname(),
        "platform": platform.platform(),
        "system": platform.system(),
        "release": platform.release(),
        "machine": platform.machine(),
        "python_implementation": platform.python_implementation(),
        "python_executable": sys.executable,
        "pid": os.getpid(),
        "cpu_count": os.cpu_count(),
        "cwd": os.getcwd(),
    }
    torch = sys.modules.get("torch")  # only if the run already imported it: never import here
    if torch is not None:
        try:
            info["torch_num_threads"] = torch.get_num_threads()
            info["cuda_available"] = bool(torch.cuda.is_available())
            if info["cuda_available"]:
                info["cuda_devices"] = [
                    torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())
                ]
        except Exception as err:  # a broken device is a likely reason to be dumping
            info["torch_error"] = repr(err)
    return info


def _slug(reason: str) -> str:
    slug = re.sub(r"[^a-z0-9]+", "-", reason.lower()).strip("-")[:_SLUG_MAX].strip("-")
    return slug or "dump"


def _as_metric(name: str, value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError, RuntimeError) as err:
        raise TypeError(f"metric {name!r} must be a number, got {value!r}") from err


class FailureForensics:
    """Rolling buffer of recent metrics plus an atomic, hashed dump of everything around a failure.

    ``record`` is cheap (a deque append of floats) so it can run every step; ``dump`` is the
    rare, expensive path. ``notifier`` is called with the dump once the file is durable; a
    notifier that fails is logged and never costs the dump.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str],
        capacity: int = 256,
        spec_sha256: str | None = None,
        dataset_sha256: str | None = None,
        config: Mapping[str, Any] | None = None,
        notifier: Callable[[ForensicsDump], None] | None = None,
    ) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be an int >= 1, got {capacity!r}")
        self.directory = Path(directory)
        self.capacity = capacity
        self.spec_sha256 = spec_sha256
        self.dataset_sha256 = dataset_sha256
        self.config: dict[str, Any] | None = None if config is None else dict(config)
        self.notifier = notifier
        self._buffer: deque[dict[str, Any]] = deque(maxlen=capacity)
        self._recorded = 0
        self._lock = threading.Lock()

    def record(
        self,
        metrics: Mapping[str, SupportsFloat],
        step: int | None = None,
        stage: str | None = None,
    ) -> None:
        """Append one set of metrics (values converted to float now, so no tensor is kept)."""
        if not isinstance(metrics, Mapping):
            raise TypeError(f"metrics must be a mapping, got {type(metrics).__name__}")
        row = {
            "step": step,
            "stage": stage,
            "metrics": {str(k): _as_metric(str(k), v) for k, v in metrics.items()},
            "recorded_at": datetime.now(UTC).isoformat(),
        }
        with self._lock:
            self._buffer.append(row)
            self._recorded += 1

    @property
    def records(self) -> list[dict[str, Any]]:
        """A copy of the buffer, oldest first."""
        with self._lock:
            return list(self._buffer)

    def __len__(self) -> int:
        return len(self._buffer)

    def dump(
        self,
        reason: str,
        exc: BaseException | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> ForensicsDump:
        """Write ``forensics-<UTC time>-<reason slug>.json`` atomically; returns path and hash.

        The traceback is ``exc``'s, else that of the exception being handled (when called in an
        ``except`` block), else null. A name already taken gets a numeric suffix, never replaced.
        """
        now = datetime.now(UTC)
        created_at = now.isoformat()
        if exc is None:
            exc = sys.exception()
        with self._lock:
            buffer = list(self._buffer)
            recorded = self._recorded
        document = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "reason": reason,
            "created_at": created_at,
            "spec_sha256": self.spec_sha256,
            "dataset_sha256": self.dataset_sha256,
            "config": self.config,
            "buffer": buffer,
            "buffer_capacity": self.capacity,
            "records_total": recorded,
            "records_dropped": recorded - len(buffer),
            "exception": None
            if exc is None
            else {"type": f"{type(exc).__module__}.{type(exc).__qualname__}", "message": str(exc)},
            "traceback": None if exc is None else "".join(traceback.format_exception(exc)),
            "extra": None if extra is None else dict(extra),
            "versions": package_versions(),
            "host": _platform_info(),
            "nonfinite_floats": "strings",
        }
        data = (canonical_json(json_safe(document)) + "\n").encode("utf-8")
        stem = f"forensics-{now.strftime('%Y%m%dT%H%M%S.%fZ')}-{_slug(reason)}"
        path = self._publish_new(stem, data)
        result = ForensicsDump(
            path=path,
            sha256=sha256_bytes(data),
            created_at=created_at,
            reason=reason,
            bytes=len(data),
        )
        if self.notifier is not None:
            try:
                self.notifier(result)
            except Exception:
                logger.warning("forensics notifier failed; the dump is at %s", path, exc_info=True)
        return result

    def _publish_new(self, stem: str, data: bytes) -> Path:
        """Write ``data`` durably under ``<stem>.json``, or ``<stem>-<n>.json`` if taken.

        Publishing is a hard link of the fsynced temporary file, which fails instead of
        replacing an existing name, so two dumps (threads or processes) in the same microsecond
        both survive.
        """
        self.directory.mkdir(parents=True, exist_ok=True)
        tmp = self.directory / f".{stem}.{secrets.token_hex(8)}.tmp"
        with open(tmp, "xb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        try:
            for n in range(10_000):
                target = self.directory / (f"{stem}.json" if n == 0 else f"{stem}-{n}.json")
                try:
                    os.link(tmp, target)
                except FileExistsError:
                    continue
                except OSError:
                    # no hard links on this filesystem: reserve the name exclusively, then replace
                    try:
                        os.close(os.open(target, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
                    except FileExistsError:
                        continue
                    os.replace(tmp, target)
                fsync_directory(self.directory)
                return target
            raise FileExistsError(f"no free name for {stem}.json in {self.directory}")
        finally:
            tmp.unlink(missing_ok=True)
