"""The deployments: ``prefect deploy --all`` with deployments/prefect.yaml, and
deployments/serve.py, each register every one with its flow, crons and parameters (read back
through the Prefect client from a test server)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
PREFECT_YAML = REPO / "deployments" / "prefect.yaml"
EXPECTED = {  # name: (campaign, crons): what a user is promised in the README
    "nightly-smoke": ("campaigns/smoke.yaml", ["0 2 * * *"]),
    "weekly-paper": ("campaigns/paper.yaml", ["0 3 * * 0"]),
    "substitution-paper": ("campaigns/substitution-paper.yaml", []),  # on demand
}
FLOWS = {"substitution-paper": ("substitution", "flows/substitution.py:substitution_flow")}
PIPELINE = ("pipeline", "flows/pipeline.py:pipeline_flow")
pytestmark = pytest.mark.usefixtures("prefect_harness")


def _serve_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("deployments_serve", REPO / "deployments" /
                                                  "serve.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _registered() -> dict[str, Any]:
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        return {name: client.read_deployment_by_name(f"{FLOWS.get(name, PIPELINE)[0]}/{name}")
                for name in EXPECTED}


def test_prefect_yaml_declares_every_deployment() -> None:
    specs = {d["name"]: d for d in yaml.safe_load(PREFECT_YAML.read_text())["deployments"]}
    assert set(specs) == set(EXPECTED)
    for name, (campaign, crons) in EXPECTED.items():
        assert specs[name]["parameters"]["campaign"] == campaign
        assert (REPO / campaign).is_file()
        assert [s["cron"] for s in specs[name]["schedules"]] == crons
        assert specs[name]["work_pool"]["name"] == "parallelcbf-process"


def test_prefect_deploy_all_registers_every_one_for_the_process_pool() -> None:
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import WorkPoolCreate
    from prefect.settings import PREFECT_API_URL

    with get_client(sync_client=True) as client:
        client.create_work_pool(WorkPoolCreate(name="parallelcbf-process", type="process"),
                                overwrite=True)
    env = {**os.environ, "PREFECT_API_URL": str(PREFECT_API_URL.value())}
    prefect = Path(sys.executable).with_name("prefect")
    done = subprocess.run(
        [str(prefect), "--no-prompt", "deploy", "--all", "--prefect-file", str(PREFECT_YAML)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    for name, deployment in _registered().items():
        campaign, crons = EXPECTED[name]
        assert deployment.work_pool_name == "parallelcbf-process"
        assert deployment.entrypoint == FLOWS.get(name, PIPELINE)[1]
        assert deployment.parameters == {"campaign": campaign, "runs_dir": "runs"}
        assert [s.schedule.cron for s in deployment.schedules] == crons
        assert all(s.active for s in deployment.schedules)
        # the worker runs the code from the repo (relative paths resolve there)
        step = deployment.pull_steps[0]["prefect.deployments.steps.set_working_directory"]
        assert Path(step["directory"]) == REPO


def test_serve_registers_every_deployment(tmp_path: Path) -> None:
    serve = _serve_module()
    for deployment in serve.build_deployments(runs_dir=str(tmp_path / "runs")):
        deployment.apply()
    for name, deployment in _registered().items():
        campaign, crons = EXPECTED[name]
        assert deployment.parameters == {"campaign": str(REPO / campaign),
                                         "runs_dir": str(tmp_path / "runs")}
        assert [s.schedule.cron for s in deployment.schedules] == crons
        assert all(s.active for s in deployment.schedules)
