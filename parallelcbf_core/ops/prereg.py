"""Pre-registration: a campaign's predictions and pass criteria, committed before any data exists.

A ``PreRegistration`` is the only source of thresholds in the pipeline: watchdogs and gates are
built from it (``DefaultWatchdogRegistry.from_preregistration``), never from code constants, so
a run can be audited against what was promised. Committing writes its canonical JSON atomically
and returns the SHA-256; every later stage verifies the spec it runs against that hash.

The hash covers the spec's content, not its formatting: ``sha256()`` is the SHA-256 of the
canonical JSON (sorted keys, no whitespace, plus a newline), which is exactly the committed
artifact's bytes. Reformatting a YAML file or editing a comment keeps the hash; changing any
value, threshold or seed changes it.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import torch
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_serializer,
    model_validator,
)

from parallelcbf_core.algorithms.bc import BCConfig
from parallelcbf_core.algorithms.critic import CriticConfig
from parallelcbf_core.algorithms.dagger import DAggerConfig
from parallelcbf_core.algorithms.policies import BACKBONES, NetworkSettings
from parallelcbf_core.algorithms.ppo import PPOConfig
from parallelcbf_core.data.integrity import atomic_write_text, canonical_json, sha256_bytes
from parallelcbf_core.device import DeviceSetting, compute_device
from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.envs.settings import DEVICE_TYPES, ENVIRONMENTS, EnvironmentSpec
from parallelcbf_core.evaluation import Stage0Config
from parallelcbf_core.limits import (
    MAX_ATTEMPTS,
    MAX_EPISODES,
    MAX_EPOCHS,
    MAX_SEED,
    MAX_SHARD_ATTEMPTS,
    MAX_STEPS,
)
from parallelcbf_core.ops.safety_spec import SafetySpec, describe_error
from parallelcbf_core.settings import Settings

Op = Literal["<=", ">=", "<", ">", "=="]
#: the training stages whose settings the spec's ``stages`` holds, in pipeline order
TRAINING_STAGES = ("bc", "dagger", "critic", "ppo", "stage0")
#: gate stages, in pipeline order
STAGES = ("collection", "audit", "bc", "dagger", "critic", "ppo", "stage0")


class SpecError(ValueError):
    """A campaign spec that cannot be used: unreadable, malformed or invalid (names the field).
    The message is one line (whitespace, newlines from YAML's messages included, collapsed)."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


class SpecMismatchError(SpecError):
    """A spec whose content no longer matches its committed SHA-256."""


_Section = Settings


class Curriculum(_Section):
    """How many collection attempts the campaign makes, and how they split over scenes."""

    total_attempts: int = Field(
        gt=0, le=MAX_ATTEMPTS, description="episodes attempted by the scripted teacher"
    )
    attempts: dict[str, float] = Field(description="fraction of attempts per scene bucket")
    shard_attempts: int = Field(
        default=1000, gt=0, le=MAX_SHARD_ATTEMPTS,
        description="attempts per collection task (one Parquet shard)"
    )

    @model_validator(mode="after")
    def _check(self) -> Curriculum:
        unknown = sorted(set(self.attempts) - set(SCENES))
        if unknown:
            raise ValueError(f"unknown scene bucket(s) {unknown}; expected some of {SCENES}")
        if any(not (0.0 <= w <= 1.0) for w in self.attempts.values()):
            raise ValueError("every attempt fraction must be in [0, 1]")
        total = sum(self.attempts.values())
        if not math.isclose(total, 1.0, abs_tol=1e-6):
            raise ValueError(f"attempt fractions must sum to 1, got {total:.6g}")
        return self

    def bucket_attempts(self) -> dict[str, int]:
        """Integer attempts per bucket summing to ``total_attempts`` (largest remainder)."""
        exact = {b: w * self.total_attempts for b, w in self.attempts.items() if w > 0}
        counts = {b: math.floor(x) for b, x in exact.items()}
        short = self.total_attempts - sum(counts.values())
        for b in sorted(exact, key=lambda b: (counts[b] - exact[b], SCENES.index(b)))[:short]:
            counts[b] += 1
        return {b: counts[b] for b in SCENES if b in counts}


class YieldPrediction(_Section):
    """Predicted fraction of attempts the teacher completes (accepted episodes) per bucket."""

    per_bucket: dict[str, float] = Field(description="predicted yield in [0, 1] per bucket")
    tolerance_pp: float = Field(
        gt=0, le=100, description="allowed |observed - predicted| in percentage points"
    )

    @model_validator(mode="after")
    def _check(self) -> YieldPrediction:
        unknown = sorted(set(self.per_bucket) - set(SCENES))
        if unknown:
            raise ValueError(f"unknown scene bucket(s) {unknown}; expected some of {SCENES}")
        if any(not (0.0 <= y <= 1.0) for y in self.per_bucket.values()):
            raise ValueError("every predicted yield must be in [0, 1]")
        return self


class AuditThresholds(_Section):
    """What ``DatasetAudit`` accepts. Each field belongs to exactly one named check."""

    max_nonfinite: int = Field(
        default=0, ge=0, le=MAX_EPISODES, description="NaN/inf values allowed"
    )
    action_limit: float = Field(default=1.0, gt=0, description="actuator box |a_i| <= limit")
    action_tolerance: float = Field(default=1e-5, ge=0, description="slack on the box")
    scene_tolerance: float = Field(
        default=0.02, ge=0, le=1,
        description="allowed |observed - spec| attempt fraction per bucket",
    )
    min_action_std: float = Field(
        default=0.05, ge=0, description="every action dimension's std must exceed this"
    )
    max_abs_action_mean: float = Field(
        default=0.5, ge=0, description="every action dimension's |mean| must stay below this"
    )
    min_episode_length: int = Field(
        default=2, ge=1, le=MAX_STEPS, description="shortest plausible episode"
    )
    max_episode_length: int = Field(
        default=200, ge=1, le=MAX_STEPS, description="longest possible episode"
    )
    length_outlier_z: float = Field(
        default=6.0, gt=0, description="episodes whose length z-score exceeds this are outliers"
    )
    max_length_outlier_fraction: float = Field(
        default=0.01, ge=0, le=1, description="fraction of outlier episodes tolerated"
    )


class BCGates(_Section):
    """What behaviour cloning's monitors and gate read (``gates.bc``)."""

    max_val_loss: float = Field(gt=0, description="gate: best validation loss at most this")
    plateau_window: int = Field(
        default=5, ge=1, le=MAX_EPOCHS,
        description="epochs without improvement before a plateau halts")
    plateau_min_delta: float = Field(
        default=1e-4, ge=0, description="smallest val-loss drop that counts as improvement")
    max_train_val_ratio: float = Field(
        default=1.5, gt=1, description="halt when val_loss / train_loss exceeds this (overfit)")


class DAggerGates(_Section):
    """What DAgger's monitors and gate read (``gates.dagger``)."""

    min_success_rate: float = Field(ge=0, le=1, description="gate: learner success rate")
    max_train_val_ratio: float = Field(
        default=3.0, gt=1,
        description="retraining halts when val/train loss exceeds this (the aggregated data "
        "holds the learner's harder states, so it sits above plain BC's)",
    )


class CriticGates(_Section):
    """The critic warmup's gate (``gates.critic``)."""

    min_explained_variance: float = Field(le=1, description="gate: explained variance")


class PPOGates(_Section):
    """PPO's per-iteration monitors and gate (``gates.ppo``)."""

    max_approx_kl: float = Field(gt=0, description="halt when approx KL exceeds this")
    max_clip_fraction: float = Field(gt=0, le=1, description="halt when clip fraction exceeds")
    max_collisions: int = Field(
        default=0, ge=0, le=MAX_EPISODES, description="collisions allowed (must stay 0)")
    min_success_rate: float = Field(ge=0, le=1, description="gate: final success rate")


class Stage0Gates(_Section):
    """Stage-0's gate (``gates.stage0``)."""

    min_success_rate: float = Field(ge=0, le=1, description="gate: success over gated episodes")
    max_collisions: int = Field(
        default=0, ge=0, le=MAX_EPISODES,
        description="gate: collisions allowed, over gated and reported episodes")
    max_out_of_arena: int = Field(
        default=0, ge=0, le=MAX_EPISODES,
        description="gate: exits allowed, over gated and reported episodes")


class Stages(_Section):
    """Every training stage's settings: each the library's own settings model, the one the
    stage's class takes (``stages.<stage>``)."""

    bc: BCConfig = Field(default=BCConfig(),
                         description="behaviour cloning (and DAgger's retraining)")
    dagger: DAggerConfig | None = Field(default=None, description="DAgger (None: skipped)")
    critic: CriticConfig = Field(default=CriticConfig(), description="critic warmup")
    ppo: PPOConfig = Field(default=PPOConfig(), description="KL-anchored PPO")
    stage0: Stage0Config = Field(description="the final evaluation")


class Gates(_Section):
    """Every threshold a watchdog or a gate reads, kept apart from the settings
    (``gates.<stage>``)."""

    audit: AuditThresholds = Field(default=AuditThresholds(), description="the dataset audit")
    bc: BCGates
    dagger: DAggerGates | None = None
    critic: CriticGates
    ppo: PPOGates
    stage0: Stage0Gates


class Substitution(_Section):
    """A controlled backbone substitution (``substitution``; the substitution flow): one
    collection, then behaviour cloning with each backbone in ``backbones`` under the identical
    ``stages.bc`` settings, seed and dataset, then each one's Stage-0. The environment, the
    filter and every gate stay the spec's own, shared by all of them.

    Each backbone's network is ``policy`` with its ``backbone`` set to that one and its
    ``policies.<backbone>`` overrides applied (sizes only: ``{d_model: 256, num_layers: 4}``),
    validated as ``NetworkSettings`` (``PreRegistration.backbone_policy``)."""

    backbones: tuple[str, ...] = Field(
        min_length=1, description="the backbones trained, in order (each one of BACKBONES, "
                                  "no repeats)")
    policies: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description="per backbone, the policy fields that differ from the spec's `policy` "
                    "(any NetworkSettings field but backbone)")

    @field_validator("backbones", mode="before")
    @classmethod
    def _listed(cls, value: Any) -> Any:
        return tuple(value) if isinstance(value, list) else value

    @field_validator("backbones")
    @classmethod
    def _known(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [b for b in value if b not in BACKBONES]
        if unknown:
            raise ValueError(f"unknown backbone(s) {unknown}; expected some of {list(BACKBONES)}")
        repeated = sorted({b for b in value if value.count(b) > 1})
        if repeated:
            raise ValueError(f"backbone(s) {repeated} listed more than once")
        return value

    @field_validator("policies")
    @classmethod
    def _check_policies(cls, value: dict[str, dict[str, Any]],
                        info: ValidationInfo) -> dict[str, dict[str, Any]]:
        listed = info.data.get("backbones")
        if listed is None:  # backbones itself failed: its own error says why
            return value
        unlisted = sorted(set(value) - set(listed))
        if unlisted:
            raise ValueError(f"override(s) for {unlisted}, which backbones does not list "
                             f"({list(listed)})")
        fields = set(NetworkSettings.model_fields) - {"backbone"}
        for backbone, overrides in value.items():
            wrong = sorted(set(overrides) - fields)
            if wrong:
                raise ValueError(f"{backbone}: unknown policy field(s) {wrong}; expected some "
                                 f"of {sorted(fields)} (backbones sets the backbone)")
        return value


class Criterion(BaseModel):
    """One pass/fail comparison: ``metric op threshold``."""

    model_config = ConfigDict(frozen=True)

    stage: str
    name: str
    metric: str
    op: Op
    threshold: float


class CriterionResult(BaseModel):
    """A criterion evaluated on observed metrics. A missing or NaN value fails (fail closed)."""

    model_config = ConfigDict(frozen=True)

    criterion: Criterion
    value: float | None
    passed: bool
    reason: str


class CriteriaReport(BaseModel):
    """Per-criterion verdicts of one evaluation; ``passed`` only if every criterion passed."""

    model_config = ConfigDict(frozen=True)

    results: list[CriterionResult]

    @property
    def passed(self) -> bool:
        return all(r.passed for r in self.results)

    @property
    def failures(self) -> list[CriterionResult]:
        return [r for r in self.results if not r.passed]


def compare(value: float, op: Op, threshold: float) -> bool:
    """``value op threshold``; False for NaN (every comparison with NaN is False except !=)."""
    if op == "<=":
        return value <= threshold
    if op == ">=":
        return value >= threshold
    if op == "<":
        return value < threshold
    if op == ">":
        return value > threshold
    return value == threshold


def check_criterion(criterion: Criterion, metrics: Mapping[str, float]) -> CriterionResult:
    """Evaluate one criterion, failing closed on a missing, non-numeric or NaN metric."""
    raw = metrics.get(criterion.metric)
    if raw is None:
        return CriterionResult(
            criterion=criterion, value=None, passed=False,
            reason=f"metric {criterion.metric!r} is missing (fail closed)",
        )
    try:
        value = float(raw)
    except (TypeError, ValueError):
        return CriterionResult(
            criterion=criterion, value=None, passed=False,
            reason=f"metric {criterion.metric!r} is not a number: {raw!r} (fail closed)",
        )
    if math.isnan(value):
        return CriterionResult(
            criterion=criterion, value=None, passed=False,
            reason=f"metric {criterion.metric!r} is NaN (fail closed)",
        )
    passed = compare(value, criterion.op, criterion.threshold)
    verdict = "holds" if passed else "violated"
    return CriterionResult(
        criterion=criterion, value=value, passed=passed,
        reason=f"{criterion.metric} = {value:.6g} {criterion.op} "
        f"{criterion.threshold:.6g} {verdict}",
    )


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a mapping with a repeated key (PyYAML keeps the last
    one silently: a spec that says two things would commit one of them)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {key!r}", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


# YAML 1.2's floats: PyYAML (YAML 1.1) reads ``1e-05`` (how JSON writes small floats, so the
# committed artifacts hold it) and ``1e12`` as strings, which a strict float field refuses
_UniqueKeyLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""", re.VERBOSE),
    list("-+0123456789."),
)


def _describe(error: Any) -> tuple[str, str]:
    """``(dotted field, message)`` of one validation error."""
    loc = tuple(error["loc"])
    safety = describe_error(loc, error["type"], error["msg"], error.get("ctx"))
    if safety is not None:
        return safety
    if loc[:1] == ("environment",):
        if len(loc) == 1 and error["type"] == "union_tag_not_found":
            return "environment.name", f"missing; name the simulator, one of {ENVIRONMENTS}"
        if len(loc) == 1 and error["type"] == "union_tag_invalid":
            return "environment.name", (f"unknown simulator {(error.get('ctx') or {}).get('tag')!r}"
                                        f"; expected one of {ENVIRONMENTS}")
        if len(loc) > 1 and loc[1] in ENVIRONMENTS:
            loc = (loc[0], *loc[2:])
    if not loc and error["type"] == "value_error":  # a cross-field check that names its field
        message = str(error["msg"]).removeprefix("Value error, ")
        named, sep, rest = message.partition(": ")
        if sep and re.fullmatch(r"[a-z_][a-z0-9_]*(\.[a-z0-9_]+)+", named):
            return named, rest
    return ".".join(str(p) for p in loc) or "(top level)", error["msg"]


#: per training stage, the model its thresholds moved to (the layout before #21 mixed them in)
GATE_MODELS: dict[str, type[Settings]] = {
    "bc": BCGates, "dagger": DAggerGates, "critic": CriticGates, "ppo": PPOGates,
    "stage0": Stage0Gates,
}
#: the top-level sections of the layout before #21 that moved
_OLD_SECTIONS = ("audit", *TRAINING_STAGES)
#: the start of the error a spec in the old layout gets
LAYOUT_HINT = ("this spec has the layout before one-configuration (#21); "
               "`parallelcbf prereg migrate FILE` rewrites it")


def old_layout(data: Mapping[str, Any]) -> str:
    """What moved, for a spec in the layout before #21 (``""`` for the current layout)."""
    moves: list[str] = []
    if isinstance(data.get("environment"), str):
        env = data["environment"]
        moves.append(f"environment: {env} -> environment: {{name: {env}}}")
    for stage in TRAINING_STAGES:
        if stage in data:
            fields = ", ".join(GATE_MODELS[stage].model_fields)
            moves.append(f"{stage} -> stages.{stage} (its {fields} -> gates.{stage})")
    if "audit" in data:
        moves.append("audit -> gates.audit")
    policy = data.get("policy")
    if isinstance(policy, Mapping) and ({"gru_layers", "transformer_layers"} & set(policy)):
        moves.append("policy.gru_layers / policy.transformer_layers -> policy.num_layers (the "
                     "backbone's)")
    if isinstance(data.get("stage0"), Mapping) and "seed_offset" in data["stage0"]:
        moves.append("stage0.seed_offset removed (Stage-0's seeds derive from seed)")
    return "; ".join(moves)


def migrate_layout(data: Mapping[str, Any]) -> dict[str, Any]:
    """A spec in the layout before #21 rewritten in the current one, values unchanged (the
    stages' settings to ``stages``, their thresholds and ``audit`` to ``gates``, the
    environment's name to ``environment.name``, the backbone's layer count to
    ``policy.num_layers``; ``stage0.seed_offset`` is dropped). A spec in the current layout
    comes back as it is."""
    if not old_layout(data):
        return dict(data)
    order = ("name", "seed", "description", "environment", "safety", "curriculum",
             "predicted_yield", "policy", "stages", "gates")
    env = data.get("environment", "toy2d")
    stages: dict[str, Any] = {}
    gates: dict[str, Any] = {}
    if "audit" in data:
        gates["audit"] = data["audit"]
    for stage in TRAINING_STAGES:
        section = data.get(stage)
        if not isinstance(section, Mapping):
            continue
        fields = GATE_MODELS[stage].model_fields
        gates[stage] = {k: v for k, v in section.items() if k in fields}
        stages[stage] = {k: v for k, v in section.items()
                         if k not in fields and k != "seed_offset"}
    rest = {k: v for k, v in data.items() if k not in (*_OLD_SECTIONS, "environment")}
    policy = rest.get("policy")
    if isinstance(policy, Mapping) and ({"gru_layers", "transformer_layers"} & set(policy)):
        layers = policy.get("gru_layers" if policy.get("backbone") == "gru"
                            else "transformer_layers")
        rest["policy"] = {**{k: v for k, v in policy.items()
                             if k not in ("gru_layers", "transformer_layers")},
                          **({"num_layers": layers} if layers is not None else {})}
    out = {**rest, "environment": {"name": env} if isinstance(env, str) else env,
           "stages": stages, "gates": gates}
    return {k: out[k] for k in sorted(out, key=lambda k: order.index(k) if k in order else -1)}


def _changes(before: Any, after: Any, at: str) -> list[str]:
    if isinstance(before, dict) and isinstance(after, dict):
        keys = [*before, *(k for k in after if k not in before)]
        return [c for k in keys
                for c in _changes(before.get(k), after.get(k), f"{at}.{k}" if at else str(k))]
    return [] if before == after else [f"{at or '(top level)'}: {before!r} -> {after!r}"]


class PreRegistration(_Section):
    """A campaign spec: the only configuration of a run. What is collected (``curriculum``), in
    which environment (``environment``: the simulator and every scene setting), with which
    safety filter (``safety``: ``safety_spec.build_filter(spec.safety)`` is the filter of every
    stage), with which policy and stage settings (``policy``, ``stages``: each the library's own
    settings model), what is predicted (``predicted_yield``) and every threshold a watchdog or
    gate reads (``gates``, kept apart from the settings)."""

    name: str = Field(min_length=1, pattern=r"^[a-z0-9][a-z0-9-]*$", description="campaign id")
    seed: int = Field(ge=0, le=MAX_SEED, description="root seed; every task's seed derives from "
                      "it (seeding.derive_seed)")
    description: str = ""
    #: the simulator and its settings (``envs.factory.environment(spec.environment)``)
    environment: EnvironmentSpec
    #: where every stage computes (``parallelcbf_core.device``): ``cpu`` (the default; a spec
    #: that says so hashes as one written before the field existed), ``cuda`` or ``auto``;
    #: resolved where a stage runs (``compute_device``), recorded with what it produced
    device: DeviceSetting = Field(
        default="cpu", description="where the stages compute: cpu, cuda, or auto (cuda when "
                                   "torch.cuda.is_available(), else cpu)")
    #: the safety filter every stage runs with (``safety_spec.build_filter``)
    safety: SafetySpec
    curriculum: Curriculum
    predicted_yield: YieldPrediction
    policy: NetworkSettings = NetworkSettings()
    stages: Stages
    gates: Gates
    #: a backbone-substitution experiment (the substitution flow); None: none. A spec without
    #: one hashes as it did before the field existed (``canonical_json`` leaves it out)
    substitution: Substitution | None = None

    @field_validator("device")
    @classmethod
    def _device_fits_the_simulator(cls, value: str, info: ValidationInfo) -> str:
        env = info.data.get("environment")
        if env is None:  # the environment itself failed: its own error says why
            return value
        supported = DEVICE_TYPES[env.name]
        if value not in ("cpu", "auto") and value not in supported:
            raise ValueError(f"{value} requested but the {env.name} simulator steps on "
                             f"{'/'.join(supported)} only (mujoco.batch physics); use cpu, or "
                             "auto (which keeps it on the CPU)")
        return value

    @model_validator(mode="after")
    def _check(self) -> PreRegistration:
        buckets = {b for b, w in self.curriculum.attempts.items() if w > 0}
        missing = sorted(buckets - set(self.predicted_yield.per_bucket))
        if missing:
            raise ValueError(f"predicted_yield.per_bucket lacks attempted bucket(s) {missing}")
        if (self.stages.dagger is None) != (self.gates.dagger is None):
            raise ValueError("stages.dagger and gates.dagger go together: give both or neither")
        if self.substitution is not None:
            for backbone in self.substitution.backbones:
                self.backbone_policy(backbone)  # each backbone's network settings validate
        return self

    @model_serializer(mode="wrap")
    def _without_unset_sections(self, handler: SerializerFunctionWrapHandler) -> Any:
        """The dump leaves out an unset ``substitution`` and the default ``device: cpu``: a spec
        that does not use a setting added to the format later hashes as it did before the
        setting existed."""
        data = handler(self)
        if isinstance(data, dict) and data.get("substitution") is None:
            data.pop("substitution", None)
        if isinstance(data, dict) and data.get("device") == "cpu":
            data.pop("device", None)
        return data

    def compute_device(self) -> torch.device:
        """Where this spec's stages compute on this machine (``device`` resolved by
        ``parallelcbf_core.device.compute_device`` for the spec's simulator). ``SpecError``
        (one line) for ``device: cuda`` on a machine without CUDA: ``device: cuda requested
        but torch.cuda.is_available() is False``."""
        try:
            return compute_device(self.device, DEVICE_TYPES[self.environment.name])
        except ValueError as err:
            raise SpecError(f"campaign {self.name!r}: {err}") from None

    def backbone_policy(self, backbone: str) -> NetworkSettings:
        """The network of ``backbone`` in this spec's substitution: ``policy`` with that backbone
        and its ``substitution.policies`` overrides. ``ValueError`` naming the field (one line)
        when the combination is invalid or the backbone is not in the substitution."""
        if self.substitution is None or backbone not in self.substitution.backbones:
            listed = list(self.substitution.backbones) if self.substitution else []
            raise ValueError(f"substitution.backbones: {backbone!r} is not listed ({listed})")
        overrides = self.substitution.policies.get(backbone, {})
        try:
            return NetworkSettings.model_validate(
                {**self.policy.model_dump(), "backbone": backbone, **overrides})
        except ValidationError as err:
            problems = "; ".join(
                ".".join(str(p) for p in e["loc"]) + ": " * bool(e["loc"])
                + e["msg"].removeprefix("Value error, ") for e in err.errors())
            raise ValueError(f"substitution.policies.{backbone}: {problems}") from None

    # -- loading and hashing ------------------------------------------------------------
    @classmethod
    def from_mapping(cls, data: Any, source: str = "spec") -> PreRegistration:
        """Validate a parsed spec; errors name every offending field."""
        if not isinstance(data, Mapping):
            raise SpecError(
                f"{source}: expected a mapping at the top level, got {type(data).__name__}"
            )
        moved = old_layout(data)
        if moved:
            raise SpecError(f"{source}: {LAYOUT_HINT}: {moved}")
        try:
            return cls.model_validate(data)
        except ValidationError as err:
            problems = "; ".join(
                f"{field}: {message}" for field, message in map(_describe, err.errors())
            )
            raise SpecError(f"{source}: invalid campaign spec: {problems}") from None

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str]) -> PreRegistration:
        """Load a spec from YAML (or JSON, a subset of YAML)."""
        source = Path(path)
        try:
            text = source.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise SpecError(f"{source}: no such campaign spec file") from None
        except (IsADirectoryError, PermissionError, UnicodeDecodeError) as err:
            raise SpecError(f"{source}: cannot read the campaign spec: {err}") from None
        try:
            data = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader
        except yaml.YAMLError as err:
            where = getattr(err, "problem_mark", None)
            at = f" at line {where.line + 1}, column {where.column + 1}" if where else ""
            problem = getattr(err, "problem", None) or str(err)
            raise SpecError(f"{source}: not valid YAML{at}: {problem}") from None
        return cls.from_mapping(data, source=str(source))

    def canonical_json(self) -> str:
        """The spec's canonical JSON (the committed artifact's content, minus the newline)."""
        return canonical_json(self.model_dump(mode="json"))

    def sha256(self) -> str:
        """SHA-256 of the committed artifact's bytes."""
        return sha256_bytes((self.canonical_json() + "\n").encode("utf-8"))

    def commit_to_artifact(self, path: str | os.PathLike[str]) -> str:
        """Write the canonical JSON atomically to ``path``; returns its SHA-256."""
        return atomic_write_text(path, self.canonical_json() + "\n")

    @classmethod
    def verify(cls, path: str | os.PathLike[str], sha256: str) -> PreRegistration:
        """Load the spec at ``path`` (YAML or a committed JSON artifact) and check its content
        hash; raises ``SpecMismatchError`` naming both hashes when it was edited."""
        expected = sha256.strip().lower()
        if len(expected) != 64 or any(c not in "0123456789abcdef" for c in expected):
            raise SpecError(f"expected a 64-hex-digit SHA-256, got {sha256!r}")
        spec = cls.from_yaml(path)
        actual = spec.sha256()
        if actual != expected:
            raise SpecMismatchError(
                f"{path}: the spec no longer matches its committed hash "
                f"(committed {expected}, now {actual}); it was edited after commit"
            )
        return spec

    def changes(self, committed: PreRegistration) -> list[str]:
        """The settings in which this spec differs from ``committed``, one
        ``"field: committed -> now"`` each (dotted fields, in spec order; ``device`` as set,
        though its default is left out of the dump)."""
        def dump(spec: PreRegistration) -> dict[str, Any]:
            return {"device": spec.device, **spec.model_dump(mode="json")}

        return _changes(dump(committed), dump(self), "")

    @classmethod
    def verify_against(cls, path: str | os.PathLike[str],
                       committed: str | os.PathLike[str]) -> PreRegistration:
        """Load the spec at ``path`` and check it against the committed artifact ``committed``
        (its canonical JSON): ``SpecMismatchError`` naming every changed field."""
        spec = cls.from_yaml(path)
        before = cls.from_yaml(committed)
        if spec.sha256() != before.sha256():
            raise SpecMismatchError(
                f"{path}: the spec no longer matches its committed hash ({before.sha256()}): "
                f"changed since commit: {'; '.join(spec.changes(before))}")
        return spec

    # -- criteria -----------------------------------------------------------------------
    def criteria(self, stage: str) -> list[Criterion]:
        """The gate criteria of ``stage`` (one of ``STAGES``), thresholds from this spec only."""
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        out: list[Criterion] = []
        gates = self.gates

        def add(name: str, metric: str, op: Op, threshold: float) -> None:
            out.append(Criterion(stage=stage, name=name, metric=metric, op=op, threshold=threshold))

        if stage == "collection":
            tol = self.predicted_yield.tolerance_pp / 100.0
            for bucket in self.curriculum.bucket_attempts():
                predicted = self.predicted_yield.per_bucket[bucket]
                add(f"yield-{bucket}-low", f"yield/{bucket}", ">=", predicted - tol)
                add(f"yield-{bucket}-high", f"yield/{bucket}", "<=", predicted + tol)
        elif stage == "audit":
            add("audit-checks", "audit/failed_checks", "<=", 0)
        elif stage == "bc":
            add("bc-val-loss", "bc/val_loss", "<=", gates.bc.max_val_loss)
            add("bc-overfit", "bc/train_val_ratio", "<=", gates.bc.max_train_val_ratio)
        elif stage == "dagger":
            if self.stages.dagger is not None and gates.dagger is not None:
                add("dagger-success", "dagger/success_rate", ">=", gates.dagger.min_success_rate)
                add("dagger-rounds", "dagger/rounds", ">=", self.stages.dagger.rounds)
        elif stage == "critic":
            add(
                "critic-explained-variance", "critic/explained_variance", ">=",
                gates.critic.min_explained_variance,
            )
        elif stage == "ppo":
            add("ppo-success", "ppo/success_rate", ">=", gates.ppo.min_success_rate)
            add("ppo-collisions", "ppo/collisions", "<=", gates.ppo.max_collisions)
            # the per-iteration monitors (approx KL, clip fraction, collisions) all held
            add("ppo-monitors", "ppo/monitor_halts", "<=", 0)
        else:
            add("stage0-success", "stage0/success_rate", ">=", gates.stage0.min_success_rate)
            add("stage0-collisions", "stage0/collisions", "<=", gates.stage0.max_collisions)
            add("stage0-out-of-arena", "stage0/out_of_arena", "<=",
                gates.stage0.max_out_of_arena)
        return out

    def evaluate(self, metrics: Mapping[str, float], stage: str | None = None) -> CriteriaReport:
        """Per-criterion pass/fail of ``metrics`` against one stage's criteria, or every
        stage's when ``stage`` is None. Missing or NaN metrics fail."""
        stages = STAGES if stage is None else (stage,)
        return CriteriaReport(
            results=[check_criterion(c, metrics) for s in stages for c in self.criteria(s)]
        )
