"""FailureForensics: dump content, rolling buffer, NaN-safe JSON, notifier, unique durable files."""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
import torch

import parallelcbf_core.ops.forensics as forensics_module
from parallelcbf_core.data.integrity import sha256_file
from parallelcbf_core.ops.forensics import FailureForensics, ForensicsDump, json_safe

SPEC = "a" * 64
DATASET = "b" * 64


def strict_load(path: Path) -> dict[str, Any]:
    """Parse as strict JSON: NaN/Infinity literals are an error, not a value."""

    def refuse(constant: str) -> Any:
        raise AssertionError(f"non-JSON constant {constant} in {path}")

    doc: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"), parse_constant=refuse)
    return doc


def test_dump_content(tmp_path: Path) -> None:
    config = {"lr": 3e-4, "layers": [64, 64], "path": tmp_path}
    fx = FailureForensics(
        tmp_path, capacity=8, spec_sha256=SPEC, dataset_sha256=DATASET, config=config
    )
    for step in range(5):
        fx.record(
            {"loss": 1.0 / (step + 1), "kl": torch.tensor(0.1 * step)}, step=step, stage="ppo"
        )
    dump = fx.dump("KL divergence > 0.05 (halt)", extra={"threshold": 0.05})

    assert isinstance(dump, ForensicsDump)
    assert dump.path.parent == tmp_path and dump.path.exists()
    assert re.fullmatch(
        r"forensics-\d{8}T\d{6}\.\d{6}Z-kl-divergence-0-05-halt\.json", dump.path.name
    ), dump.path.name
    assert dump.sha256 == sha256_file(dump.path)
    assert dump.bytes == dump.path.stat().st_size
    assert dump.reason == "KL divergence > 0.05 (halt)"
    created = datetime.fromisoformat(dump.created_at)
    assert created.tzinfo is not None and created.utcoffset() == UTC.utcoffset(None)

    doc = strict_load(dump.path)
    assert doc["format"] == "parallelcbf.forensics"
    assert doc["reason"] == dump.reason and doc["created_at"] == dump.created_at
    assert doc["spec_sha256"] == SPEC and doc["dataset_sha256"] == DATASET
    assert doc["config"] == {"lr": 3e-4, "layers": [64, 64], "path": str(tmp_path)}
    assert doc["extra"] == {"threshold": 0.05}
    assert [row["step"] for row in doc["buffer"]] == [0, 1, 2, 3, 4]
    assert all(row["stage"] == "ppo" for row in doc["buffer"])
    assert doc["buffer"][3]["metrics"] == {"loss": 0.25, "kl": pytest.approx(0.3)}
    for row in doc["buffer"]:
        datetime.fromisoformat(row["recorded_at"])
    assert doc["traceback"] is None and doc["exception"] is None

    versions = doc["versions"]
    for name in ("python", "torch", "numpy", "pyarrow", "pandera", "gymnasium", "mujoco", "osqp"):
        assert isinstance(versions[name], str) and versions[name], name
    for name in ("pydantic", "parallelcbf", "prefect", "duckdb"):
        assert isinstance(versions[name], str), name
    assert versions["torch"] == torch.__version__
    assert versions["python"] == ".".join(map(str, sys.version_info[:3]))
    host = doc["host"]
    assert host["hostname"] and host["pid"] and host["platform"]
    assert not list(tmp_path.glob(".*.tmp"))


def test_missing_package_reads_not_installed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(
        forensics_module, "TRACKED_DISTRIBUTIONS", ("torch", "no-such-distribution-xyz")
    )
    versions = forensics_module.package_versions()
    assert versions["no-such-distribution-xyz"] == "not installed"
    assert versions["torch"] == torch.__version__


def test_capacity_rollover(tmp_path: Path) -> None:
    fx = FailureForensics(tmp_path, capacity=3)
    for step in range(10):
        fx.record({"x": float(step)}, step=step)
    assert len(fx) == 3
    assert [r["step"] for r in fx.records] == [7, 8, 9]
    doc = strict_load(fx.dump("rollover").path)
    assert [r["step"] for r in doc["buffer"]] == [7, 8, 9]
    assert [r["metrics"]["x"] for r in doc["buffer"]] == [7.0, 8.0, 9.0]
    assert (doc["buffer_capacity"], doc["records_total"], doc["records_dropped"]) == (3, 10, 7)


def failing_function() -> None:
    raise ValueError("the critic diverged")


def test_traceback_inside_except_explicit_and_none(tmp_path: Path) -> None:
    fx = FailureForensics(tmp_path)
    try:
        failing_function()
    except ValueError:
        inside = fx.dump("inside except")
    doc = strict_load(inside.path)
    assert "failing_function" in doc["traceback"]
    assert "ValueError: the critic diverged" in doc["traceback"]
    assert doc["exception"] == {"type": "builtins.ValueError", "message": "the critic diverged"}

    try:
        failing_function()
    except ValueError as err:
        caught = err
    doc = strict_load(fx.dump("explicit", exc=caught).path)
    assert "failing_function" in doc["traceback"]

    assert strict_load(fx.dump("no exception").path)["traceback"] is None


def test_non_finite_metrics_survive_as_strict_json(tmp_path: Path) -> None:
    fx = FailureForensics(tmp_path, config={"clip": float("inf")})
    fx.record({"loss": float("nan"), "grad": float("inf"), "h": float("-inf"), "ok": 1.5}, step=1)
    fx.record({"loss": torch.tensor(float("nan"))}, step=2)
    dump = fx.dump("nan loss", extra={"values": [float("nan"), 2.0]})
    doc = strict_load(dump.path)
    assert doc["buffer"][0]["metrics"] == {"loss": "nan", "grad": "inf", "h": "-inf", "ok": 1.5}
    assert doc["buffer"][1]["metrics"] == {"loss": "nan"}
    assert doc["config"] == {"clip": "inf"}
    assert doc["extra"] == {"values": ["nan", 2.0]}
    assert doc["nonfinite_floats"] == "strings"
    # and the reader can recover the floats
    assert float(doc["buffer"][0]["metrics"]["grad"]) == float("inf")


def test_json_safe_handles_odd_values() -> None:
    class Odd:
        def __repr__(self) -> str:
            return "<odd>"

    assert json_safe({1: (1, 2), "t": torch.ones(2), "o": Odd(), "n": None}) == {
        "1": [1, 2],
        "t": [1.0, 1.0],
        "o": "<odd>",
        "n": None,
    }


def test_notifier_called_after_the_file_is_durable(tmp_path: Path) -> None:
    seen: list[tuple[ForensicsDump, bool, str]] = []

    def notifier(dump: ForensicsDump) -> None:
        seen.append((dump, dump.path.exists(), sha256_file(dump.path)))

    fx = FailureForensics(tmp_path, notifier=notifier)
    dump = fx.dump("gate halted")
    assert len(seen) == 1
    notified, existed, digest = seen[0]
    assert notified == dump and existed and digest == dump.sha256


def test_failing_notifier_does_not_lose_the_dump(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    def notifier(dump: ForensicsDump) -> None:
        raise ConnectionError("webhook down")

    fx = FailureForensics(tmp_path, notifier=notifier)
    fx.record({"loss": 1.0}, step=0)
    with caplog.at_level(logging.WARNING, logger="parallelcbf_core.ops.forensics"):
        dump = fx.dump("halt")
    assert dump.path.exists() and sha256_file(dump.path) == dump.sha256
    assert strict_load(dump.path)["buffer"][0]["metrics"] == {"loss": 1.0}
    assert "notifier failed" in caplog.text and "webhook down" in caplog.text


class FrozenClock(datetime):
    """``datetime.now`` stuck on one microsecond."""

    @classmethod
    def now(cls, tz: Any = None) -> FrozenClock:
        return cls(2030, 1, 2, 3, 4, 5, 678901, tzinfo=UTC)


def test_same_microsecond_dumps_never_overwrite(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(forensics_module, "datetime", FrozenClock)
    fx = FailureForensics(tmp_path)
    first = fx.dump("halt", extra={"n": 0})
    second = fx.dump("halt", extra={"n": 1})
    assert first.path != second.path
    assert first.path.name == "forensics-20300102T030405.678901Z-halt.json"
    assert second.path.name == "forensics-20300102T030405.678901Z-halt-1.json"
    assert sha256_file(first.path) == first.sha256
    assert strict_load(first.path)["extra"] == {"n": 0}

    dumps: list[ForensicsDump] = []
    lock = threading.Lock()

    def worker(i: int) -> None:
        dump = fx.dump("halt", extra={"n": i})
        with lock:
            dumps.append(dump)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(2, 10)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    paths = {d.path for d in dumps} | {first.path, second.path}
    assert len(paths) == 10
    assert sorted(strict_load(p)["extra"]["n"] for p in paths) == list(range(10))
    for dump in dumps:
        assert sha256_file(dump.path) == dump.sha256
    assert not list(tmp_path.glob(".*.tmp"))


def test_copies_when_hard_links_are_unavailable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_link(src: Any, dst: Any) -> None:
        raise PermissionError("no hard links here")

    monkeypatch.setattr(os, "link", no_link)
    monkeypatch.setattr(forensics_module, "datetime", FrozenClock)
    fx = FailureForensics(tmp_path)
    a, b = fx.dump("x"), fx.dump("x")
    assert a.path != b.path
    assert sha256_file(a.path) == a.sha256 and sha256_file(b.path) == b.sha256
    assert not list(tmp_path.glob(".*.tmp"))


def test_argument_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="capacity"):
        FailureForensics(tmp_path, capacity=0)
    fx = FailureForensics(tmp_path)
    with pytest.raises(TypeError, match="'loss'"):
        fx.record({"loss": "high"})  # type: ignore[dict-item]
    with pytest.raises(TypeError, match="'v'"):
        fx.record({"v": torch.ones(3)})
    with pytest.raises(TypeError, match="mapping"):
        fx.record([1.0])  # type: ignore[arg-type]
    assert len(fx) == 0
    assert fx.dump("!!!").path.name.endswith("-dump.json")


def test_core_ops_never_import_prefect_or_duckdb() -> None:
    code = (
        "import sys\n"
        "import parallelcbf_core.ops.checkpoint, parallelcbf_core.ops.forensics as f\n"
        "f.FailureForensics('.').__class__\n"
        "v = f.package_versions()\n"
        "assert 'prefect' in v and 'duckdb' in v\n"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('prefect', 'duckdb')]\n"
        "assert not bad, bad\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
