"""The training flow: BC -> gate -> DAgger -> gate -> critic warmup -> gate -> PPO -> gate ->
Stage-0 evaluation -> gate, on the audited shards of a committed campaign.

Orchestration only; the stages are in ``tasks.train``. Every gate is built from the committed
spec and halts the flow (forensics, ``gates`` rows, artifact, flow Failed, nothing downstream).
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from pathlib import Path
from typing import Any

import torch
from prefect import flow, get_run_logger
from prefect.runtime import flow_run

from ledger import Ledger
from tasks import progress
from tasks.artifacts import RunProgressArtifact
from tasks.gate import GateContext, gate
from tasks.plots import plot_bc, plot_ppo, publish_plots, record_plots
from tasks.prereg import commit_spec, refuse_changed_spec
from tasks.runs import check_runs_dir, recording_run
from tasks.train import (
    StageContext,
    StageResult,
    bc_stage,
    critic_stage,
    dagger_stage,
    ppo_stage,
    stage0_stage,
)


def audited_shards(ledger: Ledger, prereg_sha256: str) -> list[str]:
    """The collection shards recorded for this spec (DAgger's excluded), in plan order."""
    rows = ledger.query(
        "SELECT DISTINCT path FROM artifacts WHERE kind = 'shard' AND stage = 'collect' "
        "AND metadata->>'$.prereg_sha256' = ? ORDER BY path",
        [prereg_sha256],
    ).to_pylist()
    return [str(ledger.resolve_path(r["path"])) for r in rows]


def _gate(name: str, result: StageResult, ctx: StageContext, stage: str) -> None:
    context = GateContext(runs_dir=ctx.runs_dir, run_id=ctx.run_id,
                          prereg_path=ctx.prereg_path, prereg_sha256=ctx.prereg_sha256,
                          dataset_sha256=ctx.dataset_sha256,
                          config={"stage": stage, "policy": result.policy_path})
    detail = f"Halt reason from the stage's monitors: {result.halt_reason}\n" \
        if result.halt_reason else ""
    gate(name, [stage], result.metrics, context, history=result.history,
         details_markdown=detail)


@flow(name="train", log_prints=True)
def train_flow(campaign: str, runs_dir: str = "runs") -> dict[str, Any]:
    """Train and evaluate a policy on the campaign's audited shards, gate by gate.

    Args:
        campaign: path of the campaign spec (YAML); it must already have been collected.
        runs_dir: directory of the ledger, shards, checkpoints, reports and forensics.
    """
    logger = get_run_logger()
    # small-batch training and rollouts: one intra-op thread beats two contending ones (5-10x
    # on 2 cores measured); the batch, not the thread pool, is the parallelism here
    torch.set_num_threads(1)
    check_runs_dir(runs_dir)
    committed = commit_spec(campaign, runs_dir)
    spec, sha = committed.spec, committed.sha256
    # the stages run in this process: `device: cuda` without CUDA is refused before any of them
    logger.info("campaign %s: the stages compute on %s (device: %s)", spec.name,
                spec.compute_device(), spec.device)
    ledger = Ledger.in_runs_dir(runs_dir)
    shards = audited_shards(ledger, sha)
    if not shards:
        refuse_changed_spec(ledger, spec, campaign)
        raise ValueError(f"campaign {spec.name!r} ({sha[:12]}) has no collected shards in "
                         f"{runs_dir}: run the collect flow first")
    shard_hashes = [r["sha256"] for r in ledger.query(
        "SELECT sha256 FROM artifacts WHERE kind = 'shard' AND stage = 'collect' "
        "AND metadata->>'$.prereg_sha256' = ? ORDER BY path", [sha]).to_pylist()]
    run_id = str(flow_run.get_id() or "local")
    ctx = StageContext(runs_dir=runs_dir, run_id=run_id, prereg_path=str(committed.path),
                       prereg_sha256=sha,
                       dataset_sha256=hashlib.sha256("\n".join(shard_hashes).encode())
                       .hexdigest())
    results: dict[str, StageResult] = {}

    plots_dir = Path(runs_dir) / "reports" / run_id / "plots"

    def plot(stage: str, plotter: Any) -> None:
        path = plotter(results[stage].history, plots_dir / f"{stage}.png")
        record_plots(runs_dir, run_id, stage, [path], [results[stage].policy_sha256])
        publish_plots(runs_dir, [path], f"{stage} plots of {spec.name}")

    def run(stage: str, task: Any, *args: Any) -> str:
        started = time.perf_counter()
        result: StageResult = task(ctx, *args)
        results[stage] = dataclasses.replace(result, seconds=time.perf_counter() - started)
        _gate(stage, results[stage], ctx, stage)
        return results[stage].policy_path

    with_dagger = spec.stages.dagger is not None and spec.stages.dagger.rounds > 0
    stages = ["bc", *(["dagger"] if with_dagger else []), "critic", "ppo", "stage0"]
    tracker = RunProgressArtifact("train-progress", f"Training stages of {spec.name}", stages)
    parameters = {"campaign": campaign, "runs_dir": runs_dir}
    with recording_run(ledger, run_id, "train", spec, sha, parameters), \
            progress.listening(tracker):
        policy = run("bc", bc_stage, shards)
        plot("bc", plot_bc)
        if with_dagger:
            policy = run("dagger", dagger_stage, policy, shards)
        policy = run("critic", critic_stage, policy)
        policy = run("ppo", ppo_stage, policy)
        plot("ppo", plot_ppo)
        run("stage0", stage0_stage, policy)
        tracker.finish()
    logger.info("campaign %s trained: Stage-0 success %.1f %%", spec.name,
                100 * results["stage0"].metrics["stage0/success_rate"])
    return {"run_id": run_id, "campaign": spec.name, "prereg_sha256": sha,
            "ledger": str(ledger.path), "final_policy": results["ppo"].policy_path,
            "report_dir": str(Path(runs_dir) / "reports" / run_id), "stages": results}
