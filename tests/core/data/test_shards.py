"""Shard tables: the collected layout, the schema, atomic writes and hashes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from parallelcbf_core.data.collection import collect_episodes
from parallelcbf_core.data.integrity import atomic_write_json, canonical_json, sha256_file
from parallelcbf_core.data.schema import shard_pandera_schema
from parallelcbf_core.data.shards import read_shard, shard_path, shard_scene, write_shard
from parallelcbf_core.types import TerminationReason


@pytest.fixture(scope="module")
def collected():  # type: ignore[no-untyped-def]
    return collect_episodes("dynamic", 48, seed=7, first_episode_id=1000)


def test_rows_are_whole_episodes_in_step_order(collected) -> None:  # type: ignore[no-untyped-def]
    frame = collected.table.to_pandas()
    assert collected.attempted == 48 and frame["episode_id"].nunique() == 48
    assert frame["episode_id"].min() == 1000
    assert frame["episode_id"].is_monotonic_increasing  # contiguous per episode
    for _, episode in frame.groupby("episode_id"):
        assert episode["t"].tolist() == list(range(len(episode)))
        done = (episode["terminated"] | episode["truncated"]).to_numpy()
        assert done[-1] and not done[:-1].any()
        assert episode["termination_reason"].iloc[-1] != TerminationReason.RUNNING
        assert (episode["termination_reason"].iloc[:-1] == TerminationReason.RUNNING).all()
        success = episode["termination_reason"].iloc[-1] == TerminationReason.SUCCESS
        assert (episode["accepted"] == success).all()
    assert collected.accepted == frame.groupby("episode_id")["accepted"].first().sum()
    assert sum(collected.outcomes.values()) == 48
    assert np.abs(frame[["action_0", "action_1"]].to_numpy()).max() <= 1.0


def test_collection_is_deterministic_per_seed(collected) -> None:  # type: ignore[no-untyped-def]
    again = collect_episodes("dynamic", 48, seed=7, first_episode_id=1000)
    assert again.table.equals(collected.table)
    other = collect_episodes("dynamic", 48, seed=8, first_episode_id=1000)
    assert not other.table.equals(collected.table)


def test_schema_validates_collected_rows(collected) -> None:  # type: ignore[no-untyped-def]
    shard_pandera_schema(42, 2).validate(collected.table.to_pandas(), lazy=True)


def test_write_shard_is_atomic_hashed_and_round_trips(tmp_path: Path, collected) -> None:  # type: ignore[no-untyped-def]
    path = shard_path(tmp_path, "dynamic", "shard-0000")
    info = write_shard(collected.table, path, scene="dynamic")
    assert path == Path(info.path) and path.parent.name == "scene=dynamic"
    assert info.sha256 == sha256_file(path) and info.bytes == path.stat().st_size
    assert info.rows == collected.table.num_rows and info.episodes == 48
    assert read_shard(path).equals(collected.table.replace_schema_metadata(
        read_shard(path).schema.metadata))
    assert shard_scene(path) == "dynamic"
    assert not list(path.parent.glob("*.tmp"))


def test_write_shard_rejects_a_wrong_column_set(tmp_path: Path, collected) -> None:  # type: ignore[no-untyped-def]
    table = collected.table.drop_columns(["h_soft"]).append_column(
        "extra", pa.array(np.zeros(collected.table.num_rows)))
    with pytest.raises(ValueError, match=r"missing \['h_soft'\], extra \['extra'\]"):
        write_shard(table, tmp_path / "bad.parquet", scene="dynamic")
    assert not list(tmp_path.rglob("*.parquet")) and not list(tmp_path.rglob("*.tmp"))


def test_canonical_json_is_deterministic_and_refuses_nan(tmp_path: Path) -> None:
    assert canonical_json({"b": 1, "a": [1.5, "é"]}) == '{"a":[1.5,"é"],"b":1}'
    with pytest.raises(ValueError):
        canonical_json({"x": float("nan")})
    sha = atomic_write_json(tmp_path / "x.json", {"b": 1, "a": 2})
    assert sha == sha256_file(tmp_path / "x.json")
