"""PreRegistration: loading, canonical hashing, commit/verify, criteria and bad input."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml
from budget import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from parallelcbf_core.algorithms.bc import BCConfig
from parallelcbf_core.algorithms.critic import CriticConfig
from parallelcbf_core.algorithms.dagger import DAggerConfig
from parallelcbf_core.algorithms.policies import NetworkSettings, PolicyConfig
from parallelcbf_core.algorithms.ppo import PPOConfig
from parallelcbf_core.data.integrity import sha256_file
from parallelcbf_core.envs.scenes import SceneConfig
from parallelcbf_core.evaluation import Stage0Config
from parallelcbf_core.limits import MAX_ATTEMPTS, MAX_PARAMETERS, MAX_SEED
from parallelcbf_core.ops.prereg import (
    STAGES,
    PreRegistration,
    SpecError,
    SpecMismatchError,
    migrate_layout,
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
    assert paper.gates.stage0.min_success_rate == 0.85
    assert sum(paper.stages.stage0.episodes.values()) == 200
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
    data["gates"]["stage0"]["min_success_rate"] = 0.5
    assert PreRegistration.from_mapping(data).sha256() != spec.sha256()


def test_spec_edited_after_commit_fails_verify(tmp_path: Path) -> None:
    path = tmp_path / "prereg.json"
    sha = _smoke().commit_to_artifact(path)
    committed = json.loads(path.read_text())
    committed["gates"]["ppo"]["max_approx_kl"] = 10.0  # loosen a threshold after the fact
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
    data["gates"]["stage0"]["min_sucess_rate"] = 0.9  # typo
    with pytest.raises(SpecError, match=r"gates\.stage0\.min_sucess_rate: Extra inputs"):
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
        (lambda d: d.update(environment={"name": "gazebo"}),
         "environment.name: unknown simulator 'gazebo'"),
        (lambda d: d.update(environment={}), "environment.name: missing"),
        (lambda d: d["environment"].update(dt=0.1), "environment: .*dt = 0.05"),
        (lambda d: d["environment"]["scene"].update(robot_radius=-1.0),
         "environment.scene.robot_radius: Input should be greater than 0"),
        (lambda d: d["environment"]["scene"].update(moving_speed=[0.6, 0.2]),
         "environment.scene: .*moving_speed: expected 0 <= low <= high"),
        (lambda d: d["stages"]["stage0"].update(episodes={"open": 0}), "not all zero"),
        (lambda d: d["gates"].pop("ppo"), "gates.ppo: Field required"),
        (lambda d: d["gates"]["bc"].update(max_train_val_ratio="high"),
         "gates.bc.max_train_val_ratio"),
        (lambda d: d["stages"]["ppo"].update(max_approx_kl=0.1),
         "stages.ppo.max_approx_kl: Extra inputs"),  # thresholds live under gates only
        (lambda d: d["stages"]["bc"].update(seed=3), "stages.bc.seed: Extra inputs"),
        (lambda d: d["gates"].pop("dagger"), "stages.dagger and gates.dagger go together"),
        # out-of-range and ill-typed values (a spec cannot hang the planner or ask for memory
        # no machine has): one line naming the field
        (lambda d: d["curriculum"].update(total_attempts=True),
         "curriculum.total_attempts: Input should be a valid integer"),
        (lambda d: d["curriculum"].update(total_attempts=1e12),
         "curriculum.total_attempts: Input should be a valid integer"),
        (lambda d: d["curriculum"].update(total_attempts=10**12),
         "curriculum.total_attempts: Input should be less than or equal to 100000000"),
        (lambda d: d["curriculum"].update(shard_attempts=10**8), "curriculum.shard_attempts"),
        (lambda d: d.update(seed=2**70), "seed: Input should be less than or equal"),
        (lambda d: d["stages"]["bc"].update(learning_rate=math.nan),
         "stages.bc.learning_rate: Input should be a finite number"),
        (lambda d: d["gates"]["bc"].update(max_val_loss=math.inf),
         "gates.bc.max_val_loss: Input should be a finite number"),
        (lambda d: d["stages"]["ppo"].update(num_envs=2**30),
         "stages.ppo.num_envs: Input should be less"),
        (lambda d: d["stages"]["ppo"].update(iterations=3.0),
         "stages.ppo.iterations: Input should be a valid int"),
        (lambda d: d.update(policy={"hidden_sizes": [10**9]}), "policy: .*hidden_sizes"),
        (lambda d: d.update(policy={"hidden_sizes": [60000, 60000]}), "parameters"),
        (lambda d: d.update(policy={"backbone": "transformer", "d_model": 8192}), "parameters"),
        (lambda d: d["stages"]["stage0"]["episodes"].update(open=10**9),
         "episode counts must be in"),
        (lambda d: d["safety"].update(backup_slack=math.inf), "safety.backup_slack"),
        (lambda d: d.update(device="gpu"), "device: Input should be 'cpu', 'cuda' or 'auto'"),
        (lambda d: d.update(device=True), "device: Input should be 'cpu', 'cuda' or 'auto'"),
        (lambda d: d.update(environment={"name": "mujoco_uav"}, device="cuda"),
         "device: .*cuda requested but the mujoco_uav simulator steps on cpu only"),
    ],
)
def test_invalid_values_are_named(tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    data = _smoke_dict()
    edit(data)
    with pytest.raises(SpecError, match=message):
        PreRegistration.from_yaml(_write(tmp_path, data))


def test_a_repeated_key_is_refused_with_its_line(tmp_path: Path) -> None:
    """PyYAML keeps the last of two equal keys silently; a spec that says two things is
    refused instead."""
    text = (CAMPAIGNS / "smoke.yaml").read_text()
    path = tmp_path / "twice.yaml"
    path.write_text(text + "\nseed: 7\n")
    with pytest.raises(SpecError, match=r"not valid YAML at line \d+.*duplicate key 'seed'"):
        PreRegistration.from_yaml(path)


def test_a_committed_artifact_with_exponent_floats_loads_back(tmp_path: Path) -> None:
    """JSON writes 1e-05 without a dot, which YAML 1.1 reads as a string: the loader reads
    YAML 1.2 floats, so a strict float field takes the committed artifact back."""
    data = _smoke_dict()
    data["gates"]["audit"]["action_tolerance"] = 1e-05
    spec = PreRegistration.from_mapping(data)
    path = tmp_path / "prereg.json"
    sha = spec.commit_to_artifact(path)
    assert "1e-05" in path.read_text()
    assert PreRegistration.verify(path, sha) == spec


_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**80), max_value=2**80),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
    st.lists(st.integers(min_value=-(2**40), max_value=2**40), max_size=4),
    st.dictionaries(st.text(max_size=6), st.floats(allow_nan=True), max_size=3),
)


def _paths(data: object, prefix: tuple[object, ...] = ()) -> list[tuple[object, ...]]:
    if isinstance(data, dict):
        out: list[tuple[object, ...]] = []
        for key, value in data.items():
            out.append((*prefix, key))
            out.extend(_paths(value, (*prefix, key)))
        return out
    return []


_SMOKE_PATHS = _paths(yaml.safe_load((CAMPAIGNS / "smoke.yaml").read_text()))


@settings(max_examples=examples(300), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path=st.sampled_from(_SMOKE_PATHS), value=_VALUES, extra=st.sampled_from(_SMOKE_PATHS),
       extra_value=_VALUES)
def test_the_loader_fuzzed_over_field_values(path: tuple[object, ...], value: object,
                                             extra: tuple[object, ...],
                                             extra_value: object) -> None:
    """Any value in any field (two at a time), through YAML: a spec or one SpecError, never
    a traceback, and an accepted spec stays inside every bound."""
    data = _smoke_dict()
    for where, new in ((path, value), (extra, extra_value)):
        node = data
        for key in where[:-1]:
            node = node.get(key) if isinstance(node, dict) else None
        if isinstance(node, dict):  # not replaced by the first edit
            node[where[-1]] = new
    try:
        text = yaml.safe_dump(data)
    except yaml.YAMLError:
        return
    try:
        spec = PreRegistration.from_mapping(yaml.load(text, Loader=yaml.SafeLoader))
    except SpecError as err:
        assert "\n" not in str(err)
        return
    assert 0 <= spec.seed <= MAX_SEED
    assert spec.curriculum.total_attempts <= MAX_ATTEMPTS
    assert spec.policy.parameter_estimate() <= MAX_PARAMETERS
    assert all(math.isfinite(v) for v in spec.curriculum.attempts.values())


@settings(max_examples=examples(300), deadline=None)
@given(text=st.text(max_size=200))
def test_the_loader_fuzzed_over_yaml_documents(tmp_path_factory: pytest.TempPathFactory,
                                              text: str) -> None:
    """Any text as a spec file: a spec or one SpecError, never a traceback."""
    path = tmp_path_factory.mktemp("fuzz") / "spec.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        PreRegistration.from_yaml(path)
    except SpecError as err:
        assert "\n" not in str(err)


# -- one configuration (#21): the layout, its migration, and edits named by section ----------
OLD_SMOKE = Path(__file__).resolve().parent / "data" / "smoke-before-21.yaml"


def test_a_spec_in_the_old_layout_says_what_moved_where() -> None:
    with pytest.raises(SpecError) as err:
        PreRegistration.from_yaml(OLD_SMOKE)
    message = str(err.value)
    assert "\n" not in message and "prereg migrate" in message
    for moved in ("environment: toy2d -> environment: {name: toy2d}",
                  "bc -> stages.bc (its max_val_loss, plateau_window", "-> gates.bc",
                  "ppo -> stages.ppo", "audit -> gates.audit",
                  "policy.gru_layers / policy.transformer_layers -> policy.num_layers"):
        assert moved in message


def test_migrating_the_old_layout_keeps_every_value() -> None:
    """The old smoke spec, migrated, is today's smoke spec: same settings, same hash."""
    migrated = PreRegistration.from_mapping(migrate_layout(yaml.safe_load(OLD_SMOKE.read_text())))
    assert migrated == _smoke()
    assert migrated.sha256() == _smoke().sha256()
    assert migrate_layout(_smoke_dict()) == _smoke_dict()  # the current layout is left alone


def test_a_setting_has_one_definition() -> None:
    """Each stage section is the library's own settings model (not a copy of its fields)."""
    spec = _smoke()
    assert type(spec.stages.bc) is BCConfig and type(spec.stages.ppo) is PPOConfig
    assert type(spec.stages.critic) is CriticConfig and type(spec.stages.dagger) is DAggerConfig
    assert type(spec.stages.stage0) is Stage0Config
    assert type(spec.environment.scene) is SceneConfig  # type: ignore[union-attr]
    assert type(spec.policy) is NetworkSettings  # PolicyConfig's own fields, less the env's
    assert set(NetworkSettings.model_fields) < set(PolicyConfig.model_fields)
    # defaults come from the model: a spec that omits a setting commits the model's default
    data = _smoke_dict()
    del data["stages"]["ppo"]["learning_rate"]
    assert PreRegistration.from_mapping(data).stages.ppo.learning_rate == \
        PPOConfig().learning_rate
    # the committed JSON writes out every setting, defaults included
    committed = json.loads(spec.canonical_json())
    assert set(committed["stages"]["ppo"]) == set(PPOConfig.model_fields)
    assert set(committed["environment"]["scene"]) == set(SceneConfig.model_fields)


@pytest.mark.parametrize(
    ("section", "edit", "field"),
    [
        ("environment", lambda d: d["environment"]["scene"].update(robot_radius=0.12),
         "environment.scene.robot_radius: 0.1 -> 0.12"),
        ("environment", lambda d: d["environment"].update(perception_noise=0.01),
         "environment.perception_noise: 0.0 -> 0.01"),
        ("safety", lambda d: d["safety"].update(gamma=0.3), "safety.gamma: 0.25 -> 0.3"),
        ("stages", lambda d: d["stages"]["bc"].update(learning_rate=0.002),
         "stages.bc.learning_rate: 0.001 -> 0.002"),
        ("stages", lambda d: d["stages"]["stage0"]["episodes"].update(open=50),
         "stages.stage0.episodes.open: 100 -> 50"),
        ("gates", lambda d: d["gates"]["ppo"].update(max_approx_kl=10.0),
         "gates.ppo.max_approx_kl: 0.05 -> 10.0"),
        ("policy", lambda d: d["policy"].update(hidden_sizes=[64, 64]),
         "policy.hidden_sizes: [128, 128] -> [64, 64]"),
        ("curriculum", lambda d: d["curriculum"].update(total_attempts=3000),
         "curriculum.total_attempts: 2000 -> 3000"),
        ("device", lambda d: d.update(device="auto"), "device: 'cpu' -> 'auto'"),
    ],
)
def test_an_edit_after_commit_is_named_by_field(tmp_path: Path, section: str, edit,  # type: ignore[no-untyped-def]
                                                field: str) -> None:
    committed = tmp_path / "prereg.json"
    sha = _smoke().commit_to_artifact(committed)
    data = _smoke_dict()
    edit(data)
    edited = _write(tmp_path, data)
    with pytest.raises(SpecMismatchError, match="edited after commit"):
        PreRegistration.verify(edited, sha)
    with pytest.raises(SpecMismatchError) as err:
        PreRegistration.verify_against(edited, committed)
    assert str(err.value).endswith(f"changed since commit: {field}"), (section, str(err.value))


# -- device (#23): where the stages compute ------------------------------------------------
def test_device_is_cpu_by_default_and_a_cpu_spec_hashes_as_before(tmp_path: Path) -> None:
    """``device: cpu`` (the default) is left out of the committed JSON, so every spec written
    before the field existed keeps its hash; ``auto`` and ``cuda`` are committed, each its own
    hash."""
    smoke = _smoke()
    assert smoke.device == "cpu" and "device" not in json.loads(smoke.canonical_json())
    hashes = {}
    for device in ("cpu", "auto", "cuda"):
        spec = PreRegistration.from_mapping({**_smoke_dict(), "device": device})
        assert spec.device == device
        sha = spec.commit_to_artifact(tmp_path / f"{device}.json")
        assert PreRegistration.verify(tmp_path / f"{device}.json", sha).device == device
        hashes[device] = sha
    assert hashes["cpu"] == smoke.sha256()
    assert len(set(hashes.values())) == 3
    assert json.loads((tmp_path / "auto.json").read_text())["device"] == "auto"


def test_a_spec_resolves_its_device_on_this_machine(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert _smoke().compute_device() == torch.device("cpu")
    auto = PreRegistration.from_mapping({**_smoke_dict(), "device": "auto"})
    assert auto.compute_device() == torch.device("cpu")
    # a spec for a GPU machine loads and verifies anywhere; a stage refuses it in one line
    cuda = PreRegistration.from_mapping({**_smoke_dict(), "device": "cuda"})
    with pytest.raises(SpecError) as err:
        cuda.compute_device()
    assert str(err.value) == ("campaign 'smoke': device: cuda requested but "
                              "torch.cuda.is_available() is False")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert auto.compute_device() == cuda.compute_device() == torch.device("cuda")
    uav = PreRegistration.from_yaml(CAMPAIGNS / "mujoco-smoke.yaml")
    uav_auto = PreRegistration.from_mapping({**uav.model_dump(mode="json"), "device": "auto"})
    assert uav_auto.compute_device() == torch.device("cpu")  # CPU physics: the run stays there


def test_the_gpu_campaign_asks_for_auto() -> None:
    assert PreRegistration.from_yaml(CAMPAIGNS / "substitution-paper.yaml").device == "auto"
