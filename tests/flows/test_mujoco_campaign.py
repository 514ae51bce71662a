"""A campaign on the MuJoCo UAV: the spec names the simulator, and collection, the audit gate,
training and the Stage-0 evaluation run on it with the same filter, teacher and gates."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml
from collect_support import training_spec

from ledger import Ledger
from parallelcbf_core.data.schema import dims_from_metadata
from parallelcbf_core.ops.prereg import PreRegistration

CAMPAIGNS = Path(__file__).resolve().parents[2] / "campaigns"
pytestmark = [pytest.mark.usefixtures("prefect_harness"), pytest.mark.slow]


def _mujoco_spec(tmp_path: Path) -> Path:
    """The tiny training spec on the MuJoCo UAV, with the yields the MuJoCo smoke campaign
    pre-registers."""
    path = training_spec(tmp_path / "uav.yaml", name="tiny-uav")
    data = yaml.safe_load(path.read_text())
    smoke = PreRegistration.from_yaml(CAMPAIGNS / "mujoco-smoke.yaml")
    data["environment"] = {"name": "mujoco_uav"}
    data["predicted_yield"] = smoke.predicted_yield.model_dump()
    path.write_text(yaml.safe_dump(data))
    return path


def test_collect_and_train_on_the_mujoco_uav(tmp_path: Path) -> None:
    from flows.collect import collect_flow
    from flows.train import train_flow

    spec = _mujoco_spec(tmp_path)
    runs = tmp_path / "runs"
    collected = collect_flow(str(spec), runs_dir=str(runs))
    assert collected["audit_passed"]
    ledger = Ledger.in_runs_dir(runs)
    shards = ledger.query("SELECT path FROM artifacts WHERE kind = 'shard'").to_pylist()
    assert shards
    for row in shards:
        schema = pq.read_schema(ledger.resolve_path(row["path"]))
        assert dims_from_metadata(schema.metadata) == (63, 3)  # UAV observation, 3-D action

    plots = ledger.query("SELECT path FROM artifacts WHERE kind = 'plot' AND run_id = ?",
                         [collected["run_id"]]).to_pylist()
    assert sorted(Path(p["path"]).name for p in plots) == [
        "barriers.png", "trajectories.png", "yields.png"]  # the trajectories in 3-D

    trained = train_flow(str(spec), runs_dir=str(runs))
    assert ledger.verify().ok
    evaluations = ledger.query(
        "SELECT scene, episodes, collision, out_of_arena FROM evaluations WHERE run_id = ? "
        "ORDER BY seq", [trained["run_id"]]).to_pylist()
    assert [e["scene"] for e in evaluations] == ["open", "single", "multi"]
    assert all(e["collision"] == 0 and e["out_of_arena"] == 0 for e in evaluations[:2])
    report = json.loads(Path(trained["stages"]["stage0"].report_path).read_text())
    assert {row["scene"] for row in report["scenes"]} == {"open", "single", "multi"}
