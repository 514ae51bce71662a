"""The collection flow: pre-registration -> shards -> ledger -> yield table -> audit -> gate.

Orchestration only; the work is in ``tasks``. Shards run on the flow's task runner (threads by
default, Dask when asked); everything that writes the ledger runs in the flow process, which is
the ledger's only writer. A shard is recorded as soon as it lands, so an interrupted campaign
resumes from the shards already recorded and verified, and collects only the rest.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.futures import PrefectFuture, as_completed
from prefect.runtime import flow_run

from ledger import Ledger
from parallelcbf_core.data.integrity import sha256_file
from parallelcbf_core.ops.audit import DatasetAudit
from tasks import progress
from tasks.artifacts import RunProgressArtifact, publish_markdown, publish_table
from tasks.collect import ShardPlan, collect_shard, dataset_dir, plan_shards
from tasks.gate import GateContext, gate
from tasks.plots import (
    plot_barriers,
    plot_trajectories,
    plot_yields,
    publish_plots,
    record_plots,
)
from tasks.prereg import CommittedSpec, commit_spec
from tasks.runs import check_runs_dir, recording_run
from tasks.yields import yield_markdown, yield_metrics, yield_table


def recorded_shards(ledger: Ledger, prereg_sha256: str) -> dict[str, dict[str, Any]]:
    """Shards already recorded for this spec whose files still hash to the ledger's record,
    by stored path (the resume set)."""
    if not ledger.path.exists():
        return {}
    rows = ledger.query(
        "SELECT path, sha256, metadata FROM artifacts "
        "WHERE kind = 'shard' AND metadata->>'$.prereg_sha256' = ?",
        [prereg_sha256],
    ).to_pylist()
    reusable: dict[str, dict[str, Any]] = {}
    for row in rows:
        file = ledger.resolve_path(row["path"])
        if file.exists() and sha256_file(file) == row["sha256"]:
            reusable[row["path"]] = {**row, "metadata": json.loads(row["metadata"])}
    return reusable


def _shard_metadata(meta: dict[str, Any], prereg_sha256: str) -> dict[str, Any]:
    keep = ("bucket", "index", "attempts", "seed", "first_episode_id", "episodes",
            "attempted", "accepted", "outcomes", "env_steps", "device", "seconds")
    return {"prereg_sha256": prereg_sha256, **{k: meta[k] for k in keep}}


@flow(name="collect", log_prints=True)
def collect_flow(
    campaign: str,
    runs_dir: str = "runs",
    teacher_path: str | None = None,
) -> dict[str, Any]:
    """Collect a campaign's shards, record them, audit them and gate on the spec.

    Args:
        campaign: path of the campaign spec (YAML).
        runs_dir: directory of the ledger, shards, reports and forensics.
        teacher_path: a saved Algorithm to collect with instead of the ScriptedTeacher.
    """
    logger = get_run_logger()
    check_runs_dir(runs_dir)
    committed = commit_spec(campaign, runs_dir)
    run_id = str(flow_run.get_id() or "local")
    parameters = {"campaign": campaign, "runs_dir": runs_dir, "teacher_path": teacher_path}
    with recording_run(Ledger.in_runs_dir(runs_dir), run_id, "collect", committed.spec,
                       committed.sha256, parameters):
        summary = _collect(committed, runs_dir, run_id, teacher_path, logger)
    return summary


def _collect(
    committed: CommittedSpec, runs_dir: str, run_id: str, teacher_path: str | None, logger: Any
) -> dict[str, Any]:
    spec, sha = committed.spec, committed.sha256
    ledger = Ledger.in_runs_dir(runs_dir)
    plans = plan_shards(spec, sha)
    reusable = recorded_shards(ledger, sha)
    done: dict[str, dict[str, Any]] = {}
    for plan in plans:
        stored = ledger.stored_path(Path(runs_dir) / plan.path)
        if stored in reusable:
            done[plan.path] = {**plan.as_dict(), **reusable[stored]["metadata"],
                               "sha256": reusable[stored]["sha256"]}
    missing: list[ShardPlan] = [p for p in plans if p.path not in done]
    tracker = RunProgressArtifact("collect-progress", f"Episodes collected for {spec.name}")
    with progress.listening(tracker):
        progress.plan(plans, reused=[done[p.path] for p in plans if p.path in done])
        logger.info(
            "campaign %s (%s): %d shards, %d reused from the ledger, %d to collect",
            spec.name, sha[:12], len(plans), len(done), len(missing),
        )
        futures: list[PrefectFuture[dict[str, Any]]] = [
            collect_shard.submit(p.as_dict(), runs_dir, teacher_path) for p in missing
        ]
        for future in as_completed(futures):
            meta = future.result()
            with ledger.writer() as writer:  # recorded as it lands: a crash loses no shard
                writer.record_artifact(
                    Path(runs_dir) / meta["path"], "shard", sha256=meta["sha256"],
                    rows=meta["rows"], run_id=run_id, stage="collect", parents=[sha],
                    metadata=_shard_metadata(meta, sha),
                )
            done[meta["path"]] = meta
            progress.shard_done(meta)
    tracker.finish()

    shards = [done[p.path] for p in plans]
    rows = yield_table(spec, shards)
    yields_md = yield_markdown(rows, spec.predicted_yield.tolerance_pp)
    report_dir = Path(runs_dir) / "reports" / run_id
    report_dir.mkdir(parents=True, exist_ok=True)
    (report_dir / "yields.md").write_text(f"# Yields: {spec.name}\n\n{yields_md}")
    publish_table("yield-table", rows, f"Per-bucket yields of {spec.name}")
    with ledger.writer() as writer:
        for row in rows:
            writer.append("yield", {"run_id": run_id, "prereg_sha256": sha, **row})

    shard_paths = [Path(runs_dir) / p.path for p in plans]
    hashes = {str(path.resolve()): done[p.path]["sha256"] for path, p in zip(shard_paths, plans,
                                                                           strict=True)}
    report = DatasetAudit.from_preregistration(spec).run(shard_paths, ledger_hashes=hashes)
    report_path = report_dir / "audit.json"
    report_sha = report.write(report_path)
    with ledger.writer() as writer:
        writer.record_artifact(
            report_path, "audit_report", sha256=report_sha, rows=report.rows, run_id=run_id,
            stage="audit", parents=[done[p.path]["sha256"] for p in plans],
            metadata={"passed": report.passed, "failed_checks": report.failed_checks},
        )
    publish_markdown("audit-report", report.to_markdown(), f"Dataset audit of {spec.name}")

    plots_dir = report_dir / "plots"
    plots = [
        plot_yields(rows, plots_dir / "yields.png", spec.predicted_yield.tolerance_pp),
        plot_barriers(shard_paths, plots_dir / "barriers.png"),
        plot_trajectories(shard_paths, plots_dir / "trajectories.png",
                          environment=spec.environment.name),
    ]
    record_plots(runs_dir, run_id, "collect", plots, [done[p.path]["sha256"] for p in plans])
    publish_plots(runs_dir, plots, f"Collection plots of {spec.name}")

    dataset_sha = _dataset_digest([done[p.path]["sha256"] for p in plans])
    context = GateContext(
        runs_dir=runs_dir, run_id=run_id, prereg_path=str(committed.path), prereg_sha256=sha,
        dataset_sha256=dataset_sha, config={"campaign": spec.name, "shards": len(plans)},
    )
    metrics = {**yield_metrics(rows), **report.metrics()}
    verdict = gate(
        "audit", ["collection", "audit"], metrics, context,
        details_markdown="## Yields\n\n" + yields_md + "\n" + report.to_markdown(),
    )
    return {
        "run_id": run_id,
        "campaign": spec.name,
        "prereg_sha256": sha,
        "ledger": str(ledger.path),
        "shards_dir": str(Path(runs_dir) / dataset_dir(spec, sha)),
        "report_dir": str(report_dir),
        "shards": shards,
        "yields": rows,
        "audit_passed": report.passed,
        "dataset_sha256": dataset_sha,
        "gate": verdict,
        "reused_shards": len(plans) - len(missing),
        "pid": os.getpid(),
    }


def _dataset_digest(shard_hashes: list[str]) -> str:
    """One hash naming the whole dataset: SHA-256 over its shards' hashes in plan order."""
    return hashlib.sha256("\n".join(shard_hashes).encode()).hexdigest()
