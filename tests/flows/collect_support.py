"""Shared helpers of the collection-flow tests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from ledger import Ledger

CAMPAIGNS = Path(__file__).resolve().parents[2] / "campaigns"


def tiny_spec(tmp_path: Path, name: str = "tiny", **overrides: Any) -> Path:
    """The smoke spec at 120 attempts in shards of 40 (5 shards over 4 buckets)."""
    data = yaml.safe_load((CAMPAIGNS / "smoke.yaml").read_text())
    data["name"] = name
    data["curriculum"]["total_attempts"] = 120
    data["curriculum"]["shard_attempts"] = 40
    data["audit"]["scene_tolerance"] = 0.05  # a 120-attempt split rounds by up to 1/120
    for key, value in overrides.items():
        section, field = key.split("__")
        data[section][field] = value
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def shard_hashes(runs_dir: Path) -> dict[str, str]:
    rows = Ledger.in_runs_dir(runs_dir).query(
        "SELECT path, sha256 FROM artifacts WHERE kind = 'shard' ORDER BY path"
    ).to_pylist()
    return {r["path"]: r["sha256"] for r in rows}
