"""The spec's ``device`` reaches every stage: on the CPU, ``cpu`` (explicit or by default) and
``auto`` (with no CUDA) collect and initialise the same things, and the device is recorded; on
a machine with CUDA, the tiny pipeline runs every stage there and its policy loads on the CPU
(skipped elsewhere)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml
from collect_support import tiny_spec, training_spec

from parallelcbf_core.ops.prereg import PreRegistration
from tasks.collect import collect_shard_fn, plan_shards
from tasks.train import make_policy


def _spec(tmp_path: Path, device: str | None) -> PreRegistration:
    path = tiny_spec(tmp_path, name=f"tiny-{device or 'unset'}")
    if device is not None:
        data = yaml.safe_load(path.read_text())
        data["device"] = device
        path.write_text(yaml.safe_dump(data))
    return PreRegistration.from_yaml(path)


def test_cpu_and_auto_without_cuda_collect_the_same_shard(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    shards: dict[str | None, dict[str, Any]] = {}
    for device in (None, "cpu", "auto"):
        spec = _spec(tmp_path, device)
        plans = plan_shards(spec, spec.sha256())
        assert {p.device for p in plans} == {device or "cpu"}  # the setting travels as set
        plan = dataclasses.replace(next(p for p in plans if p.bucket == "multi"), attempts=12)
        shards[device] = collect_shard_fn(plan.as_dict(), str(tmp_path / "runs"))
    assert {m["device"] for m in shards.values()} == {"cpu"}  # where it ran, resolved
    assert len({m["sha256"] for m in shards.values()}) == 1  # byte for byte the same shard
    assert len({m["accepted"] for m in shards.values()}) == 1


def test_the_policy_starts_the_same_on_cpu_and_auto_without_cuda(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    policies = {d: make_policy(_spec(tmp_path, d)) for d in (None, "cpu", "auto")}
    assert {str(p.network.device) for p in policies.values()} == {"cpu"}
    first = policies[None].state_dict()
    for policy in policies.values():
        state = policy.state_dict()
        assert all(torch.equal(first[k], state[k]) for k in first)


def _spying(monkeypatch: pytest.MonkeyPatch) -> dict[str, set[str]]:
    """Record the device type of every policy forward pass (the network's and its input's)
    and of every filtered env step, in any thread."""
    from parallelcbf_core.algorithms.policies import PolicyNetwork
    from parallelcbf_core.safety.wrapper import VectorSafetyWrapper

    seen: dict[str, set[str]] = {"network": set(), "obs": set(), "env": set()}

    def spy(name: str) -> None:
        original: Callable[..., Any] = getattr(PolicyNetwork, name)

        def wrapped(self: PolicyNetwork, obs: torch.Tensor, *args: Any, **kwargs: Any) -> Any:
            seen["network"].add(self.device.type)
            seen["obs"].add(obs.device.type)
            return original(self, obs, *args, **kwargs)

        monkeypatch.setattr(PolicyNetwork, name, wrapped)

    for name in ("forward_sequence", "actor_step"):
        spy(name)
    step = VectorSafetyWrapper.step

    def env_step(self: VectorSafetyWrapper, actions: Any) -> Any:
        out = step(self, actions)
        seen["env"].add(out[0].device.type)
        return out

    monkeypatch.setattr(VectorSafetyWrapper, "step", env_step)
    return seen


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.usefixtures("prefect_harness")
def test_the_tiny_pipeline_runs_every_stage_on_cuda(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from flows.collect import collect_flow
    from flows.train import train_flow
    from ledger import Ledger
    from parallelcbf_core.algorithms import load
    from parallelcbf_core.ops.checkpoint import AtomicCheckpoint

    spec = training_spec(tmp_path / "spec.yaml", name="tiny-cuda", device="cuda",
                         predicted_yield__tolerance_pp=100.0)  # the yields are not under test
    runs = tmp_path / "runs"
    seen = _spying(monkeypatch)
    collected = collect_flow(str(spec), runs_dir=str(runs), return_state=True)
    assert collected.is_completed(), collected
    assert seen["env"] == {"cuda"}  # the teacher's envs and filter
    state = train_flow(str(spec), runs_dir=str(runs), return_state=True)
    assert state.is_completed(), state
    summary = state.result()
    # every forward pass of every stage ran on CUDA, on CUDA inputs; every env step too
    assert seen == {"network": {"cuda"}, "obs": {"cuda"}, "env": {"cuda"}}
    stages = summary["stages"]
    assert set(stages) == {"bc", "dagger", "critic", "ppo", "stage0"}
    assert all(r.device.startswith("cuda") for r in stages.values()), stages
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    recorded = ledger.query(
        "SELECT kind, stage, metadata->>'$.device' AS device FROM artifacts "
        "WHERE kind IN ('shard', 'checkpoint', 'evaluation')").to_pylist()
    assert {(r["kind"], r["stage"]) for r in recorded} == {
        ("shard", "collect"), ("shard", "dagger"), ("checkpoint", "bc"),
        ("checkpoint", "dagger"), ("checkpoint", "critic"), ("checkpoint", "ppo"),
        ("evaluation", "stage0")}
    assert all(r["device"].startswith("cuda") for r in recorded), recorded
    # the policy, trained on CUDA, loads on the CPU: its file holds CPU tensors only
    final = summary["final_policy"]
    saved = torch.load(final, weights_only=True)  # no map_location needed
    assert {t.device.type for t in saved["state_dict"].values()} == {"cpu"}
    policy = load(final)
    assert {p.device.type for p in policy.network.parameters()} == {"cpu"}
    action, _ = policy.predict(torch.zeros(3, 42), deterministic=True)
    assert action.shape == (3, 2) and action.device.type == "cpu"
    # and so does a training checkpoint (its tensors are CUDA's; the load maps them)
    ppo_dir = Path(stages["ppo"].policy_path).parent / "checkpoints"
    last = AtomicCheckpoint(ppo_dir, keep=2, mode="max").load("last")
    assert {t.device.type for t in last["policy"].values()} == {"cpu"}
