"""The BPTT-aware sharded loader: fixed-length windows of whole episodes, streamed from shards.

Behaviour cloning of a recurrent or attention policy trains on windows of ``context`` consecutive
steps of one episode (truncated back-propagation through time); an MLP trains on single steps
(``context=1``). ``ShardWindowLoader`` cuts every selected episode into windows with stride
``context`` (the last one right-padded and masked), so a window never crosses an episode and
every step is in exactly one window, and streams them in batches.

Memory is bounded by ``window_budget``, not by the dataset. The constructor runs an *index pass*
that reads only ``episode_id``, ``t`` and ``accepted`` of each shard (checking that episodes are
contiguous and that ``t`` counts 0..T-1); an epoch then visits the shards one at a time, in an
order shuffled per epoch, reads only their ``obs_*`` and ``action_*`` columns, and puts their
windows through a shuffle buffer of at most ``window_budget`` windows, which mixes windows of
different shards. So at any moment the loader holds the index, one shard's columns and the buffer.

The train/validation split is by episode, from a hash of ``(episode_id, seed)``: the same episode
is in the same split whatever the shard order or the other shards, and an episode is never split.
Everything random is seeded by ``(seed, epoch)``: the same epoch gives the same batches.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pyarrow.parquet as pq
import torch
from torch import Tensor

from parallelcbf_core.data.schema import (
    action_columns,
    dims_from_columns,
    dims_from_metadata,
    obs_columns,
)
from parallelcbf_core.data.shards import read_shard

Split = Literal["train", "val", "all"]
SPLITS: tuple[str, ...] = ("train", "val", "all")
_MASK64 = (1 << 64) - 1


@dataclass(frozen=True)
class WindowBatch:
    """A batch of B windows of T = ``context`` steps (windows shorter than T are right-padded)."""

    #: (B, T, obs_dim) float32 observations, zero at padded steps
    obs: Tensor
    #: (B, T, A) float32 labels: the executed (filtered) action ``action_i``, zero at padding
    action: Tensor
    #: (B, T) bool: True at real steps, False at padding
    mask: Tensor
    #: (B, T) bool: True where the step is an episode's t = 0 (only ever a window's first step)
    episode_start: Tensor
    #: (B,) int64 episode id of each window (for bookkeeping and tests)
    episode_id: Tensor
    #: (B, T) int64 step index ``t`` inside the episode, -1 at padding
    t: Tensor

    @property
    def num_steps(self) -> int:
        """Real (unpadded) steps in the batch."""
        return int(self.mask.sum())


def split_unit(episode_ids: np.ndarray, seed: int) -> np.ndarray:
    """A uniform number in [0, 1) per episode, a hash (splitmix64) of ``(episode_id, seed)``.

    An episode goes to the validation split when its number is below ``val_fraction``.
    """

    def mix(z: np.ndarray) -> np.ndarray:
        z = z + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        mixed: np.ndarray = z ^ (z >> np.uint64(31))
        return mixed

    salt = mix(np.array([seed & _MASK64], dtype=np.uint64))[0]
    z = mix(np.asarray(episode_ids).astype(np.int64).view(np.uint64) ^ salt)
    unit: np.ndarray = (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)
    return unit


@dataclass(frozen=True)
class _ShardIndex:
    """The selected episodes of one shard (the rows of an episode are contiguous)."""

    path: Path
    episode_id: np.ndarray  # (E,) int64
    start: np.ndarray  # (E,) int64 first row of the episode in the shard
    length: np.ndarray  # (E,) int64 steps of the episode


class _WindowBuffer:
    """Preallocated storage for at most ``capacity`` windows (the shuffle buffer)."""

    def __init__(self, capacity: int, context: int, obs_dim: int, action_dim: int) -> None:
        self.capacity = capacity
        self.obs = np.zeros((capacity, context, obs_dim), dtype=np.float32)
        self.action = np.zeros((capacity, context, action_dim), dtype=np.float32)
        self.length = np.zeros(capacity, dtype=np.int64)  # real steps of the window
        self.offset = np.zeros(capacity, dtype=np.int64)  # t of the window's first step
        self.episode_id = np.zeros(capacity, dtype=np.int64)
        self.count = 0

    def move(self, dst: np.ndarray | slice, src: np.ndarray | slice) -> None:
        for array in (self.obs, self.action, self.length, self.offset, self.episode_id):
            array[dst] = array[src]


class ShardWindowLoader:
    """Batches of ``context``-step windows of the episodes of one split, streamed from shards.

    Args:
        shard_paths: Parquet shards in the shard schema (``parallelcbf_core.data.schema``).
        context: steps per window (the BPTT window / attention context; 1 for an MLP).
        batch_size: windows per batch (the last batch of an epoch may be smaller).
        split: ``"train"``, ``"val"`` (episodes hashed below ``val_fraction``) or ``"all"``.
        val_fraction: the fraction of episodes in the validation split, in [0, 1).
        seed: seeds the split hash and, with the epoch, every shuffle.
        accepted_only: keep only episodes whose rows are all ``accepted`` (the BC dataset).
        window_budget: the most windows the shuffle buffer holds (bounds the memory).
        shuffle: shuffle shards and windows per epoch; else shard order and step order.

    Iterating gives one epoch. Each ``iter`` uses the current epoch (starting at 0) and then
    advances it; ``set_epoch(e)`` picks the epoch explicitly (resumed training does this).
    """

    def __init__(
        self,
        shard_paths: Sequence[str | Path],
        context: int,
        batch_size: int,
        split: Split = "train",
        val_fraction: float = 0.1,
        seed: int = 0,
        accepted_only: bool = True,
        window_budget: int = 65536,
        shuffle: bool = True,
    ) -> None:
        if isinstance(shard_paths, str | Path):
            raise TypeError("shard_paths must be a sequence of paths, not a single path")
        paths = [Path(p) for p in shard_paths]
        if not paths:
            raise ValueError("shard_paths is empty: the loader needs at least one shard")
        for name, value in (
            ("context", context), ("batch_size", batch_size), ("window_budget", window_budget)
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if window_budget < batch_size:
            raise ValueError(
                f"window_budget ({window_budget}) must be >= batch_size ({batch_size}): the "
                "shuffle buffer must hold at least one batch"
            )
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        if not (isinstance(val_fraction, int | float) and 0.0 <= val_fraction < 1.0):
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"shard file(s) not found: {', '.join(missing)}")

        self.context = context
        self.batch_size = batch_size
        self.split: Split = split
        self.val_fraction = float(val_fraction)
        self.seed = int(seed)
        self.accepted_only = accepted_only
        self.window_budget = window_budget
        self.shuffle = shuffle
        #: the most windows the shuffle buffer has held at once (never above window_budget)
        self.peak_buffered = 0
        self._epoch = 0
        self._obs_dim, self._action_dim = self._read_dims(paths)
        self._shards = self._index(paths)
        self._num_episodes = sum(s.episode_id.size for s in self._shards)
        if self._num_episodes == 0:
            raise ValueError(
                f"no episodes left in split {split!r} of {len(paths)} shard(s) "
                f"(accepted_only={accepted_only}, val_fraction={val_fraction}, seed={seed})"
            )
        self._num_windows = sum(int(self._windows(s.length).sum()) for s in self._shards)
        self._num_steps = sum(int(s.length.sum()) for s in self._shards)

    # ------------------------------------------------------------------ properties

    @property
    def obs_dim(self) -> int:
        return self._obs_dim

    @property
    def action_dim(self) -> int:
        return self._action_dim

    @property
    def num_episodes(self) -> int:
        """Episodes in this split (after ``accepted_only``)."""
        return self._num_episodes

    @property
    def num_windows(self) -> int:
        """Windows per epoch."""
        return self._num_windows

    @property
    def num_steps(self) -> int:
        """Real steps per epoch (every step of every selected episode, once)."""
        return self._num_steps

    @property
    def episode_ids(self) -> np.ndarray:
        """The sorted episode ids of this split."""
        return np.sort(np.concatenate([s.episode_id for s in self._shards]))

    @property
    def epoch(self) -> int:
        """The epoch the next ``iter`` gives."""
        return self._epoch

    def set_epoch(self, epoch: int) -> None:
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
            raise ValueError(f"epoch must be an int >= 0, got {epoch!r}")
        self._epoch = epoch

    def __len__(self) -> int:
        """Batches per epoch."""
        return math.ceil(self._num_windows / self.batch_size)

    # ------------------------------------------------------------------ index pass

    @staticmethod
    def _read_dims(paths: list[Path]) -> tuple[int, int]:
        dims: tuple[int, int] | None = None
        for path in paths:
            schema = pq.read_schema(path)
            found = dims_from_metadata(schema.metadata) or dims_from_columns(schema.names)
            if found[0] < 1 or found[1] < 1:
                raise ValueError(f"{path} has no obs_*/action_* columns: not a shard")
            if dims is not None and found != dims:
                raise ValueError(
                    f"{path} has (obs_dim, action_dim) = {found}, but {paths[0]} has {dims}"
                )
            dims = found
        assert dims is not None
        return dims

    def _index(self, paths: list[Path]) -> list[_ShardIndex]:
        """Episodes of every shard, checked, filtered by ``accepted_only`` and the split."""
        shards: list[_ShardIndex] = []
        seen: dict[int, Path] = {}
        for path in paths:
            table = read_shard(path, columns=["episode_id", "t", "accepted"])
            ids = table.column("episode_id").to_numpy().astype(np.int64)
            t = table.column("t").to_numpy().astype(np.int64)
            accepted = table.column("accepted").to_numpy(zero_copy_only=False).astype(bool)
            rows = ids.size
            if rows == 0:
                shards.append(_ShardIndex(path, *(np.empty(0, np.int64) for _ in range(3))))
                continue
            start = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
            length = np.diff(np.r_[start, rows])
            episode = ids[start]
            unique, counts = np.unique(episode, return_counts=True)
            if unique.size != episode.size:
                raise ValueError(
                    f"{path}: the rows of episode {int(unique[counts > 1][0])} are not contiguous"
                )
            expected_t = np.arange(rows) - np.repeat(start, length)
            if not np.array_equal(t, expected_t):
                bad = int(ids[np.flatnonzero(t != expected_t)[0]])
                raise ValueError(f"{path}: episode {bad} does not count t = 0, 1, ... in order")
            for eid in episode.tolist():
                if eid in seen:
                    raise ValueError(f"episode {eid} appears in both {seen[eid]} and {path}")
                seen[eid] = path
            keep = np.ones(episode.size, dtype=bool)
            if self.accepted_only:
                keep &= np.logical_and.reduceat(accepted, start)
            if self.split != "all":
                in_val = split_unit(episode, self.seed) < self.val_fraction
                keep &= in_val if self.split == "val" else ~in_val
            shards.append(_ShardIndex(path, episode[keep], start[keep], length[keep]))
        return shards

    def _windows(self, length: np.ndarray) -> np.ndarray:
        """Windows per episode: ceil(length / context)."""
        return np.asarray(-(-length // self.context), dtype=np.int64)

    # ------------------------------------------------------------------ one epoch

    def __iter__(self) -> Iterator[WindowBatch]:
        epoch = self._epoch
        self._epoch += 1
        return self._epoch_batches(epoch)

    def _epoch_batches(self, epoch: int) -> Iterator[WindowBatch]:
        rng = np.random.default_rng([self.seed & _MASK64, epoch])
        order = rng.permutation(len(self._shards)) if self.shuffle else range(len(self._shards))
        capacity = min(self.window_budget, self._num_windows)
        buffer = _WindowBuffer(capacity, self.context, self._obs_dim, self._action_dim)
        # when the buffer is full, emit about half of it (whole batches) and refill
        emit = max(self.batch_size, (capacity // 2) // self.batch_size * self.batch_size)
        for s in order:
            shard = self._shards[s]
            if shard.episode_id.size == 0:
                continue
            obs, action = self._read_columns(shard.path)
            episode, offset = self._shard_windows(shard)
            if self.shuffle:
                perm = rng.permutation(episode.size)
                episode, offset = episode[perm], offset[perm]
            pos = 0
            while pos < episode.size:
                take = min(capacity - buffer.count, episode.size - pos)
                self._fill(buffer, shard, obs, action, episode[pos : pos + take],
                           offset[pos : pos + take])
                pos += take
                if buffer.count == capacity:
                    yield from self._drain(buffer, emit, rng)
        yield from self._drain(buffer, buffer.count, rng)

    def _read_columns(self, path: Path) -> tuple[np.ndarray, np.ndarray]:
        obs_names, action_names = obs_columns(self._obs_dim), action_columns(self._action_dim)
        table = read_shard(path, columns=obs_names + action_names)

        def stack(names: list[str]) -> np.ndarray:
            return np.stack(
                [table.column(n).to_numpy().astype(np.float32, copy=False) for n in names], axis=1
            )

        return stack(obs_names), stack(action_names)

    def _shard_windows(self, shard: _ShardIndex) -> tuple[np.ndarray, np.ndarray]:
        """(episode index in the shard, t of the first step) of every window, in step order."""
        per_episode = self._windows(shard.length)
        episode = np.repeat(np.arange(shard.length.size), per_episode)
        first = np.repeat(np.cumsum(per_episode) - per_episode, per_episode)
        offset = (np.arange(episode.size) - first) * self.context
        return episode, offset

    def _fill(
        self,
        buffer: _WindowBuffer,
        shard: _ShardIndex,
        obs: np.ndarray,
        action: np.ndarray,
        episode: np.ndarray,
        offset: np.ndarray,
    ) -> None:
        """Copy windows (zero-padded past the episode's end) into the buffer's free slots."""
        n = episode.size
        if n == 0:
            return
        length = np.minimum(self.context, shard.length[episode] - offset)
        steps = np.arange(self.context)
        real = steps[None, :] < length[:, None]  # (n, T)
        rows = shard.start[episode, None] + offset[:, None] + np.where(real, steps, 0)
        slots = slice(buffer.count, buffer.count + n)
        buffer.obs[slots] = np.where(real[..., None], obs[rows], 0.0)
        buffer.action[slots] = np.where(real[..., None], action[rows], 0.0)
        buffer.length[slots] = length
        buffer.offset[slots] = offset
        buffer.episode_id[slots] = shard.episode_id[episode]
        buffer.count += n
        self.peak_buffered = max(self.peak_buffered, buffer.count)

    def _drain(
        self, buffer: _WindowBuffer, n: int, rng: np.random.Generator
    ) -> Iterator[WindowBatch]:
        """Emit ``n`` windows of the buffer in batches (random ones if shuffling), then compact."""
        count = buffer.count
        n = min(n, count)
        if n == 0:
            return
        chosen = rng.choice(count, size=n, replace=False) if self.shuffle else np.arange(n)
        for i in range(0, n, self.batch_size):
            yield self._batch(buffer, chosen[i : i + self.batch_size])
        remaining = count - n
        if self.shuffle:
            # fill the emitted slots below `remaining` with the kept windows above it
            emitted = np.zeros(count, dtype=bool)
            emitted[chosen] = True
            holes = np.flatnonzero(emitted[:remaining])
            movers = np.flatnonzero(~emitted[remaining:]) + remaining
            buffer.move(holes, movers)
        else:
            buffer.move(slice(0, remaining), slice(n, count))
        buffer.count = remaining

    def _batch(self, buffer: _WindowBuffer, index: np.ndarray) -> WindowBatch:
        steps = torch.arange(self.context)
        length = torch.from_numpy(buffer.length[index])
        offset = torch.from_numpy(buffer.offset[index])
        mask = steps.unsqueeze(0) < length.unsqueeze(1)
        t = torch.where(mask, offset.unsqueeze(1) + steps, -1)
        return WindowBatch(
            obs=torch.from_numpy(buffer.obs[index]),
            action=torch.from_numpy(buffer.action[index]),
            mask=mask,
            episode_start=t == 0,
            episode_id=torch.from_numpy(buffer.episode_id[index]),
            t=t,
        )
