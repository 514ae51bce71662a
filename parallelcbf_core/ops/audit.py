"""Dataset audit: every shard checked against the pre-registered thresholds before BC sees it.

``DatasetAudit.run`` reads each shard once (memory-mapped, hashed from the same bytes), validates
it with the pandera shard schema, and reduces it to per-step counters and per-episode summaries;
the cross-shard checks then run on those summaries alone. Memory is one shard plus a few arrays
per episode, and there is no Python loop over rows or episodes.

Each fault is reported by exactly one named check, so a failed gate says what went wrong:

* ``schema``: columns, dtypes and codes (pandera), and a known scene per shard.
* ``finite_values``: NaN/inf/null in any float column.
* ``action_bounds``: finite executed or nominal actions outside the actuator box (NaN is
  ``finite_values``' to report, not this check's).
* ``scene_distribution``: attempts per scene against the curriculum.
* ``action_distribution``: a degenerate (constant) or biased teacher.
* ``trajectory_lengths``: implausible lengths of well-formed episodes, and z-score outliers.
* ``bptt_integrity``: every *episode record* (a maximal run of rows with one episode id inside
  one shard, cut again wherever ``t`` restarts at 0) must be a whole episode: ``t`` = 0, 1, 2, ...,
  exactly one terminal flag, on its last row, and a constant ``accepted``. A record that starts
  at t > 0 is an episode split across shards, interleaved within a shard, or cut at its head;
  the failure case says which.
* ``duplicate_episodes``: an episode id with two or more *whole* records (each from t = 0 to a
  terminal step), within or across shards. A malformed copy is ``bptt_integrity``'s.
* ``shard_hashes``: each shard's SHA-256 against the ledger's record.

Records that ``bptt_integrity`` rejects are left out of the length statistics, and episodes are
counted once per id (in the scene of their first record), so a broken record does not also skew
the length or scene checks.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import math
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pandera.pandas as pa
import pyarrow as pa_arrow
import pyarrow.parquet as pq
from pandera.errors import SchemaError, SchemaErrors
from pydantic import BaseModel, ConfigDict, Field, model_validator

from parallelcbf_core.data.integrity import atomic_write_text, canonical_json
from parallelcbf_core.data.schema import (
    META_SCENE,
    META_SCHEMA_VERSION,
    SCHEMA_VERSION,
    dims_from_columns,
    dims_from_metadata,
    shard_pandera_schema,
)
from parallelcbf_core.data.shards import scene_of_path
from parallelcbf_core.ops.prereg import AuditThresholds, PreRegistration

#: the checks, in the order they run and are reported
CHECK_NAMES: tuple[str, ...] = (
    "schema",
    "finite_values",
    "action_bounds",
    "scene_distribution",
    "action_distribution",
    "trajectory_lengths",
    "bptt_integrity",
    "duplicate_episodes",
    "shard_hashes",
)
#: failure examples kept per check (the count is always exact)
MAX_FAILURE_CASES = 20
#: scene label for a shard whose scene is unknown (a ``schema`` failure)
UNKNOWN_SCENE = "<unknown>"

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]


# -- report models ----------------------------------------------------------------------------
class CheckResult(BaseModel):
    """One named check: verdict, a one-line summary, the exact failure count, a few examples."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    passed: bool
    summary: str
    n_failures: int = Field(default=0, ge=0)
    failure_cases: list[dict[str, Any]] = Field(default_factory=list)
    skipped: bool = False
    #: the check's measured quantities (finite floats; None where undefined)
    stats: dict[str, float | None] = Field(default_factory=dict)


class ShardSummary(BaseModel):
    """What was audited: the file, its hash (computed from the bytes that were read) and size."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    path: str
    scene: str | None
    sha256: str
    bytes: int
    rows: int
    episodes: int


class AuditReport(BaseModel):
    """The audit's verdict; ``passed`` only if every check that ran passed."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    passed: bool
    checks: list[CheckResult]
    shards: list[ShardSummary]
    rows: int
    #: distinct episode ids (a duplicated or split episode counts once)
    episodes: int
    #: distinct episodes per scene, in the scene of their first record (known scenes only)
    episodes_per_scene: dict[str, int]
    accepted_per_scene: dict[str, int]
    created_at: str
    thresholds: dict[str, Any]
    expected_attempts: dict[str, float] | None = None
    #: seconds spent: read and hash (on the prefetch thread, overlapping the rest), wait (for
    #: the prefetch), pandera (frame + validation), checks, and the wall-clock total
    timings_s: dict[str, float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _consistent(self) -> AuditReport:
        expected = all(c.passed for c in self.checks if not c.skipped)
        if self.passed != expected:
            raise ValueError(f"passed={self.passed} contradicts the checks (expected {expected})")
        return self

    @property
    def failed_checks(self) -> list[str]:
        """Names of the checks that ran and failed, in check order."""
        return [c.name for c in self.checks if not c.skipped and not c.passed]

    def check(self, name: str) -> CheckResult:
        """The result of the check called ``name``."""
        for result in self.checks:
            if result.name == name:
                return result
        raise KeyError(f"no check named {name!r}; checks are {[c.name for c in self.checks]}")

    def metrics(self) -> dict[str, float]:
        """Flat metrics for gates and the ledger; ``audit/failed_checks`` is the gate's."""
        out: dict[str, float] = {
            "audit/failed_checks": float(len(self.failed_checks)),
            "audit/passed": float(self.passed),
            "audit/shards": float(len(self.shards)),
            "audit/rows": float(self.rows),
            "audit/episodes": float(self.episodes),
        }
        for result in self.checks:
            out[f"audit/{result.name}/passed"] = float(result.passed)
            out[f"audit/{result.name}/skipped"] = float(result.skipped)
            out[f"audit/{result.name}/failures"] = float(result.n_failures)
            for key, value in result.stats.items():
                if value is not None:
                    out[f"audit/{result.name}/{key}"] = float(value)
        known = sum(self.episodes_per_scene.values())
        for scene, count in self.episodes_per_scene.items():
            out[f"audit/episodes/{scene}"] = float(count)
            out[f"audit/accepted/{scene}"] = float(self.accepted_per_scene.get(scene, 0))
            if known:
                out[f"audit/scene_fraction/{scene}"] = count / known
            if count:
                out[f"audit/acceptance_rate/{scene}"] = (
                    self.accepted_per_scene.get(scene, 0) / count
                )
        return out

    def to_markdown(self, max_cases: int = 5) -> str:
        """A readable summary (for a Prefect markdown artifact): the checks table, the scenes,
        then the first failure cases of each failed check."""
        verdict = "PASSED" if self.passed else f"FAILED ({', '.join(self.failed_checks)})"
        lines = [
            f"# Dataset audit: {verdict}",
            "",
            f"{len(self.shards)} shards, {self.rows:,} rows, {self.episodes:,} episodes "
            f"(audited {self.created_at}).",
            "",
            "| check | result | failures | summary |",
            "|---|---|---:|---|",
        ]
        for c in self.checks:
            result = "skipped" if c.skipped else ("pass" if c.passed else "**FAIL**")
            lines.append(f"| {c.name} | {result} | {c.n_failures} | {_md(c.summary)} |")
        if self.episodes_per_scene:
            lines += [
                "",
                "| scene | episodes | accepted | fraction | expected |",
                "|---|---:|---:|---:|---:|",
            ]
            known = sum(self.episodes_per_scene.values()) or 1
            for scene, count in self.episodes_per_scene.items():
                expected = (self.expected_attempts or {}).get(scene)
                shown = "-" if expected is None else f"{expected:.3f}"
                lines.append(
                    f"| {scene} | {count} | {self.accepted_per_scene.get(scene, 0)} "
                    f"| {count / known:.3f} | {shown} |"
                )
        for c in self.checks:
            if c.skipped or c.passed or not c.failure_cases:
                continue
            cases = c.failure_cases[:max_cases]
            keys = list(dict.fromkeys(k for case in cases for k in case))
            lines += [
                "",
                f"## {c.name}: first {len(cases)} of {c.n_failures} failures",
                "",
                "| " + " | ".join(keys) + " |",
                "|" + "---|" * len(keys),
            ]
            lines += [
                "| " + " | ".join(_md(case.get(k, "")) for k in keys) + " |" for case in cases
            ]
        return "\n".join(lines) + "\n"

    def write(self, path: str | os.PathLike[str]) -> str:
        """Write the report as canonical JSON, atomically; returns the file's SHA-256."""
        return atomic_write_text(path, canonical_json(self.model_dump(mode="json")) + "\n")

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> AuditReport:
        """Load a report written by ``write``."""
        return cls.model_validate_json(Path(path).read_text(encoding="utf-8"))


def _md(value: Any) -> str:
    text = f"{value:.4g}" if isinstance(value, float) else str(value)
    return text.replace("|", "\\|").replace("\n", " ")


def _json_safe(value: Any) -> Any:
    """Plain JSON values: numpy scalars unwrapped, non-finite floats as strings ("nan")."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else str(value)
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return str(value)


def _stat(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


# -- accumulation -----------------------------------------------------------------------------
@dataclass
class _Failures:
    """An exact failure count plus the first ``MAX_FAILURE_CASES`` examples."""

    count: int = 0
    cases: list[dict[str, Any]] = field(default_factory=list)

    @property
    def room(self) -> int:
        return MAX_FAILURE_CASES - len(self.cases)

    def add(self, n: int, cases: Sequence[Mapping[str, Any]] = ()) -> None:
        self.count += int(n)
        for case in cases[: max(self.room, 0)]:
            self.cases.append(_json_safe(dict(case)))


@dataclass
class _Moments:
    """Count, mean and sum of squared deviations, merged shard by shard (Chan et al.)."""

    n: int = 0
    mean: float = 0.0
    m2: float = 0.0

    def add(self, values: npt.NDArray[Any]) -> None:
        k = int(values.size)
        if k == 0:
            return
        mean = float(np.mean(values, dtype=np.float64))
        m2 = float(np.sum(np.square(values.astype(np.float64) - mean)))
        total = self.n + k
        delta = mean - self.mean
        self.m2 += m2 + delta * delta * self.n * k / total
        self.mean += delta * k / total
        self.n = total

    @property
    def std(self) -> float:
        return math.sqrt(self.m2 / self.n) if self.n else math.nan


@dataclass
class _Records:
    """Per-record summaries of one shard (see the module docstring for what a record is)."""

    episode_id: IntArray
    shard: IntArray
    start: IntArray
    length: IntArray
    first_t: IntArray
    t_gaps: IntArray  # rows whose t is not the previous row's t + 1
    n_terminal: IntArray  # rows with terminated or truncated
    last_terminal: BoolArray
    accepted_rows: IntArray


@dataclass
class _State:
    schema: _Failures = field(default_factory=_Failures)
    nonfinite: _Failures = field(default_factory=_Failures)
    bounds: _Failures = field(default_factory=_Failures)
    moments: dict[str, _Moments] = field(default_factory=dict)
    records: list[_Records] = field(default_factory=list)
    shards: list[ShardSummary] = field(default_factory=list)
    scene_of_shard: list[str] = field(default_factory=list)
    dims: tuple[int, int] | None = None
    timings: dict[str, float] = field(
        default_factory=lambda: dict.fromkeys(("read", "hash", "wait", "pandera", "checks"), 0.0)
    )


# -- the audit --------------------------------------------------------------------------------
class DatasetAudit:
    """Audits a set of shards against ``AuditThresholds`` (and the curriculum's attempt split).

    ``expected_attempts`` maps scene -> fraction of attempts (summing to 1); without it the
    ``scene_distribution`` check is skipped.
    """

    def __init__(
        self,
        thresholds: AuditThresholds,
        expected_attempts: Mapping[str, float] | None = None,
    ) -> None:
        self.thresholds = thresholds
        self.expected_attempts: dict[str, float] | None = None
        if expected_attempts is not None:
            expected = {str(k): float(v) for k, v in expected_attempts.items()}
            if not expected or any(not (0.0 <= v <= 1.0) for v in expected.values()):
                raise ValueError(f"expected_attempts must be fractions in [0, 1], got {expected}")
            total = sum(expected.values())
            if not math.isclose(total, 1.0, abs_tol=1e-6):
                raise ValueError(f"expected_attempts must sum to 1, got {total:.6g}")
            self.expected_attempts = expected
        self._schemas: dict[tuple[int, int], pa.DataFrameSchema] = {}

    @classmethod
    def from_preregistration(cls, prereg: PreRegistration) -> DatasetAudit:
        """The audit a campaign pre-registered: its thresholds and its attempt split."""
        return cls(prereg.gates.audit, expected_attempts=dict(prereg.curriculum.attempts))

    # -- entry point --------------------------------------------------------------------
    def run(
        self,
        shard_paths: Sequence[str | os.PathLike[str]],
        ledger_hashes: Mapping[str, str] | None = None,
    ) -> AuditReport:
        """Audit ``shard_paths``; ``ledger_hashes`` maps shard path -> recorded SHA-256.

        Raises ``ValueError`` for an empty list, a path listed twice or a file that is not a
        readable Parquet file, and ``FileNotFoundError`` for a missing one (each naming the
        path): those are caller errors, not dataset faults to report.
        """
        started = time.perf_counter()
        if isinstance(shard_paths, (str, os.PathLike)):
            raise TypeError("shard_paths must be a sequence of paths, not a single path")
        paths = [Path(p) for p in shard_paths]
        if not paths:
            raise ValueError("no shards to audit: shard_paths is empty")
        seen: dict[Path, Path] = {}
        for path in paths:
            resolved = path.resolve()
            if resolved in seen:
                raise ValueError(f"shard {path} is listed twice (also as {seen[resolved]})")
            seen[resolved] = path
            if not path.exists():
                raise FileNotFoundError(f"shard {path} does not exist")
            if not path.is_file():
                raise ValueError(f"shard {path} is not a file")

        state = _State()
        # Shard i+1 is decoded and hashed on two worker threads (pyarrow and hashlib release the
        # GIL) while shard i is validated and checked: two shards in memory at most.
        with (
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="audit-read") as pool,
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="audit-hash") as hasher,
        ):
            pending = pool.submit(_load_shard, paths[0], hasher)
            for index, path in enumerate(paths):
                t0 = time.perf_counter()
                loaded = pending.result()
                state.timings["wait"] += time.perf_counter() - t0
                if index + 1 < len(paths):
                    pending = pool.submit(_load_shard, paths[index + 1], hasher)
                state.timings["read"] += loaded.read_s
                state.timings["hash"] += loaded.hash_s
                self._audit_shard(index, path, loaded, state)
                del loaded

        t0 = time.perf_counter()
        records = _concat_records(state.records)
        bptt, whole, malformed = self._check_bptt(records, state)
        first = _first_records(records)
        episodes_per_scene, accepted_per_scene = self._scene_counts(records, first, state)
        checks = [
            self._schema_result(state),
            self._finite_result(state),
            self._bounds_result(state),
            self._scene_result(episodes_per_scene, state),
            self._action_distribution_result(state),
            self._lengths_result(records, ~malformed),
            bptt,
            self._duplicates_result(records, whole, state),
            self._hash_result(state, ledger_hashes),
        ]
        state.timings["checks"] += time.perf_counter() - t0
        state.timings["total"] = time.perf_counter() - started
        return AuditReport(
            passed=all(c.passed for c in checks if not c.skipped),
            checks=checks,
            shards=state.shards,
            rows=sum(s.rows for s in state.shards),
            episodes=len(first),
            episodes_per_scene=episodes_per_scene,
            accepted_per_scene=accepted_per_scene,
            created_at=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            thresholds=self.thresholds.model_dump(mode="json"),
            expected_attempts=self.expected_attempts,
            timings_s={k: round(v, 6) for k, v in state.timings.items()},
        )

    # -- one shard ----------------------------------------------------------------------
    def _audit_shard(self, index: int, path: Path, loaded: _Loaded, state: _State) -> None:
        schema, frame, sha256, size = loaded.schema, loaded.frame, loaded.sha256, loaded.bytes
        metadata = schema.metadata or {}
        scene = self._shard_scene(path, metadata, state.schema)
        try:
            dims = dims_from_metadata(metadata) or dims_from_columns(schema.names)
        except ValueError:  # unparsable dims in the metadata
            dims = dims_from_columns(schema.names)
            _shard_fault(state.schema, path, "dims", "unparsable obs/action dims in the metadata")
        if state.dims is None:
            state.dims = dims
        elif dims != state.dims:
            _shard_fault(
                state.schema,
                path,
                "dims",
                f"obs_dim, action_dim = {dims}, first shard has {state.dims}",
            )
        version = metadata.get(META_SCHEMA_VERSION)
        if version is not None and version != SCHEMA_VERSION.encode():
            _shard_fault(state.schema, path, "schema_version", version.decode(errors="replace"))
        float_columns = [f.name for f in schema if pa_arrow.types.is_floating(f.type)]
        rows = len(frame)

        t4 = time.perf_counter()
        self._validate(frame, dims, path, state.schema)
        t5 = time.perf_counter()
        state.timings["pandera"] += t5 - t4

        ids = _int_column(frame, "episode_id")
        ts = _int_column(frame, "t")
        self._scan_values(frame, float_columns, dims[1], path, ids, ts, state)
        episodes = 0
        flags = [_bool_column(frame, c) for c in ("terminated", "truncated", "accepted")]
        if ids is not None and ts is not None and rows and all(f is not None for f in flags):
            terminated, truncated, accepted = flags
            assert terminated is not None and truncated is not None and accepted is not None
            rec = _shard_records(index, ids, ts, terminated | truncated, accepted)
            state.records.append(rec)
            episodes = int(np.unique(rec.episode_id).size)
        state.shards.append(
            ShardSummary(
                path=str(path),
                scene=scene,
                sha256=sha256,
                bytes=size,
                rows=rows,
                episodes=episodes,
            )
        )
        state.scene_of_shard.append(scene if scene is not None else UNKNOWN_SCENE)
        state.timings["checks"] += time.perf_counter() - t5

    @staticmethod
    def _shard_scene(
        path: Path, metadata: Mapping[bytes, bytes], failures: _Failures
    ) -> str | None:
        """The scene from the shard's metadata, else its hive directory; unknown or
        contradictory scenes are schema failures. The metadata wins a contradiction (it
        travels with the file)."""
        from_dir = scene_of_path(path)
        raw = metadata.get(META_SCENE)
        from_meta = raw.decode(errors="replace") if raw is not None else None
        if from_meta is None and from_dir is None:
            _shard_fault(
                failures,
                path,
                "scene_known",
                "no scene in the metadata nor a scene=<bucket> directory",
            )
            return None
        if from_meta is not None and from_dir is not None and from_meta != from_dir:
            _shard_fault(
                failures,
                path,
                "scene_consistent",
                f"metadata scene {from_meta!r} but directory scene={from_dir}",
            )
        return from_meta if from_meta is not None else from_dir

    def _validate(self, frame: Any, dims: tuple[int, int], path: Path, failures: _Failures) -> None:
        """pandera over every row (lazy: every failure at once), once per shard."""
        if dims[0] < 1 or dims[1] < 1:
            _shard_fault(failures, path, "dims", f"obs_dim, action_dim = {dims}")
            return
        schema = self._schemas.get(dims)
        if schema is None:
            schema = self._schemas[dims] = shard_pandera_schema(*dims)
        try:
            schema.validate(frame, lazy=True, inplace=True)
        except SchemaErrors as err:
            cases = err.failure_cases
            n = len(cases)
            examples = cases.head(max(failures.room, 0)).to_dict("records")
            failures.add(n, [_pandera_case(path, case, frame) for case in examples])
        except SchemaError as err:  # pragma: no cover - lazy=True raises SchemaErrors
            failures.add(1, [{"shard": str(path), "check": "pandera", "failure_case": str(err)}])

    def _scan_values(
        self,
        frame: Any,
        float_columns: list[str],
        action_dim: int,
        path: Path,
        ids: IntArray | None,
        ts: IntArray | None,
        state: _State,
    ) -> None:
        """Finite values, action bounds and action moments: one vectorised pass per column."""
        bound = self.thresholds.action_limit + self.thresholds.action_tolerance
        action_names = {f"action_{i}" for i in range(action_dim)}
        bounded = action_names | {f"nominal_{i}" for i in range(action_dim)}

        def where(rows: IntArray, column: str, values: npt.NDArray[Any]) -> list[dict[str, Any]]:
            return [
                {
                    "shard": str(path),
                    "row": int(r),
                    "episode_id": None if ids is None else int(ids[r]),
                    "t": None if ts is None else int(ts[r]),
                    "column": column,
                    "value": float(values[r]),
                }
                for r in rows
            ]

        for name in float_columns:
            values = frame[name].to_numpy()
            finite = np.isfinite(values)
            all_finite = bool(finite.all())
            if not all_finite:
                bad = np.flatnonzero(~finite)
                state.nonfinite.add(bad.size, where(bad[: state.nonfinite.room], name, values))
            if name in bounded:
                outside = np.abs(values) > bound
                if not all_finite:
                    outside &= finite
                if outside.any():
                    bad = np.flatnonzero(outside)
                    state.bounds.add(bad.size, where(bad[: state.bounds.room], name, values))
            if name in action_names:
                state.moments.setdefault(name, _Moments()).add(
                    values if all_finite else values[finite]
                )

    # -- checks -------------------------------------------------------------------------
    @staticmethod
    def _schema_result(state: _State) -> CheckResult:
        f = state.schema
        shards = len(state.shards)
        summary = (
            f"{shards} shards match the shard schema"
            if not f.count
            else f"{f.count} schema failures (pandera cases and shard-level problems)"
        )
        return CheckResult(
            name="schema",
            passed=f.count == 0,
            summary=summary,
            n_failures=f.count,
            failure_cases=f.cases,
        )

    def _finite_result(self, state: _State) -> CheckResult:
        f, limit = state.nonfinite, self.thresholds.max_nonfinite
        return CheckResult(
            name="finite_values",
            passed=f.count <= limit,
            summary=f"{f.count} NaN/inf/null float values (allowed {limit})",
            n_failures=f.count,
            failure_cases=f.cases,
            stats={"nonfinite": float(f.count)},
        )

    def _bounds_result(self, state: _State) -> CheckResult:
        f = state.bounds
        limit, tol = self.thresholds.action_limit, self.thresholds.action_tolerance
        return CheckResult(
            name="action_bounds",
            passed=f.count == 0,
            summary=f"{f.count} executed/nominal action values outside ±{limit:g} (+{tol:g})",
            n_failures=f.count,
            failure_cases=f.cases,
        )

    def _scene_counts(
        self, records: _Records, first: IntArray, state: _State
    ) -> tuple[dict[str, int], dict[str, int]]:
        """Distinct episodes (and accepted ones) per known scene, by each id's first record."""
        scenes = sorted(
            {s for s in state.scene_of_shard if s != UNKNOWN_SCENE}
            | set(self.expected_attempts or {})
        )
        episodes = dict.fromkeys(scenes, 0)
        accepted = dict.fromkeys(scenes, 0)
        if first.size:
            shard_scene = np.array(state.scene_of_shard, dtype=object)
            shard_of = records.shard[first]
            acc = records.accepted_rows[first] == records.length[first]
            per_shard = np.bincount(shard_of, minlength=len(shard_scene))
            acc_shard = np.bincount(shard_of, weights=acc, minlength=len(shard_scene))
            for s, scene in enumerate(shard_scene):
                if scene == UNKNOWN_SCENE:
                    continue
                episodes[scene] += int(per_shard[s])
                accepted[scene] += int(acc_shard[s])
        return episodes, accepted

    def _scene_result(self, episodes: Mapping[str, int], state: _State) -> CheckResult:
        expected = self.expected_attempts
        total = sum(episodes.values())
        observed = {s: (n / total if total else math.nan) for s, n in episodes.items()}
        stats: dict[str, float | None] = {f"fraction_{s}": _stat(v) for s, v in observed.items()}
        if expected is None:
            return CheckResult(
                name="scene_distribution",
                passed=True,
                skipped=True,
                stats=stats,
                summary="skipped: no expected attempt distribution given",
            )
        tol = self.thresholds.scene_tolerance
        cases = [
            {
                "scene": s,
                "episodes": episodes.get(s, 0),
                "observed": observed.get(s, 0.0),
                "expected": expected.get(s, 0.0),
            }
            for s in sorted(set(observed) | set(expected))
            if not abs(observed.get(s, 0.0) - expected.get(s, 0.0)) <= tol
        ]
        parts = ", ".join(
            f"{s} {observed.get(s, 0.0):.3f}/{expected.get(s, 0.0):.3f}"
            for s in sorted(set(observed) | set(expected))
        )
        summary = f"{total} episodes; observed/expected fractions {parts} (tolerance {tol:g})"
        if total == 0:
            summary = "no episodes in shards of a known scene"
        return CheckResult(
            name="scene_distribution",
            passed=not cases,
            summary=summary,
            n_failures=len(cases),
            failure_cases=cases,
            stats=stats,
        )

    def _action_distribution_result(self, state: _State) -> CheckResult:
        th = self.thresholds
        cases: list[dict[str, Any]] = []
        stats: dict[str, float | None] = {}
        parts: list[str] = []
        names = sorted(state.moments, key=lambda c: int(c.rsplit("_", 1)[1]))
        for name in names:
            m = state.moments[name]
            mean, std = (m.mean if m.n else math.nan), m.std
            stats[f"mean_{name}"], stats[f"std_{name}"] = _stat(mean), _stat(std)
            parts.append(f"{name} mean {mean:+.3f} std {std:.3f}")
            reasons = []
            if not std >= th.min_action_std:
                reasons.append(f"std {std:.4g} < {th.min_action_std:g} (degenerate teacher)")
            if not abs(mean) <= th.max_abs_action_mean:
                reasons.append(f"|mean| {abs(mean):.4g} > {th.max_abs_action_mean:g} (biased)")
            if reasons:
                cases.append(
                    {
                        "column": name,
                        "mean": mean,
                        "std": std,
                        "values": m.n,
                        "reason": "; ".join(reasons),
                    }
                )
        if not names:
            cases.append({"column": "action_*", "reason": "no executed action columns"})
        summary = "; ".join(parts) or "no executed action values"
        return CheckResult(
            name="action_distribution",
            passed=not cases,
            summary=summary,
            n_failures=len(cases),
            failure_cases=cases,
            stats=stats,
        )

    def _lengths_result(self, records: _Records, ok: BoolArray) -> CheckResult:
        """Lengths of the records ``bptt_integrity`` accepted (``ok``)."""
        th = self.thresholds
        lengths = records.length[ok].astype(np.float64)
        n = int(lengths.size)
        if n == 0:
            return CheckResult(
                name="trajectory_lengths",
                passed=False,
                n_failures=0,
                summary="no well-formed episodes to measure",
            )
        mean, std = float(lengths.mean()), float(lengths.std())
        short = lengths < th.min_episode_length
        long = lengths > th.max_episode_length
        z = np.abs(lengths - mean) / std if std > 0 else np.zeros(n)
        outlier = z > th.length_outlier_z
        fraction = float(outlier.mean())
        too_many = fraction > th.max_length_outlier_fraction
        bad = short | long | (outlier if too_many else np.zeros(n, dtype=bool))
        idx = np.flatnonzero(ok)[np.flatnonzero(bad)[:MAX_FAILURE_CASES]]
        pos = np.flatnonzero(bad)[:MAX_FAILURE_CASES]
        cases = [
            {
                "episode_id": int(records.episode_id[i]),
                "shard_index": int(records.shard[i]),
                "length": int(records.length[i]),
                "z": float(z[p]),
                "reason": "too short" if short[p] else "too long" if long[p] else "z outlier",
            }
            for i, p in zip(idx, pos, strict=True)
        ]
        summary = (
            f"{n} episodes, length {int(lengths.min())}..{int(lengths.max())} "
            f"(mean {mean:.1f}, std {std:.1f}); {int(short.sum())} < {th.min_episode_length}, "
            f"{int(long.sum())} > {th.max_episode_length}; z > {th.length_outlier_z:g}: "
            f"{int(outlier.sum())} ({fraction:.2%}, allowed {th.max_length_outlier_fraction:.2%})"
        )
        return CheckResult(
            name="trajectory_lengths",
            passed=not bad.any(),
            summary=summary,
            n_failures=int(bad.sum()),
            failure_cases=cases,
            stats={
                "mean": mean,
                "std": std,
                "min": float(lengths.min()),
                "max": float(lengths.max()),
                "outlier_fraction": fraction,
            },
        )

    @staticmethod
    def _check_bptt(records: _Records, state: _State) -> tuple[CheckResult, BoolArray, BoolArray]:
        """Every record a whole episode. Returns the result, the mask of whole records
        (t from 0, one terminal flag, on the last step) and the mask of rejected ones."""
        n = records.episode_id.size
        head_bad = records.first_t != 0
        gaps = records.t_gaps > 0
        term_bad = (records.n_terminal != 1) | ~records.last_terminal
        acc_bad = (records.accepted_rows != 0) & (records.accepted_rows != records.length)
        whole = ~(head_bad | gaps | term_bad)
        bad = ~whole | acc_bad
        # What a headless record is: the tail of an episode whose head is elsewhere.
        same_id, same_shard = _group_sizes(records)
        interleaved = head_bad & (same_shard > 1)
        split = head_bad & ~interleaved & (same_id > 1)
        headless = head_bad & ~interleaved & ~split
        early = (records.n_terminal > 1) | ((records.n_terminal == 1) & ~records.last_terminal)
        missing = records.n_terminal == 0
        cases = []
        for i in np.flatnonzero(bad)[:MAX_FAILURE_CASES]:
            reasons = [
                text
                for flag, text in (
                    (split[i], "continues an episode from another shard"),
                    (interleaved[i], "not contiguous: the episode resumes after other rows"),
                    (headless[i], f"starts at t={int(records.first_t[i])}, not 0"),
                    (gaps[i], f"{int(records.t_gaps[i])} steps where t does not advance by 1"),
                    (missing[i], "no terminal flag on the last step"),
                    (early[i], "terminal flag before the last step"),
                    (acc_bad[i], "accepted changes within the episode"),
                )
                if flag
            ]
            cases.append(
                {
                    "shard": state.shards[int(records.shard[i])].path,
                    "episode_id": int(records.episode_id[i]),
                    "row": int(records.start[i]),
                    "t_first": int(records.first_t[i]),
                    "length": int(records.length[i]),
                    "reason": "; ".join(reasons),
                }
            )
        counts = {
            "split across shards": int(split.sum()),
            "not contiguous": int(interleaved.sum()),
            "not starting at 0": int(headless.sum()),
            "t gaps": int(gaps.sum()),
            "terminal missing": int(missing.sum()),
            "terminal early": int(early.sum()),
            "accepted varies": int(acc_bad.sum()),
        }
        n_bad = int(bad.sum())
        detail = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
        summary = (
            f"{n} episode records, all whole episodes"
            if not n_bad
            else (f"{n_bad} of {n} episode records are not whole episodes: {detail}")
        )
        result = CheckResult(
            name="bptt_integrity",
            passed=n_bad == 0,
            summary=summary,
            n_failures=n_bad,
            failure_cases=cases,
            stats={k.replace(" ", "_"): float(v) for k, v in counts.items()},
        )
        return result, whole, bad

    @staticmethod
    def _duplicates_result(records: _Records, whole: BoolArray, state: _State) -> CheckResult:
        ids = records.episode_id[whole]
        unique, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
        dup_ids = unique[counts > 1]
        extra = int((counts[counts > 1] - 1).sum())
        cases = []
        if dup_ids.size:
            where = np.flatnonzero(whole)
            for eid in dup_ids[:MAX_FAILURE_CASES]:
                copies = where[inverse == np.searchsorted(unique, eid)]
                cases.append(
                    {
                        "episode_id": int(eid),
                        "copies": int(copies.size),
                        "where": [
                            f"{state.shards[int(records.shard[c])].path}:{int(records.start[c])}"
                            for c in copies
                        ],
                    }
                )
        summary = (
            f"{unique.size} whole episodes, no id recorded twice"
            if not extra
            else f"{dup_ids.size} episode ids recorded as more than one whole episode "
            f"({extra} extra copies)"
        )
        return CheckResult(
            name="duplicate_episodes",
            passed=extra == 0,
            summary=summary,
            n_failures=extra,
            failure_cases=cases,
            stats={"duplicated_ids": float(dup_ids.size)},
        )

    @staticmethod
    def _hash_result(state: _State, ledger_hashes: Mapping[str, str] | None) -> CheckResult:
        if ledger_hashes is None:
            return CheckResult(
                name="shard_hashes",
                passed=True,
                skipped=True,
                summary="skipped: no ledger hashes given",
            )
        recorded = {Path(p).resolve(): str(h).strip().lower() for p, h in ledger_hashes.items()}
        failures = _Failures()
        for shard in state.shards:
            want = recorded.get(Path(shard.path).resolve())
            if want is None:
                failures.add(
                    1,
                    [
                        {
                            "shard": shard.path,
                            "reason": "not recorded in the ledger",
                            "sha256": shard.sha256,
                        }
                    ],
                )
            elif want != shard.sha256:
                failures.add(
                    1,
                    [
                        {
                            "shard": shard.path,
                            "reason": "hash differs from the ledger",
                            "sha256": shard.sha256,
                            "ledger_sha256": want,
                        }
                    ],
                )
        summary = (
            f"{len(state.shards)} shard hashes match the ledger"
            if not failures.count
            else f"{failures.count} of {len(state.shards)} shards do not match the ledger"
        )
        return CheckResult(
            name="shard_hashes",
            passed=failures.count == 0,
            summary=summary,
            n_failures=failures.count,
            failure_cases=failures.cases,
        )


# -- reading --------------------------------------------------------------------------------
@dataclass
class _Loaded:
    schema: pa_arrow.Schema
    frame: Any  # pandas.DataFrame
    sha256: str
    bytes: int
    read_s: float
    hash_s: float


def _load_shard(path: Path, hasher: ThreadPoolExecutor) -> _Loaded:
    """Memory-map a shard, hash its bytes (on ``hasher``) while decoding them, and make the
    pandas frame: the file is read once, and the hash is of exactly the bytes audited."""
    t0 = time.perf_counter()
    try:
        source = pa_arrow.memory_map(str(path), "r")
    except FileNotFoundError:
        raise FileNotFoundError(f"shard {path} does not exist") from None
    except (OSError, pa_arrow.ArrowException) as err:
        raise ValueError(f"shard {path} cannot be opened: {err}") from err
    with source:
        buffer = source.read_buffer()
        digest = hasher.submit(_sha256, buffer)
        try:
            table = pq.read_table(pa_arrow.BufferReader(buffer))
        except (OSError, pa_arrow.ArrowException) as err:
            raise ValueError(f"shard {path} is not a readable Parquet file: {err}") from err
        finally:
            sha256, hash_s = digest.result()
        size = int(buffer.size)
    # One contiguous chunk per column makes the pandas frame a zero-copy view (bar the
    # bit-packed bools), and pandera validates it in place, without its defensive copy.
    frame = table.combine_chunks().to_pandas(split_blocks=True, self_destruct=True)
    schema = table.schema
    del table
    return _Loaded(schema, frame, sha256, size, read_s=time.perf_counter() - t0, hash_s=hash_s)


def _sha256(buffer: pa_arrow.Buffer) -> tuple[str, float]:
    t0 = time.perf_counter()
    return hashlib.sha256(memoryview(buffer)).hexdigest(), time.perf_counter() - t0


# -- vectorised helpers -----------------------------------------------------------------------
def _int_column(frame: Any, name: str) -> IntArray | None:
    """``name`` as int64 (nulls as -1), or None when absent or not numeric."""
    if name not in frame.columns:
        return None
    series = frame[name]
    values = series.to_numpy()
    if values.dtype.kind in "iu":
        return np.asarray(values, dtype=np.int64)
    try:
        return np.asarray(series.fillna(-1).to_numpy(dtype=np.float64), dtype=np.int64)
    except (TypeError, ValueError):
        return None


def _bool_column(frame: Any, name: str) -> BoolArray | None:
    """``name`` as bool (nulls as False), or None when absent or not convertible."""
    if name not in frame.columns:
        return None
    series = frame[name]
    values = series.to_numpy()
    if values.dtype == np.bool_:
        return np.asarray(values)
    try:
        return np.asarray(series.fillna(False).to_numpy(dtype=np.float64) != 0)
    except (TypeError, ValueError):
        return None


def _shard_records(
    shard: int, ids: IntArray, ts: IntArray, terminal: BoolArray, accepted: BoolArray
) -> _Records:
    """Cut one shard into episode records and summarise each (no loop over rows or records)."""
    n = ids.size
    boundary = np.empty(n, dtype=bool)
    boundary[0] = True
    np.not_equal(ids[1:], ids[:-1], out=boundary[1:])
    boundary |= ts == 0
    starts = np.flatnonzero(boundary)
    ends = np.append(starts[1:], n)
    gap = np.zeros(n, dtype=bool)
    np.not_equal(ts[1:], ts[:-1] + 1, out=gap[1:])
    gap &= ~boundary
    return _Records(
        episode_id=ids[starts],
        shard=np.full(starts.size, shard, dtype=np.int64),
        start=starts.astype(np.int64),
        length=(ends - starts).astype(np.int64),
        first_t=ts[starts],
        t_gaps=np.add.reduceat(gap, starts, dtype=np.int64),
        n_terminal=np.add.reduceat(terminal, starts, dtype=np.int64),
        last_terminal=terminal[ends - 1],
        accepted_rows=np.add.reduceat(accepted, starts, dtype=np.int64),
    )


def _concat_records(parts: list[_Records]) -> _Records:
    if not parts:
        i64, flag = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
        return _Records(i64, i64, i64, i64, i64, i64, i64, flag, i64)
    return _Records(
        **{
            name: np.concatenate([getattr(p, name) for p in parts])
            for name in _Records.__dataclass_fields__
        }
    )


def _group_sizes(records: _Records) -> tuple[IntArray, IntArray]:
    """Per record: how many records share its episode id, and its (episode id, shard)."""
    n = records.episode_id.size
    if n == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    order = np.lexsort((records.start, records.shard, records.episode_id))
    eid, shard = records.episode_id[order], records.shard[order]

    def sizes(new_group: BoolArray) -> IntArray:
        starts = np.flatnonzero(new_group)
        counts = np.diff(np.append(starts, n))
        out = np.empty(n, dtype=np.int64)
        out[order] = np.repeat(counts, counts)
        return out

    id_change = np.empty(n, dtype=bool)
    id_change[0] = True
    np.not_equal(eid[1:], eid[:-1], out=id_change[1:])
    pair_change = id_change.copy()
    pair_change[1:] |= shard[1:] != shard[:-1]
    return sizes(id_change), sizes(pair_change)


def _first_records(records: _Records) -> IntArray:
    """Index of each distinct episode id's first record (in shard order, then row order)."""
    if records.episode_id.size == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort((records.start, records.shard, records.episode_id))
    eid = records.episode_id[order]
    first = np.empty(eid.size, dtype=bool)
    first[0] = True
    np.not_equal(eid[1:], eid[:-1], out=first[1:])
    return np.asarray(order[first], dtype=np.int64)


def _shard_fault(failures: _Failures, path: Path, check: str, text: str) -> None:
    """A shard-level schema failure (not a pandera row): one count, one example."""
    failures.add(1, [{"shard": str(path), "check": check, "failure_case": text}])


def _pandera_case(path: Path, case: Mapping[str, Any], frame: Any) -> dict[str, Any]:
    """A pandera failure case with the shard, and the episode/step of a row-level failure."""
    out: dict[str, Any] = {
        "shard": str(path),
        "column": case.get("column"),
        "check": case.get("check"),
        "failure_case": case.get("failure_case"),
    }
    index = case.get("index")
    if isinstance(index, (int, np.integer)) and 0 <= int(index) < len(frame):
        out["row"] = int(index)
        for name in ("episode_id", "t"):
            if name in frame.columns:
                out[name] = frame[name].iloc[int(index)]
    column = out["column"]
    if isinstance(column, float) and math.isnan(column):
        out["column"] = None
    return out
