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
    data["gates"]["audit"]["scene_tolerance"] = 0.05  # a 120-attempt split rounds by 1/120
    override(data, overrides)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def override(data: dict[str, Any], overrides: dict[str, Any]) -> None:
    """Set ``data``'s fields named by ``section__sub__field`` keys (``gates__bc__max_val_loss``)."""
    for key, value in overrides.items():
        *path, field = key.split("__")
        node = data
        for part in path:
            node = node[part]
        node[field] = value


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
    data["policy"].update(hidden_sizes=[32, 32], hidden_size=16, d_model=16, num_heads=2,
                          num_layers=1, context=8)
    stages, gates = data["stages"], data["gates"]
    stages["bc"].update(epochs=2, batch_size=128)
    stages["dagger"].update(rounds=1, num_envs=16, epochs_per_round=1)
    stages["critic"].update(num_envs=32, rollout_steps=200, iterations=1, epochs=2)
    stages["ppo"].update(iterations=2, num_envs=16, rollout_steps=16, num_minibatches=2,
                         update_epochs=1)
    stages["stage0"].update(episodes={"open": 8, "single": 8}, report_episodes={"multi": 4})
    gates["audit"]["scene_tolerance"] = 0.05
    gates["bc"].update(max_val_loss=10.0, max_train_val_ratio=100.0)
    gates["dagger"].update(min_success_rate=0.0, max_train_val_ratio=100.0)
    gates["critic"].update(min_explained_variance=-1e9)
    gates["ppo"].update(min_success_rate=0.0, max_approx_kl=10.0, max_clip_fraction=1.0)
    gates["stage0"].update(min_success_rate=0.0)
    override(data, overrides)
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
