"""Serve the project's deployments from this process (``make serve``).

The deployments are those of ``deployments/prefect.yaml`` (the work-pool setup, ``make
deploy``), read from it so the two never drift: the smoke pipeline nightly and the paper
campaign weekly, each with its cron schedule and parameters, and the paper's backbone
substitution, with no schedule (``prefect deployment run substitution/substitution-paper``).
``serve`` runs the flows in subprocesses of this one; ``pause_on_shutdown=False`` keeps the
schedules active when it stops (Prefect pauses them otherwise). Point ``PREFECT_API_URL`` at a
server first (``make server``), or the runs will only exist in an ephemeral API.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
PREFECT_YAML = REPO / "deployments" / "prefect.yaml"
if str(REPO) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(REPO))


#: the flows a deployment may run, by entrypoint; the pipeline's runs on a schedule
ENTRYPOINTS = {"flows/pipeline.py:pipeline_flow": "scheduled",
               "flows/substitution.py:substitution_flow": "on demand"}


def deployment_specs() -> list[dict[str, Any]]:
    """The ``deployments`` entries of prefect.yaml, each checked for what serving needs."""
    specs = yaml.safe_load(PREFECT_YAML.read_text())["deployments"]
    for spec in specs:
        entrypoint = spec.get("entrypoint")
        if entrypoint not in ENTRYPOINTS:
            raise ValueError(f"{PREFECT_YAML}: deployment {spec.get('name')!r} must have one "
                             f"of the entrypoints {sorted(ENTRYPOINTS)}")
        crons = [s.get("cron") for s in spec.get("schedules") or []]
        if not all(crons) or (ENTRYPOINTS[entrypoint] == "scheduled" and not crons):
            raise ValueError(f"{PREFECT_YAML}: deployment {spec['name']!r} needs a cron schedule")
    return list(specs)


def _flow(entrypoint: str) -> Any:
    if entrypoint == "flows/substitution.py:substitution_flow":
        from flows.substitution import substitution_flow

        return substitution_flow
    from flows.pipeline import pipeline_flow

    return pipeline_flow


def build_deployments(runs_dir: str | None = None) -> list[Any]:
    """The deployments (``RunnerDeployment`` objects), with the campaign and runs paths made
    absolute (a served run's working directory is not the repo)."""
    from prefect.client.schemas.schedules import CronSchedule

    deployments = []
    for spec in deployment_specs():
        parameters = dict(spec.get("parameters", {}))
        parameters["campaign"] = str(REPO / parameters["campaign"])
        parameters["runs_dir"] = runs_dir or str(REPO / parameters.get("runs_dir", "runs"))
        schedules = [CronSchedule(cron=s["cron"], timezone=s.get("timezone"))
                     for s in spec.get("schedules") or []]
        deployments.append(_flow(spec["entrypoint"]).to_deployment(
            name=spec["name"], schedules=schedules, parameters=parameters,
            description=spec.get("description"), tags=spec.get("tags"),
        ))
    return deployments


def main() -> None:
    from prefect import serve

    serve(*build_deployments(), pause_on_shutdown=False)


if __name__ == "__main__":
    main()
