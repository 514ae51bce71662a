"""The one post-update sequence every trainer runs (``algorithms.callbacks``), through the
trainers' public interfaces: forensics, watchdogs, a user's callbacks, halt, checkpoint,
progress."""

from __future__ import annotations

from pathlib import Path

import torch

from parallelcbf_core.algorithms.callbacks import (
    Callback,
    CallbackList,
    ForensicsCallback,
    ProgressCallback,
    WatchdogCallback,
    training_callbacks,
)
from parallelcbf_core.algorithms.critic import CriticConfig, warmup_critic
from parallelcbf_core.algorithms.policies import PolicyAlgorithm
from parallelcbf_core.algorithms.ppo import KLAnchoredPPO, PPOConfig
from parallelcbf_core.ops.checkpoint import AtomicCheckpoint
from parallelcbf_core.ops.forensics import FailureForensics
from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry, ThresholdWatchdog


class StopAt(Callback):
    """A user's callback: halts at update ``step``, and logs what it was shown."""

    def __init__(self, step: int) -> None:
        self.step = step
        self.updates: list[int] = []
        self.saved: list[int] = []

    def on_update(self, metrics: object, step: int) -> str | None:
        self.updates.append(step)
        return f"stopped by the user at {step}" if step == self.step else None

    def on_saved(self, metrics: object, step: int) -> None:
        self.saved.append(step)


def test_the_sequence_is_forensics_watchdogs_user_then_progress(tmp_path: Path) -> None:
    forensics = FailureForensics(tmp_path)
    watchdogs = DefaultWatchdogRegistry([ThresholdWatchdog("kl", "kl", "<=", 1.0)], "ppo")
    user = StopAt(step=99)
    seen: list[dict[str, float]] = []
    hooks = training_callbacks("ppo", forensics=forensics, watchdogs=watchdogs,
                               progress=seen.append, callbacks=[user])
    kinds = [type(c) for c in hooks.callbacks]
    assert kinds == [ForensicsCallback, WatchdogCallback, StopAt, ProgressCallback]
    assert hooks.on_update({"kl": 0.5}, 0) is None
    hooks.on_saved({"kl": 0.5}, 0)
    assert seen == [{"kl": 0.5}] and user.updates == [0] and user.saved == [0]
    # a halting update: every callback still runs; the watchdog's reason comes first
    reason = hooks.on_update({"kl": 2.0}, 99)
    assert reason is not None and "kl" in reason and user.updates == [0, 99]
    assert [r["step"] for r in forensics.records] == [0, 99]
    assert CallbackList().on_update({}, 0) is None


def _policies() -> tuple[PolicyAlgorithm, PolicyAlgorithm]:
    torch.manual_seed(0)
    policy = PolicyAlgorithm(obs_dim=42, action_dim=2, hidden_sizes=(16,))
    anchor = PolicyAlgorithm(obs_dim=42, action_dim=2, hidden_sizes=(16,))
    anchor.load_state_dict(policy.state_dict())
    return policy, anchor


def test_a_user_callback_halts_ppo_and_the_halting_iteration_is_not_saved(
    tmp_path: Path,
) -> None:
    policy, anchor = _policies()
    user = StopAt(step=1)
    progress: list[dict[str, float]] = []
    config = PPOConfig(iterations=4, num_envs=8, rollout_steps=4, update_epochs=1,
                       num_minibatches=1, eval_episodes=0)
    ppo = KLAnchoredPPO(policy, anchor, config, tmp_path, callbacks=[user],
                        progress=progress.append).learn()
    assert ppo.halted and ppo.halt_reason == "stopped by the user at 1"
    assert user.updates == [0, 1] and user.saved == [0, 1] and len(progress) == 2
    assert AtomicCheckpoint(tmp_path, mode="max").last.step == 0  # type: ignore[union-attr]


def test_a_user_callback_ends_the_critic_warmup() -> None:
    policy, _ = _policies()
    user = StopAt(step=0)
    config = CriticConfig(num_envs=8, rollout_steps=6, iterations=3, epochs=1, batch_size=32)
    result = warmup_critic(policy, config, callbacks=[user])
    assert result.halt_reason == "stopped by the user at 0"
    assert user.updates == [0] and len(result.explained_variances) == 1
