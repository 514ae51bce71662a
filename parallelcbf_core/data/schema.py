"""The shard schema: one Parquet row per env-step of one episode.

A shard holds whole episodes of one curriculum bucket, in step order, and lives under a hive
directory ``scene=<bucket>/``; the bucket is therefore a path partition, not a file column (a
column of the same name would clash with the partition when read as a dataset), and it is also
stored in the file's schema metadata so a shard copied elsewhere still says what it holds.

Vector quantities are flattened into numbered float32 columns (``obs_0 .. obs_{D-1}``,
``action_0 ..``, ``nominal_0 ..``): columnar, zero-copy into numpy, and plain columns that a
pandera schema and SQL both understand. ``action`` is what was executed (the filtered action,
the behaviour-cloning label); ``nominal`` is what the teacher asked for.

The pandera schema checks structure only (columns, dtypes, no nulls in integer or flag columns,
valid codes). Value checks with thresholds (finite, inside the actuator box, ...) belong to
``DatasetAudit``, so that each failure is reported by exactly one named check.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import TYPE_CHECKING

import pyarrow as pa_arrow

from parallelcbf_core.types import TerminationReason

if TYPE_CHECKING:
    import pandera.pandas as pa

SCHEMA_VERSION = "1"
#: schema-metadata keys written into every shard
META_SCHEMA_VERSION = b"parallelcbf.schema_version"
META_SCENE = b"parallelcbf.scene"
META_OBS_DIM = b"parallelcbf.obs_dim"
META_ACTION_DIM = b"parallelcbf.action_dim"

_SCALAR_COLUMNS: tuple[tuple[str, pa_arrow.DataType], ...] = (
    ("episode_id", pa_arrow.int64()),
    ("t", pa_arrow.int32()),
)
_STEP_COLUMNS: tuple[tuple[str, pa_arrow.DataType], ...] = (
    ("reward", pa_arrow.float32()),
    ("terminated", pa_arrow.bool_()),
    ("truncated", pa_arrow.bool_()),
    ("termination_reason", pa_arrow.int8()),
    ("intervened", pa_arrow.bool_()),
    ("fallback", pa_arrow.bool_()),
    ("h_hard", pa_arrow.float32()),
    ("h_soft", pa_arrow.float32()),
    ("accepted", pa_arrow.bool_()),
)


def obs_columns(obs_dim: int) -> list[str]:
    return [f"obs_{i}" for i in range(obs_dim)]


def action_columns(action_dim: int) -> list[str]:
    return [f"action_{i}" for i in range(action_dim)]


def nominal_columns(action_dim: int) -> list[str]:
    return [f"nominal_{i}" for i in range(action_dim)]


def shard_arrow_schema(
    obs_dim: int, action_dim: int, scene: str | None = None
) -> pa_arrow.Schema:
    """The Arrow schema of a shard; ``scene`` goes into the schema metadata."""
    if obs_dim < 1 or action_dim < 1:
        raise ValueError(f"obs_dim and action_dim must be >= 1, got {obs_dim}, {action_dim}")
    fields = [pa_arrow.field(name, dtype, nullable=False) for name, dtype in _SCALAR_COLUMNS]
    for name in (*obs_columns(obs_dim), *action_columns(action_dim), *nominal_columns(action_dim)):
        fields.append(pa_arrow.field(name, pa_arrow.float32(), nullable=False))
    fields += [pa_arrow.field(name, dtype, nullable=False) for name, dtype in _STEP_COLUMNS]
    metadata = {
        META_SCHEMA_VERSION: SCHEMA_VERSION.encode(),
        META_OBS_DIM: str(obs_dim).encode(),
        META_ACTION_DIM: str(action_dim).encode(),
    }
    if scene is not None:
        metadata[META_SCENE] = scene.encode()
    return pa_arrow.schema(fields, metadata=metadata)


def dims_from_columns(columns: list[str]) -> tuple[int, int]:
    """``(obs_dim, action_dim)`` inferred from a shard's column names."""
    obs = sum(1 for c in columns if re.fullmatch(r"obs_\d+", c))
    act = sum(1 for c in columns if re.fullmatch(r"action_\d+", c))
    return obs, act


def dims_from_metadata(metadata: Mapping[bytes, bytes] | None) -> tuple[int, int] | None:
    """``(obs_dim, action_dim)`` from shard schema metadata, or None if absent."""
    if not metadata or META_OBS_DIM not in metadata or META_ACTION_DIM not in metadata:
        return None
    return int(metadata[META_OBS_DIM]), int(metadata[META_ACTION_DIM])


def shard_pandera_schema(obs_dim: int, action_dim: int) -> pa.DataFrameSchema:
    """The pandera schema of a shard read into pandas (structure, dtypes, codes).

    Float columns are nullable here on purpose: a NaN is a value fault that the audit's
    ``finite_values`` check names; reporting it twice would blur which check failed.
    """
    import pandera.pandas as pa  # deferred: importing pandera costs ~2 s, most callers never do

    reasons = [int(r) for r in TerminationReason]
    columns: dict[str, pa.Column] = {
        "episode_id": pa.Column("int64", nullable=False, checks=pa.Check.ge(0)),
        "t": pa.Column("int32", nullable=False, checks=pa.Check.ge(0)),
    }
    for name in (*obs_columns(obs_dim), *action_columns(action_dim), *nominal_columns(action_dim)):
        columns[name] = pa.Column("float32", nullable=True)
    columns.update(
        {
            "reward": pa.Column("float32", nullable=True),
            "terminated": pa.Column("bool", nullable=False),
            "truncated": pa.Column("bool", nullable=False),
            "termination_reason": pa.Column(
                "int8", nullable=False, checks=pa.Check.isin(reasons)
            ),
            "intervened": pa.Column("bool", nullable=False),
            "fallback": pa.Column("bool", nullable=False),
            "h_hard": pa.Column("float32", nullable=True),
            "h_soft": pa.Column("float32", nullable=True),
            "accepted": pa.Column("bool", nullable=False),
        }
    )
    return pa.DataFrameSchema(columns, strict=True, ordered=False, name="parallelcbf_shard")
