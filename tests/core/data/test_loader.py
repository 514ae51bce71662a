"""ShardWindowLoader: windows inside episodes, a stable episode split, bounded shuffling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
import torch

from parallelcbf_core.data.collection import collect_episodes
from parallelcbf_core.data.loader import ShardWindowLoader, WindowBatch, split_unit
from parallelcbf_core.data.schema import action_columns, obs_columns
from parallelcbf_core.data.shards import read_shard, shard_path, write_shard


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Three shards, 112 episodes; ``multi`` has rejected (timed-out) episodes."""
    root = tmp_path_factory.mktemp("shards")
    paths = []
    for k, (scene, attempts) in enumerate([("open", 40), ("single", 40), ("multi", 32)]):
        result = collect_episodes(scene, attempts, seed=11 + k, first_episode_id=1000 * k)
        path = shard_path(root, scene, f"shard-{k:04d}")
        write_shard(result.table, path, scene=scene)
        paths.append(path)
    return paths


def _table(paths: list[Path]) -> pa.Table:
    return pa.concat_tables([read_shard(p) for p in paths])


def _steps(batches: list[WindowBatch]) -> np.ndarray:
    """(episode_id, t) of every real step, in emission order: (S, 2)."""
    pairs = []
    for b in batches:
        eid = b.episode_id[:, None].expand_as(b.t)
        pairs.append(torch.stack([eid[b.mask], b.t[b.mask]], dim=1))
    return torch.cat(pairs).numpy()


def test_windows_are_slices_of_one_episode(shards: list[Path]) -> None:
    table = _table(shards)
    ids = table.column("episode_id").to_numpy()
    t = table.column("t").to_numpy()
    obs = np.stack([table.column(c).to_numpy() for c in obs_columns(42)], axis=1)
    act = np.stack([table.column(c).to_numpy() for c in action_columns(2)], axis=1)
    row_of = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(ids, t, strict=True))}
    length = {int(e): int(n) for e, n in zip(*np.unique(ids, return_counts=True), strict=True)}

    loader = ShardWindowLoader(shards, context=8, batch_size=32, split="all", accepted_only=False)
    batches = list(loader)
    padded_windows = 0
    for b in batches:
        assert b.obs.shape[1:] == (8, 42) and b.action.shape[1:] == (8, 2)
        assert b.obs.dtype == torch.float32 and b.mask.dtype == torch.bool
        for w in range(b.obs.shape[0]):
            eid, mask, steps = int(b.episode_id[w]), b.mask[w], b.t[w]
            n = int(mask.sum())
            # real steps first, then padding; consecutive t of one episode, starting at k*context
            assert mask.tolist() == [True] * n + [False] * (8 - n)
            first = int(steps[0])
            assert first % 8 == 0 and steps[:n].tolist() == list(range(first, first + n))
            assert n == min(8, length[eid] - first)
            padded_windows += n < 8
            rows = [row_of[(eid, s)] for s in range(first, first + n)]
            assert torch.equal(b.obs[w, :n], torch.from_numpy(obs[rows]))
            assert torch.equal(b.action[w, :n], torch.from_numpy(act[rows]))
            assert (steps[n:] == -1).all() and (b.obs[w, n:] == 0).all()
            assert b.episode_start[w].tolist() == [s == 0 for s in steps.tolist()]
    assert padded_windows > 0  # the tail windows were exercised


def test_every_step_of_the_split_appears_exactly_once_per_epoch(shards: list[Path]) -> None:
    table = _table(shards)
    accepted = table.filter(table.column("accepted"))
    ids = accepted.column("episode_id").to_numpy()
    expected = {(int(e), int(s)) for e, s in zip(ids, accepted.column("t").to_numpy(), strict=True)}
    assert len(np.unique(ids)) < 112  # some multi episodes were rejected

    seen: list[np.ndarray] = []
    for split in ("train", "val"):
        loader = ShardWindowLoader(shards, context=5, batch_size=24, split=split, seed=3)
        for _ in range(2):  # two epochs, each complete
            steps = _steps(list(loader))
            keys = steps[:, 0] * 10_000 + steps[:, 1]
            assert np.unique(keys).size == keys.size == loader.num_steps
        seen.append(steps)
    both = np.concatenate(seen)
    assert {(int(e), int(s)) for e, s in both} == expected
    assert len(both) == len(expected)


def test_split_is_by_episode_disjoint_and_stable(shards: list[Path]) -> None:
    train = ShardWindowLoader(shards, context=4, batch_size=16, split="train", val_fraction=0.2)
    val = ShardWindowLoader(shards, context=4, batch_size=16, split="val", val_fraction=0.2)
    everything = ShardWindowLoader(shards, context=4, batch_size=16, split="all")
    assert not set(train.episode_ids) & set(val.episode_ids)
    assert np.array_equal(np.sort(np.r_[train.episode_ids, val.episode_ids]),
                          everything.episode_ids)
    assert 0.08 < val.num_episodes / everything.num_episodes < 0.35
    # the same episodes whatever the shard order, and a shard's episodes whatever the others
    reordered = ShardWindowLoader(shards[::-1], context=4, batch_size=16, split="val",
                                  val_fraction=0.2)
    assert np.array_equal(reordered.episode_ids, val.episode_ids)
    alone = ShardWindowLoader(shards[1:2], context=4, batch_size=16, split="val",
                              val_fraction=0.2)
    assert set(alone.episode_ids) == {e for e in val.episode_ids if 1000 <= e < 2000}
    # the split is a function of (episode_id, seed) and moves with the seed
    other = ShardWindowLoader(shards, context=4, batch_size=16, split="val", val_fraction=0.2,
                              seed=1)
    assert not np.array_equal(other.episode_ids, val.episode_ids)
    ids = everything.episode_ids
    assert np.array_equal(split_unit(ids, 0), split_unit(ids[::-1], 0)[::-1])


def test_shuffle_is_seeded_per_epoch(shards: list[Path]) -> None:
    def order(loader: ShardWindowLoader) -> np.ndarray:
        return _steps(list(loader))

    loader = ShardWindowLoader(shards, context=4, batch_size=16, seed=5)
    first, second = order(loader), order(loader)
    assert loader.epoch == 2
    assert not np.array_equal(first, second)
    assert np.array_equal(np.unique(first, axis=0), np.unique(second, axis=0))
    loader.set_epoch(0)
    assert np.array_equal(order(loader), first)
    assert np.array_equal(order(ShardWindowLoader(shards, context=4, batch_size=16, seed=5)),
                          first)
    # windows of different shards are mixed inside a batch
    batch = next(iter(ShardWindowLoader(shards, context=4, batch_size=64, seed=5)))
    assert len(set((batch.episode_id // 1000).tolist())) > 1
    # no shuffle: shard order, then step order
    plain = order(ShardWindowLoader(shards, context=4, batch_size=16, shuffle=False))
    assert np.array_equal(plain, np.unique(plain, axis=0))


def test_shuffle_buffer_never_exceeds_the_budget(shards: list[Path]) -> None:
    loader = ShardWindowLoader(shards, context=4, batch_size=16, window_budget=64,
                               accepted_only=False, split="all")
    assert loader.num_windows > 20 * 64
    batches = list(loader)
    assert loader.peak_buffered == 64
    assert all(b.obs.shape[0] == 16 for b in batches[:-1])
    assert len(batches) == len(loader) == -(-loader.num_windows // 16)
    steps = _steps(batches)
    assert len(steps) == loader.num_steps == len(np.unique(steps, axis=0))
    # the shuffle still mixes windows of different episodes and positions
    starts = [int(b.t[0, 0]) for b in batches]
    assert starts != sorted(starts)


def test_context_one_gives_single_steps(shards: list[Path]) -> None:
    loader = ShardWindowLoader(shards, context=1, batch_size=256, split="all")
    assert loader.num_windows == loader.num_steps
    assert (loader.obs_dim, loader.action_dim) == (42, 2)
    batches = list(loader)
    for b in batches:
        assert b.obs.shape[1:] == (1, 42) and bool(b.mask.all())
        assert torch.equal(b.episode_start, b.t == 0)
    assert sum(int(b.episode_start.sum()) for b in batches) == loader.num_episodes


def test_accepted_only_drops_rejected_episodes(shards: list[Path]) -> None:
    table = _table(shards)
    rejected = set(table.filter(pc.invert(table.column("accepted")))
                   .column("episode_id").to_numpy().tolist())
    assert rejected
    kept = ShardWindowLoader(shards, context=4, batch_size=16, split="all")
    every = ShardWindowLoader(shards, context=4, batch_size=16, split="all", accepted_only=False)
    assert not rejected & set(kept.episode_ids.tolist())
    assert set(every.episode_ids.tolist()) == set(kept.episode_ids.tolist()) | rejected


def test_bad_inputs_are_refused(shards: list[Path], tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="empty"):
        ShardWindowLoader([], context=4, batch_size=8)
    with pytest.raises(FileNotFoundError, match=r"nope\.parquet"):
        ShardWindowLoader([shards[0], tmp_path / "nope.parquet"], context=4, batch_size=8)
    with pytest.raises(ValueError, match="context"):
        ShardWindowLoader(shards, context=0, batch_size=8)
    with pytest.raises(ValueError, match="batch_size"):
        ShardWindowLoader(shards, context=4, batch_size=0)
    with pytest.raises(ValueError, match="window_budget"):
        ShardWindowLoader(shards, context=4, batch_size=8, window_budget=4)
    for fraction in (1.0, -0.1):
        with pytest.raises(ValueError, match="val_fraction"):
            ShardWindowLoader(shards, context=4, batch_size=8, val_fraction=fraction)
    with pytest.raises(ValueError, match="split"):
        ShardWindowLoader(shards, context=4, batch_size=8, split="test")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no episodes left"):
        ShardWindowLoader(shards, context=4, batch_size=8, split="val", val_fraction=0.0)
    with pytest.raises(TypeError, match="sequence"):
        ShardWindowLoader(shards[0], context=4, batch_size=8)  # type: ignore[arg-type]


def test_malformed_shards_are_refused(shards: list[Path], tmp_path: Path) -> None:
    table = read_shard(shards[0])
    with pytest.raises(ValueError, match="appears in both"):
        ShardWindowLoader([shards[0], shards[0]], context=4, batch_size=8)
    # rows of one episode split apart
    ids = table.column("episode_id").to_numpy()
    first, second = table.filter(pa.array(ids < 2)), table.filter(pa.array(ids >= 2))
    shuffled = pa.concat_tables([first.slice(0, 10), second, first.slice(10)])
    path = tmp_path / "scene=open" / "bad.parquet"
    write_shard(shuffled, path, scene="open")
    with pytest.raises(ValueError, match="not contiguous"):
        ShardWindowLoader([path], context=4, batch_size=8)
    # a step missing inside an episode
    gap = pa.concat_tables([table.slice(0, 5), table.slice(6)])
    write_shard(gap, path, scene="open")
    with pytest.raises(ValueError, match="does not count t"):
        ShardWindowLoader([path], context=4, batch_size=8)
