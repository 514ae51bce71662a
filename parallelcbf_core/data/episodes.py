"""Laying out one-episode-per-env rollout buffers as shard rows (collection and DAgger share it).

``EpisodeBuffers`` records the steps of ``rollouts.run_episodes`` into those buffers.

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
from parallelcbf_core.rollouts import EpisodeRun, Step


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


class EpisodeBuffers:
    """Preallocated (T, N, ...) CPU buffers of a one-episode-per-env run, in the shard layout.

    ``record(step, action, nominal)`` writes one ``Step`` of ``rollouts.run_episodes`` (the
    observation acted on, the action the rows label, the nominal action, and the step's
    reward, barriers, flags and reason); ``table(run, ...)`` lays the recorded episodes out
    as shard rows (``episode_table``).
    """

    def __init__(self, horizon: int, num_envs: int, obs_dim: int, dim: int) -> None:
        t, n = horizon, num_envs
        self.obs = torch.zeros(t, n, obs_dim)
        self.action = torch.zeros(t, n, dim)
        self.nominal = torch.zeros(t, n, dim)
        self.scalars = torch.zeros(t, n, 3)  # reward, h_hard, h_soft
        self.flags = torch.zeros(t, n, 4, dtype=torch.bool)  # term, trunc, intervened, fallback
        self.reason = torch.zeros(t, n, dtype=torch.int8)

    def record(self, step: Step, action: Tensor, nominal: Tensor) -> None:
        t, safety = step.t, step.safety
        self.obs[t] = step.obs.cpu()
        self.action[t] = action.cpu()
        self.nominal[t] = nominal.cpu()
        self.scalars[t] = torch.stack([step.reward, safety["h_hard"], safety["h_soft"]], -1).cpu()
        self.flags[t] = torch.stack(
            [step.terminated, step.truncated, safety["intervened"], safety["fallback"]], -1
        ).cpu()
        self.reason[t] = step.reason.to(torch.int8).cpu()

    def table(
        self, run: EpisodeRun, first_episode_id: int, scene: str, accepted: np.ndarray
    ) -> pa.Table:
        """The shard rows of ``run``'s episodes (``accepted``: (N,) bool per episode)."""
        return episode_table(
            obs=self.obs, action=self.action, nominal=self.nominal, scalars=self.scalars,
            flags=self.flags, reason=self.reason, length=run.length.cpu(), steps=run.steps,
            first_episode_id=first_episode_id, scene=scene, accepted=accepted,
        )
