"""Laying out one-episode-per-env rollout buffers as shard rows (collection and DAgger share it).

Rollouts record steps into preallocated (T, N, ...) buffers; a shard wants each episode's rows
contiguous and in step order. ``episode_table`` transposes to (N, T), keeps the steps before
each env's episode ended, and builds the Arrow table in the shard schema's column order.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import torch
from torch import Tensor

from parallelcbf_core.data.schema import (
    action_columns,
    nominal_columns,
    obs_columns,
    shard_arrow_schema,
)
from parallelcbf_core.types import TerminationReason


def episode_table(
    *,
    obs: Tensor,
    action: Tensor,
    nominal: Tensor,
    scalars: Tensor,
    flags: Tensor,
    reason: Tensor,
    length: Tensor,
    steps: int,
    first_episode_id: int,
    scene: str,
    accepted: np.ndarray,
) -> pa.Table:
    """The shard table of N one-episode rollouts.

    Args:
        obs, action, nominal: (T, N, ·) float buffers (``action`` is what the rows label).
        scalars: (T, N, 3) reward, h_hard, h_soft.
        flags: (T, N, 4) terminated, truncated, intervened, fallback.
        reason: (T, N) int8 termination reasons.
        length: (N,) steps of each env's episode.
        steps: steps actually recorded (the buffers' first ``steps`` rows).
        first_episode_id: env i's episode id is ``first_episode_id + i``.
        scene: the bucket, written into the schema metadata.
        accepted: (N,) bool, the ``accepted`` flag of each episode.
    """
    n, obs_dim, dim = obs.shape[1], obs.shape[2], action.shape[2]
    valid = (torch.arange(steps).unsqueeze(0) < length.unsqueeze(1)).numpy()  # (N, T)

    def rows(buf: Tensor) -> np.ndarray:
        out: np.ndarray = buf[:steps].transpose(0, 1).numpy()[valid]
        return out

    obs_rows, action_rows, nominal_rows = rows(obs), rows(action), rows(nominal)
    scalar_rows, flag_rows = rows(scalars), rows(flags)
    episode = np.repeat(np.arange(n, dtype=np.int64), length.numpy())
    columns: dict[str, np.ndarray] = {
        "episode_id": episode + first_episode_id,
        "t": np.broadcast_to(np.arange(steps, dtype=np.int32), (n, steps))[valid],
    }
    columns.update({c: obs_rows[:, i] for i, c in enumerate(obs_columns(obs_dim))})
    columns.update({c: action_rows[:, i] for i, c in enumerate(action_columns(dim))})
    columns.update({c: nominal_rows[:, i] for i, c in enumerate(nominal_columns(dim))})
    columns.update(
        {
            "reward": scalar_rows[:, 0],
            "terminated": flag_rows[:, 0],
            "truncated": flag_rows[:, 1],
            "termination_reason": rows(reason),
            "intervened": flag_rows[:, 2],
            "fallback": flag_rows[:, 3],
            "h_hard": scalar_rows[:, 1],
            "h_soft": scalar_rows[:, 2],
            "accepted": accepted[episode],
        }
    )
    schema = shard_arrow_schema(obs_dim, dim, scene=scene)
    return pa.table({name: columns[name] for name in schema.names}, schema=schema)


def outcome_counts(final_reason: Tensor) -> dict[str, int]:
    """Episodes per termination reason (lower-case names), RUNNING left out."""
    counts = torch.bincount(final_reason, minlength=len(TerminationReason))
    return {r.name.lower(): int(counts[r]) for r in TerminationReason if r}
