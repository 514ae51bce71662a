"""Collection: the shard plan of a campaign, and the coarse task that fills one shard.

The plan is a pure function of the committed spec: every shard has a bucket, an index, a number
of attempts, a seed derived from the campaign seed, a range of episode ids and the spec's
``safety`` section (the task builds its own filter from it: a filter is not shared between
threads). So any runner
(threads, Dask, a resumed run) produces the same shards, byte for byte, on one kind of device:
the env and the filter compute where the spec's ``device`` resolves on the task's machine, and
CUDA's kernels (and its random streams) differ from the CPU's, so a shard collected on CUDA is
a different file (the ledger records the device with every shard).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from prefect import task

from parallelcbf_core.algorithms import Algorithm, ScriptedTeacher, load
from parallelcbf_core.data.collection import collect_episodes
from parallelcbf_core.data.shards import shard_path, write_shard
from parallelcbf_core.device import compute_device
from parallelcbf_core.envs.factory import environment
from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.envs.settings import DEVICE_TYPES
from parallelcbf_core.ops.prereg import PreRegistration
from parallelcbf_core.ops.safety_spec import build_filter, safety_section
from parallelcbf_core.seeding import derive_seed
from parallelcbf_core.settings import plain
from tasks import progress


@dataclass(frozen=True)
class ShardPlan:
    """One shard to collect: plain data, so it travels to any task runner."""

    bucket: str
    index: int
    attempts: int
    seed: int
    first_episode_id: int
    #: path relative to the runs directory
    path: str
    #: the spec's ``safety`` section as plain JSON (``settings.plain``): the filter in the loop
    safety: dict[str, Any]
    #: the spec's ``environment`` section as plain JSON: the simulator and its settings
    environment: dict[str, Any]
    #: the spec's ``device`` setting, resolved by the task on the machine it runs on
    device: str = "cpu"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def shard_seed(campaign_seed: int, bucket: str, index: int) -> int:
    """A 63-bit seed per shard, independent of how many shards or workers there are:
    ``derive_seed(campaign_seed, bucket, index)``."""
    return derive_seed(campaign_seed, bucket, index)


def dataset_dir(spec: PreRegistration, prereg_sha256: str) -> Path:
    """``shards/<campaign>-<sha12>``: one dataset directory per committed spec."""
    return Path("shards") / f"{spec.name}-{prereg_sha256[:12]}"


def plan_shards(spec: PreRegistration, prereg_sha256: str) -> list[ShardPlan]:
    """Every shard of the campaign, buckets in scene order, each split into tasks of at most
    ``curriculum.shard_attempts`` attempts. Episode ids are global attempt numbers."""
    plans: list[ShardPlan] = []
    first_id = 0
    per_shard = spec.curriculum.shard_attempts
    root = dataset_dir(spec, prereg_sha256)
    for bucket, attempts in spec.curriculum.bucket_attempts().items():
        assert bucket in SCENES
        for index, start in enumerate(range(0, attempts, per_shard)):
            n = min(per_shard, attempts - start)
            plans.append(
                ShardPlan(
                    bucket=bucket,
                    index=index,
                    attempts=n,
                    seed=shard_seed(spec.seed, bucket, index),
                    first_episode_id=first_id,
                    path=str(shard_path(root, bucket, f"shard-{index:05d}")),
                    safety=plain(spec.safety),
                    environment=plain(spec.environment),
                    device=spec.device,
                )
            )
            first_id += n
    return plans


def _teacher(teacher_path: str | None, environment_name: str) -> Algorithm:
    if teacher_path is None:
        return ScriptedTeacher.for_environment(environment_name)
    return load(teacher_path)


def collect_shard_fn(
    plan: dict[str, Any], runs_dir: str, teacher_path: str | None = None
) -> dict[str, Any]:
    """Collect one shard's attempts and write it; returns the metadata the flow records
    (``device``: where the env, the teacher and the filter computed)."""
    shard = ShardPlan(**plan)
    name = str(shard.environment["name"])
    env = environment(shard.environment, compute_device(shard.device, DEVICE_TYPES[name]))
    started = time.perf_counter()
    result = collect_episodes(
        shard.bucket,
        shard.attempts,
        seed=shard.seed,
        first_episode_id=shard.first_episode_id,
        teacher=_teacher(teacher_path, env.name),
        safety_filter=build_filter(safety_section(shard.safety)),
        make_env=env.make,
        progress=lambda n: progress.episodes(shard.bucket, n),
    )
    info = write_shard(result.table, Path(runs_dir) / shard.path, scene=shard.bucket)
    return {
        **shard.as_dict(),
        "sha256": info.sha256,
        "bytes": info.bytes,
        "rows": info.rows,
        "episodes": info.episodes,
        "attempted": result.attempted,
        "accepted": result.accepted,
        "outcomes": result.outcomes,
        "env_steps": result.env_steps,
        "device": result.device,
        "seconds": time.perf_counter() - started,
        "pid": os.getpid(),
    }


collect_shard = task(
    name="collect-shard",
    task_run_name="collect-{plan[bucket]}-{plan[index]}",
)(collect_shard_fn)
