"""KL-anchored PPO: every backbone trains, the anchor holds, monitors halt, resume is exact."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from rollout_envs import CollidesOnce, CountingFilter, ShortEpisodes

from parallelcbf_core.algorithms.policies import PolicyAlgorithm
from parallelcbf_core.algorithms.ppo import TIMING_KEYS, KLAnchoredPPO, PPOConfig
from parallelcbf_core.ops.checkpoint import AtomicCheckpoint
from parallelcbf_core.ops.forensics import FailureForensics
from parallelcbf_core.ops.prereg import PreRegistration
from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry

TINY: dict[str, dict[str, Any]] = {
    "mlp": {"hidden_sizes": (32, 32)},
    "gru": {"backbone": "gru", "hidden_size": 16},
    "transformer": {"backbone": "transformer", "d_model": 16, "num_heads": 2, "context": 8},
    "ssm": {"backbone": "ssm", "d_model": 16, "d_state": 8, "context": 8},
}
SMALL = {"iterations": 3, "num_envs": 32, "rollout_steps": 16, "eval_episodes": 8}
HISTORY_KEYS = {
    "ppo/approx_kl", "ppo/clip_fraction", "ppo/collisions", "ppo/success_rate", "ppo/return",
    "ppo/kl_to_anchor", "ppo/beta", "ppo/value_loss", "ppo/policy_loss", "ppo/entropy",
    "ppo/env_steps_per_s", "ppo/intervention_rate",
}  # fmt: skip


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """32 envs are far too few for intra-op threads; on a loaded machine they only wait."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _policies(backbone: str = "mlp", seed: int = 0) -> tuple[PolicyAlgorithm, PolicyAlgorithm]:
    torch.manual_seed(seed)
    policy = PolicyAlgorithm(obs_dim=42, action_dim=2, **TINY[backbone])
    return policy, copy.deepcopy(policy)


def _smoke_monitors() -> DefaultWatchdogRegistry:
    spec = PreRegistration.from_yaml("campaigns/smoke.yaml")
    return DefaultWatchdogRegistry.from_preregistration(spec, "ppo", during_training=True)


def _weights(policy: PolicyAlgorithm) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in policy.network.state_dict().items()}


def _same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _untimed(history: list[dict[str, float]]) -> list[dict[str, float]]:
    return [{k: v for k, v in h.items() if k not in TIMING_KEYS} for h in history]


@pytest.mark.parametrize("backbone", sorted(TINY))
def test_every_backbone_trains(backbone: str, tmp_path: Path) -> None:
    policy, anchor = _policies(backbone)
    start, anchored = _weights(policy), _weights(anchor)
    forensics = FailureForensics(tmp_path / "forensics")
    ppo = KLAnchoredPPO(
        policy, anchor, PPOConfig(**SMALL), tmp_path / "ckpt", forensics=forensics,
        watchdogs=_smoke_monitors(),
    ).learn()  # fmt: skip

    assert not ppo.halted and ppo.halt_reason is None
    assert len(ppo.history) == 3
    for h in ppo.history:
        assert h.keys() >= HISTORY_KEYS
        assert all(math.isfinite(v) for v in h.values()), h
        assert h["ppo/collisions"] == 0
    # the policy starts as a copy of the anchor: no distance at iteration 0, some after it
    assert abs(ppo.history[0]["ppo/kl_to_anchor"]) < 1e-6
    assert ppo.history[-1]["ppo/kl_to_anchor"] > 0
    assert [h["ppo/beta"] for h in ppo.history] == pytest.approx([1.0, 0.55, 0.1])
    assert not _same_weights(start, _weights(policy))  # the policy learned ...
    assert _same_weights(anchored, _weights(anchor))  # ... the anchor did not
    metrics = ppo.metrics()
    assert {"ppo/success_rate", "ppo/collisions"} <= metrics.keys()
    assert all(math.isfinite(v) for v in metrics.values()), metrics
    assert metrics["ppo/eval_episodes"] == 8 and metrics["ppo/collisions"] == 0
    assert [r["step"] for r in forensics.records] == [0, 1, 2]
    checkpoint = AtomicCheckpoint(tmp_path / "ckpt", keep=2, mode="max")
    assert checkpoint.last is not None and checkpoint.last.step == 2
    assert checkpoint.best is not None
    assert _same_weights(checkpoint.load("last")["policy"], _weights(policy))


def test_recurrent_minibatches_cross_episode_boundaries(tmp_path: Path) -> None:
    """Episodes of 5 steps inside 16-step rollouts: sequences are recomputed with the resets
    where they happened, so the first minibatch's ratio is exactly what it should be (1)."""
    policy, _ = _policies("gru")
    with torch.no_grad():  # a mean that depends strongly on the hidden state
        policy.network.mean_head.weight.mul_(100.0)
    anchor = copy.deepcopy(policy)
    config = PPOConfig(**{**SMALL, "iterations": 1, "update_epochs": 1, "learning_rate": 1e-12})
    ppo = KLAnchoredPPO(policy, anchor, config, tmp_path, make_env=ShortEpisodes).learn()
    h = ppo.history[0]
    assert h["ppo/episodes"] == 3 * 32  # ended at t = 4, 9, 14
    assert h["ppo/clip_fraction"] == 0.0
    assert abs(h["ppo/minibatch_approx_kl"]) < 1e-9  # what the minibatches recomputed
    assert abs(h["ppo/approx_kl"]) < 1e-9  # what the whole-rollout pass recomputed


def test_beta_schedule_is_linear() -> None:
    config = PPOConfig(iterations=5, beta_start=1.0, beta_end=0.2)
    assert [config.beta(i) for i in range(5)] == pytest.approx([1.0, 0.8, 0.6, 0.4, 0.2])
    assert PPOConfig(iterations=1, beta_start=0.7).beta(0) == 0.7


def test_the_kl_penalty_holds_the_policy_near_the_anchor(tmp_path: Path) -> None:
    def drift(beta: float) -> float:
        policy, anchor = _policies("mlp")
        config = PPOConfig(
            **{**SMALL, "eval_episodes": 0, "learning_rate": 3e-3},
            beta_start=beta, beta_end=beta,
        )  # fmt: skip
        ppo = KLAnchoredPPO(policy, anchor, config, tmp_path / str(beta)).learn()
        return ppo.metrics()["ppo/kl_to_anchor"]

    free, held = drift(0.0), drift(30.0)
    assert held < 0.5 * free, (held, free)


def test_a_collision_halts_the_smoke_monitors_at_that_iteration(tmp_path: Path) -> None:
    class CollidesInIterationOne(CollidesOnce):
        at_step = SMALL["rollout_steps"] + 3  # the 4th step of iteration 1

    policy, anchor = _policies("mlp")
    ppo = KLAnchoredPPO(
        policy, anchor, PPOConfig(**SMALL), tmp_path, watchdogs=_smoke_monitors(),
        make_env=CollidesInIterationOne,
    ).learn()  # fmt: skip

    assert ppo.halted
    assert ppo.halt_reason is not None and "ppo/collisions" in ppo.halt_reason
    assert [h["ppo/collisions"] for h in ppo.history] == [0.0, 1.0]
    assert ppo.metrics()["ppo/collisions"] == 1.0
    assert ppo.evaluation is None  # a halted run is not evaluated
    last = AtomicCheckpoint(tmp_path, keep=2, mode="max").last
    assert last is not None and last.step == 0  # the halted iteration is not checkpointed


def test_a_diverged_update_halts_fail_closed(tmp_path: Path) -> None:
    policy, anchor = _policies("mlp")
    config = PPOConfig(**{**SMALL, "learning_rate": 1e30})
    ppo = KLAnchoredPPO(policy, anchor, config, tmp_path, watchdogs=_smoke_monitors()).learn()
    assert ppo.halted and len(ppo.history) == 1
    assert ppo.halt_reason is not None and "fail closed" in ppo.halt_reason
    assert not math.isfinite(ppo.history[0]["ppo/approx_kl"])
    assert AtomicCheckpoint(tmp_path, keep=2, mode="max").last is None


class Interrupted(RuntimeError):
    pass


@pytest.mark.parametrize("backbone", ["mlp", "gru"])
def test_resume_continues_where_the_run_stopped_and_ends_equal(
    backbone: str, tmp_path: Path
) -> None:
    config = PPOConfig(**SMALL)
    policy, anchor = _policies(backbone)
    whole = KLAnchoredPPO(policy, anchor, config, tmp_path / "whole").learn()

    def crash_after_iteration_1(metrics: dict[str, float]) -> None:
        if metrics["ppo/iteration"] == 1:
            raise Interrupted  # after iteration 1's checkpoint was written

    first, first_anchor = _policies(backbone)
    with pytest.raises(Interrupted):
        KLAnchoredPPO(
            first, first_anchor, config, tmp_path / "resumed", progress=crash_after_iteration_1
        ).learn()
    # a new process: new objects, the policy even initialised differently
    again, _ = _policies(backbone, seed=123)
    _, again_anchor = _policies(backbone)
    seen: list[float] = []
    resumed = KLAnchoredPPO(
        again, again_anchor, config, tmp_path / "resumed",
        progress=lambda m: seen.append(m["ppo/iteration"]),
    ).learn()  # fmt: skip

    assert resumed.resumed_from == 1 and seen == [2.0]
    assert _untimed(resumed.history) == _untimed(whole.history)
    assert _same_weights(_weights(again), _weights(policy))
    assert resumed.metrics() == whole.metrics()
    changed = PPOConfig(**{**SMALL, "learning_rate": 1e-3})
    with pytest.raises(ValueError, match="another configuration"):
        KLAnchoredPPO(again, again_anchor, changed, tmp_path / "resumed").learn()


def test_the_anchor_must_be_a_separate_copy(tmp_path: Path) -> None:
    policy, _ = _policies("mlp")
    with pytest.raises(ValueError, match="separate"):
        KLAnchoredPPO(policy, policy, PPOConfig(**SMALL), tmp_path)
    other = PolicyAlgorithm(obs_dim=42, action_dim=3)
    with pytest.raises(ValueError, match="action_dim"):
        KLAnchoredPPO(policy, other, PPOConfig(**SMALL), tmp_path)
    with pytest.raises(ValueError, match="num_envs"):
        PPOConfig(num_envs=0)


def test_the_given_filter_runs_the_rollouts_and_the_evaluation(tmp_path: Path) -> None:
    policy, anchor = _policies()
    shield = CountingFilter(gamma=0.2, dodge_steps=4)
    config = PPOConfig(iterations=1, num_envs=8, rollout_steps=4, update_epochs=1,
                       num_minibatches=1, eval_episodes=3)
    KLAnchoredPPO(policy, anchor, config, tmp_path, safety_filter=shield, seed=5).learn()
    # the rollout's 4 steps at 8 envs, then the evaluation's episodes (scene_split of 3 over
    # open and single: batches of 2 and 1) until each has ended
    assert shield.batch_sizes == {8, 2, 1}
    assert shield.calls > 4
