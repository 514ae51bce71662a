"""The collection flow on Prefect: shards, ledger, yields, the audit gate, determinism, resume."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest
import torch
import yaml
from collect_support import shard_hashes, tiny_spec

from ledger import Ledger
from parallelcbf_core.algorithms import ScriptedTeacher
from parallelcbf_core.ops.prereg import PreRegistration

CAMPAIGNS = Path(__file__).resolve().parents[2] / "campaigns"
pytestmark = pytest.mark.usefixtures("prefect_harness")


def test_smoke_campaign_completes_and_verifies(tmp_path: Path) -> None:
    from flows.collect import collect_flow

    runs = tmp_path / "runs"
    state = collect_flow(str(CAMPAIGNS / "smoke.yaml"), runs_dir=str(runs), return_state=True)
    assert state.is_completed(), state
    summary = state.result()
    spec = PreRegistration.from_yaml(CAMPAIGNS / "smoke.yaml")
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    planned = spec.curriculum.bucket_attempts()
    recorded = ledger.query(
        "SELECT metadata->>'$.bucket' AS bucket, sum(CAST(metadata->>'$.attempted' AS INT)) AS n "
        "FROM artifacts WHERE kind = 'shard' GROUP BY 1"
    ).to_pylist()
    assert {r["bucket"]: r["n"] for r in recorded} == planned
    devices = ledger.query("SELECT DISTINCT metadata->>'$.device' AS d FROM artifacts "
                           "WHERE kind = 'shard'").column("d").to_pylist()
    assert devices == ["cpu"]  # where each shard's env and filter ran
    tol = spec.predicted_yield.tolerance_pp
    for row in summary["yields"]:
        assert abs(row["delta_pp"]) <= tol, row
    runs_view = ledger.query("SELECT flow, status, prereg_sha256 FROM runs").to_pylist()
    assert runs_view == [{"flow": "collect", "status": "completed",
                          "prereg_sha256": spec.sha256()}]
    gates = ledger.query("SELECT stage, passed FROM gates").to_pylist()
    assert gates and all(g["passed"] for g in gates)
    assert {g["stage"] for g in gates} == {"collection", "audit"}
    # lineage: every shard descends from the spec; the audit report from every shard
    audit_sha = ledger.query("SELECT sha256 FROM artifacts WHERE kind = 'audit_report'")
    ancestors = ledger.lineage(audit_sha.column("sha256")[0].as_py())
    kinds = {a["kind"] for a in ancestors}
    assert {"shard", "prereg"} <= kinds
    assert (Path(summary["report_dir"]) / "yields.md").exists()
    yields = ledger.query("SELECT bucket, attempts FROM yields ORDER BY bucket").to_pylist()
    assert {y["bucket"]: y["attempts"] for y in yields} == planned


class SabotagedTeacher(ScriptedTeacher):
    """Brakes forever: no episode reaches the goal, every yield falls far below its band."""

    algorithm_name = "sabotaged_teacher"

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        return -observation[:, 2:4].clamp(-1.0, 1.0)


def _assert_halted_at_audit(runs: Path, state: Any, failing_metric: str) -> None:
    assert state.is_failed(), state
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    assert ledger.query("SELECT status FROM runs").to_pylist() == [{"status": "halted"}]
    failed = ledger.query("SELECT metric FROM gates WHERE NOT passed").to_pylist()
    assert failing_metric in {f["metric"] for f in failed}
    dumps = ledger.query(
        "SELECT path, sha256 FROM artifacts WHERE kind = 'forensics'"
    ).to_pylist()
    assert len(dumps) == 1
    dump = json.loads(ledger.resolve_path(dumps[0]["path"]).read_text())
    assert "gate audit halted" in dump["reason"]


def test_sabotaged_teacher_halts_at_the_audit_gate(tmp_path: Path) -> None:
    from flows.collect import collect_flow

    teacher = tmp_path / "sabotaged.pt"
    SabotagedTeacher().save(teacher)
    runs = tmp_path / "runs"
    state = collect_flow(str(tiny_spec(tmp_path)), runs_dir=str(runs),
                         teacher_path=str(teacher), return_state=True)
    _assert_halted_at_audit(runs, state, "yield/open")


def test_corrupted_shard_halts_the_pipeline(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import flows.collect as collect_module
    from flows.pipeline import pipeline_flow

    real_run = collect_module.DatasetAudit.run

    def corrupt_then_audit(self: Any, paths: Any, ledger_hashes: Any = None) -> Any:
        victim = Path(paths[0])  # bit rot after the shard was recorded: one NaN observation
        table = pq.read_table(victim)
        obs = table.column("obs_0").to_numpy().copy()
        obs[3] = float("nan")
        table = table.set_column(table.schema.get_field_index("obs_0"), "obs_0",
                                 [obs.astype("float32")])
        pq.write_table(table, victim, compression="zstd")
        return real_run(self, paths, ledger_hashes=ledger_hashes)

    monkeypatch.setattr(collect_module.DatasetAudit, "run", corrupt_then_audit)
    runs = tmp_path / "runs"
    state = pipeline_flow(str(tiny_spec(tmp_path)), runs_dir=str(runs), return_state=True)
    assert state.is_failed()
    ledger = Ledger.in_runs_dir(runs)
    failed_checks = ledger.query(
        "SELECT metadata->>'$.failed_checks' AS f FROM artifacts WHERE kind = 'audit_report'"
    ).to_pylist()
    assert set(json.loads(failed_checks[0]["f"])) == {"finite_values", "shard_hashes"}
    gate_rows = ledger.query("SELECT metric, passed FROM gates").to_pylist()
    assert {"metric": "audit/failed_checks", "passed": False} in gate_rows
    assert ledger.query("SELECT status FROM runs").to_pylist() == [{"status": "halted"}]
    # verify names the rotten shard too
    report = ledger.verify()
    assert not report.ok and any("shard-00000" in str(m) for m in report.mismatches)


def test_same_seed_same_shards_and_resume_reuses_them(tmp_path: Path) -> None:
    from flows.collect import collect_flow

    spec = tiny_spec(tmp_path)
    first, second = tmp_path / "a", tmp_path / "b"
    collect_flow(str(spec), runs_dir=str(first))
    collect_flow(str(spec), runs_dir=str(second))
    assert shard_hashes(first) == shard_hashes(second)
    assert len(shard_hashes(first)) == 5

    reseeded = tiny_spec(tmp_path, name="reseeded")
    data = yaml.safe_load(reseeded.read_text())
    data["seed"] += 1
    reseeded.write_text(yaml.safe_dump(data))
    third = tmp_path / "c"
    collect_flow(str(reseeded), runs_dir=str(third))
    assert set(shard_hashes(third).values()).isdisjoint(shard_hashes(first).values())

    # a second run on the same runs dir collects nothing new and records nothing twice
    summary = collect_flow(str(spec), runs_dir=str(first))
    assert summary["reused_shards"] == 5
    ledger = Ledger.in_runs_dir(first)
    n = ledger.query("SELECT count(*) AS n FROM artifacts WHERE kind = 'shard'")
    assert n.column("n")[0].as_py() == 5
    assert ledger.verify().ok
