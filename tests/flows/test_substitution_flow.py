"""The backbone-substitution flow: one collection, BC per backbone on one dataset, each
backbone's Stage-0, the report and plot; and its pieces as plain functions."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from collect_support import training_spec
from typer.testing import CliRunner

from ledger import Ledger
from parallelcbf_core.ops.prereg import PreRegistration, SpecError
from tasks.substitution import (
    PAPER_TABLE3,
    BackboneRun,
    loss_rows,
    report_markdown,
    stage0_rows,
    substitution_report,
)
from tasks.train import StageResult

BACKBONES = ["mlp", "gru"]


def substitution_spec(path: Path, backbones: list[str], **policies: Any) -> Path:
    """The tiny training spec with a substitution section (tiny Stage-0: the plumbing)."""
    training_spec(path, name="tiny-sub")
    data = yaml.safe_load(path.read_text())
    data["stages"]["stage0"].update(episodes={"open": 4, "single": 4},
                                    report_episodes={"multi": 2})
    data["substitution"] = {"backbones": backbones, "policies": policies}
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def substituted(tmp_path_factory: pytest.TempPathFactory,
                prefect_harness: None) -> tuple[dict[str, Any], Path]:
    from flows.substitution import substitution_flow

    root = tmp_path_factory.mktemp("substitution")
    spec = substitution_spec(root / "spec.yaml", BACKBONES, gru={"hidden_size": 8})
    state = substitution_flow(str(spec), runs_dir=str(root / "runs"), return_state=True)
    assert state.is_completed(), state
    return state.result(), root / "runs"


@pytest.mark.slow
def test_one_dataset_hash_under_every_bc_checkpoint(
        substituted: tuple[dict[str, Any], Path]) -> None:
    summary, runs = substituted
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    shard_hashes = [s["sha256"] for s in summary["collect"]["shards"]]
    dataset = summary["dataset_sha256"]
    assert dataset == hashlib.sha256("\n".join(shard_hashes).encode()).hexdigest()
    assert dataset == summary["collect"]["dataset_sha256"]  # the collect flow's dataset hash
    checkpoints = ledger.query(
        "SELECT sha256, stage, metadata->>'$.backbone' AS backbone FROM artifacts "
        "WHERE kind = 'checkpoint' AND run_id = ? ORDER BY seq", [summary["run_id"]]).to_pylist()
    assert [c["backbone"] for c in checkpoints] == BACKBONES
    assert [c["stage"] for c in checkpoints] == [f"bc-{b}" for b in BACKBONES]
    datasets_under = ledger.query(
        "SELECT DISTINCT p.sha256 FROM lineage AS l JOIN artifacts AS p "
        "ON p.sha256 = l.parent_sha256 JOIN artifacts AS c ON c.sha256 = l.child_sha256 "
        "WHERE c.kind = 'checkpoint' AND c.run_id = ? AND p.kind = 'dataset'",
        [summary["run_id"]]).column("sha256").to_pylist()
    assert datasets_under == [dataset]
    for checkpoint in checkpoints:  # `parallelcbf ledger lineage SHA` walks the same
        walked = {r["sha256"]: r for r in ledger.lineage(checkpoint["sha256"])}
        assert walked[dataset]["depth"] == 1 and walked[dataset]["kind"] == "dataset"
        assert set(shard_hashes) <= set(walked)  # the dataset's parents: the shards
    # two different networks trained on it
    assert len({c["sha256"] for c in checkpoints}) == len(BACKBONES)


@pytest.mark.slow
def test_the_report_has_a_row_per_backbone_and_epoch_and_the_stage0_breakdown(
        substituted: tuple[dict[str, Any], Path]) -> None:
    summary, runs = substituted
    report = json.loads(Path(summary["report_json"]).read_text())
    spec = PreRegistration.from_yaml(runs.parent / "spec.yaml")
    epochs = spec.stages.bc.epochs
    assert [(r["backbone"], r["epoch"]) for r in report["losses"]] == \
        [(b, e) for b in BACKBONES for e in range(1, epochs + 1)]
    assert all(r["train_loss"] > 0 and r["val_loss"] > 0 for r in report["losses"])
    rows = {r["backbone"]: r for r in report["backbones"]}
    assert list(rows) == BACKBONES
    assert rows["gru"]["params"] < rows["mlp"]["params"]  # hidden 8 against 32x32
    assert all(r["samples_per_s"] > 0 and r["bc_seconds"] > 0 for r in rows.values())
    assert report["dataset_sha256"] == summary["dataset_sha256"]
    # the Stage-0 breakdown per (backbone, scene), as the evaluations view records it
    ledger = Ledger.in_runs_dir(runs)
    recorded = ledger.query(
        "SELECT stage, scene, episodes, success, collision, out_of_arena, timeout "
        "FROM evaluations WHERE run_id = ? ORDER BY seq", [summary["run_id"]]).to_pylist()
    assert [(r["backbone"], r["scene"]) for r in report["stage0"]] == \
        [(b, s) for b in BACKBONES for s in ("open", "single", "multi")]
    for row, db in zip(report["stage0"], recorded, strict=True):
        assert db["stage"] == f"stage0-{row['backbone']}" + ("" if row["gated"] else "-report")
        assert {k: row[k] for k in ("episodes", "success", "collision", "out_of_arena",
                                    "timeout")} == \
            {k: db[k] for k in ("episodes", "success", "collision", "out_of_arena", "timeout")}
        assert row["success"] + row["collision"] + row["out_of_arena"] + row["timeout"] == \
            row["episodes"]
    markdown = Path(summary["report"]).read_text()
    assert summary["dataset_sha256"] in markdown and "| 30 (V24 final) | **0.0595** |" in markdown
    plot = Path(summary["plot"])
    assert plot.parent == Path(summary["report"]).parent and plot.read_bytes()[:4] == b"\x89PNG"
    kinds = ledger.query("SELECT kind, path FROM artifacts WHERE run_id = ? AND kind IN "
                         "('plot', 'report')", [summary["run_id"]]).to_pylist()
    assert sorted(Path(k["path"]).name for k in kinds) == \
        ["substitution.json", "substitution.md", "substitution.png"]


def test_a_spec_without_a_substitution_is_refused_before_any_work(tmp_path: Path) -> None:
    from flows.cli import app
    from flows.substitution import substitution_spec as checked

    spec = training_spec(tmp_path / "plain.yaml")
    with pytest.raises(SpecError, match=r"plain.yaml: substitution: missing"):
        checked(str(spec))
    result = CliRunner().invoke(app, ["run", "substitution", "--campaign", str(spec),
                                      "--runs-dir", str(tmp_path / "runs")])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "substitution: missing" in lines[0], result.output
    assert not (tmp_path / "runs" / "ledger.duckdb").exists()


def test_a_bad_substitution_is_refused_in_one_line_by_the_cli(tmp_path: Path) -> None:
    from flows.cli import app

    spec = substitution_spec(tmp_path / "bad.yaml", ["mlp", "mlp"])
    result = CliRunner().invoke(app, ["run", "substitution", "--campaign", str(spec),
                                      "--runs-dir", str(tmp_path / "runs")])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    assert "substitution.backbones" in lines[0] and "listed more than once" in lines[0]


def _result(stage: str, history: list[dict[str, float]], rows: list[dict[str, Any]] = (),
            **metrics: float) -> StageResult:
    return StageResult(stage=stage, metrics=dict(metrics), history=history, halt_reason=None,
                       policy_path=f"/x/{stage}.pt", policy_sha256="0" * 64, params=10,
                       rows=list(rows), seconds=1.5)


def _runs() -> list[BackboneRun]:
    spec = PreRegistration.from_mapping({**yaml.safe_load(
        (Path(__file__).resolve().parents[2] / "campaigns" / "substitution.yaml").read_text())})
    scene = {"scene": "open", "gated": True, "episodes": 4, "success": 3, "collision": 0,
             "out_of_arena": 0, "timeout": 1, "success_rate": 0.75}
    runs = []
    for backbone, losses in (("gru", [0.4, 0.1, 0.06]), ("transformer", [0.09, 0.04])):
        history = [{"epoch": float(e + 1), "bc/train_loss": v, "bc/val_loss": v * 1.1,
                    "bc/samples_per_s": 100.0} for e, v in enumerate(losses)]
        runs.append(BackboneRun(
            backbone, spec.backbone_policy(backbone),
            _result(f"bc-{backbone}", history, **{"bc/val_loss": losses[-1] * 1.1,
                                                   "bc/train_val_ratio": 1.1,
                                                   "bc/best_epoch": float(len(losses))}),
            _result(f"stage0-{backbone}", [], [scene], **{"stage0/success_rate": 0.75,
                                                          "stage0/collisions": 0.0,
                                                          "stage0/out_of_arena": 0.0})))
    return runs


def test_loss_rows_put_the_papers_figures_beside_ours() -> None:
    rows = loss_rows(_runs())
    assert [(r["backbone"], r["epoch"]) for r in rows] == \
        [("gru", 1), ("gru", 2), ("gru", 3), ("transformer", 1), ("transformer", 2)]
    first = {(r["backbone"], r["epoch"]): r for r in rows}
    assert first[("gru", 1)]["paper_train_loss"] == 0.368
    assert first[("gru", 2)]["paper_train_loss"] is None
    assert (first[("transformer", 2)]["paper_train_loss"],
            first[("transformer", 2)]["paper_val_loss"]) == (0.0460, 0.0485)
    assert stage0_rows(_runs())[0] == {"backbone": "gru", "scene": "open", "gated": True,
                                       "episodes": 4, "success": 3, "collision": 0,
                                       "out_of_arena": 0, "timeout": 1, "success_rate": 0.75}


def test_the_report_quotes_table_3_and_reports_the_criteria_without_halting() -> None:
    spec = PreRegistration.from_yaml(Path(__file__).resolve().parents[2] / "campaigns" /
                                     "substitution.yaml")
    runs = _runs()
    report = substitution_report(spec, "a" * 64, "b" * 64, "run-1", runs)
    rows = {r["backbone"]: r for r in report["backbones"]}
    # gates.bc: max_val_loss 0.10: the GRU's 0.066 passes; everything JSON-safe
    assert rows["gru"]["bc_criteria_passed"] and rows["gru"]["epochs"] == 3
    assert math.isclose(rows["gru"]["best_val_loss"], 0.066)
    assert rows["transformer"]["paper_params"] == 3_170_000
    json.dumps(report, allow_nan=False)
    markdown = report_markdown(report)
    for row in PAPER_TABLE3:
        assert "| " + " | ".join(row) + " |" in markdown
    assert "`" + "b" * 64 + "`" in markdown
    assert "**halt**" not in markdown  # verdicts are reported as pass / fail


def test_the_dataset_artifact_hashes_to_the_dataset_hash_and_is_recorded_once(
        tmp_path: Path) -> None:
    from tasks.substitution import dataset_path, record_dataset

    runs = tmp_path / "runs"
    spec = PreRegistration.from_yaml(training_spec(tmp_path / "spec.yaml"))
    shards = []
    with Ledger.in_runs_dir(runs).writer() as writer:
        for k in range(3):
            shard = runs / "shards" / f"shard-{k}.parquet"
            shard.parent.mkdir(parents=True, exist_ok=True)
            shard.write_bytes(f"shard {k}".encode())
            shards.append(writer.record_artifact(shard, "shard", stage="collect"))
    sha = record_dataset(runs, "run-1", spec, spec.sha256(), shards)
    assert sha == hashlib.sha256("\n".join(shards).encode()).hexdigest()
    assert record_dataset(runs, "run-2", spec, spec.sha256(), shards) == sha
    ledger = Ledger.in_runs_dir(runs)
    rows = ledger.query("SELECT sha256, run_id, rows FROM artifacts WHERE kind = 'dataset'"
                        ).to_pylist()
    assert rows == [{"sha256": sha, "run_id": "run-1", "rows": 3}]  # recorded once
    assert [r["sha256"] for r in ledger.lineage(sha) if r["depth"] == 1] == sorted(shards)
    assert ledger.verify().ok
    dataset_path(runs, spec, spec.sha256()).unlink()  # a lost file is written and recorded again
    assert record_dataset(runs, "run-3", spec, spec.sha256(), shards) == sha
    assert ledger.verify().ok
    with pytest.raises(ValueError, match="no shards"):
        record_dataset(runs, "run-4", spec, spec.sha256(), [])
