"""DAgger: relabelled learner rollouts, aggregated shards, retraining, halting and resume."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import torch
from torch import Tensor

import parallelcbf_core.algorithms.dagger as dagger_module
from parallelcbf_core.algorithms import ScriptedTeacher
from parallelcbf_core.algorithms.bc import BCConfig, BehaviorCloning
from parallelcbf_core.algorithms.dagger import (
    DONE_NAME,
    ROUND_ID_STRIDE,
    DAgger,
    DAggerConfig,
    relabelled_rollout,
)
from parallelcbf_core.algorithms.policies import PolicyAlgorithm
from parallelcbf_core.data.collection import collect_episodes
from parallelcbf_core.data.schema import action_columns, nominal_columns, obs_columns
from parallelcbf_core.data.shards import ShardInfo, read_shard, shard_path, write_shard
from parallelcbf_core.envs.toy2d import Toy2DAvoidanceVecEnv
from parallelcbf_core.evaluation import evaluate_policy
from parallelcbf_core.ops.audit import DatasetAudit
from parallelcbf_core.ops.prereg import AuditThresholds
from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry, ThresholdWatchdog
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.types import SafetyState

OBS_DIM, ACTION_DIM = 42, 2
BC = BCConfig(epochs=1, batch_size=64)


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """Batches of a few dozen envs run up to 10x faster on one thread than on two busy cores
    (module scope: it must be in force before the module's fixtures run)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[str], dict[str, Any]]:
    """A tiny teacher dataset (28 episodes, ids 0..27) and the weights of an MLP trained on it
    for a single epoch: a poor learner."""
    root = tmp_path_factory.mktemp("base")
    paths: list[str] = []
    first = 0
    for i, (scene, n) in enumerate((("open", 8), ("single", 12), ("multi", 8))):
        result = collect_episodes(scene, n, seed=100 + i, first_episode_id=first)
        paths.append(write_shard(result.table, shard_path(root, scene, "shard-0"), scene).path)
        first += n
    torch.manual_seed(0)
    policy = _mlp()
    BehaviorCloning(policy, BC, root / "bc").learn(paths)
    return paths, policy.state_dict()


def _mlp() -> PolicyAlgorithm:
    return PolicyAlgorithm(obs_dim=OBS_DIM, action_dim=ACTION_DIM, hidden_sizes=(64, 64))


def _poor_policy(base: tuple[list[str], dict[str, Any]]) -> PolicyAlgorithm:
    policy = _mlp()
    policy.load_state_dict(base[1])
    return policy


def _weights_equal(a: PolicyAlgorithm, b: PolicyAlgorithm) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


class _RecordingEnv(Toy2DAvoidanceVecEnv):
    """Keeps the safety state, observation and executed action of every step."""

    def __init__(self, num_envs: int, scene: str, seed: int) -> None:
        super().__init__(num_envs, scene=scene, seed=seed)
        self.states: list[SafetyState] = []
        self.observations: list[Tensor] = []
        self.executed: list[Tensor] = []

    def step(self, actions: Any) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Any]]:
        state = self.safety_state()
        self.states.append(
            dataclasses.replace(
                state,
                **{
                    f.name: getattr(state, f.name).clone()
                    for f in dataclasses.fields(state)
                    if isinstance(getattr(state, f.name), Tensor)
                },
            )
        )
        self.observations.append(self.world.observation().clone())
        self.executed.append(torch.as_tensor(actions).clone())
        return super().step(actions)


def _columns(table: pa.Table, names: list[str]) -> np.ndarray:
    return np.stack([table.column(c).to_numpy() for c in names], axis=1)


# -- config ---------------------------------------------------------------------------------
def test_config_splits_envs_over_scenes_and_validates() -> None:
    config = DAggerConfig(num_envs=10, scenes={"open": 0.3, "single": 0.4, "multi": 0.3})
    split = config.envs_per_scene()
    assert sum(split.values()) == 10 and split == {"open": 3, "single": 4, "multi": 3}
    assert DAggerConfig(num_envs=1, scenes={"open": 1, "multi": 1}).envs_per_scene() in (
        {"open": 1},
        {"multi": 1},
    )
    for bad in (
        {"rounds": -1},
        {"num_envs": 0},
        {"num_envs": ROUND_ID_STRIDE + 1},
        {"beta": 1.5},
        {"epochs_per_round": 0},
        {"scenes": {"maze": 1.0}},
        {"scenes": {"open": 0.0}},
    ):
        with pytest.raises(ValueError):
            DAggerConfig(**bad)


# -- one relabelled rollout -----------------------------------------------------------------
def test_labels_are_the_filtered_teacher_action_at_the_visited_states() -> None:
    torch.manual_seed(1)
    learner = _mlp()  # untrained: it drives nothing like the teacher
    envs: list[_RecordingEnv] = []

    def make_env(n: int, scene: str, seed: int) -> _RecordingEnv:
        envs.append(_RecordingEnv(n, scene, seed))
        return envs[-1]

    rollout = relabelled_rollout(
        learner, ScriptedTeacher(), "multi", 8, seed=5, first_episode_id=77, make_env=make_env
    )
    table, env = rollout.table, envs[0]
    ids = table.column("episode_id").to_numpy()
    ts = table.column("t").to_numpy()
    assert rollout.env_steps == table.num_rows and rollout.episodes == 8
    assert sorted(set(ids.tolist())) == list(range(77, 85))
    assert bool(table.column("accepted").to_numpy().all())
    labels = _columns(table, action_columns(ACTION_DIM))
    nominals = _columns(table, nominal_columns(ACTION_DIM))
    observations = _columns(table, obs_columns(OBS_DIM))

    shield, teacher = DualBarrierCBF(), ScriptedTeacher()
    rows = np.random.default_rng(0).choice(table.num_rows, size=40, replace=False)
    differs = 0
    for row in rows:
        i, t = int(ids[row]) - 77, int(ts[row])
        obs = env.observations[t]
        assert np.array_equal(observations[row], obs[i].numpy())
        nominal = teacher.act(obs)
        label = shield.filter_action(obs, nominal, env.states[t]).action
        assert np.array_equal(nominals[row], nominal[i].numpy())
        assert np.array_equal(labels[row], label[i].numpy())
        differs += int(not torch.allclose(env.executed[t][i], label[i], atol=1e-3))
    assert differs >= 20  # the recorded label is not what the learner executed


def test_with_beta_one_the_teacher_drives_and_the_rows_are_the_collections() -> None:
    learner = _mlp()
    rollout = relabelled_rollout(
        learner, ScriptedTeacher(), "single", 12, seed=31, first_episode_id=5, beta=1.0
    )
    collected = collect_episodes("single", 12, seed=31, first_episode_id=5)
    assert rollout.outcomes == collected.outcomes
    assert rollout.table.drop(["accepted"]).equals(collected.table.drop(["accepted"]))


def test_same_arguments_same_table() -> None:
    learner = _mlp()
    args: dict[str, Any] = {"seed": 8, "first_episode_id": 0, "beta": 0.3, "deterministic": False}
    a = relabelled_rollout(learner, ScriptedTeacher(), "open", 6, **args)
    b = relabelled_rollout(learner, ScriptedTeacher(), "open", 6, **args)
    assert a.table.equals(b.table)


# -- the loop -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def one_round(
    base: tuple[list[str], dict[str, Any]], tmp_path_factory: pytest.TempPathFactory
) -> tuple[DAgger, list[tuple[ShardInfo, int]]]:
    """One DAgger round of 16 envs (open and single) from the poor policy."""
    seen: list[tuple[ShardInfo, int]] = []
    scenes = {"open": 0.5, "single": 0.5}
    config = DAggerConfig(rounds=1, num_envs=16, scenes=scenes, epochs_per_round=1)
    work = tmp_path_factory.mktemp("dagger")
    dagger = DAgger(
        _poor_policy(base),
        ScriptedTeacher(),
        config,
        BC,
        work,
        on_shard=lambda info, r: seen.append((info, r)),
        seed=3,
    ).learn(base[0])
    return dagger, seen


def test_round_writes_one_valid_shard_per_scene(
    one_round: tuple[DAgger, list[tuple[ShardInfo, int]]], base: tuple[list[str], Any]
) -> None:
    dagger, seen = one_round
    assert not dagger.halted and dagger.halt_reason is None
    assert [(Path(i.path).parent.name, r) for i, r in seen] == [
        ("scene=open", 0),
        ("scene=single", 0),
    ]
    assert [i for i, _ in seen] == dagger.shards
    assert all(Path(i.path).name == "dagger-round-000.parquet" for i in dagger.shards)
    assert sum(i.episodes for i in dagger.shards) == 16

    report = DatasetAudit(AuditThresholds()).run([*base[0], *(i.path for i in dagger.shards)])
    for check in (
        "schema",
        "finite_values",
        "action_bounds",
        "bptt_integrity",
        "duplicate_episodes",
    ):
        assert report.check(check).passed, report.check(check)
    assert report.episodes == 28 + 16

    ids = np.concatenate(
        [read_shard(i.path, ["episode_id"]).column(0).to_numpy() for i in dagger.shards]
    )
    unique = np.unique(ids)
    assert unique.size == 16
    offset = dagger.config.episode_id_offset
    assert unique.tolist() == list(range(offset, offset + 16))


def test_history_and_metrics(one_round: tuple[DAgger, list[tuple[ShardInfo, int]]]) -> None:
    dagger, _ = one_round
    (row,) = dagger.history
    assert row["dagger/round"] == 0.0
    assert 0.0 <= row["dagger/success_rate"] <= 1.0
    assert row["dagger/collisions"] == 0.0  # the filter is in the loop
    assert row["dagger/steps"] == sum(i.rows for i in dagger.shards)
    assert np.isfinite(row["dagger/bc_val_loss"])
    metrics = dagger.metrics()
    assert metrics["dagger/success_rate"] == row["dagger/success_rate"]
    assert metrics["dagger/rounds"] == 1.0 and metrics["dagger/halted"] == 0.0
    assert (dagger.work_dir / "round-000" / DONE_NAME).exists()


def test_resume_skips_done_rounds(
    one_round: tuple[DAgger, list[tuple[ShardInfo, int]]],
    base: tuple[list[str], dict[str, Any]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    done, _ = one_round
    work = tmp_path / "work"
    shutil.copytree(done.work_dir, work)
    rollouts: list[str] = []
    real_rollout = dagger_module.relabelled_rollout

    def counting(*args: Any, **kwargs: Any) -> Any:
        rollouts.append(args[2])
        return real_rollout(*args, **kwargs)

    monkeypatch.setattr(dagger_module, "relabelled_rollout", counting)
    config = done.config.model_copy()

    # everything done: nothing reruns, the policy is the finished run's
    resumed = DAgger(_poor_policy(base), ScriptedTeacher(), config, BC, work,
                     seed=done.seed).learn(base[0])
    assert resumed.resumed_rounds == [0] and rollouts == []
    assert resumed.history == done.history
    assert [s.sha256 for s in resumed.shards] == [s.sha256 for s in done.shards]
    assert all(Path(s.path).is_relative_to(work) for s in resumed.shards)
    assert _weights_equal(resumed.policy, done.policy)

    # one more round: round 0 is skipped, only round 1 runs
    more = config.model_copy(update={"rounds": 2})
    extended = DAgger(_poor_policy(base), ScriptedTeacher(), more, BC, work,
                      seed=done.seed).learn(base[0])
    assert extended.resumed_rounds == [0] and rollouts == ["open", "single"]
    assert len(extended.history) == 2 and extended.history[0] == done.history[0]
    assert (work / "round-001" / DONE_NAME).exists()

    # a different run may not reuse the directory
    with pytest.raises(ValueError, match="different DAgger run"):
        DAgger(_poor_policy(base), ScriptedTeacher(), config, BC, work,
               seed=done.seed + 1).learn(base[0])


def test_a_round_whose_files_changed_is_redone(
    one_round: tuple[DAgger, list[tuple[ShardInfo, int]]],
    base: tuple[list[str], dict[str, Any]],
    tmp_path: Path,
) -> None:
    done, _ = one_round
    work = tmp_path / "work"
    shutil.copytree(done.work_dir, work)
    (work / "shards" / "scene=single" / "dagger-round-000.parquet").unlink()
    redone = DAgger(_poor_policy(base), ScriptedTeacher(), done.config, BC, work,
                    seed=done.seed).learn(base[0])
    assert redone.resumed_rounds == []
    # the rollout is deterministic, so the rewritten shards are the same files
    assert [s.sha256 for s in redone.shards] == [s.sha256 for s in done.shards]
    assert redone.history[0]["dagger/success_rate"] == done.history[0]["dagger/success_rate"]


def test_bc_halt_halts_dagger(base: tuple[list[str], dict[str, Any]], tmp_path: Path) -> None:
    def halting() -> DefaultWatchdogRegistry:
        return DefaultWatchdogRegistry(
            [ThresholdWatchdog("impossible", "bc/val_loss", "<=", 0.0)], stage="bc"
        )

    config = DAggerConfig(rounds=2, num_envs=6, epochs_per_round=1, scenes={"open": 1.0})
    dagger = DAgger(
        _poor_policy(base), ScriptedTeacher(), config, BC, tmp_path, watchdogs_factory=halting
    ).learn(base[0])
    assert dagger.halted
    assert dagger.halt_reason is not None and "round 0" in dagger.halt_reason
    assert "bc/val_loss" in dagger.halt_reason
    assert len(dagger.history) == 1  # round 1 never ran
    assert not (tmp_path / "round-000" / DONE_NAME).exists()
    assert dagger.metrics()["dagger/halted"] == 1.0 and dagger.metrics()["dagger/rounds"] == 0.0


def test_a_user_callback_halts_dagger_before_the_round_is_marked_done(
    base: tuple[list[str], dict[str, Any]], tmp_path: Path
) -> None:
    from parallelcbf_core.algorithms.callbacks import Callback

    class StopAtZero(Callback):
        def on_update(self, metrics: object, step: int) -> str | None:
            return "the user stopped DAgger" if step == 0 else None

    config = DAggerConfig(rounds=2, num_envs=6, epochs_per_round=1, scenes={"open": 1.0})
    dagger = DAgger(_poor_policy(base), ScriptedTeacher(), config, BC, tmp_path,
                    callbacks=[StopAtZero()]).learn(base[0])
    assert dagger.halted and dagger.halt_reason == "the user stopped DAgger"
    assert len(dagger.history) == 1 and not (tmp_path / "round-000" / DONE_NAME).exists()


@pytest.mark.slow
def test_dagger_improves_a_poorly_trained_policy(
    base: tuple[list[str], dict[str, Any]], tmp_path: Path
) -> None:
    """From a 1-epoch BC policy, 2 rounds of 64 envs raise closed-loop success (measured on
    2026-05: 9 % -> ~55 % over open/single/multi, 32 episodes each)."""
    episodes = {"open": 32, "single": 32, "multi": 32}

    def success(policy: PolicyAlgorithm) -> float:
        outcomes = evaluate_policy(policy, episodes, seed=424_242)
        assert all(o.collision == 0 for o in outcomes.values())
        return sum(o.success for o in outcomes.values()) / sum(episodes.values())

    policy = _poor_policy(base)
    before = success(policy)
    config = DAggerConfig(rounds=2, num_envs=64, epochs_per_round=2)
    dagger = DAgger(policy, ScriptedTeacher(), config, BC, tmp_path, seed=1).learn(base[0])
    after = success(policy)
    assert after >= before + 0.2, (before, after)
    # the learner's own rollout success rises from round 0 to round 1 as well
    first, second = (row["dagger/success_rate"] for row in dagger.history)
    assert second > first, dagger.history
