"""BehaviorCloning: clones the teacher, halts fail-closed, resumes bit for bit, keeps the best."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest
import torch

from parallelcbf_core.algorithms.bc import BCConfig, BehaviorCloning, masked_mse
from parallelcbf_core.algorithms.policies import PolicyAlgorithm
from parallelcbf_core.data.collection import collect_episodes
from parallelcbf_core.data.loader import ShardWindowLoader
from parallelcbf_core.data.shards import read_shard, shard_path, write_shard
from parallelcbf_core.envs.toy2d import Toy2DAvoidanceVecEnv
from parallelcbf_core.ops.checkpoint import AtomicCheckpoint
from parallelcbf_core.ops.forensics import FailureForensics
from parallelcbf_core.ops.prereg import PreRegistration
from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.safety.wrapper import VectorSafetyWrapper
from parallelcbf_core.types import TerminationReason

SMOKE = Path(__file__).resolve().parents[3] / "campaigns" / "smoke.yaml"
TINY: dict[str, dict[str, Any]] = {
    "mlp": {"hidden_sizes": (32, 32)},
    "gru": {"hidden_size": 16, "context": 8},
    "transformer": {"d_model": 16, "num_heads": 2, "num_layers": 1, "context": 8},
    "ssm": {"d_model": 16, "num_layers": 1, "d_state": 8, "context": 8},
}


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Teacher data: 256 filtered episodes of the open and single scenes in four shards."""
    root = tmp_path_factory.mktemp("bc-shards")
    paths = []
    for k, scene in enumerate(["open", "single", "open", "single"]):
        result = collect_episodes(scene, 64, seed=100 + k, first_episode_id=1000 * k)
        paths.append(shard_path(root, scene, f"shard-{k:04d}"))
        write_shard(result.table, paths[-1], scene=scene)
    return paths


def make_policy(backbone: str = "mlp", seed: int = 0) -> PolicyAlgorithm:
    torch.manual_seed(seed)
    return PolicyAlgorithm(obs_dim=42, action_dim=2, backbone=backbone, **TINY[backbone])


def smoke_monitors() -> DefaultWatchdogRegistry:
    return DefaultWatchdogRegistry.from_preregistration(
        PreRegistration.from_yaml(SMOKE), "bc", during_training=True
    )


def val_loss(policy: PolicyAlgorithm, shards: list[Path], config: BCConfig, context: int) -> float:
    """The masked MSE of the policy on the validation split, computed here independently."""
    loader = ShardWindowLoader(shards, context=context, batch_size=512, split="val",
                               val_fraction=config.val_fraction, seed=0, shuffle=False)
    total, count = 0.0, 0
    with torch.no_grad():
        for b in loader:
            mean = policy.network.forward_sequence(b.obs, b.episode_start).mean
            total += float(masked_mse(mean, b.action, b.mask)) * b.num_steps
            count += b.num_steps
    return total / count


def outcomes(policy: PolicyAlgorithm, scene: str, num_envs: int = 32) -> dict[str, int]:
    """First-episode outcomes of the deterministic policy behind the CBF filter."""
    base = Toy2DAvoidanceVecEnv(num_envs, scene=scene, seed=4242)
    env = VectorSafetyWrapper(base, DualBarrierCBF())  # what SafetyWrapper(vector env) builds
    obs, _ = env.reset(seed=4242)
    start = torch.ones(num_envs, dtype=torch.bool)
    reason = torch.zeros(num_envs, dtype=torch.long)
    state = None
    for _ in range(base.max_episode_steps):
        action, state = policy.predict(obs, state, start, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        start = terminated | truncated
        code = info["termination_reason"]
        first = (reason == TerminationReason.RUNNING) & (code != TerminationReason.RUNNING)
        reason[first] = code[first]
        if bool((reason != TerminationReason.RUNNING).all()):
            break
    return {r.name.lower(): int((reason == r).sum()) for r in TerminationReason}


@pytest.fixture(scope="module")
def cloned(
    shards: list[Path], tmp_path_factory: pytest.TempPathFactory
) -> tuple[PolicyAlgorithm, BehaviorCloning, list[dict[str, float]], FailureForensics]:
    root = tmp_path_factory.mktemp("bc-mlp")
    torch.manual_seed(0)
    policy = PolicyAlgorithm(obs_dim=42, action_dim=2, hidden_sizes=(64, 64))
    forensics = FailureForensics(root / "forensics")
    seen: list[dict[str, float]] = []
    config = BCConfig(epochs=6, batch_size=64, learning_rate=3e-3)
    bc = BehaviorCloning(policy, config, root / "checkpoints", forensics=forensics,
                         progress=seen.append).learn(shards)
    return policy, bc, seen, forensics


@pytest.mark.slow
def test_mlp_clones_the_teacher_with_a_low_val_loss(
    cloned: tuple[PolicyAlgorithm, BehaviorCloning, list[dict[str, float]], FailureForensics],
    shards: list[Path],
) -> None:
    policy, bc, seen, forensics = cloned
    assert not bc.halted and bc.halt_reason is None and bc.epochs_run == 6
    keys = {"epoch", "bc/train_loss", "bc/val_loss", "bc/train_val_ratio", "bc/samples_per_s",
            "bc/lr"}
    assert [set(row) for row in bc.history] == [keys] * 6
    assert [row["epoch"] for row in bc.history] == [1, 2, 3, 4, 5, 6]
    assert seen == bc.history
    assert [r["step"] for r in forensics.records] == [1, 2, 3, 4, 5, 6]
    assert {r["stage"] for r in forensics.records} == {"bc"}
    first, best = bc.history[0]["bc/val_loss"], bc.best_val_loss
    assert best < 0.05 and best < first / 2  # measured 0.026 after 6 epochs
    assert all(row["bc/samples_per_s"] > 0 and row["bc/lr"] == 3e-3 for row in bc.history)
    metrics = bc.metrics()
    at_best = next(r for r in bc.history if r["epoch"] == bc.best_epoch)
    assert metrics["bc/val_loss"] == best == at_best["bc/val_loss"]
    assert metrics["bc/train_loss"] == at_best["bc/train_loss"]
    assert metrics["bc/train_val_ratio"] == pytest.approx(best / at_best["bc/train_loss"])
    assert metrics["bc/epochs"] == 6
    # the policy holds the best weights: its loss, recomputed here, is the best epoch's
    assert val_loss(policy, shards, bc.config, context=1) == pytest.approx(best, rel=1e-5)
    # only the actor was fitted: the critic is still at its initialisation
    torch.manual_seed(0)
    fresh = PolicyAlgorithm(obs_dim=42, action_dim=2, hidden_sizes=(64, 64))
    for trained, init in zip(policy.network.critic_parameters(),
                             fresh.network.critic_parameters(), strict=True):
        assert torch.equal(trained, init)
    assert not torch.equal(policy.network.actor_parameters()[0],
                           fresh.network.actor_parameters()[0])


@pytest.mark.slow
def test_cloned_mlp_reaches_the_goal_behind_the_filter(
    cloned: tuple[PolicyAlgorithm, BehaviorCloning, list[dict[str, float]], FailureForensics],
) -> None:
    policy = cloned[0]
    for scene, least in (("open", 0.9), ("single", 0.75)):  # measured 1.0 and 0.9
        result = outcomes(policy, scene)
        assert result["success"] >= least * 32, (scene, result)
        assert result["collision"] == 0 and result["out_of_arena"] == 0, (scene, result)


@pytest.mark.parametrize("backbone", ["gru", "transformer", "ssm"])
def test_sequence_backbones_train_an_epoch_and_their_loss_decreases(
    backbone: str, shards: list[Path], tmp_path: Path
) -> None:
    policy = make_policy(backbone)
    config = BCConfig(epochs=1, batch_size=16, learning_rate=3e-3)
    data = shards[1:2]
    before = val_loss(policy, data, config, context=8)
    bc = BehaviorCloning(policy, config, tmp_path).learn(data)
    assert not bc.halted and bc.epochs_run == 1
    after = bc.history[0]["bc/val_loss"]
    assert after < 0.85 * before, (before, after)  # measured: gru 0.72x, transformer < 0.7x
    assert val_loss(policy, data, config, context=8) == pytest.approx(after, rel=1e-5)


def _poisoned_shard(source: Path, target: Path) -> Path:
    """A copy of ``source`` whose ``obs_0`` is NaN on every row."""
    table = read_shard(source)
    nan = pa.array([math.nan] * table.num_rows, type=pa.float32())
    table = table.set_column(table.schema.get_field_index("obs_0"), "obs_0", nan)
    write_shard(table, target, scene="open")
    return target


def test_nan_loss_halts_without_a_watchdog(shards: list[Path], tmp_path: Path) -> None:
    poisoned = _poisoned_shard(shards[0], tmp_path / "scene=open" / "nan.parquet")
    policy = make_policy()
    before = [p.detach().clone() for p in policy.network.actor_parameters()]
    bc = BehaviorCloning(policy, BCConfig(epochs=5), tmp_path / "ckpt").learn([poisoned])
    assert bc.halted and bc.epochs_run == 1
    assert bc.halt_reason is not None and "not finite" in bc.halt_reason
    assert math.isnan(bc.metrics()["bc/val_loss"])  # the gate fails closed
    # no update was taken with the NaN loss, and the NaN epoch was not checkpointed
    for p, q in zip(policy.network.actor_parameters(), before, strict=True):
        assert torch.equal(p, q)
    assert AtomicCheckpoint(tmp_path / "ckpt").last is None


def test_nan_loss_halts_through_the_pre_registered_monitors(
    shards: list[Path], tmp_path: Path
) -> None:
    poisoned = _poisoned_shard(shards[0], tmp_path / "scene=open" / "nan.parquet")
    monitors = smoke_monitors()
    bc = BehaviorCloning(make_policy(), BCConfig(epochs=5), tmp_path / "ckpt",
                         watchdogs=monitors).learn([shards[1], poisoned])
    assert bc.halted and bc.epochs_run == 1 and monitors.should_halt
    assert {e.kind for e in monitors.events} == {"non_finite"}
    assert bc.halt_reason == monitors.halt_reason() and "NaN" in bc.halt_reason


def test_plateau_halts_at_the_pre_registered_window(shards: list[Path], tmp_path: Path) -> None:
    prereg = PreRegistration.from_yaml(SMOKE)
    window = prereg.gates.bc.plateau_window
    # a learning rate too small to move the loss by plateau_min_delta: a plateau from epoch 1
    config = BCConfig(epochs=window + 5, learning_rate=1e-9)
    monitors = smoke_monitors()
    bc = BehaviorCloning(make_policy(), config, tmp_path / "run", watchdogs=monitors)
    bc.learn(shards[:1])
    assert bc.halted and bc.epochs_run == window + 1  # epoch 1 sets the best, then `window` stale
    assert bc.halt_reason is not None and "bc/val_loss has not improved" in bc.halt_reason
    assert [e.kind for e in monitors.events] == ["plateau"]
    assert monitors.events[0].step == window + 1
    assert AtomicCheckpoint(tmp_path / "run").last.step == window + 1  # type: ignore[union-attr]
    # a halted stage stays halted when run again: nothing more is trained
    again = BehaviorCloning(make_policy(), config, tmp_path / "run", watchdogs=smoke_monitors())
    again.learn(shards[:1])
    assert again.halted and again.epochs_run == window + 1
    assert again.halt_reason == bc.halt_reason
    # interrupted inside the plateau and resumed with fresh monitors: halts at the same epoch
    # (the restored epochs are replayed into the monitors)
    short = BCConfig(epochs=3, learning_rate=1e-9)
    BehaviorCloning(make_policy(), short, tmp_path / "cut", watchdogs=smoke_monitors()).learn(
        shards[:1]
    )
    resumed = BehaviorCloning(make_policy(), config, tmp_path / "cut", watchdogs=smoke_monitors())
    resumed.learn(shards[:1])
    assert resumed.halted and resumed.epochs_run == window + 1
    assert _without_timing(resumed.history) == _without_timing(bc.history)


def _without_timing(history: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in row.items() if k != "bc/samples_per_s"} for row in history]


def test_resume_continues_from_the_last_checkpoint_bit_for_bit(
    shards: list[Path], tmp_path: Path
) -> None:
    def config(epochs: int) -> BCConfig:
        return BCConfig(epochs=epochs, batch_size=256, learning_rate=3e-3)

    data = shards[:1]
    straight = BehaviorCloning(make_policy(), config(5), tmp_path / "straight").learn(data)

    BehaviorCloning(make_policy(), config(3), tmp_path / "resumed").learn(data)
    resumed_epochs: list[float] = []
    policy = make_policy(seed=123)  # different initial weights: all of them come from `last`
    resumed = BehaviorCloning(policy, config(5), tmp_path / "resumed",
                              progress=lambda row: resumed_epochs.append(row["epoch"]))
    resumed.learn(data)
    assert resumed_epochs == [4, 5]
    assert resumed.epochs_run == 5
    assert _without_timing(resumed.history) == _without_timing(straight.history)
    assert resumed.best_epoch == straight.best_epoch
    for (name, a), (_, b) in zip(straight.policy.network.state_dict().items(),
                                 policy.network.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    for which in ("last", "best"):
        a = AtomicCheckpoint(tmp_path / "straight").load(which)["policy"]
        b = AtomicCheckpoint(tmp_path / "resumed").load(which)["policy"]
        assert all(torch.equal(a[k], b[k]) for k in a)
    # a different run in the same directory is refused instead of silently continued
    with pytest.raises(ValueError, match="resume with the same config"):
        BehaviorCloning(make_policy(), BCConfig(epochs=6, learning_rate=1e-4),
                        tmp_path / "resumed").learn(data)


def test_the_best_epoch_weights_are_restored(shards: list[Path], tmp_path: Path) -> None:
    policy = make_policy()

    def sabotage(row: dict[str, float]) -> None:
        if row["epoch"] == 2:  # after epoch 2's checkpoint: epoch 3 starts from noise
            with torch.no_grad():
                for p in policy.network.actor_parameters():
                    p.add_(torch.randn_like(p) * 3.0)

    bc = BehaviorCloning(policy, BCConfig(epochs=3, batch_size=128, learning_rate=3e-3),
                         tmp_path, progress=sabotage).learn(shards[:2])
    losses = [row["bc/val_loss"] for row in bc.history]
    assert losses[2] > max(losses[:2])  # the sabotaged last epoch is the worst
    assert bc.best_epoch == 1 + losses.index(min(losses)) != 3
    assert bc.best_val_loss == min(losses)
    checkpoints = AtomicCheckpoint(tmp_path)
    assert checkpoints.last.step == 3  # type: ignore[union-attr]
    best, last = checkpoints.load("best")["policy"], checkpoints.load("last")["policy"]
    state = policy.network.state_dict()
    assert all(torch.equal(state[k], best[k]) for k in best)
    assert not all(torch.equal(state[k], last[k]) for k in last)
    assert bc.metrics()["bc/val_loss"] == min(losses) and bc.metrics()["bc/epochs"] == 3


def test_bad_configs_and_mismatched_shards_are_refused(
    shards: list[Path], tmp_path: Path
) -> None:
    for bad in ({"epochs": 0}, {"batch_size": 0}, {"learning_rate": 0.0},
                {"val_fraction": 0.0}, {"val_fraction": 1.0}, {"weight_decay": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            BCConfig(**bad)
    wrong = PolicyAlgorithm(obs_dim=40, action_dim=2, hidden_sizes=(8,))
    with pytest.raises(ValueError, match="obs_dim"):
        BehaviorCloning(wrong, BCConfig(epochs=1), tmp_path).learn(shards[:1])
    with pytest.raises(FileNotFoundError, match=r"missing\.parquet"):
        BehaviorCloning(make_policy(), BCConfig(epochs=1), tmp_path).learn(
            [tmp_path / "missing.parquet"]
        )


def test_a_user_callback_halts_bc_and_a_rerun_stays_halted(
    shards: list[Path], tmp_path: Path
) -> None:
    """The callbacks' sequence in BC: a halting epoch is checkpointed (BC's own rule), so the
    stage run again resumes halted and trains nothing."""
    from parallelcbf_core.algorithms.callbacks import Callback

    class StopAtTwo(Callback):
        def __init__(self) -> None:
            self.restored: list[int] = []

        def on_update(self, metrics: object, step: int) -> str | None:
            return "enough" if step == 2 else None

        def on_restored(self, metrics: object, step: int) -> str | None:
            self.restored.append(step)
            return None

    bc = BehaviorCloning(make_policy(), BCConfig(epochs=5, batch_size=128), tmp_path,
                         callbacks=[StopAtTwo()]).learn(shards[:1])
    assert bc.halted and bc.halt_reason == "enough" and bc.epochs_run == 2
    assert AtomicCheckpoint(tmp_path).last.step == 2  # type: ignore[union-attr]
    user = StopAtTwo()
    again = BehaviorCloning(make_policy(), BCConfig(epochs=5, batch_size=128), tmp_path,
                            callbacks=[user]).learn(shards[:1])
    assert again.halted and again.epochs_run == 2 and user.restored == [1, 2]
