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
* Policy step: ms per ``PolicyNetwork.step`` (actor and critic, no grad) of 256 envs with a
  warm state (a full attention cache for the Transformer): the policy's share of a rollout step.
* Paper estimate: each paper stage's work (rows x epochs, env-steps) divided by the rate
  measured here for the paper's backbone and sizes. An extrapolation, labelled as one.
* The paper's Transformer (d_model 256, 4 layers, 8 heads, context 64, ~3.17 M parameters):
  BC samples/s on a small dataset (``PAPER_TRANSFORMER_EPISODES``) and the policy step; no PPO
  iteration (``ppo_env_steps_per_s`` null), to keep the run short.
* ``before``: the Transformer figures of the per-window backbone that the banded, key/value
  cached one replaced (#23), carried over from the results file this run replaces (taken from
  its Transformer cases the first time), so the two can be shown side by side.

Run: ``python benchmarks/bench_training.py [--quick] [--backbones mlp,gru,...] [--no-stages]
[--result NAME]``; writes ``results/training.json`` (``results/NAME.json`` with ``--result``).
"""

from __future__ import annotations

import argparse
import json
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
#: episodes per scene of the paper-size Transformer's BC epoch (a few batches of 256 windows)
PAPER_TRANSFORMER_EPISODES = 48
#: envs of the policy-step timing
STEP_ENVS = 256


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


def step_ms(config: dict[str, Any], num_envs: int = STEP_ENVS, repeats: int = 20) -> float:
    """ms per ``step`` of ``num_envs`` envs (actor and critic, no grad), after as many warm-up
    steps as the context (a Transformer's cache full), best of three runs."""
    network = PolicyAlgorithm(**config).network
    obs = torch.randn(num_envs, int(config["obs_dim"]))
    starts = torch.zeros(num_envs, dtype=torch.bool)
    best = float("inf")
    with torch.no_grad():
        state = network.initial_state(num_envs)
        for _ in range(int(config["context"])):
            state = network.step(obs, starts, state).state
        for _ in range(3):
            started = time.perf_counter()
            for _ in range(repeats):
                state = network.step(obs, starts, state).state
            best = min(best, (time.perf_counter() - started) / repeats)
    return 1e3 * best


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


#: #23's targets for the smoke-size Transformer on one thread
TARGETS = {"bc_samples_per_s": 20e3, "ppo_env_steps_per_s": 5e3}


def targets(cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each target of ``TARGETS`` with the smoke Transformer's measured value."""
    case = next((c for c in cases if c["profile"] == "smoke" and c["backbone"] == "transformer"),
                None)
    if case is None:
        return []
    return [{"description": f"smoke transformer (#23): {metric} >= {target:g}, 1 thread",
             "value": case[metric], "threshold": target,
             "status": "pass" if case[metric] is not None and case[metric] >= target else "fail"}
            for metric, target in TARGETS.items()]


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
            for stage, result in summary["stages"].items():  # tasks.train.StageResult
                timings[stage] = float(getattr(result, "seconds", float("nan")))
    return timings


#: the paper's Transformer (``campaigns/paper.yaml``'s comment: backbone transformer, 4 layers)
PAPER_TRANSFORMER = {"backbone": "transformer", "num_layers": 4}


def _shards(folder: Path, per_scene: int) -> list[str]:
    """Teacher episodes of the open, single and multi scenes, one shard each."""
    paths = []
    for i, scene in enumerate(("open", "single", "multi")):
        result = collect_episodes(scene, per_scene, seed=i, first_episode_id=i * 10**6)
        paths.append(write_shard(result.table, shard_path(folder, scene, "s"), scene).path)
    return paths


def _before(name: str) -> dict[str, Any] | None:
    """The per-window Transformer's figures (#23): the ``before`` entry of the results file
    this run replaces (``results/<name>.json``), or, the first time, its Transformer cases."""
    path = REPO / "benchmarks" / "results" / f"{name}.json"
    try:
        previous = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if "before" in previous:
        before: dict[str, Any] | None = previous["before"]
        return before
    return {
        "note": "the per-window Transformer (nn.TransformerEncoder over every step's own "
                "window, every rollout step re-encoding its window) before #23",
        "timestamp": previous.get("timestamp"),
        "code": previous.get("code"),
        "load1": previous.get("load1"),
        "cases": [c for c in previous.get("cases", []) if c.get("backbone") == "transformer"],
    }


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
        shards = _shards(tmp / "data", episodes // 3)
        # every backbone at the smoke sizes; at the paper's sizes the paper's backbone and the
        # paper's Transformer (BC on a small dataset, no PPO iteration: see the docstring)
        profiles = [("smoke", smoke, smoke_backbones)]
        if not args.quick:
            profiles.append(("paper", paper, (paper.policy.backbone, "transformer")))
        small: list[str] = []
        for profile, spec, backbones in profiles:
            for backbone in backbones:
                config = sizes(spec, backbone)
                paper_transformer = profile == "paper" and backbone == "transformer"
                if paper_transformer:
                    config.update(PAPER_TRANSFORMER)
                    if not small:
                        small = _shards(tmp / "small", PAPER_TRANSFORMER_EPISODES)
                rate, params = bc_rate(small if paper_transformer else shards, config,
                                       tmp / f"bc-{profile}-{backbone}")
                n_envs = 64 if args.quick else 256
                ppo = (None if paper_transformer
                       else ppo_rate(config, n_envs, 32, tmp / f"ppo-{profile}-{backbone}"))
                step = step_ms(config)
                cases.append({"profile": profile, "backbone": backbone, "params": params,
                              "bc_samples_per_s": rate, "ppo_env_steps_per_s": ppo,
                              "ppo_num_envs": n_envs, "policy_step_ms": step,
                              "policy_step_envs": STEP_ENVS})
                print(f"{profile:6s} {backbone:12s} params {params:>9,}  BC {si(rate)}/s  "
                      f"PPO {si(ppo)} env-steps/s  step {step:.2f} ms", flush=True)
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
        "targets": targets(cases),
        "before": _before(args.result),
    }
    path = write_result(args.result, payload)
    print(format_table(["profile", "backbone", "params", "BC samples/s", "PPO env-steps/s",
                        "step ms"],
                       [[c["profile"], c["backbone"], f"{c['params']:,}",
                         si(c["bc_samples_per_s"]), si(c["ppo_env_steps_per_s"]),
                         f"{c['policy_step_ms']:.2f}"]
                        for c in cases]))
    print("smoke stage wall times (s):", {k: round(v, 1) for k, v in stages.items()})
    if estimate:
        print("paper profile estimate (s):", {k: round(v) for k, v in estimate.items()})
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
