"""Synthetic shard datasets for the audit tests: a clean one, and variants that each break one
audit check (``VARIANTS`` maps a variant id to the check it breaks and how).

A dataset is built in memory as a list of ``Shard`` (numpy columns per shard, episodes in step
order), mutated by a variant, then written with ``write_shard`` (or raw Parquet where the
variant needs a dtype or column set ``write_shard`` would refuse).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from parallelcbf_core.data.integrity import sha256_file
from parallelcbf_core.data.schema import (
    META_SCENE,
    action_columns,
    nominal_columns,
    obs_columns,
    shard_arrow_schema,
)
from parallelcbf_core.data.shards import shard_path, write_shard
from parallelcbf_core.types import TerminationReason

OBS_DIM = 3
ACTION_DIM = 2
#: the paper's attempt split; with 200 episodes every bucket's count is exact
FRACTIONS: dict[str, float] = {"open": 0.18, "single": 0.36, "multi": 0.26, "dynamic": 0.20}
EPISODES = 200
SHARDS_PER_SCENE = 2
LENGTHS = (70, 90)


@dataclass
class Shard:
    """One shard before writing: columns, and how to write it."""

    scene: str
    name: str
    columns: dict[str, np.ndarray]
    directory_scene: str | None = None  # hive directory, when it differs from ``scene``
    raw_types: dict[str, pa.DataType] = field(default_factory=dict)  # written without casting

    @property
    def episode_ids(self) -> np.ndarray:
        return np.unique(self.columns["episode_id"])

    def rows_of(self, episode_id: int) -> np.ndarray:
        return np.flatnonzero(self.columns["episode_id"] == episode_id)

    def take(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        return {k: v[rows] for k, v in self.columns.items()}

    def reorder(self, rows: np.ndarray) -> None:
        self.columns = self.take(rows)

    def append(self, columns: dict[str, np.ndarray], at: int | None = None) -> None:
        at = len(self.columns["t"]) if at is None else at
        self.columns = {
            k: np.concatenate([v[:at], columns[k], v[at:]]) for k, v in self.columns.items()
        }


@dataclass
class Dataset:
    paths: list[Path]
    ledger_hashes: dict[str, str]
    expected: dict[str, float]


def episode_columns(
    rng: np.random.Generator,
    episode_ids: np.ndarray,
    lengths: np.ndarray,
    obs_dim: int = OBS_DIM,
    action_dim: int = ACTION_DIM,
) -> dict[str, np.ndarray]:
    """Whole, well-formed episodes: t = 0..T-1, one terminal flag on the last step,
    ``accepted`` constant (success), actions uniform in ±0.8 (inside the ±1 box)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    n = int(lengths.sum())
    ends = np.cumsum(lengths)
    starts = ends - lengths
    t = (np.arange(n) - np.repeat(starts, lengths)).astype(np.int32)
    reason = rng.choice(
        [TerminationReason.SUCCESS, TerminationReason.COLLISION, TerminationReason.TIMEOUT],
        size=lengths.size,
        p=[0.7, 0.2, 0.1],
    ).astype(np.int8)
    last = np.zeros(n, dtype=bool)
    last[ends - 1] = True
    step_reason = np.zeros(n, dtype=np.int8)
    step_reason[ends - 1] = reason
    timeout = step_reason == TerminationReason.TIMEOUT
    cols: dict[str, np.ndarray] = {
        "episode_id": np.repeat(np.asarray(episode_ids, dtype=np.int64), lengths),
        "t": t,
    }
    for name in obs_columns(obs_dim):
        cols[name] = rng.standard_normal(n, dtype=np.float32)
    for name in action_columns(action_dim):
        cols[name] = rng.uniform(-0.8, 0.8, n).astype(np.float32)
    for name in nominal_columns(action_dim):
        cols[name] = rng.uniform(-1.0, 1.0, n).astype(np.float32)
    cols.update(
        reward=rng.standard_normal(n, dtype=np.float32),
        terminated=last & ~timeout,
        truncated=timeout,
        termination_reason=step_reason,
        intervened=rng.random(n) < 0.2,
        fallback=rng.random(n) < 0.01,
        h_hard=rng.uniform(0.0, 5.0, n).astype(np.float32),
        h_soft=rng.uniform(0.0, 5.0, n).astype(np.float32),
        accepted=np.repeat(reason == TerminationReason.SUCCESS, lengths),
    )
    return cols


def clean_shards(
    seed: int = 0,
    fractions: dict[str, float] = FRACTIONS,
    episodes: int = EPISODES,
    length_overrides: dict[int, int] | None = None,
) -> list[Shard]:
    """A clean dataset: ``episodes`` episodes split over scenes by ``fractions``, each scene
    in ``SHARDS_PER_SCENE`` shards; episode ids unique and increasing. ``length_overrides``
    sets the length of chosen episode ids."""
    rng = np.random.default_rng(seed)
    shards: list[Shard] = []
    next_id = 0
    for scene, fraction in fractions.items():
        count = round(fraction * episodes)
        for k, part in enumerate(np.array_split(np.arange(count), SHARDS_PER_SCENE)):
            ids = next_id + part
            lengths = rng.integers(LENGTHS[0], LENGTHS[1] + 1, size=ids.size)
            for eid, length in (length_overrides or {}).items():
                lengths[ids == eid] = length
            shards.append(Shard(scene, f"shard-{k}", episode_columns(rng, ids, lengths)))
        next_id += count
    return shards


def write_dataset(root: Path, shards: list[Shard]) -> Dataset:
    """Write the shards under ``root`` (hive layout); the ledger records each file's hash."""
    paths: list[Path] = []
    hashes: dict[str, str] = {}
    for shard in shards:
        path = shard_path(root, shard.directory_scene or shard.scene, shard.name)
        table = pa.table(shard.columns)
        if shard.raw_types:
            schema = shard_arrow_schema(OBS_DIM, ACTION_DIM, scene=shard.scene)
            fields = [pa.field(f.name, shard.raw_types.get(f.name, f.type)) for f in schema] + [
                pa.field(n, table.schema.field(n).type)
                for n in shard.raw_types
                if n not in schema.names
            ]
            table = table.select([f.name for f in fields]).cast(
                pa.schema(fields, metadata=schema.metadata)
            )
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path, compression="zstd")
            hashes[str(path)] = sha256_file(path)
        else:
            hashes[str(path)] = write_shard(table, path, shard.scene).sha256
        paths.append(path)
    return Dataset(paths, hashes, dict(FRACTIONS))


# -- variants: each breaks exactly one check ---------------------------------------------------
def _first_episode(shard: Shard, k: int = 0) -> np.ndarray:
    return shard.rows_of(int(shard.episode_ids[k]))


def _set(column: str, value: float, shard: int = 0, row: int = 10) -> Callable[[list[Shard]], None]:
    def apply(shards: list[Shard]) -> None:
        shards[shard].columns[column][row] = value

    return apply


def _schema_dtype(shards: list[Shard]) -> None:
    shards[0].raw_types["t"] = pa.int64()


def _negative_id(shards: list[Shard]) -> None:
    shards[0].columns["episode_id"][_first_episode(shards[0], 0)] = -7


def _schema_extra_column(shards: list[Shard]) -> None:
    shards[0].columns["debug"] = np.zeros(len(shards[0].columns["t"]), dtype=np.float32)
    shards[0].raw_types["debug"] = pa.float32()


def _schema_scene_conflict(shards: list[Shard]) -> None:
    # the file says "open" (and is counted there) but sits under scene=single/
    shards[0].directory_scene = "single"
    shards[0].name = "moved"


def _constant_actions(shards: list[Shard]) -> None:
    for shard in shards:
        shard.columns["action_1"][:] = 0.1


def _biased_actions(shards: list[Shard]) -> None:
    rng = np.random.default_rng(1)
    for shard in shards:
        n = len(shard.columns["t"])
        shard.columns["action_0"] = rng.uniform(0.4, 0.95, n).astype(np.float32)


def _bptt_split(shards: list[Shard]) -> None:
    # the tail of shard 0's last episode is written at the head of shard 1 (same scene)
    a, b = shards[0], shards[1]
    rows = a.rows_of(int(a.episode_ids[-1]))
    tail = rows[40:]
    b.append(a.take(tail), at=0)
    a.reorder(np.setdiff1d(np.arange(len(a.columns["t"])), tail))


def _bptt_interleaved(shards: list[Shard]) -> None:
    a = shards[0]
    first, second = _first_episode(a, 0), _first_episode(a, 1)
    rest = np.arange(second[-1] + 1, len(a.columns["t"]))
    a.reorder(np.concatenate([first[:30], second, first[30:], rest]))


def _bptt_t_gap(shards: list[Shard]) -> None:
    rows = _first_episode(shards[0], 2)
    shards[0].columns["t"][rows[20]] += 1


def _bptt_headless(shards: list[Shard]) -> None:
    a = shards[0]
    rows = _first_episode(a, 3)
    a.reorder(np.setdiff1d(np.arange(len(a.columns["t"])), rows[:5]))


def _bptt_terminal_missing(shards: list[Shard]) -> None:
    rows = _first_episode(shards[0], 1)
    shards[0].columns["terminated"][rows[-1]] = False
    shards[0].columns["truncated"][rows[-1]] = False


def _bptt_terminal_early(shards: list[Shard]) -> None:
    rows = _first_episode(shards[0], 1)
    shards[0].columns["truncated"][rows[30]] = True


def _bptt_accepted_varies(shards: list[Shard]) -> None:
    rows = _first_episode(shards[0], 1)
    shards[0].columns["accepted"][rows[5]] ^= True


def _duplicate(src: int, dst: int, adjacent: bool = False) -> Callable[[list[Shard]], None]:
    def apply(shards: list[Shard]) -> None:
        rows = _first_episode(shards[src], 0)
        copy = shards[src].take(rows)
        shards[dst].append(copy, at=int(rows[-1]) + 1 if adjacent else None)

    return apply


VariantFn = Callable[[list[Shard]], None]
#: variant id -> (the one check it must fail, how it breaks the clean dataset)
VARIANTS: dict[str, tuple[str, VariantFn]] = {
    "schema-dtype": ("schema", _schema_dtype),
    "schema-code": ("schema", _set("termination_reason", 9, row=5)),
    "schema-negative-id": ("schema", _negative_id),
    "schema-extra-column": ("schema", _schema_extra_column),
    "schema-scene-conflict": ("schema", _schema_scene_conflict),
    "finite-nan-obs": ("finite_values", _set("obs_1", float("nan"))),
    "finite-inf-reward": ("finite_values", _set("reward", float("inf"), shard=3)),
    "finite-inf-action": ("finite_values", _set("action_0", float("-inf"), shard=2)),
    "bounds-action": ("action_bounds", _set("action_0", 1.2)),
    "bounds-nominal": ("action_bounds", _set("nominal_1", -1.5, shard=5)),
    "actions-constant": ("action_distribution", _constant_actions),
    "actions-biased": ("action_distribution", _biased_actions),
    "bptt-split-across-shards": ("bptt_integrity", _bptt_split),
    "bptt-interleaved": ("bptt_integrity", _bptt_interleaved),
    "bptt-t-gap": ("bptt_integrity", _bptt_t_gap),
    "bptt-headless": ("bptt_integrity", _bptt_headless),
    "bptt-terminal-missing": ("bptt_integrity", _bptt_terminal_missing),
    "bptt-terminal-early": ("bptt_integrity", _bptt_terminal_early),
    "bptt-accepted-varies": ("bptt_integrity", _bptt_accepted_varies),
    "dup-across-shards": ("duplicate_episodes", _duplicate(0, 1)),
    "dup-across-scenes": ("duplicate_episodes", _duplicate(0, 3)),
    "dup-within-shard": ("duplicate_episodes", _duplicate(0, 0)),
    "dup-adjacent": ("duplicate_episodes", _duplicate(0, 0, adjacent=True)),
}
#: variants built differently (not by mutating the clean shards)
SPECIAL_VARIANTS: dict[str, str] = {
    "scene-shifted": "scene_distribution",
    "lengths-too-long": "trajectory_lengths",
    "lengths-too-short": "trajectory_lengths",
    "lengths-outliers": "trajectory_lengths",
    "hashes-rewritten": "shard_hashes",
    "hashes-unknown": "shard_hashes",
}
ALL_VARIANTS: dict[str, str] = {
    **{k: check for k, (check, _) in VARIANTS.items()},
    **SPECIAL_VARIANTS,
}


def build(root: Path, variant: str | None = None) -> Dataset:
    """The clean dataset (``variant=None``) or one broken by ``variant``, written under root."""
    if variant is None:
        return write_dataset(root, clean_shards())
    if variant in VARIANTS:
        shards = clean_shards()
        VARIANTS[variant][1](shards)
        return write_dataset(root, shards)
    if variant == "scene-shifted":
        shifted = {"open": 0.30, "single": 0.24, "multi": 0.26, "dynamic": 0.20}
        return write_dataset(root, clean_shards(fractions=shifted))
    if variant == "lengths-too-long":
        return write_dataset(root, clean_shards(length_overrides={50: 250}))
    if variant == "lengths-too-short":
        return write_dataset(root, clean_shards(length_overrides={50: 1}))
    if variant == "lengths-outliers":
        # 1.5 % of episodes at 195 steps: under the 200-step cap, but > 6 sigma from the rest
        return write_dataset(root, clean_shards(length_overrides=dict.fromkeys(range(3), 195)))
    if variant == "hashes-rewritten":
        data = write_dataset(root, clean_shards())
        table = pq.read_table(data.paths[0], partitioning=None)
        pq.write_table(table, data.paths[0], compression="zstd", row_group_size=1000)
        return data
    if variant == "hashes-unknown":
        data = write_dataset(root, clean_shards())
        del data.ledger_hashes[str(data.paths[2])]
        return data
    raise KeyError(f"unknown variant {variant!r}")


def unknown_scene_shard(root: Path) -> Path:
    """A valid shard with no scene anywhere: no metadata key, not under a scene= directory."""
    shard = clean_shards()[0]
    schema = shard_arrow_schema(OBS_DIM, ACTION_DIM)
    table = pa.table(shard.columns).select(schema.names).cast(schema)
    assert META_SCENE not in (table.schema.metadata or {})
    path = root / "loose" / "shard.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="zstd")
    return path
