"""A small populated ledger: one run with three shards, an audit report made from them, gate
verdicts and an evaluation, written in two writer blocks."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import pytest

from ledger import Ledger


@dataclass
class Populated:
    runs: Path
    ledger: Ledger
    shards: list[Path]
    shard_shas: list[str]
    report_sha: str


@pytest.fixture
def populated(tmp_path: Path) -> Populated:
    runs = tmp_path / "runs"
    shards = []
    for k in range(3):
        shard = runs / "shards" / "scene=open" / f"shard-{k}.parquet"
        shard.parent.mkdir(parents=True, exist_ok=True)
        shard.write_bytes(os.urandom(4096 + k))
        shards.append(shard)
    report = runs / "reports" / "audit.json"
    report.parent.mkdir(parents=True)
    report.write_text('{"ok": true}\n')
    ledger = Ledger.in_runs_dir(runs)
    with ledger.writer() as w:
        w.record_run_started("run-1", "collect", "smoke", "a" * 64, {"seed": 0}, "abc123")
        shas = [
            w.record_artifact(s, "shard", rows=100, run_id="run-1", stage="collect") for s in shards
        ]
    with ledger.writer() as w:
        report_sha = w.record_artifact(
            report, "audit_report", run_id="run-1", stage="audit", parents=shas
        )
        w.record_gate("run-1", "audit", "accepted_fraction", 0.9, 0.5, True, op=">=")
        w.record_evaluation("run-1", "stage0", "open", 100, 97, 0, 1, 2)
        w.record_run_finished("run-1", "completed")
    return Populated(runs, ledger, shards, shas, report_sha)
