"""`parallelcbf prereg commit|verify`: hashes, ledger record, exit codes, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from typer.testing import CliRunner

from flows.cli import app
from ledger import Ledger
from parallelcbf_core.ops.prereg import PreRegistration

CAMPAIGNS = Path(__file__).resolve().parents[2] / "campaigns"
runner = CliRunner()


def _invoke(*args: str | Path) -> tuple[int, str, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def test_commit_prints_the_hash_and_records_it(tmp_path: Path) -> None:
    code, out, _ = _invoke("prereg", "commit", CAMPAIGNS / "smoke.yaml", "--runs-dir", tmp_path)
    assert code == 0
    sha = out.strip()
    assert sha == PreRegistration.from_yaml(CAMPAIGNS / "smoke.yaml").sha256()
    rows = Ledger.in_runs_dir(tmp_path).query(
        "SELECT sha256, kind, path FROM artifacts WHERE kind = 'prereg'"
    ).to_pylist()
    assert len(rows) == 1 and rows[0]["sha256"] == sha
    # committing the same content again records nothing new
    code, out, _ = _invoke("prereg", "commit", CAMPAIGNS / "smoke.yaml", "--runs-dir", tmp_path)
    assert code == 0 and out.strip() == sha
    n = Ledger.in_runs_dir(tmp_path).query("SELECT count(*) AS n FROM artifacts")
    assert n.column("n")[0].as_py() == 1
    assert Ledger.in_runs_dir(tmp_path).verify().ok


def test_verify_exit_codes(tmp_path: Path) -> None:
    code, out, _ = _invoke("prereg", "commit", CAMPAIGNS / "smoke.yaml", "--runs-dir", tmp_path)
    sha = out.strip()
    code, out, _ = _invoke("prereg", "verify", CAMPAIGNS / "smoke.yaml", sha)
    assert code == 0 and "ok" in out
    committed = next((tmp_path / "prereg").glob("*.json"))
    code, _, _ = _invoke("prereg", "verify", committed, sha)
    assert code == 0
    data = json.loads(committed.read_text())
    data["gates"]["stage0"]["min_success_rate"] = 0.1
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(data))
    code, _, err = _invoke("prereg", "verify", edited, sha)
    assert code == 1 and "edited after commit" in err
    # with the runs dir holding the committed artifact, the changed field is named
    data["safety"]["gamma"] = 0.3
    edited.write_text(json.dumps(data))
    code, _, err = _invoke("prereg", "verify", edited, sha, "--runs-dir", tmp_path)
    assert code == 1
    assert "safety.gamma: 0.25 -> 0.3; gates.stage0.min_success_rate: 0.85 -> 0.1" in " ".join(
        err.split())


def test_migrate_rewrites_the_old_layout(tmp_path: Path) -> None:
    old = Path(__file__).resolve().parents[1] / "core" / "ops" / "data" / "smoke-before-21.yaml"
    code, _, err = _invoke("prereg", "commit", old, "--runs-dir", tmp_path)
    assert code == 2 and "prereg migrate" in err
    code, _, _ = _invoke("prereg", "migrate", old, "--output", tmp_path / "new.yaml")
    assert code == 0
    migrated = PreRegistration.from_yaml(tmp_path / "new.yaml")
    assert migrated.sha256() == PreRegistration.from_yaml(CAMPAIGNS / "smoke.yaml").sha256()


def test_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    malformed = tmp_path / "malformed.yaml"
    malformed.write_text("name: smoke\ncurriculum: {total_attempts: 10\n")
    unknown = tmp_path / "unknown.yaml"
    data = yaml.safe_load((CAMPAIGNS / "smoke.yaml").read_text())
    data["stages"]["ppo"]["lerning_rate"] = 3e-4  # a typo: unknown fields are refused
    unknown.write_text(yaml.safe_dump(data))
    cases = {
        malformed: "not valid YAML",
        unknown: "stages.ppo.lerning_rate: Extra inputs are not permitted",
        tmp_path / "missing.yaml": "no such campaign spec file",
    }
    for spec, message in cases.items():
        code, _, err = _invoke("prereg", "commit", spec, "--runs-dir", tmp_path / "runs")
        assert code == 2, (spec, err)
        assert message in err
        assert "Traceback" not in err
    code, _, err = _invoke("prereg", "verify", CAMPAIGNS / "smoke.yaml", "not-a-hash")
    assert code == 2 and "64-hex-digit" in err
    assert not (tmp_path / "runs" / "ledger.duckdb").exists()  # nothing recorded on bad input
