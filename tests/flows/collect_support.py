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


def training_spec(path: Path, name: str = "tiny-train", **overrides: Any) -> Path:
    """A tiny collection (120 attempts) with tiny training stages and lenient gates: the
    plumbing under test, not the policy's quality (``make demo`` shows that)."""
    data = yaml.safe_load((CAMPAIGNS / "smoke.yaml").read_text())
    data["name"] = name
    data["curriculum"].update(total_attempts=120, shard_attempts=60)
    data["audit"]["scene_tolerance"] = 0.05
    data["policy"].update(hidden_sizes=[32, 32], hidden_size=16, d_model=16, num_heads=2,
                          transformer_layers=1, context=8)
    data["bc"].update(epochs=2, batch_size=128, max_val_loss=10.0, max_train_val_ratio=100.0)
    data["dagger"].update(rounds=1, num_envs=16, epochs_per_round=1, min_success_rate=0.0,
                          max_train_val_ratio=100.0)
    data["critic"].update(num_envs=32, rollout_steps=200, iterations=1, epochs=2,
                          min_explained_variance=-1e9)
    data["ppo"].update(iterations=2, num_envs=16, rollout_steps=16, num_minibatches=2,
                       update_epochs=1, min_success_rate=0.0, max_approx_kl=10.0,
                       max_clip_fraction=1.0)
    data["stage0"].update(episodes={"open": 8, "single": 8}, report_episodes={"multi": 4},
                          min_success_rate=0.0)
    for key, value in overrides.items():
        section, field = key.split("__")
        data[section][field] = value
    path.write_text(yaml.safe_dump(data))
    return path


def latest_artifact(key: str) -> Any:
    """The newest Prefect artifact under ``key`` on the current API (the test harness)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey
    from prefect.client.schemas.sorting import ArtifactSort

    with get_client(sync_client=True) as client:
        found = client.read_artifacts(
            artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=[key])),
            sort=ArtifactSort.CREATED_DESC, limit=1)
    assert found, f"no artifact {key!r}"
    return found[0]
