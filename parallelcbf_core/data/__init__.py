"""Layer-3 data: the shard schema (pyarrow + pandera), the shard writer and reader, and the
integrity primitives (canonical JSON, SHA-256, atomic writes) every artifact goes through."""

from parallelcbf_core.data.integrity import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    canonical_json,
    sha256_bytes,
    sha256_file,
)
from parallelcbf_core.data.schema import (
    SCHEMA_VERSION,
    action_columns,
    nominal_columns,
    obs_columns,
    shard_arrow_schema,
    shard_pandera_schema,
)
from parallelcbf_core.data.shards import (
    ShardInfo,
    read_shard,
    scene_of_path,
    shard_path,
    shard_scene,
    write_shard,
)

__all__ = [
    "SCHEMA_VERSION",
    "ShardInfo",
    "action_columns",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "canonical_json",
    "nominal_columns",
    "obs_columns",
    "read_shard",
    "scene_of_path",
    "sha256_bytes",
    "sha256_file",
    "shard_arrow_schema",
    "shard_pandera_schema",
    "shard_path",
    "shard_scene",
    "write_shard",
]
