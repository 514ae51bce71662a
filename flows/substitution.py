"""The backbone-substitution flow: the paper's Layer-3 experiment (its Table 3) as one campaign.

One collection (the collect flow as a subflow: shards, yields, the dataset audit and its gate,
which blocks as in the pipeline), then behaviour cloning with each backbone the spec's
``substitution.backbones`` lists, on the identical dataset, ``stages.bc`` settings and seeds
(the environment, the filter and the gates are the spec's, shared), then each backbone's
Stage-0 evaluation; finally the report in the shape of Table 3 and the loss-curve plot.

Orchestration only: the stages are the pipeline's own tasks (``tasks.train``), the dataset
artifact and the report are ``tasks.substitution``. Every BC checkpoint is recorded with the one
``dataset`` artifact as its lineage parent. The BC and Stage-0 criteria are evaluated and
reported per backbone, not gated: the experiment is the comparison.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import torch
from prefect import flow, get_run_logger
from prefect.runtime import flow_run

from flows.collect import collect_flow
from flows.runners import make_task_runner
from flows.train import audited_shards
from ledger import Ledger
from parallelcbf_core.ops.prereg import PreRegistration, SpecError
from tasks import progress
from tasks.artifacts import RunProgressArtifact, publish_markdown
from tasks.plots import plot_substitution, publish_plots, record_plots
from tasks.prereg import commit_spec
from tasks.runs import check_runs_dir, recording_run
from tasks.substitution import (
    PAPER_LOSSES,
    BackboneRun,
    record_dataset,
    substitution_report,
    write_report,
)
from tasks.train import StageContext, StageResult, bc_stage, stage0_stage


def substitution_spec(campaign: str) -> PreRegistration:
    """The campaign's spec; ``SpecError`` (one line) when it has no ``substitution``."""
    spec = PreRegistration.from_yaml(campaign)
    if spec.substitution is None:
        raise SpecError(f"{campaign}: substitution: missing; the substitution flow needs "
                        "`substitution: {backbones: [...]}` in the spec")
    return spec


@flow(name="substitution", log_prints=True)
def substitution_flow(
    campaign: str,
    runs_dir: str = "runs",
    task_runner: str = "threads",
    workers: int | None = None,
    dask_address: str | None = None,
) -> dict[str, Any]:
    """Collect once, then train and evaluate every backbone of the spec's substitution.

    Args:
        campaign: path of the campaign spec (YAML) with a ``substitution`` section.
        runs_dir: directory of the ledger, shards, checkpoints, reports and forensics.
        task_runner: ``threads`` or ``dask`` for the collection shards.
        workers: shards in flight at once (default: the cores available).
        dask_address: an existing Dask scheduler (with ``task_runner="dask"``).
    """
    logger = get_run_logger()
    substitution_spec(campaign)  # refused before anything is collected
    check_runs_dir(runs_dir)
    runner = make_task_runner(task_runner, workers, dask_address)
    collected = collect_flow.with_options(task_runner=runner)(campaign, runs_dir=runs_dir)
    # as in the train flow: one intra-op thread beats two contending ones for these batches
    torch.set_num_threads(1)
    committed = commit_spec(campaign, runs_dir)
    spec, sha = committed.spec, committed.sha256
    assert spec.substitution is not None  # substitution_spec checked it
    backbones = list(spec.substitution.backbones)
    ledger = Ledger.in_runs_dir(runs_dir)
    shards = audited_shards(ledger, sha)
    shard_hashes = [s["sha256"] for s in collected["shards"]]
    run_id = str(flow_run.get_id() or "local")
    ctx = StageContext(runs_dir=runs_dir, run_id=run_id, prereg_path=str(committed.path),
                       prereg_sha256=sha, dataset_sha256=collected["dataset_sha256"])
    stages = [f"{kind}-{b}" for kind in ("bc", "stage0") for b in backbones]
    tracker = RunProgressArtifact("substitution-progress",
                                  f"Backbone substitution of {spec.name}", stages)
    parameters = {"campaign": campaign, "runs_dir": runs_dir}
    report_dir = Path(runs_dir) / "reports" / run_id
    with recording_run(ledger, run_id, "substitution", spec, sha, parameters), \
            progress.listening(tracker):
        dataset = record_dataset(runs_dir, run_id, spec, sha, shard_hashes)
        if dataset != ctx.dataset_sha256:  # one definition of the dataset hash, two writers
            raise RuntimeError(f"dataset artifact {dataset} is not the collection's dataset "
                               f"hash {ctx.dataset_sha256}")

        def timed(task: Any, *args: Any) -> StageResult:
            started = time.perf_counter()
            result: StageResult = task(ctx, *args)
            return dataclasses.replace(result, seconds=time.perf_counter() - started)

        trained = {b: timed(bc_stage, shards, f"bc-{b}", spec.backbone_policy(b),
                            [dataset, sha]) for b in backbones}
        evaluated = {b: timed(stage0_stage, trained[b].policy_path, f"stage0-{b}")
                     for b in backbones}
        runs = [BackboneRun(b, spec.backbone_policy(b), trained[b], evaluated[b])
                for b in backbones]
        plot = plot_substitution({b: trained[b].history for b in backbones},
                                 report_dir / "substitution.png", paper=PAPER_LOSSES)
        checkpoints = [trained[b].policy_sha256 for b in backbones]
        record_plots(runs_dir, run_id, "substitution", [plot], [dataset, *checkpoints])
        publish_plots(runs_dir, [plot], f"BC loss per backbone of {spec.name}")
        report = substitution_report(spec, sha, dataset, run_id, runs, plot=str(plot))
        markdown, data = write_report(report_dir, report)
        with ledger.writer() as writer:
            for path in (markdown, data):
                writer.record_artifact(path, "report", run_id=run_id, stage="substitution",
                                       parents=[dataset, *checkpoints])
        publish_markdown("substitution-report", markdown.read_text(),
                         f"Backbone substitution of {spec.name}")
        tracker.finish()
    for row in report["backbones"]:
        logger.info("%s: %s params, best val loss %s, Stage-0 success %s", row["backbone"],
                    row["params"], row["best_val_loss"], row["stage0_success_rate"])
    return {"run_id": run_id, "campaign": spec.name, "prereg_sha256": sha,
            "dataset_sha256": dataset, "ledger": str(ledger.path), "collect": collected,
            "report_dir": str(report_dir), "report": str(markdown), "report_json": str(data),
            "plot": str(plot), "backbones": report["backbones"], "stages": {
                **{f"bc-{b}": trained[b] for b in backbones},
                **{f"stage0-{b}": evaluated[b] for b in backbones}}}
