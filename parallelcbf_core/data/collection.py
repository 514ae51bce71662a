"""Collecting episodes into shard tables: one episode per attempt, the filter always in the loop.

``collect_episodes`` runs ``attempts`` envs of one scene side by side, each for exactly one
episode (the first one; same-step autoreset would start another, which is ignored), with the
teacher's nominal actions filtered by ``SafetyWrapper``: ``rollouts.run_episodes`` steps them,
with the teacher as its actor. Steps are written into preallocated (T, N, ...) buffers
(``EpisodeBuffers``) and the rows of each episode are then laid out contiguously, in step
order, as the shard schema requires. The same seed gives the same table, bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pyarrow as pa
from torch import Tensor

from parallelcbf_core.algorithms.base import Algorithm
from parallelcbf_core.algorithms.teacher import ScriptedTeacher
from parallelcbf_core.data.episodes import EpisodeBuffers
from parallelcbf_core.envs.factory import EnvFactory, nominal_dim, toy2d_factory
from parallelcbf_core.rollouts import Act, Step, episode_horizon, filtered_env, run_episodes
from parallelcbf_core.safety.base import SafetyFilter
from parallelcbf_core.types import TerminationReason


@dataclass(frozen=True)
class CollectionResult:
    """The collected rows and what happened to every attempt."""

    table: pa.Table
    scene: str
    attempted: int
    accepted: int
    env_steps: int
    outcomes: dict[str, int]  # episodes per termination reason name (lower case)
    #: where the env and the filter computed (``table`` is built from CPU copies, whatever it is)
    device: str = "cpu"


def collect_episodes(
    scene: str,
    attempts: int,
    seed: int,
    first_episode_id: int = 0,
    teacher: Algorithm | None = None,
    safety_filter: SafetyFilter | None = None,
    make_env: EnvFactory = toy2d_factory,
    progress: Callable[[int], None] | None = None,
) -> CollectionResult:
    """Run one filtered episode per attempt; returns the rows in shard-schema order.

    Args:
        scene: the bucket (one scene name); every attempt is an episode of it.
        attempts: episodes to run (the batch size).
        seed: seed of the env; the same seed gives the same rows.
        first_episode_id: episode ids are ``first_episode_id + i`` for attempt i.
        teacher: the nominal policy (default ``ScriptedTeacher()``).
        safety_filter: the filter (default ``DualBarrierCBF()``; the pipeline passes its spec's,
            ``ops.safety_spec.build_filter(spec.safety)``).
        make_env: ``(num_envs, scene, seed) -> vector env``; the teacher and the filter compute
            on its device (``envs.factory.environment(settings, device).make``).
        progress: called with the number of episodes that finished at each step.
    """
    if attempts < 1:
        raise ValueError(f"attempts must be >= 1, got {attempts}")
    act_with = teacher or ScriptedTeacher()
    env = filtered_env(make_env, attempts, scene, seed, safety_filter)
    horizon = episode_horizon(env)
    obs, _ = env.reset(seed=seed)
    n, obs_dim = obs.shape
    buffers = EpisodeBuffers(horizon, n, obs_dim, nominal_dim(env))

    def act(obs: Tensor, episode_start: Tensor, state: Any) -> Act:
        nominal, _ = act_with.predict(obs, deterministic=True)
        return Act(nominal)

    def record(step: Step) -> None:
        buffers.record(step, action=step.safety["action"], nominal=step.act.action)

    run = run_episodes(env, act, obs, record=record, progress=progress)
    success = (run.final_reason == TerminationReason.SUCCESS).cpu().numpy()
    return CollectionResult(
        table=buffers.table(run, first_episode_id, scene, accepted=success),
        scene=scene,
        attempted=n,
        accepted=int(success.sum()),
        env_steps=run.steps * n,
        outcomes=run.outcomes,
        device=str(obs.device),
    )
