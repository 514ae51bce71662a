"""DatasetAudit: a clean dataset passes every check, and a dataset built to break one check
fails that check and only that one."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from audit_datasets import (
    ALL_VARIANTS,
    EPISODES,
    FRACTIONS,
    Dataset,
    build,
    clean_shards,
    unknown_scene_shard,
    write_dataset,
)
from pydantic import ValidationError

from parallelcbf_core.data.integrity import sha256_file
from parallelcbf_core.ops.audit import CHECK_NAMES, MAX_FAILURE_CASES, AuditReport, DatasetAudit
from parallelcbf_core.ops.prereg import AuditThresholds, PreRegistration


def audit(data: Dataset, thresholds: AuditThresholds | None = None) -> AuditReport:
    return DatasetAudit(thresholds or AuditThresholds(), data.expected).run(
        data.paths, data.ledger_hashes
    )


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    return build(tmp_path_factory.mktemp("clean"))


@pytest.fixture(scope="module")
def clean_report(clean: Dataset) -> AuditReport:
    return audit(clean)


# -- the headline ------------------------------------------------------------------------------
def test_clean_dataset_passes_every_check(clean_report: AuditReport) -> None:
    report = clean_report
    assert [c.name for c in report.checks] == list(CHECK_NAMES)
    assert report.passed, report.to_markdown()
    assert report.failed_checks == []
    assert not any(c.skipped for c in report.checks)
    assert all(c.n_failures == 0 and c.failure_cases == [] for c in report.checks)
    assert report.episodes == EPISODES
    assert report.episodes_per_scene == {
        s: round(f * EPISODES) for s, f in sorted(FRACTIONS.items())
    }
    assert 0 < sum(report.accepted_per_scene.values()) < EPISODES
    assert report.rows == sum(s.rows for s in report.shards)
    assert len(report.shards) == 8


@pytest.mark.parametrize("variant", sorted(ALL_VARIANTS))
def test_variant_fails_exactly_its_check(tmp_path: Path, variant: str) -> None:
    broken = ALL_VARIANTS[variant]
    report = audit(build(tmp_path, variant))
    assert report.failed_checks == [broken], report.to_markdown()
    assert not report.passed
    result = report.check(broken)
    assert result.n_failures >= 1
    assert result.failure_cases, result
    assert report.metrics()["audit/failed_checks"] == 1.0


def test_every_check_has_a_breaking_variant() -> None:
    assert set(ALL_VARIANTS.values()) == set(CHECK_NAMES)


# -- what the failures say ---------------------------------------------------------------------
@pytest.mark.parametrize(
    ("variant", "reason"),
    [
        ("bptt-split-across-shards", "continues an episode from another shard"),
        ("bptt-interleaved", "not contiguous"),
        ("bptt-headless", "starts at t=5"),
        ("bptt-t-gap", "does not advance by 1"),
        ("bptt-terminal-missing", "no terminal flag"),
        ("bptt-terminal-early", "terminal flag before the last step"),
        ("bptt-accepted-varies", "accepted changes"),
    ],
)
def test_bptt_failure_names_the_fault(tmp_path: Path, variant: str, reason: str) -> None:
    result = audit(build(tmp_path, variant)).check("bptt_integrity")
    assert any(reason in case["reason"] for case in result.failure_cases), result


def test_split_episode_reports_both_pieces(tmp_path: Path) -> None:
    data = build(tmp_path, "bptt-split-across-shards")
    result = audit(data).check("bptt_integrity")
    assert result.n_failures == 2
    shards = {case["shard"] for case in result.failure_cases}
    assert shards == {str(data.paths[0]), str(data.paths[1])}
    assert len({case["episode_id"] for case in result.failure_cases}) == 1


def test_duplicate_names_every_copy(tmp_path: Path) -> None:
    data = build(tmp_path, "dup-across-scenes")
    result = audit(data).check("duplicate_episodes")
    assert result.n_failures == 1
    (case,) = result.failure_cases
    assert case["copies"] == 2
    assert [w.rsplit(":", 1)[0] for w in case["where"]] == [str(data.paths[0]), str(data.paths[3])]


def test_pandera_failure_cases_locate_the_row(tmp_path: Path) -> None:
    data = build(tmp_path, "schema-code")
    result = audit(data).check("schema")
    (case,) = result.failure_cases
    assert case["column"] == "termination_reason" and case["failure_case"] == 9
    assert case["row"] == 5 and case["t"] == 5 and case["shard"] == str(data.paths[0])


def test_scene_conflict_and_unknown_scene_are_schema_failures(tmp_path: Path) -> None:
    conflict = audit(build(tmp_path / "a", "schema-scene-conflict")).check("schema")
    assert "scene_consistent" in {c["check"] for c in conflict.failure_cases}
    path = unknown_scene_shard(tmp_path / "b")
    report = DatasetAudit(AuditThresholds()).run([path])
    assert report.failed_checks == ["schema"]
    assert report.check("schema").failure_cases[0]["check"] == "scene_known"
    assert report.shards[0].scene is None and report.episodes_per_scene == {}


def test_nonfinite_within_allowance_passes_and_cases_are_capped(tmp_path: Path) -> None:
    shards = clean_shards()
    shards[0].columns["obs_0"][:100] = np.nan
    data = write_dataset(tmp_path, shards)
    strict = audit(data).check("finite_values")
    assert not strict.passed and strict.n_failures == 100
    assert len(strict.failure_cases) == MAX_FAILURE_CASES
    assert strict.failure_cases[0] == {
        "shard": str(data.paths[0]),
        "row": 0,
        "episode_id": 0,
        "t": 0,
        "column": "obs_0",
        "value": "nan",
    }
    lenient = audit(data, AuditThresholds(max_nonfinite=100))
    assert lenient.passed, lenient.to_markdown()


def test_action_tolerance_is_slack_on_the_box(tmp_path: Path) -> None:
    shards = clean_shards()
    shards[0].columns["action_0"][3] = 1.0 + 5e-6
    data = write_dataset(tmp_path, shards)
    assert audit(data).passed
    assert audit(data, AuditThresholds(action_tolerance=0.0)).failed_checks == ["action_bounds"]


def test_optional_checks_are_skipped_and_pass(clean: Dataset) -> None:
    report = DatasetAudit(AuditThresholds()).run(clean.paths)
    skipped = [c.name for c in report.checks if c.skipped]
    assert skipped == ["scene_distribution", "shard_hashes"]
    assert report.passed and report.metrics()["audit/failed_checks"] == 0.0


def test_ledger_paths_are_matched_after_resolving(
    clean: Dataset, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(clean.paths[0].parent)
    relative = [Path(os.path.relpath(p)) for p in clean.paths]
    ledger = {
        str(p.parent / ".." / p.parent.name / p.name): h
        for p, h in zip(clean.paths, clean.ledger_hashes.values(), strict=True)
    }
    report = DatasetAudit(AuditThresholds()).run(relative, ledger)
    assert report.check("shard_hashes").passed
    assert not report.check("shard_hashes").skipped
    upper = {k: v.upper() for k, v in clean.ledger_hashes.items()}
    assert DatasetAudit(AuditThresholds()).run(clean.paths, upper).passed


# -- caller errors -----------------------------------------------------------------------------
def test_bad_inputs_raise_naming_the_path(clean: Dataset, tmp_path: Path) -> None:
    auditor = DatasetAudit(AuditThresholds())
    with pytest.raises(ValueError, match="empty"):
        auditor.run([])
    missing = tmp_path / "scene=open" / "nope.parquet"
    with pytest.raises(FileNotFoundError, match=r"nope\.parquet"):
        auditor.run([*clean.paths, missing])
    garbage = tmp_path / "scene=open" / "garbage.parquet"
    garbage.parent.mkdir(parents=True)
    garbage.write_bytes(b"not parquet at all")
    with pytest.raises(ValueError, match=r"garbage\.parquet.*not a readable Parquet"):
        auditor.run([garbage])
    empty = tmp_path / "scene=open" / "empty.parquet"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.parquet"):
        auditor.run([empty])
    with pytest.raises(ValueError, match="listed twice"):
        auditor.run([clean.paths[0], clean.paths[1], Path(str(clean.paths[0]))])
    with pytest.raises(ValueError, match="not a file"):
        auditor.run([tmp_path])
    with pytest.raises(TypeError):
        auditor.run(str(clean.paths[0]))  # type: ignore[arg-type]


def test_expected_attempts_must_be_a_distribution() -> None:
    with pytest.raises(ValueError, match="sum to 1"):
        DatasetAudit(AuditThresholds(), {"open": 0.5, "single": 0.4})
    with pytest.raises(ValueError, match="fractions"):
        DatasetAudit(AuditThresholds(), {"open": 1.5, "single": -0.5})


# -- the report --------------------------------------------------------------------------------
def test_report_round_trips_and_hashes(clean_report: AuditReport, tmp_path: Path) -> None:
    target = tmp_path / "reports" / "audit.json"
    sha = clean_report.write(target)
    assert sha == sha256_file(target)
    assert AuditReport.read(target) == clean_report
    document = json.loads(target.read_text())
    assert document["passed"] is True and document["thresholds"]["max_nonfinite"] == 0
    with pytest.raises(ValidationError):
        clean_report.passed = False  # type: ignore[misc]


def test_report_with_nan_data_is_strict_json(tmp_path: Path) -> None:
    report = audit(build(tmp_path, "finite-nan-obs"))
    sha = report.write(tmp_path / "audit.json")
    assert len(sha) == 64
    assert AuditReport.read(tmp_path / "audit.json").failed_checks == ["finite_values"]


def test_passed_must_agree_with_the_checks(clean_report: AuditReport) -> None:
    data = clean_report.model_dump()
    data["checks"][0]["passed"] = False
    with pytest.raises(ValidationError, match="contradicts"):
        AuditReport.model_validate(data)


def test_metrics(clean_report: AuditReport) -> None:
    metrics = clean_report.metrics()
    assert metrics["audit/failed_checks"] == 0.0
    assert metrics["audit/passed"] == 1.0
    for name in CHECK_NAMES:
        assert metrics[f"audit/{name}/passed"] == 1.0
    assert metrics["audit/episodes"] == EPISODES
    assert metrics["audit/scene_fraction/single"] == pytest.approx(0.36)
    assert 0.0 < metrics["audit/acceptance_rate/open"] <= 1.0
    assert abs(metrics["audit/action_distribution/mean_action_0"]) < 0.1
    assert all(isinstance(v, float) and math.isfinite(v) for v in metrics.values())


def test_markdown_lists_checks_and_first_failures(tmp_path: Path) -> None:
    report = audit(build(tmp_path, "bounds-nominal"))
    text = report.to_markdown()
    assert text.startswith("# Dataset audit: FAILED (action_bounds)")
    for name in CHECK_NAMES:
        assert f"| {name} |" in text
    assert "## action_bounds: first 1 of 1 failures" in text
    assert "nominal_1" in text and "-1.5" in text


def test_from_preregistration_feeds_the_audit_gate(clean: Dataset, tmp_path: Path) -> None:
    spec = PreRegistration.from_mapping(
        {
            "name": "audit-test",
            "seed": 0,
            "environment": {"name": "toy2d"},
            "safety": {"filter": "DualBarrierCBF"},
            "curriculum": {"total_attempts": EPISODES, "attempts": FRACTIONS},
            "predicted_yield": {"per_bucket": dict.fromkeys(FRACTIONS, 0.7), "tolerance_pp": 10},
            "stages": {"stage0": {"episodes": {"open": 10}}},
            "gates": {
                "audit": {"scene_tolerance": 0.01},
                "bc": {"max_val_loss": 0.1},
                "critic": {"min_explained_variance": 0.5},
                "ppo": {"max_approx_kl": 0.05, "max_clip_fraction": 0.5,
                        "min_success_rate": 0.8},
                "stage0": {"min_success_rate": 0.85},
            },
        }
    )
    auditor = DatasetAudit.from_preregistration(spec)
    assert auditor.thresholds.scene_tolerance == 0.01
    good = auditor.run(clean.paths, clean.ledger_hashes)
    assert good.passed and spec.evaluate(good.metrics(), stage="audit").passed
    bad = auditor.run(build(tmp_path, "scene-shifted").paths)
    assert bad.failed_checks == ["scene_distribution"]
    assert not spec.evaluate(bad.metrics(), stage="audit").passed
