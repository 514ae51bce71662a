"""Writing and reading Parquet shards: zstd, hive layout, atomic, hashed on write."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from parallelcbf_core.data.integrity import ARTIFACT_MODE, fsync_directory, sha256_file
from parallelcbf_core.data.schema import META_SCENE, dims_from_columns, shard_arrow_schema

COMPRESSION = "zstd"
ROW_GROUP_SIZE = 1 << 17


@dataclass(frozen=True)
class ShardInfo:
    """What a written shard is: enough for the ledger to record and later verify it."""

    path: str
    sha256: str
    bytes: int
    rows: int
    episodes: int
    scene: str


def shard_path(root: str | os.PathLike[str], scene: str, name: str) -> Path:
    """``root/scene=<scene>/<name>.parquet``: the hive layout pyarrow datasets read."""
    return Path(root) / f"scene={scene}" / f"{name}.parquet"


def scene_of_path(path: str | os.PathLike[str]) -> str | None:
    """The bucket of a shard from its hive directory (``scene=<bucket>``), or None."""
    for part in reversed(Path(path).parts[:-1]):
        if part.startswith("scene="):
            return part.removeprefix("scene=")
    return None


def write_shard(table: pa.Table, path: str | os.PathLike[str], scene: str) -> ShardInfo:
    """Write ``table`` as a zstd Parquet shard at ``path`` atomically; returns its metadata.

    The table is cast to the shard schema (so a wrong column set fails here, loudly, naming the
    difference) and the scene is stored in the schema metadata.
    """
    obs_dim, action_dim = dims_from_columns(table.column_names)
    schema = shard_arrow_schema(obs_dim, action_dim, scene=scene)
    missing = sorted(set(schema.names) - set(table.column_names))
    extra = sorted(set(table.column_names) - set(schema.names))
    if missing or extra:
        raise ValueError(f"shard columns do not match the schema: missing {missing}, extra {extra}")
    table = table.select(schema.names).cast(schema)
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.fchmod(fd, ARTIFACT_MODE)
    os.close(fd)
    try:
        pq.write_table(
            table,
            tmp_name,
            compression=COMPRESSION,
            row_group_size=ROW_GROUP_SIZE,
            # dictionary-encode only the discrete columns: for continuous floats the dictionary
            # never pays off and costs ~4x write time and ~50 % more bytes
            use_dictionary=[f.name for f in table.schema if not pa.types.is_floating(f.type)],
        )
        with open(tmp_name, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
    fsync_directory(target.parent)
    episode_ids = table.column("episode_id").to_numpy()
    return ShardInfo(
        path=str(target),
        sha256=sha256_file(target),
        bytes=target.stat().st_size,
        rows=table.num_rows,
        episodes=int(np.unique(episode_ids).size),
        scene=scene,
    )


def read_shard(path: str | os.PathLike[str], columns: list[str] | None = None) -> pa.Table:
    """Read one shard (all columns, or ``columns``) without the hive partition column."""
    return pq.read_table(path, columns=columns, partitioning=None)


def shard_scene(path: str | os.PathLike[str]) -> str | None:
    """The scene a shard says it holds (schema metadata), falling back to its directory."""
    metadata = pq.read_schema(path).metadata or {}
    if META_SCENE in metadata:
        return str(metadata[META_SCENE].decode())
    return scene_of_path(path)


def episode_count(table: pa.Table) -> int:
    """Distinct episode ids in a shard table."""
    return len(pc.unique(table.column("episode_id")))
