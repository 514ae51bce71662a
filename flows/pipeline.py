"""The pipeline flow: collection and its audit gate, then training and Stage-0, as subflows."""

from __future__ import annotations

from typing import Any

from prefect import flow
from prefect.runtime import flow_run

from flows.collect import collect_flow
from flows.runners import make_task_runner
from flows.train import train_flow
from ledger import Ledger
from tasks.summary import publish_pipeline_summary


@flow(name="pipeline", log_prints=True)
def pipeline_flow(
    campaign: str,
    runs_dir: str = "runs",
    task_runner: str = "threads",
    workers: int | None = None,
    dask_address: str | None = None,
) -> dict[str, Any]:
    """Run the campaign's stages in order; a halted gate fails this flow and stops the rest.

    Args:
        campaign: path of the campaign spec (YAML).
        runs_dir: directory of the ledger, shards, reports and forensics.
        task_runner: ``threads`` or ``dask`` for the collection shards.
        workers: shards in flight at once (default: the cores available).
        dask_address: an existing Dask scheduler (with ``task_runner="dask"``).
    """
    runner = make_task_runner(task_runner, workers, dask_address)
    try:
        collected = collect_flow.with_options(task_runner=runner)(campaign, runs_dir=runs_dir)
        trained = train_flow(campaign, runs_dir=runs_dir)
    finally:  # completed or halted, the pipeline run shows its stages' summaries too
        publish_pipeline_summary(Ledger.in_runs_dir(runs_dir), str(flow_run.get_id()))
    return {"collect": collected, "train": trained}
