"""PreRegistration: loading, canonical hashing, commit/verify, criteria and bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml

from parallelcbf_core.data.integrity import sha256_file
from parallelcbf_core.ops.prereg import (
    STAGES,
    PreRegistration,
    SpecError,
    SpecMismatchError,
)

CAMPAIGNS = Path(__file__).resolve().parents[3] / "campaigns"


def _smoke() -> PreRegistration:
    return PreRegistration.from_yaml(CAMPAIGNS / "smoke.yaml")


def _write(tmp_path: Path, data: object, name: str = "spec.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _smoke_dict() -> dict:
    return yaml.safe_load((CAMPAIGNS / "smoke.yaml").read_text())


def test_shipped_campaigns_load() -> None:
    paper = PreRegistration.from_yaml(CAMPAIGNS / "paper.yaml")
    assert paper.curriculum.total_attempts == 50_000
    assert paper.curriculum.attempts == {"open": 0.18, "single": 0.36, "multi": 0.26,
                                         "dynamic": 0.20}
    assert paper.stage0.min_success_rate == 0.85
    assert sum(paper.stage0.episodes.values()) == 200
    assert paper.curriculum.bucket_attempts() == {"open": 9000, "single": 18000,
                                                  "multi": 13000, "dynamic": 10000}
    smoke = _smoke()
    assert sum(smoke.curriculum.bucket_attempts().values()) == smoke.curriculum.total_attempts


@pytest.mark.parametrize("total", [1, 7, 13, 999, 1001])
def test_bucket_attempts_sum_to_total(total: int) -> None:
    data = _smoke_dict()
    data["curriculum"]["total_attempts"] = total
    counts = PreRegistration.from_mapping(data).curriculum.bucket_attempts()
    assert sum(counts.values()) == total
    for bucket, n in counts.items():
        assert abs(n - data["curriculum"]["attempts"][bucket] * total) < 1


def test_commit_writes_canonical_json_and_returns_its_hash(tmp_path: Path) -> None:
    spec = _smoke()
    sha = spec.commit_to_artifact(tmp_path / "prereg.json")
    assert sha == sha256_file(tmp_path / "prereg.json") == spec.sha256()
    assert json.loads((tmp_path / "prereg.json").read_text()) == spec.model_dump(mode="json")
    assert PreRegistration.verify(tmp_path / "prereg.json", sha) == spec
    # the YAML source verifies against the same hash: formatting is not content
    assert PreRegistration.verify(CAMPAIGNS / "smoke.yaml", sha) == spec
    assert not list(tmp_path.glob("*.tmp"))


def test_hash_ignores_formatting_but_not_values(tmp_path: Path) -> None:
    spec = _smoke()
    reformatted = tmp_path / "reformatted.yaml"
    reformatted.write_text("# a comment\n" + yaml.safe_dump(_smoke_dict(), sort_keys=False,
                                                            default_flow_style=True))
    assert PreRegistration.from_yaml(reformatted).sha256() == spec.sha256()
    data = _smoke_dict()
    data["stage0"]["min_success_rate"] = 0.5
    assert PreRegistration.from_mapping(data).sha256() != spec.sha256()


def test_spec_edited_after_commit_fails_verify(tmp_path: Path) -> None:
    path = tmp_path / "prereg.json"
    sha = _smoke().commit_to_artifact(path)
    committed = json.loads(path.read_text())
    committed["ppo"]["max_approx_kl"] = 10.0  # loosen a threshold after the fact
    path.write_text(json.dumps(committed))
    with pytest.raises(SpecMismatchError, match="edited after commit"):
        PreRegistration.verify(path, sha)


def test_verify_rejects_a_malformed_hash(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match="64-hex-digit"):
        PreRegistration.verify(CAMPAIGNS / "smoke.yaml", "abc")


def test_evaluate_reports_every_criterion() -> None:
    spec = _smoke()
    metrics = {
        "stage0/success_rate": 0.9,
        "stage0/collisions": 1,
        "stage0/out_of_arena": 0,
    }
    report = spec.evaluate(metrics, "stage0")
    assert [r.criterion.name for r in report.results] == [
        "stage0-success", "stage0-collisions", "stage0-out-of-arena"]
    assert [r.passed for r in report.results] == [True, False, True]
    assert not report.passed
    assert "stage0/collisions = 1 <= 0 violated" in report.failures[0].reason


def test_evaluate_fails_closed_on_missing_and_nan() -> None:
    spec = _smoke()
    report = spec.evaluate({"critic/explained_variance": math.nan}, "critic")
    assert not report.passed and "NaN" in report.results[0].reason
    report = spec.evaluate({}, "stage0")
    assert not report.passed
    assert all("missing" in r.reason for r in report.results)
    report = spec.evaluate({"audit/failed_checks": "many"}, "audit")  # type: ignore[dict-item]
    assert "not a number" in report.results[0].reason


def test_collection_criteria_are_the_yield_band() -> None:
    spec = _smoke()
    tol = spec.predicted_yield.tolerance_pp / 100
    inside = {f"yield/{b}": spec.predicted_yield.per_bucket[b]
              for b in spec.curriculum.bucket_attempts()}
    assert spec.evaluate(inside, "collection").passed
    edge = dict(inside, **{"yield/multi": spec.predicted_yield.per_bucket["multi"] - tol - 1e-9})
    failures = spec.evaluate(edge, "collection").failures
    assert [f.criterion.name for f in failures] == ["yield-multi-low"]


def test_every_stage_has_criteria_and_unknown_stage_fails() -> None:
    spec = _smoke()
    for stage in STAGES:
        assert spec.criteria(stage), stage
    with pytest.raises(ValueError, match="stage must be one of"):
        spec.criteria("warmup")
    full = spec.evaluate({})
    assert {r.criterion.stage for r in full.results} == set(STAGES)


# -- bad input: each error names the problem ------------------------------------------------
def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match="no such campaign spec file"):
        PreRegistration.from_yaml(tmp_path / "absent.yaml")


def test_malformed_yaml_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("name: smoke\nseed: [1, 2\n")
    with pytest.raises(SpecError, match=r"not valid YAML at line \d+"):
        PreRegistration.from_yaml(path)


def test_unknown_field_is_named(tmp_path: Path) -> None:
    data = _smoke_dict()
    data["stage0"]["min_sucess_rate"] = 0.9  # typo
    with pytest.raises(SpecError, match=r"stage0\.min_sucess_rate: Extra inputs"):
        PreRegistration.from_yaml(_write(tmp_path, data))


def test_top_level_must_be_a_mapping(tmp_path: Path) -> None:
    with pytest.raises(SpecError, match="expected a mapping"):
        PreRegistration.from_yaml(_write(tmp_path, [1, 2, 3]))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["curriculum"]["attempts"].update(open=0.5), "must sum to 1"),
        (lambda d: d["curriculum"]["attempts"].update(forest=0.0), "unknown scene bucket"),
        (lambda d: d["curriculum"].update(total_attempts=0), "curriculum.total_attempts"),
        (lambda d: d["predicted_yield"]["per_bucket"].pop("multi"), "lacks attempted bucket"),
        (lambda d: d["predicted_yield"]["per_bucket"].update(open=1.5), r"in \[0, 1\]"),
        (lambda d: d.update(name="Smoke Test"), "name: String should match"),
        (lambda d: d.update(environment="gazebo"), "environment: Input should be"),
        (lambda d: d["stage0"].update(episodes={"open": 0}), "not all zero"),
        (lambda d: d.pop("ppo"), "ppo: Field required"),
        (lambda d: d["bc"].update(max_train_val_ratio="high"), "bc.max_train_val_ratio"),
    ],
)
def test_invalid_values_are_named(tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    data = _smoke_dict()
    edit(data)
    with pytest.raises(SpecError, match=message):
        PreRegistration.from_yaml(_write(tmp_path, data))
