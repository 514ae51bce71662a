"""Crash-safe training checkpoints: every file on disk is a whole checkpoint, always.

A training run is killed at arbitrary moments (pre-emption, OOM killer, a gate halting the flow),
and the next run resumes from whatever is on disk, so no file may ever be half written. Every
checkpoint goes through :func:`~parallelcbf_core.data.integrity.atomic_write_bytes` (temp file in
the same directory, fsync, ``os.replace``, fsync of the directory); ``last.pt`` and ``best.pt`` are
published the same way, as a hard link to the step file made under a temporary name and renamed
over the alias (a whole copy where the filesystem has no hard links). ``index.json`` records each
file's step, metric and SHA-256; it is rewritten atomically after the files it names are durable,
so it never names a file that is not there. A save interrupted between those steps is completed
when the directory is next opened: the step file itself carries its step and metric.

Files are read back with ``torch.load(..., weights_only=True)`` only, never full pickle: a
checkpoint is data, and loading one must not run code. A state that ``weights_only`` could not
load is refused at save time, so a run never discovers that its checkpoints are unloadable at
the moment it needs them.

Layout of a checkpoint directory::

    step-00000123.pt   one per save; the newest ``keep`` are kept
    last.pt            the most recent save
    best.pt            the save with the best finite metric so far
    index.json         {"checkpoints": [...], "last": {...}, "best": {...}, "mode": ...}

One writer per directory at a time (the training process); any number of readers.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import pickle
import re
import secrets
from collections import Counter, OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from parallelcbf_core.data.integrity import (
    atomic_write_bytes,
    atomic_write_json,
    fsync_directory,
    sha256_file,
)

__all__ = [
    "AtomicCheckpoint",
    "CheckpointError",
    "CheckpointInfo",
    "CheckpointNotFoundError",
]

logger = logging.getLogger(__name__)

#: marks a file as ours, so a foreign ``.pt`` is rejected instead of misread
PAYLOAD_FORMAT = "parallelcbf.checkpoint"
INDEX_FORMAT = "parallelcbf.checkpoint-index"
FORMAT_VERSION = 1

LAST_NAME = "last.pt"
BEST_NAME = "best.pt"
INDEX_NAME = "index.json"
_STEP_RE = re.compile(r"^step-(\d+)\.pt$")

Mode = Literal["min", "max"]

#: the leaf types ``torch.load(weights_only=True)`` reconstructs (see torch/_weights_only_unpickler)
_LEAF_TYPES: tuple[type, ...] = (
    str,
    bytes,
    bytearray,
    int,
    float,
    complex,
    bool,
    type(None),
    torch.dtype,
    torch.device,
    torch.layout,
)
_MAPPING_TYPES: tuple[type, ...] = (dict, OrderedDict, Counter)
_SEQUENCE_TYPES: tuple[type, ...] = (list, tuple, set, torch.Size)
_TENSOR_TYPES: tuple[type, ...] = (torch.Tensor, torch.nn.Parameter)


class CheckpointError(RuntimeError):
    """A checkpoint directory or file is not what it should be (foreign, corrupt, tampered)."""


class CheckpointNotFoundError(CheckpointError, FileNotFoundError):
    """The requested checkpoint does not exist (never saved, or pruned by ``keep``)."""


@dataclass(frozen=True)
class CheckpointInfo:
    """What the ledger needs to register a checkpoint: where, its hash and size, and what it is.

    ``path`` is the step file for :meth:`AtomicCheckpoint.save`, and the stable alias
    (``last.pt`` / ``best.pt``) for :attr:`AtomicCheckpoint.last` / :attr:`AtomicCheckpoint.best`,
    which survives the step file being pruned. The bytes (and so ``sha256``) are the same.
    """

    path: Path
    sha256: str
    bytes: int
    step: int
    metric: float | None
    is_best: bool


@dataclass(frozen=True)
class _Entry:
    """One checkpoint as the index records it."""

    step: int
    file: str
    sha256: str
    bytes: int
    metric: float | None

    def to_json(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "file": self.file,
            "sha256": self.sha256,
            "bytes": self.bytes,
            "metric": _metric_to_json(self.metric),
        }

    @classmethod
    def from_json(cls, obj: Any, where: str) -> _Entry:
        try:
            step, file, digest, size = obj["step"], obj["file"], obj["sha256"], obj["bytes"]
            metric = _metric_from_json(obj["metric"])
        except (KeyError, TypeError, ValueError) as err:
            raise CheckpointError(f"{where}: malformed checkpoint entry {obj!r}") from err
        if not (isinstance(step, int) and isinstance(file, str) and isinstance(digest, str)):
            raise CheckpointError(f"{where}: malformed checkpoint entry {obj!r}")
        if not isinstance(size, int) or isinstance(step, bool):
            raise CheckpointError(f"{where}: malformed checkpoint entry {obj!r}")
        return cls(step=step, file=file, sha256=digest, bytes=size, metric=metric)


def _metric_to_json(metric: float | None) -> float | str | None:
    """JSON has no NaN or infinity (and canonical_json refuses them): spell those as strings."""
    if metric is None or math.isfinite(metric):
        return metric
    return "nan" if math.isnan(metric) else ("inf" if metric > 0 else "-inf")


def _metric_from_json(value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, str):
        if value not in ("nan", "inf", "-inf"):
            raise ValueError(f"bad metric {value!r}")
        return float(value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"bad metric {value!r}")
    return float(value)


def step_filename(step: int) -> str:
    """``step-00000123.pt``: zero-padded so a directory listing sorts by step."""
    return f"step-{step:08d}.pt"


def _check_weights_only_safe(obj: Any, where: str) -> None:
    """Refuse, naming the key path, anything ``torch.load(weights_only=True)`` would reject."""
    kind = type(obj)
    if kind in _TENSOR_TYPES:
        return
    if isinstance(obj, torch.Tensor):
        raise TypeError(
            f"{where} is a {kind.__qualname__} (a tensor subclass); weights_only checkpoints "
            "hold plain tensors: store tensor.detach().as_subclass(torch.Tensor)"
        )
    if kind in _LEAF_TYPES:
        return
    if kind in _MAPPING_TYPES:
        for key, value in obj.items():
            _check_weights_only_safe(key, f"{where} key {key!r}")
            _check_weights_only_safe(value, f"{where}[{key!r}]")
        return
    if kind in _SEQUENCE_TYPES:
        for i, value in enumerate(obj):
            _check_weights_only_safe(value, f"{where}[{i}]")
        return
    hint = " (convert numpy arrays with torch.from_numpy)" if kind.__module__ == "numpy" else ""
    raise TypeError(
        f"{where} is a {kind.__module__}.{kind.__qualname__}, which torch.load(weights_only=True) "
        f"cannot load; checkpoints hold only tensors, containers and plain scalars{hint}"
    )


def _load_payload(path: Path, map_location: Any = "cpu", mmap: bool = False) -> dict[str, Any]:
    """Read one of our checkpoint files with ``weights_only=True`` and check its envelope."""
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except FileNotFoundError as err:
        raise CheckpointNotFoundError(f"checkpoint file {path} does not exist") from err
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"{path} cannot be loaded with weights_only=True (it holds objects other than "
            f"tensors, containers and plain scalars, or it is not a torch file): {err}"
        ) from err
    except (RuntimeError, EOFError, OSError, ValueError) as err:
        raise CheckpointError(f"{path} is not a readable torch checkpoint: {err}") from err
    if not (
        isinstance(payload, dict)
        and payload.get("format") == PAYLOAD_FORMAT
        and isinstance(payload.get("step"), int)
        and isinstance(payload.get("state_dict"), dict)
    ):
        raise CheckpointError(f"{path} is not a {PAYLOAD_FORMAT} file")
    if payload.get("version") != FORMAT_VERSION:
        raise CheckpointError(f"{path} has format version {payload.get('version')!r}")
    return payload


class AtomicCheckpoint:
    """Checkpoints of a state dict in one directory: atomic, hashed, best/last aware, pruned.

    ``keep`` step files are kept (the newest by step); ``last.pt`` and ``best.pt`` are kept on
    top of those and never pruned. ``mode`` says whether a lower (``"min"``) or higher
    (``"max"``) metric is better; a NaN or missing metric is never the best. Everything is
    rediscovered from the directory when a new instance opens it, so ``best`` survives restarts.
    """

    def __init__(self, directory: str | os.PathLike[str], keep: int = 3, mode: Mode = "min"):
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            raise ValueError(f"keep must be an int >= 1, got {keep!r}")
        if mode not in ("min", "max"):
            raise ValueError(f"mode must be 'min' or 'max', got {mode!r}")
        self.directory = Path(directory)
        self.keep = keep
        self.mode: Mode = mode
        self._entries: dict[int, _Entry] = {}
        self._last: _Entry | None = None
        self._best: _Entry | None = None
        self.directory.mkdir(parents=True, exist_ok=True)
        self._clean_temporaries()
        self._recover()

    # ------------------------------------------------------------------ public API

    def save(
        self, state: Mapping[str, Any], step: int, metric: float | None = None
    ) -> CheckpointInfo:
        """Write ``state`` as the checkpoint of ``step``; returns its info (path = step file).

        Steps must not decrease (a resumed run continues from ``last``); saving the step of
        ``last`` again replaces it. Raises ``TypeError`` for a state ``weights_only`` could not
        load, before anything is written.
        """
        if not isinstance(state, Mapping):
            raise TypeError(f"state must be a dict (a state dict), got {type(state).__name__}")
        if isinstance(step, bool) or not isinstance(step, int) or step < 0:
            raise ValueError(f"step must be an int >= 0, got {step!r}")
        if self._last is not None and step < self._last.step:
            raise ValueError(
                f"step {step} is before the last checkpoint's step {self._last.step} in "
                f"{self.directory}; steps must not decrease (branch into a new directory)"
            )
        metric_value = self._validate_metric(metric)
        state_dict = dict(state)
        _check_weights_only_safe(state_dict, "state")

        payload = {
            "format": PAYLOAD_FORMAT,
            "version": FORMAT_VERSION,
            "step": step,
            "metric": metric_value,
            "state_dict": state_dict,
        }
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        data = buffer.getvalue()

        name = step_filename(step)
        digest = atomic_write_bytes(self.directory / name, data)
        entry = _Entry(step=step, file=name, sha256=digest, bytes=len(data), metric=metric_value)
        self._entries[step] = entry
        self._last = entry
        self._publish(LAST_NAME, name, data)
        is_best = self._is_better(entry, self._best)
        if is_best:
            self._best = entry
            self._publish(BEST_NAME, name, data)
        pruned = self._prune_plan()
        for old in pruned:
            self._entries.pop(old.step)
        self._write_index()
        # the index no longer names them; unlinking last means a crash only leaves extra files
        for old in pruned:
            (self.directory / old.file).unlink(missing_ok=True)
        if pruned:
            fsync_directory(self.directory)
        return self._info(entry, self.directory / name)

    def load(
        self, which: int | str | os.PathLike[str] = "last", map_location: Any = "cpu"
    ) -> dict[str, Any]:
        """The saved state dict: ``"last"``, ``"best"``, a step number, or a checkpoint path.

        Files this directory indexed are verified against their recorded SHA-256 first.
        """
        path, expected = self._resolve(which)
        if expected is not None:
            actual = sha256_file(path)
            if actual != expected.sha256:
                raise CheckpointError(
                    f"{path} has sha256 {actual}, but the index recorded {expected.sha256} "
                    f"(step {expected.step}): the file changed after it was written"
                )
        payload = _load_payload(path, map_location=map_location)
        if expected is not None and payload["step"] != expected.step:
            raise CheckpointError(
                f"{path} holds step {payload['step']}, expected step {expected.step}"
            )
        state: dict[str, Any] = payload["state_dict"]
        return state

    @property
    def last(self) -> CheckpointInfo | None:
        """The most recent save (path = ``last.pt``), or None before the first save."""
        if self._last is None:
            return None
        return self._info(self._last, self.directory / LAST_NAME)

    @property
    def best(self) -> CheckpointInfo | None:
        """The save with the best finite metric (path = ``best.pt``), or None if none had one."""
        if self._best is None:
            return None
        return self._info(self._best, self.directory / BEST_NAME)

    def steps(self) -> list[int]:
        """The steps whose step files are on disk, ascending."""
        return sorted(self._entries)

    def __repr__(self) -> str:
        last = None if self._last is None else self._last.step
        best = None if self._best is None else self._best.step
        return (
            f"AtomicCheckpoint({str(self.directory)!r}, keep={self.keep}, mode={self.mode!r}, "
            f"last={last}, best={best})"
        )

    # ------------------------------------------------------------------ internals

    @staticmethod
    def _validate_metric(metric: float | None) -> float | None:
        if metric is None:
            return None
        if isinstance(metric, torch.Tensor):
            if metric.numel() != 1:
                raise ValueError(f"metric must be a scalar, got a tensor of shape {metric.shape}")
            return float(metric.item())
        try:
            return float(metric)
        except (TypeError, ValueError) as err:
            raise TypeError(f"metric must be a float or None, got {metric!r}") from err

    def _is_better(self, candidate: _Entry, incumbent: _Entry | None) -> bool:
        """Strictly better and finite-comparable: NaN never wins, ties keep the older one."""
        value = candidate.metric
        if value is None or math.isnan(value):
            return False
        if incumbent is None or incumbent.metric is None:
            return True
        if self.mode == "min":
            return value < incumbent.metric
        return value > incumbent.metric

    def _info(self, entry: _Entry, path: Path) -> CheckpointInfo:
        best = self._best
        is_best = best is not None and best.step == entry.step and best.sha256 == entry.sha256
        return CheckpointInfo(
            path=path,
            sha256=entry.sha256,
            bytes=entry.bytes,
            step=entry.step,
            metric=entry.metric,
            is_best=is_best,
        )

    def _publish(self, alias: str, source: str, data: bytes | None = None) -> None:
        """Point ``alias`` at the bytes of ``source`` atomically: hard-link under a temporary
        name, then rename over the alias, so the alias is at every instant a whole checkpoint
        (the old one or the new one). Falls back to an atomic copy without hard links."""
        directory = self.directory
        tmp = directory / f".{alias}.{secrets.token_hex(8)}.tmp"
        try:
            os.link(directory / source, tmp)
        except FileExistsError:
            raise
        except OSError:
            if data is None:
                data = (directory / source).read_bytes()
            atomic_write_bytes(directory / alias, data)
            return
        try:
            os.replace(tmp, directory / alias)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        fsync_directory(directory)

    def _prune_plan(self) -> list[_Entry]:
        steps = sorted(self._entries)
        return [self._entries[s] for s in steps[: max(0, len(steps) - self.keep)]]

    def _write_index(self) -> None:
        index = {
            "format": INDEX_FORMAT,
            "version": FORMAT_VERSION,
            "mode": self.mode,
            "checkpoints": [self._entries[s].to_json() for s in sorted(self._entries)],
            "last": None if self._last is None else self._last.to_json(),
            "best": None if self._best is None else self._best.to_json(),
        }
        atomic_write_json(self.directory / INDEX_NAME, index)

    def _clean_temporaries(self) -> None:
        """Remove the temporary files a killed writer left; they are never a checkpoint."""
        removed = False
        with os.scandir(self.directory) as it:
            for item in it:
                if item.name.endswith(".tmp") and item.is_file(follow_symlinks=False):
                    Path(item.path).unlink(missing_ok=True)
                    removed = True
        if removed:
            fsync_directory(self.directory)

    def _read_index(self) -> dict[str, Any] | None:
        path = self.directory / INDEX_NAME
        try:
            raw = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        try:
            index = json.loads(raw)
        except ValueError as err:
            raise CheckpointError(f"{path} is not valid JSON: {err}") from err
        if not isinstance(index, dict) or index.get("format") != INDEX_FORMAT:
            raise CheckpointError(f"{path} is not a {INDEX_FORMAT} file")
        if index.get("version") != FORMAT_VERSION:
            raise CheckpointError(f"{path} has format version {index.get('version')!r}")
        if index.get("mode") != self.mode:
            raise ValueError(
                f"{self.directory} holds checkpoints ranked with mode={index.get('mode')!r}, "
                f"not mode={self.mode!r}; the best checkpoint would be meaningless"
            )
        return index

    def _entry_from_file(self, name: str, expect_step: int | None) -> _Entry | None:
        """Metadata of a checkpoint file the index does not describe (a save cut short): the
        file carries its own step and metric."""
        path = self.directory / name
        try:
            payload = _load_payload(path, mmap=True)
        except CheckpointError as err:
            logger.warning("ignoring %s: %s", path, err)
            return None
        step: int = payload["step"]
        if expect_step is not None and step != expect_step:
            logger.warning("ignoring %s: it holds step %s", path, step)
            return None
        metric = payload.get("metric")
        metric_value = float(metric) if isinstance(metric, int | float) else None
        return _Entry(
            step=step,
            file=step_filename(step),
            sha256=sha256_file(path),
            bytes=path.stat().st_size,
            metric=metric_value,
        )

    def _recover(self) -> None:
        """Rebuild the in-memory view from disk alone and finish a save a crash interrupted.

        A save writes, in order: the step file, ``last.pt``, ``best.pt``, ``index.json``, then
        unlinks pruned files. So a step file the index does not know (or the newest one, saved
        again) is a save cut short: its metadata is read from the file and the aliases are
        brought up to date. Without an index, ``best.pt`` describes itself.
        """
        index = self._read_index()
        where = str(self.directory / INDEX_NAME)
        indexed: dict[int, _Entry] = {}
        index_last: _Entry | None = None
        best: _Entry | None = None
        if index is not None:
            for obj in index.get("checkpoints") or []:
                entry = _Entry.from_json(obj, where)
                indexed[entry.step] = entry
            if index.get("last") is not None:
                index_last = _Entry.from_json(index["last"], where)
            if index.get("best") is not None:
                best = _Entry.from_json(index["best"], where)
        elif (self.directory / BEST_NAME).is_file():
            best = self._entry_from_file(BEST_NAME, expect_step=None)
            if best is not None and not self._is_better(best, None):
                best = None

        on_disk: dict[int, str] = {}
        with os.scandir(self.directory) as it:
            for item in it:
                match = _STEP_RE.match(item.name)
                if match and item.is_file(follow_symlinks=False):
                    on_disk[int(match.group(1))] = item.name

        changed = index is None and (bool(on_disk) or best is not None)
        newest = max(on_disk, default=None)
        entries: dict[int, _Entry] = {}
        for step, name in sorted(on_disk.items()):
            known = indexed.get(step)
            if known is not None and known.file != name:
                known = None
            if known is not None and step == newest:
                # the newest step may have been saved again after the index was written
                path = self.directory / name
                if path.stat().st_size != known.bytes or sha256_file(path) != known.sha256:
                    known = None
            if known is None:
                known = self._entry_from_file(name, expect_step=step)
                if known is None:
                    continue
                changed = True
                if self._is_better(known, best):
                    best = known
            entries[step] = known
        if set(indexed) - set(entries):
            changed = True  # an indexed file was removed by hand: forget it

        self._entries = entries
        self._best = best
        self._last = entries[max(entries)] if entries else index_last
        for alias, target in ((LAST_NAME, self._last), (BEST_NAME, self._best)):
            if target is None:
                continue
            # republish only from a step file that still holds exactly this checkpoint
            source = entries.get(target.step)
            if source is None or source.sha256 != target.sha256:
                continue
            if not self._alias_matches(alias, target):
                self._publish(alias, target.file)
                changed = True
        if changed:
            self._write_index()

    def _alias_matches(self, alias: str, entry: _Entry) -> bool:
        """Whether ``last.pt``/``best.pt`` already holds ``entry``: the same inode (a hard
        link, free to check) or, for a copy, the same size and hash."""
        alias_path = self.directory / alias
        source = self.directory / entry.file
        try:
            if os.path.samefile(alias_path, source):
                return True
            return (
                alias_path.stat().st_size == entry.bytes and sha256_file(alias_path) == entry.sha256
            )
        except FileNotFoundError:
            return False

    def _resolve(self, which: int | str | os.PathLike[str]) -> tuple[Path, _Entry | None]:
        """The file ``which`` names and, where this directory indexed it, its entry."""
        if isinstance(which, bool):
            raise ValueError(f"unknown checkpoint {which!r}: use 'last', 'best', a step or a path")
        if isinstance(which, int):
            entry = self._entries.get(which)
            if entry is None:
                raise CheckpointNotFoundError(
                    f"no checkpoint for step {which} in {self.directory} "
                    f"(steps on disk: {self.steps() or 'none'}; keep={self.keep})"
                )
            return self.directory / entry.file, entry
        if which == "last":
            if self._last is None:
                raise CheckpointNotFoundError(f"no checkpoint has been saved in {self.directory}")
            return self.directory / LAST_NAME, self._last
        if which == "best":
            if self._best is None:
                raise CheckpointNotFoundError(
                    f"no best checkpoint in {self.directory}: no save had a finite metric"
                )
            return self.directory / BEST_NAME, self._best
        if isinstance(which, str) and not Path(which).is_file():
            raise ValueError(
                f"unknown checkpoint {which!r}: use 'last', 'best', a step number, or the path "
                "of an existing checkpoint file"
            )
        if not isinstance(which, str | os.PathLike):
            raise ValueError(f"unknown checkpoint {which!r}: use 'last', 'best', a step or a path")
        path = Path(which)
        if not path.is_file():
            raise CheckpointNotFoundError(f"checkpoint file {path} does not exist")
        return path, self._entry_for_path(path)

    def _entry_for_path(self, path: Path) -> _Entry | None:
        try:
            if path.resolve().parent != self.directory.resolve():
                return None
        except OSError:
            return None
        if path.name == LAST_NAME:
            return self._last
        if path.name == BEST_NAME:
            return self._best
        match = _STEP_RE.match(path.name)
        return self._entries.get(int(match.group(1))) if match else None
