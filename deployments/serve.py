"""Serve the project's scheduled deployments from this process (``make serve``).

The same two deployments as a work-pool setup would register: the smoke pipeline nightly and
the paper campaign weekly, each with its cron schedule and parameters. ``serve`` runs the flows
in subprocesses of this one; ``pause_on_shutdown=False`` keeps the schedules active when it
stops (Prefect pauses them otherwise). Point ``PREFECT_API_URL`` at a server first
(``make server``), or the runs will only exist in an ephemeral API.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(REPO))

#: (deployment name, campaign spec, cron, description)
SCHEDULES = (
    ("nightly-smoke", "campaigns/smoke.yaml", "0 2 * * *",
     "The smoke campaign's whole pipeline, every night at 02:00 UTC."),
    ("weekly-paper", "campaigns/paper.yaml", "0 3 * * 0",
     "The paper's 50,000-attempt campaign, every Sunday at 03:00 UTC."),
)


def build_deployments(runs_dir: str | None = None) -> list[Any]:
    """The scheduled deployments of the pipeline flow (``RunnerDeployment`` objects)."""
    from flows.pipeline import pipeline_flow

    runs = runs_dir or str(REPO / "runs")
    return [
        pipeline_flow.to_deployment(
            name=name,
            cron=cron,
            parameters={"campaign": str(REPO / campaign), "runs_dir": runs},
            description=description,
            tags=["parallelcbf", name.split("-")[1]],
        )
        for name, campaign, cron, description in SCHEDULES
    ]


def main() -> None:
    from prefect import serve

    serve(*build_deployments(), pause_on_shutdown=False)


if __name__ == "__main__":
    main()
