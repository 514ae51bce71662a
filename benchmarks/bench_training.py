"""Training throughput: BC samples/s and PPO env-steps/s per backbone, the smoke pipeline's stage
wall times, and the paper profile's wall time extrapolated from measured rates.

* BC: one epoch of ``BehaviorCloning`` per backbone on the same teacher dataset (``--episodes``
  collected episodes), at the smoke spec's sizes for every backbone and at the paper's sizes for
  the paper's backbone (GRU hidden 128). samples/s = training steps (rows) per second.
* PPO: one ``KLAnchoredPPO`` iteration per backbone with the policy and the filter in the loop,
  policy inference batched over all envs; env-steps/s of the whole iteration (rollout + update)
  and of the rollout alone.
* Stages: the smoke pipeline's flows (``collect`` then ``train``) on Prefect's ephemeral API,
  each stage's wall time from the task runs.
* Paper estimate: each paper stage's work (rows x epochs, env-steps) divided by the rate
  measured here for the paper's backbone and sizes. An extrapolation, labelled as one.

Run: ``python benchmarks/bench_training.py [--quick] [--backbones mlp,gru,...] [--no-stages]
[--result NAME]``; writes ``results/training.json`` (``results/NAME.json`` with ``--result``).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

import torch
from common import code_version, format_table, load1, si, write_result

from parallelcbf_core.algorithms.bc import BCConfig, BehaviorCloning
from parallelcbf_core.algorithms.policies import BACKBONES, PolicyAlgorithm
from parallelcbf_core.algorithms.ppo import KLAnchoredPPO, PPOConfig
from parallelcbf_core.data.collection import collect_episodes
from parallelcbf_core.data.shards import shard_path, write_shard
from parallelcbf_core.ops.prereg import PreRegistration

RESULT_NAME = "training"
REPO = Path(__file__).resolve().parents[1]
#: the paper's dataset: 50,000 attempts of ~82 steps
PAPER_ROWS = 4.1e6


def sizes(spec: PreRegistration, backbone: str) -> dict[str, Any]:
    """The spec's network with ``backbone``; a GRU has one layer, as the paper's (the spec's
    ``num_layers`` is its Transformer's when the campaign's own backbone is not the GRU)."""
    update: dict[str, Any] = {"backbone": backbone}
    if backbone == "gru":
        update["num_layers"] = 1
    data = spec.policy.model_copy(update=update).model_dump()
    return {"obs_dim": 42, "action_dim": 2, "accel_limit": 1.0, **data}


def bc_rate(shards: list[str], config: dict[str, Any], work: Path) -> tuple[float, int]:
    policy = PolicyAlgorithm(**config)
    bc = BehaviorCloning(policy, BCConfig(epochs=1, batch_size=256), work)
    started = time.perf_counter()
    bc.learn(shards)
    seconds = time.perf_counter() - started
    rate = float(bc.history[-1].get("bc/samples_per_s", 0.0)) or 0.0
    return rate or 1.0 / seconds, policy.network.num_actor_parameters()


def ppo_rate(config: dict[str, Any], num_envs: int, steps: int, work: Path) -> float:
    """Env-steps/s of one PPO iteration (rollout with policy and filter, then the update)."""
    policy = PolicyAlgorithm(**config)
    anchor = PolicyAlgorithm(**config)
    anchor.load_state_dict(policy.state_dict())
    ppo = KLAnchoredPPO(policy, anchor, PPOConfig(iterations=1, num_envs=num_envs,
                                                  rollout_steps=steps, eval_episodes=0), work)
    started = time.perf_counter()
    ppo.learn()
    return num_envs * steps / (time.perf_counter() - started)


def stage_times(quick: bool, tmp: Path) -> dict[str, float]:
    """Wall time per stage of the smoke pipeline, from the flows' own task runs."""
    from prefect.testing.utilities import prefect_test_harness

    from flows.collect import collect_flow
    from flows.train import train_flow

    timings: dict[str, float] = {}
    spec = REPO / "campaigns" / "smoke.yaml"
    with prefect_test_harness(server_startup_timeout=120):
        runs = tmp / "runs"
        started = time.perf_counter()
        collect_flow(str(spec), runs_dir=str(runs))
        timings["collect"] = time.perf_counter() - started
        if not quick:
            started = time.perf_counter()
            summary = train_flow(str(spec), runs_dir=str(runs))
            timings["train_total"] = time.perf_counter() - started
            for stage, result in summary["stages"].items():
                timings[stage] = float(result.get("seconds", float("nan")))
    return timings


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small dataset, no stage timing")
    parser.add_argument("--episodes", type=int, default=512)
    parser.add_argument("--backbones", default=",".join(BACKBONES),
                        help="comma-separated backbones at the smoke sizes (default: all)")
    parser.add_argument("--no-stages", action="store_true",
                        help="skip the smoke pipeline's stage timing")
    parser.add_argument("--result", default=RESULT_NAME,
                        help="the results file's name (results/NAME.json)")
    args = parser.parse_args(argv)
    smoke_backbones = tuple(args.backbones.split(","))
    if unknown := set(smoke_backbones) - set(BACKBONES):
        parser.error(f"--backbones: unknown {sorted(unknown)}; choose from {list(BACKBONES)}")
    torch.set_num_threads(1)  # small-batch RL: one thread beats two contending ones
    smoke = PreRegistration.from_yaml(REPO / "campaigns" / "smoke.yaml")
    paper = PreRegistration.from_yaml(REPO / "campaigns" / "paper.yaml")
    episodes = 128 if args.quick else args.episodes
    cases: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="bench-training-") as tmpdir:
        tmp = Path(tmpdir)
        shards = []
        for i, scene in enumerate(("open", "single", "multi")):
            result = collect_episodes(scene, episodes // 3, seed=i, first_episode_id=i * 10**6)
            shards.append(write_shard(result.table, shard_path(tmp / "data", scene, "s"),
                                      scene).path)
        # every backbone at the smoke sizes; at the paper's sizes only the paper's backbone
        # (the paper-size Transformer recomputes a 64-step window per step: BC at batch 256
        # needs ~100 GB of activations, far beyond this machine)
        profiles = [("smoke", smoke, smoke_backbones)]
        if not args.quick:
            profiles.append(("paper", paper, (paper.policy.backbone,)))
        for profile, spec, backbones in profiles:
            for backbone in backbones:
                config = sizes(spec, backbone)
                rate, params = bc_rate(shards, config, tmp / f"bc-{profile}-{backbone}")
                n_envs = 64 if args.quick else 256
                ppo = ppo_rate(config, n_envs, 32, tmp / f"ppo-{profile}-{backbone}")
                cases.append({"profile": profile, "backbone": backbone, "params": params,
                              "bc_samples_per_s": rate, "ppo_env_steps_per_s": ppo,
                              "ppo_num_envs": n_envs})
                print(f"{profile:6s} {backbone:12s} params {params:>9,}  BC {si(rate)}/s  "
                      f"PPO {si(ppo)} env-steps/s", flush=True)
        stages = {} if args.no_stages else stage_times(args.quick, tmp)
    estimate: dict[str, float] = {}
    paper_case = next((c for c in cases if c["profile"] == "paper"
                       and c["backbone"] == paper.policy.backbone), None)
    if paper_case:
        p = paper.stages
        bc_rows = PAPER_ROWS * (1 - p.bc.val_fraction) * p.bc.epochs
        estimate["bc_s"] = bc_rows / paper_case["bc_samples_per_s"]
        if p.dagger is not None:
            dagger_rows = p.dagger.rounds * p.dagger.epochs_per_round * PAPER_ROWS
            dagger_env = p.dagger.rounds * p.dagger.num_envs * 100
            estimate["dagger_s"] = (dagger_rows / paper_case["bc_samples_per_s"]
                                    + dagger_env / paper_case["ppo_env_steps_per_s"])
        estimate["critic_s"] = (p.critic.iterations * p.critic.num_envs * p.critic.rollout_steps
                                / paper_case["ppo_env_steps_per_s"])
        estimate["ppo_s"] = (p.ppo.iterations * p.ppo.num_envs * p.ppo.rollout_steps
                             / paper_case["ppo_env_steps_per_s"])
        estimate["total_training_s"] = sum(estimate.values())
    payload = {
        "quick": args.quick,
        "threads": torch.get_num_threads(),
        "load1": load1(),
        "code_version": code_version(),
        "episodes": episodes,
        "cases": cases,
        "smoke_stage_wall_s": stages,
        "paper_estimate_s": estimate,
        "paper_estimate_note": "extrapolated: each paper stage's rows x epochs and env-steps "
        "divided by the rates measured here for the paper's backbone and sizes",
        "targets": [],
    }
    path = write_result(args.result, payload)
    print(format_table(["profile", "backbone", "params", "BC samples/s", "PPO env-steps/s"],
                       [[c["profile"], c["backbone"], f"{c['params']:,}",
                         si(c["bc_samples_per_s"]), si(c["ppo_env_steps_per_s"])]
                        for c in cases]))
    print("smoke stage wall times (s):", {k: round(v, 1) for k, v in stages.items()})
    if estimate:
        print("paper profile estimate (s):", {k: round(v) for k, v in estimate.items()})
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
