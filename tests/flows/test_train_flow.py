"""The training flow on Prefect: every backbone through PPO, each gate's halt, refused inputs."""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from collect_support import training_spec

from ledger import Ledger
from parallelcbf_core.ops.prereg import PreRegistration, SpecMismatchError

pytestmark = pytest.mark.usefixtures("prefect_harness")


@pytest.fixture(scope="module")
def collected(tmp_path_factory: pytest.TempPathFactory, prefect_harness: None) -> Path:
    """One collection for the whole module; each test trains on a copy of its runs dir."""
    from flows.collect import collect_flow

    root = tmp_path_factory.mktemp("collected")
    spec = training_spec(root / "spec.yaml")
    collect_flow(str(spec), runs_dir=str(root / "runs"))
    return root


def _copy(collected: Path, tmp_path: Path, **overrides: Any) -> tuple[Path, Path]:
    runs = tmp_path / "runs"
    shutil.copytree(collected / "runs", runs)
    spec = training_spec(tmp_path / "spec.yaml", **overrides)
    if overrides:  # an edited spec is a new campaign: it needs its own collection
        from flows.collect import collect_flow

        collect_flow(str(spec), runs_dir=str(runs))
    return spec, runs


@pytest.fixture
def train(collected: Path, tmp_path: Path) -> Iterator[Any]:
    from flows.train import train_flow

    def run(**overrides: Any) -> tuple[Any, Path]:
        spec, runs = _copy(collected, tmp_path, **overrides)
        state = train_flow(str(spec), runs_dir=str(runs), return_state=True)
        return state, runs

    yield run


@pytest.mark.parametrize(
    "backbone",
    ["mlp", pytest.param("gru", marks=pytest.mark.slow),
     pytest.param("transformer", marks=pytest.mark.slow),
     pytest.param("ssm", marks=pytest.mark.slow)],
)
def test_every_backbone_runs_the_pipeline_through_ppo(collected: Path, tmp_path: Path,
                                                       backbone: str) -> None:
    from flows.train import train_flow
    from parallelcbf_core.algorithms import load

    spec, runs = _copy(collected, tmp_path)
    data = yaml.safe_load(spec.read_text())
    data["policy"]["backbone"] = backbone  # a spec change only
    spec.write_text(yaml.safe_dump(data))
    if backbone != "mlp":
        from flows.collect import collect_flow

        collect_flow(str(spec), runs_dir=str(runs))
    state = train_flow(str(spec), runs_dir=str(runs), return_state=True)
    assert state.is_completed(), state
    summary = state.result()
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    stages = [r["stage"] for r in ledger.query(
        "SELECT stage FROM artifacts WHERE kind = 'checkpoint' ORDER BY seq").to_pylist()]
    assert stages == ["bc", "dagger", "critic", "ppo"]
    # every stage records where it ran: the spec's default device, the CPU
    devices = ledger.query(
        "SELECT stage, metadata->>'$.device' AS device FROM artifacts "
        "WHERE kind IN ('checkpoint', 'evaluation') OR (kind = 'shard' AND stage = 'dagger')"
    ).to_pylist()
    assert {d["stage"] for d in devices} == {"bc", "dagger", "critic", "ppo", "stage0"}
    assert {d["device"] for d in devices} == {"cpu"}
    assert {r.device for r in summary["stages"].values()} == {"cpu"}
    gates = {r["stage"] for r in ledger.query("SELECT stage FROM gates").to_pylist()}
    assert {"bc", "dagger", "critic", "ppo", "stage0"} <= gates
    evaluations = ledger.query(
        "SELECT stage, scene, episodes FROM evaluations ORDER BY scene").to_pylist()
    assert {(e["stage"], e["scene"]) for e in evaluations} == {
        ("stage0", "open"), ("stage0", "single"), ("stage0-report", "multi")}
    # lineage runs from the final checkpoint back to the spec and every collected shard
    final = ledger.query("SELECT sha256 FROM artifacts WHERE kind = 'checkpoint' "
                         "AND stage = 'ppo'").column("sha256")[0].as_py()
    kinds = [a["kind"] for a in ledger.lineage(final)]
    collected_shards = ledger.query(
        "SELECT count(*) AS n FROM artifacts WHERE kind = 'shard' AND stage = 'collect' "
        "AND metadata->>'$.prereg_sha256' = ?", [summary["prereg_sha256"]]
    ).column("n")[0].as_py()
    assert "prereg" in kinds and kinds.count("shard") >= collected_shards
    policy = load(summary["final_policy"])
    import torch

    obs = torch.zeros(3, 42)
    action, hidden = policy.predict(obs, episode_start=torch.ones(3, dtype=torch.bool),
                                    deterministic=True)
    assert action.shape == (3, 2)
    again, _ = policy.predict(obs, state=hidden, deterministic=True)
    assert again.shape == (3, 2)


#: the tasks whose work runs the safety filter (BC reads shards; the audit reads shards)
FILTERED_STAGES = {"collect_shard_fn", "dagger_stage_fn", "critic_stage_fn", "ppo_stage_fn",
                   "stage0_stage_fn"}


def _calling_task() -> str:
    """The ``tasks`` function on the current thread's stack (collection runs in workers)."""
    frame = sys._getframe(2)
    while frame is not None:
        if str(frame.f_globals.get("__name__", "")).startswith("tasks."):
            return frame.f_code.co_name
        frame = frame.f_back
    return "(outside tasks)"


def test_every_stage_runs_the_filter_and_env_its_spec_names(
    train: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    from parallelcbf_core.safety import DualBarrierCBF
    from parallelcbf_core.safety.config import DualBarrierSettings

    seen: set[tuple[str, DualBarrierSettings]] = set()
    original = DualBarrierCBF.filter_action

    def spy(self: DualBarrierCBF, *args: Any, **kwargs: Any) -> Any:
        seen.add((_calling_task(), self.settings))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(DualBarrierCBF, "filter_action", spy)
    from parallelcbf_core.envs.scenes import SceneConfig
    from parallelcbf_core.envs.toy2d import Toy2DWorld

    scenes: set[tuple[str, SceneConfig]] = set()
    world_init = Toy2DWorld.__init__

    def env_spy(self: Toy2DWorld, *args: Any, **kwargs: Any) -> None:
        world_init(self, *args, **kwargs)
        scenes.add((_calling_task(), self.config))

    monkeypatch.setattr(Toy2DWorld, "__init__", env_spy)
    # non-default settings: a stage that built its own default filter or env would show here
    state, runs = train(safety__gamma=0.2, safety__dodge_steps=12,  # collects, then trains
                        environment__scene__clearance=0.35)
    assert state.is_completed(), state
    assert {stage for stage, _ in seen} == FILTERED_STAGES
    expected = DualBarrierSettings(gamma=0.2, dodge_steps=12)
    assert {settings for _, settings in seen} == {expected}
    assert {stage for stage, _ in scenes} >= FILTERED_STAGES
    assert {config for _, config in scenes} == {SceneConfig(clearance=0.35)}

    # the ledger answers which filter settings produced each checkpoint: checkpoint -> run,
    # and checkpoint -> run -> committed spec
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    rows = ledger.query(
        "SELECT a.stage, r.safety->>'$.filter' AS filter, "
        "CAST(r.safety->>'$.gamma' AS DOUBLE) AS gamma, "
        "CAST(p.metadata->>'$.safety.dodge_steps' AS INTEGER) AS dodge_steps "
        "FROM artifacts a JOIN runs r USING (run_id) "
        "JOIN artifacts p ON p.kind = 'prereg' AND p.sha256 = r.prereg_sha256 "
        "WHERE a.kind = 'checkpoint' ORDER BY a.seq").to_pylist()
    assert rows == [{"stage": stage, "filter": "DualBarrierCBF", "gamma": 0.2,
                     "dodge_steps": 12} for stage in ("bc", "dagger", "critic", "ppo")]
    recorded = ledger.query(
        "SELECT DISTINCT flow, safety, environment FROM runs "
        "WHERE prereg_sha256 = (SELECT prereg_sha256 FROM runs WHERE flow = 'train') "
        "ORDER BY flow").to_pylist()
    assert [r["flow"] for r in recorded] == ["collect", "train"]
    assert all(json.loads(r["safety"]) == {**expected.model_dump(), "filter": "DualBarrierCBF"}
               for r in recorded)
    env = PreRegistration.from_yaml(runs.parent / "spec.yaml").environment
    assert all(json.loads(r["environment"]) == env.model_dump(mode="json") for r in recorded)
    from tasks.summary import summary_markdown

    summary = summary_markdown(ledger, state.result()["run_id"])
    assert "- safety filter: `DualBarrierCBF` (" in summary and "gamma=0.2" in summary


def test_a_spec_edited_after_collection_is_refused_naming_each_field(
    collected: Path, tmp_path: Path
) -> None:
    """The campaign's filter or scene changed after its data was collected: training refuses,
    naming every changed field, instead of training on data the new settings did not make."""
    from flows.train import train_flow

    spec, runs = _copy(collected, tmp_path)
    data = yaml.safe_load(spec.read_text())
    data["environment"]["scene"]["robot_radius"] = 0.12
    data["safety"]["gamma"] = 0.3
    spec.write_text(yaml.safe_dump(data))
    with pytest.raises(SpecMismatchError, match=r"its settings changed since: "
                       r"environment\.scene\.robot_radius: 0\.1 -> 0\.12; "
                       r"safety\.gamma: 0\.25 -> 0\.3;"):
        train_flow(str(spec), runs_dir=str(runs))
    # `run train` says so in one line and exits 1 (a check failed), not 2
    from typer.testing import CliRunner

    from flows.cli import app

    result = CliRunner().invoke(app, ["run", "train", "--campaign", str(spec),
                                      "--runs-dir", str(runs)])
    assert result.exit_code == 1, result.stderr
    message = " ".join(result.stderr.split())
    assert message.startswith("refused:") and "safety.gamma: 0.25 -> 0.3" in message


def test_unreachable_bc_criterion_halts_at_the_bc_gate(train: Any) -> None:
    state, runs = train(gates__bc__max_val_loss=1e-9)
    assert state.is_failed()
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    failed = ledger.query("SELECT stage, metric FROM gates WHERE NOT passed").to_pylist()
    assert failed == [{"stage": "bc", "metric": "bc/val_loss"}]
    stages = {r["stage"] for r in ledger.query(
        "SELECT stage FROM artifacts WHERE kind = 'checkpoint'").to_pylist()}
    assert stages == {"bc"}  # nothing downstream ran
    dump_path = ledger.query("SELECT path FROM artifacts WHERE kind = 'forensics' "
                             "AND stage = 'bc'").column("path")[0].as_py()
    dump = json.loads(ledger.resolve_path(dump_path).read_text())
    assert dump["dataset_sha256"] and dump["spec_sha256"]
    curve = [r["metrics"] for r in dump["buffer"] if "bc/val_loss" in r["metrics"]]
    assert len(curve) >= 2  # the loss curve, epoch by epoch


def test_corrupted_shard_makes_training_refuse_to_start(collected: Path, tmp_path: Path) -> None:
    from flows.train import train_flow

    spec, runs = _copy(collected, tmp_path)
    shard = next((runs / "shards").rglob("*.parquet"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    state = train_flow(str(spec), runs_dir=str(runs), return_state=True)
    assert state.is_failed()
    with pytest.raises(Exception, match="refusing to start on inputs that do not verify"):
        state.result()
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.query("SELECT count(*) AS n FROM artifacts WHERE kind = 'checkpoint'"
                        ).column("n")[0].as_py() == 0
    assert ledger.query("SELECT status FROM runs WHERE flow = 'train'").to_pylist() == [
        {"status": "failed"}]


@pytest.mark.slow
def test_injected_ppo_collision_halts_at_the_ppo_gate(
    train: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tasks.train as train_tasks
    from parallelcbf_core.envs.toy2d import Toy2DAvoidanceVecEnv
    from parallelcbf_core.types import TerminationReason

    class CollidingEnv(Toy2DAvoidanceVecEnv):
        """Reports a collision in env 0 on the third step: a fault the filter cannot cause
        in a static scene, injected to prove the watchdog and the gate catch it."""

        steps = 0

        def step(self, actions: Any) -> Any:
            obs, reward, terminated, truncated, info = super().step(actions)
            CollidingEnv.steps += 1
            if CollidingEnv.steps == 3:
                reason = info["termination_reason"].clone()
                reason[0] = TerminationReason.COLLISION
                info["termination_reason"] = reason
                terminated = terminated.clone()
                terminated[0] = True
            return obs, reward, terminated, truncated, info

    def factory(num_envs: int, scene: Any, seed: int) -> Toy2DAvoidanceVecEnv:
        return CollidingEnv(num_envs, scene=scene, seed=seed)

    monkeypatch.setattr(train_tasks, "ppo_env_factory", factory)
    state, runs = train()
    assert state.is_failed()
    failed = Ledger.in_runs_dir(runs).query(
        "SELECT stage, metric FROM gates WHERE NOT passed").to_pylist()
    assert {"stage": "ppo", "metric": "ppo/collisions"} in failed
