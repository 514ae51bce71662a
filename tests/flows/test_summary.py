"""The dashboard's run summary and progress artifacts."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from collect_support import latest_artifact, tiny_spec, training_spec

from ledger import Ledger
from parallelcbf_core.algorithms import ScriptedTeacher
from tasks import artifacts, progress
from tasks.report import ReportError
from tasks.summary import summary_markdown


def _halted_ledger(tmp_path: Path) -> Ledger:
    ledger = Ledger.in_runs_dir(tmp_path)
    dump = tmp_path / "forensics" / "dump.json"
    dump.parent.mkdir()
    dump.write_text("{}")
    with ledger.writer() as w:
        w.record_run_started("run-7", "train", "camp", "b" * 64, {}, "abc123")
        w.record_artifact(dump, "forensics", run_id="run-7", stage="bc-gate")
        w.record_gate("run-7", "bc", "bc/val_loss", 0.5, 1.0, True, op="<=")
        w.record_gate("run-7", "bc", "bc/train_val_ratio", math.inf, 3.0, False, op="<=",
                      message="ratio | too high")
        w.record_run_finished("run-7", "halted")
    return ledger


def test_summary_of_a_halted_run_leads_with_the_halting_gate(tmp_path: Path) -> None:
    ledger = _halted_ledger(tmp_path)
    md = summary_markdown(ledger, "run-7")
    first = md.splitlines()
    assert first[0] == "# train run of `camp`: halted"
    assert ("> **Halted by gate `bc-gate`** (bc criterion): `bc/train_val_ratio` = inf, "
            "needs <= 3") in md
    assert "ratio \\| too high" in md  # a pipe in a message cannot break the table
    assert "b" * 64 in md
    assert "| bc | bc/val_loss | 0.5 | <= | 1 | pass | — |" in md
    head = ledger.head()
    assert head is not None and f"seq {head[0]}, entry hash `{head[1]}`" in md


def test_summary_of_an_unknown_run_is_refused(tmp_path: Path) -> None:
    _halted_ledger(tmp_path)
    with pytest.raises(ReportError, match="no run 'nope'"):
        summary_markdown(Ledger.in_runs_dir(tmp_path), "nope")


class _Recorder:
    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.values: list[float] = []
        monkeypatch.setattr(artifacts, "_in_run", lambda: True)
        monkeypatch.setattr(artifacts, "create_progress_artifact",
                            lambda value, key, description: self.values.append(value) or "id")
        monkeypatch.setattr(artifacts, "update_progress_artifact",
                            lambda _id, value, _description: self.values.append(value))


class _Plan:
    def __init__(self, attempts: int) -> None:
        self.attempts = attempts


def test_collection_progress_moves_by_recorded_shards(monkeypatch: pytest.MonkeyPatch) -> None:
    recorder = _Recorder(monkeypatch)
    tracker = artifacts.RunProgressArtifact("collect-progress", "d")
    with progress.listening(tracker):
        progress.plan([_Plan(40)] * 4, reused=[{"attempted": 40}])
        progress.episodes("open", 7)  # from worker threads: not an API call each
        progress.shard_done({"attempted": 40})
        progress.shard_done({"attempted": 40})
    progress.shard_done({"attempted": 40})  # no longer listening
    assert recorder.values == [0.0, 25.0, 50.0, 75.0]
    tracker.finish()
    assert recorder.values[-1] == 100.0


def test_training_progress_gives_each_stage_an_equal_share(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    recorder = _Recorder(monkeypatch)
    tracker = artifacts.RunProgressArtifact("train-progress", "d", ["bc", "ppo"])
    with progress.listening(tracker):
        for epoch in range(5):
            progress.training("bc", epoch, 4)  # epoch 4 of 4 and beyond: the stage's share
        progress.training("other", 1, 2)  # not one of this run's stages
        progress.training("ppo", 1, 2)
        progress.training("ppo", 1, 2)  # unchanged: no call
    assert recorder.values == [0.0, 12.0, 25.0, 37.0, 50.0, 75.0]


class SabotagedTeacher(ScriptedTeacher):
    algorithm_name = "sabotaged_teacher_summary"

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        return -observation[:, 2:4].clamp(-1.0, 1.0)


@pytest.mark.usefixtures("prefect_harness")
def test_a_halted_collection_publishes_its_summary_and_progress(tmp_path: Path) -> None:
    from flows.collect import collect_flow

    teacher = tmp_path / "sabotaged.pt"
    SabotagedTeacher().save(teacher)
    state = collect_flow(str(tiny_spec(tmp_path)), runs_dir=str(tmp_path / "runs"),
                         teacher_path=str(teacher), return_state=True)
    assert state.is_failed(), state
    run_id = str(state.state_details.flow_run_id)
    summary = latest_artifact("collect-summary")
    assert str(summary.flow_run_id) == run_id
    md = summary.data
    assert md.startswith("# collect run of `tiny`: halted")
    assert "> **Halted by gate `audit`** (collection criterion): `yield/open` = 0" in md
    assert "## Yields" in md and "| open |" in md
    assert "## Dataset audit" in md and "## Gates" in md and "## Ledger head" in md
    assert md == summary_markdown(Ledger.in_runs_dir(tmp_path / "runs"), run_id)
    collected = latest_artifact("collect-progress")
    assert str(collected.flow_run_id) == run_id and collected.data == 100.0


@pytest.mark.slow
@pytest.mark.usefixtures("prefect_harness")
def test_a_halted_pipeline_summarises_its_stages(tmp_path: Path) -> None:
    from flows.pipeline import pipeline_flow

    spec = training_spec(tmp_path / "spec.yaml", name="tiny-halt", gates__bc__max_val_loss=1e-9)
    state = pipeline_flow(str(spec), runs_dir=str(tmp_path / "runs"), return_state=True)
    assert state.is_failed(), state
    summary = latest_artifact("pipeline-summary")
    assert str(summary.flow_run_id) == str(state.state_details.flow_run_id)
    md = summary.data
    assert md.startswith(f"# Pipeline run `{summary.flow_run_id}`: halted")
    collect_at, train_at = md.index("## collect run of `tiny-halt`: completed"), \
        md.index("## train run of `tiny-halt`: halted")
    assert collect_at < train_at
    assert "> **Halted by gate `bc`** (bc criterion): `bc/val_loss`" in md
    assert "### Yields" in md and "#### Dataset audit: PASSED" in md
