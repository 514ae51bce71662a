"""deployments/serve.py registers the scheduled deployments with their crons and parameters."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.usefixtures("prefect_harness")


def _serve_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("deployments_serve", REPO / "deployments" /
                                                  "serve.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_serve_registers_both_schedules(tmp_path: Path) -> None:
    from prefect.client.orchestration import get_client

    serve = _serve_module()
    for deployment in serve.build_deployments(runs_dir=str(tmp_path / "runs")):
        deployment.apply()
    with get_client(sync_client=True) as client:
        found = {}
        for name, campaign, cron, _ in serve.SCHEDULES:
            d = client.read_deployment_by_name(f"pipeline/{name}")
            found[name] = d
            assert d.parameters["campaign"] == str(REPO / campaign)
            assert d.parameters["runs_dir"] == str(tmp_path / "runs")
            assert [s.schedule.cron for s in d.schedules] == [cron]
            assert all(s.active for s in d.schedules)
    assert set(found) == {"nightly-smoke", "weekly-paper"}
