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

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from parallelcbf_core.data.integrity import atomic_write_text, canonical_json, sha256_bytes
from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.limits import MAX_PARAMETERS, parameter_estimate
from parallelcbf_core.ops.safety_spec import SafetySpec, describe_error

Op = Literal["<=", ">=", "<", ">", "=="]
ENVIRONMENTS = ("toy2d", "mujoco_uav")
#: Upper bounds of the spec's counts and sizes: far above any campaign this project runs, low
#: enough that a typo cannot hang the planner or ask for more memory than a machine has.
MAX_SEED = 2**62  # seeds and offsets: their sums stay inside torch's 64-bit seeds
MAX_ATTEMPTS = 10**8
MAX_SHARD_ATTEMPTS = 10**6
MAX_ENVS = 2**20
MAX_STEPS = 10**6
MAX_EPOCHS = 10**5
MAX_ITERATIONS = 10**6
MAX_BATCH = 2**24
MAX_EPISODES = 10**7
MAX_WIDTH = 2**16
MAX_LAYERS = 64
#: gate stages, in pipeline order
STAGES = ("collection", "audit", "bc", "dagger", "critic", "ppo", "stage0")


class SpecError(ValueError):
    """A campaign spec that cannot be used: unreadable, malformed or invalid (names the field).
    The message is one line (whitespace, newlines from YAML's messages included, collapsed)."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


class SpecMismatchError(SpecError):
    """A spec whose content no longer matches its committed SHA-256."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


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


class PolicySpec(_Section):
    """The policy network. Swapping the backbone is a spec change only."""

    backbone: Literal["mlp", "gru", "transformer"] = Field(default="mlp", description="backbone")
    hidden_sizes: list[int] = Field(default=[128, 128], description="MLP trunk widths")
    hidden_size: int = Field(default=128, gt=0, le=MAX_WIDTH, description="GRU hidden size")
    gru_layers: int = Field(default=1, gt=0, le=MAX_LAYERS, description="GRU layers")
    transformer_layers: int = Field(
        default=2, gt=0, le=MAX_LAYERS, description="Transformer layers"
    )
    d_model: int = Field(default=64, gt=0, le=MAX_WIDTH, description="Transformer width")
    num_heads: int = Field(default=4, gt=0, le=MAX_WIDTH, description="Transformer attention heads")
    context: int = Field(
        default=16, gt=0, le=MAX_STEPS, description="Transformer attention window; GRU BPTT window"
    )
    init_log_std: float = Field(default=-1.0, description="initial log std of the Gaussian")

    @model_validator(mode="after")
    def _check(self) -> PolicySpec:
        if any(h <= 0 for h in self.hidden_sizes) or not self.hidden_sizes:
            raise ValueError("hidden_sizes must be a non-empty list of positive widths")
        if len(self.hidden_sizes) > MAX_LAYERS or max(self.hidden_sizes) > MAX_WIDTH:
            raise ValueError(f"hidden_sizes: at most {MAX_LAYERS} layers of at most "
                             f"{MAX_WIDTH} units")
        if self.parameter_estimate() > MAX_PARAMETERS:
            raise ValueError(f"the {self.backbone} network would have about "
                             f"{self.parameter_estimate():.3g} parameters, more than "
                             f"{MAX_PARAMETERS:.0e}: shrink its widths or layers")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model {self.d_model} must be divisible by num_heads "
                             f"{self.num_heads}")
        return self

    def parameter_estimate(self) -> int:
        """The weight count of the backbone's hidden layers (``policies.parameter_estimate``;
        the input and output layers, a few dozen units wide, add little)."""
        layers = self.gru_layers if self.backbone == "gru" else self.transformer_layers
        return parameter_estimate(self.backbone, self.hidden_sizes, self.hidden_size, layers,
                                  self.d_model)

    def network_config(self) -> dict[str, Any]:
        """The ``PolicyConfig`` fields this spec sets (obs/action dims come from the env)."""
        layers = self.gru_layers if self.backbone == "gru" else self.transformer_layers
        return {
            "backbone": self.backbone,
            "hidden_sizes": list(self.hidden_sizes),
            "hidden_size": self.hidden_size,
            "num_layers": layers,
            "d_model": self.d_model,
            "num_heads": self.num_heads,
            "context": 1 if self.backbone == "mlp" else self.context,
            "init_log_std": self.init_log_std,
        }


def _check_scenes(scenes: dict[str, float], what: str) -> None:
    unknown = sorted(set(scenes) - set(SCENES))
    if unknown:
        raise ValueError(f"{what}: unknown scene(s) {unknown}; expected some of {SCENES}")
    if any(w < 0 for w in scenes.values()) or sum(scenes.values()) <= 0:
        raise ValueError(f"{what}: weights must be non-negative and not all zero")


class BCCriteria(_Section):
    """Behaviour cloning: its settings, the per-epoch monitors and the gate."""

    max_val_loss: float = Field(gt=0, description="gate: best validation loss at most this")
    plateau_window: int = Field(
        default=5, ge=1, le=MAX_EPOCHS,
        description="epochs without improvement before a plateau halts"
    )
    plateau_min_delta: float = Field(
        default=1e-4, ge=0, description="smallest val-loss drop that counts as improvement"
    )
    max_train_val_ratio: float = Field(
        default=1.5, gt=1, description="halt when val_loss / train_loss exceeds this (overfit)"
    )
    epochs: int = Field(default=20, gt=0, le=MAX_EPOCHS, description="training epochs")
    batch_size: int = Field(default=256, gt=0, le=MAX_BATCH, description="windows per minibatch")
    learning_rate: float = Field(default=3e-4, gt=0, description="Adam learning rate")
    weight_decay: float = Field(default=0.0, ge=0, description="Adam weight decay")
    val_fraction: float = Field(default=0.1, gt=0, lt=1, description="episodes held out")
    window_budget: int = Field(
        default=65536, gt=0, le=MAX_BATCH, description="shuffle buffer, in windows"
    )
    grad_clip: float = Field(default=1.0, gt=0, description="gradient-norm clip")


class DAggerCriteria(_Section):
    """DAgger rounds: the learner drives, the teacher relabels; gated on closed-loop success."""

    min_success_rate: float = Field(ge=0, le=1, description="gate: learner success rate")
    rounds: int = Field(
        default=2, ge=0, le=MAX_ITERATIONS, description="rounds (0 disables DAgger)"
    )
    num_envs: int = Field(default=256, gt=0, le=MAX_ENVS, description="learner episodes per round")
    scenes: dict[str, float] = Field(
        default={"open": 0.3, "single": 0.4, "multi": 0.3}, description="scene weights"
    )
    epochs_per_round: int = Field(
        default=5, gt=0, le=MAX_EPOCHS, description="BC epochs after each round"
    )
    beta: float = Field(default=0.0, ge=0, le=1, description="probability the teacher drives")
    max_train_val_ratio: float = Field(
        default=3.0, gt=1,
        description="retraining halts when val/train loss exceeds this (the aggregated data "
        "holds the learner's harder states, so it sits above plain BC's)",
    )

    @model_validator(mode="after")
    def _check(self) -> DAggerCriteria:
        _check_scenes(self.scenes, "dagger.scenes")
        return self


class CriticCriteria(_Section):
    """Critic warmup on rollouts of the frozen BC policy; gated on explained variance."""

    min_explained_variance: float = Field(le=1, description="gate: explained variance")
    num_envs: int = Field(default=256, gt=0, le=MAX_ENVS, description="rollout envs")
    rollout_steps: int = Field(default=200, gt=0, le=MAX_STEPS, description="steps per rollout")
    iterations: int = Field(
        default=2, gt=0, le=MAX_ITERATIONS, description="rollout-and-fit rounds"
    )
    epochs: int = Field(default=10, gt=0, le=MAX_EPOCHS, description="fitting epochs per round")
    batch_size: int = Field(default=1024, gt=0, le=MAX_BATCH, description="minibatch size")
    learning_rate: float = Field(default=1e-3, gt=0, description="Adam learning rate")
    gamma: float = Field(default=0.99, gt=0, le=1, description="discount")
    gae_lambda: float = Field(default=0.95, ge=0, le=1, description="GAE lambda")
    scenes: dict[str, float] = Field(default={"open": 0.5, "single": 0.5},
                                     description="scene weights")

    @model_validator(mode="after")
    def _check(self) -> CriticCriteria:
        _check_scenes(self.scenes, "critic.scenes")
        return self


class PPOCriteria(_Section):
    """KL-anchored PPO: its settings, the per-iteration monitors and the gate."""

    max_approx_kl: float = Field(gt=0, description="halt when approx KL exceeds this")
    max_clip_fraction: float = Field(gt=0, le=1, description="halt when clip fraction exceeds")
    max_collisions: int = Field(
        default=0, ge=0, le=MAX_EPISODES, description="collisions allowed (must stay 0)"
    )
    min_success_rate: float = Field(ge=0, le=1, description="gate: final success rate")
    iterations: int = Field(default=10, gt=0, le=MAX_ITERATIONS, description="PPO iterations")
    num_envs: int = Field(default=256, gt=0, le=MAX_ENVS, description="rollout envs")
    rollout_steps: int = Field(default=64, gt=0, le=MAX_STEPS, description="steps per rollout")
    update_epochs: int = Field(default=4, gt=0, le=MAX_EPOCHS, description="epochs per iteration")
    num_minibatches: int = Field(default=4, gt=0, le=MAX_BATCH, description="minibatches per epoch")
    learning_rate: float = Field(default=1e-4, gt=0, description="Adam learning rate")
    gamma: float = Field(default=0.99, gt=0, le=1, description="discount")
    gae_lambda: float = Field(default=0.95, ge=0, le=1, description="GAE lambda")
    clip_coef: float = Field(default=0.2, gt=0, description="surrogate clip range")
    vf_coef: float = Field(default=0.5, ge=0, description="value-loss weight")
    ent_coef: float = Field(default=0.0, ge=0, description="entropy bonus weight")
    max_grad_norm: float = Field(default=0.5, gt=0, description="gradient-norm clip")
    beta_start: float = Field(default=1.0, ge=0, description="KL-to-BC weight at iteration 0")
    beta_end: float = Field(default=0.1, ge=0, description="KL-to-BC weight at the last")
    scenes: dict[str, float] = Field(default={"open": 0.5, "single": 0.5},
                                     description="scene weights (static: collisions must be 0)")

    @model_validator(mode="after")
    def _check(self) -> PPOCriteria:
        _check_scenes(self.scenes, "ppo.scenes")
        return self


class Stage0Criteria(_Section):
    """Stage-0 evaluation: the trained policy, filter in the loop, on fresh seeds."""

    episodes: dict[str, int] = Field(description="gated evaluation episodes per scene")
    report_episodes: dict[str, int] = Field(
        default={"multi": 100, "dynamic": 100}, description="evaluated and reported, not gated"
    )
    seed_offset: int = Field(
        default=1_000_003, ge=0, le=MAX_SEED,
        description="evaluation seed = campaign seed + this"
    )
    min_success_rate: float = Field(ge=0, le=1, description="gate: success over all episodes")
    max_collisions: int = Field(
        default=0, ge=0, le=MAX_EPISODES,
        description="gate: collisions allowed, over gated and reported episodes"
    )
    max_out_of_arena: int = Field(
        default=0, ge=0, le=MAX_EPISODES,
        description="gate: exits allowed, over gated and reported episodes"
    )

    @model_validator(mode="after")
    def _check(self) -> Stage0Criteria:
        for what, table in (("episodes", self.episodes), ("report_episodes",
                                                          self.report_episodes)):
            unknown = sorted(set(table) - set(SCENES))
            if unknown:
                raise ValueError(f"{what}: unknown scene(s) {unknown}; expected some of {SCENES}")
            if any(n < 0 or n > MAX_EPISODES for n in table.values()):
                raise ValueError(f"{what}: episode counts must be in [0, {MAX_EPISODES}]")
        if sum(self.episodes.values()) == 0:
            raise ValueError("episodes must be non-negative and not all zero")
        return self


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
    return ".".join(str(p) for p in loc) or "(top level)", error["msg"]


class PreRegistration(_Section):
    """A campaign spec: what is collected, with which safety filter (``safety``, required:
    ``safety_spec.build_filter(spec.safety)`` is the filter of every stage), what is
    predicted, and every pass criterion."""

    name: str = Field(min_length=1, pattern=r"^[a-z0-9][a-z0-9-]*$", description="campaign id")
    seed: int = Field(ge=0, le=MAX_SEED, description="root seed; every task's seed derives from it")
    environment: Literal["toy2d", "mujoco_uav"] = "toy2d"
    description: str = ""
    #: the safety filter every stage runs with (``safety_spec.build_filter``)
    safety: SafetySpec
    curriculum: Curriculum
    predicted_yield: YieldPrediction
    audit: AuditThresholds = AuditThresholds()
    policy: PolicySpec = PolicySpec()
    bc: BCCriteria
    dagger: DAggerCriteria | None = None
    critic: CriticCriteria
    ppo: PPOCriteria
    stage0: Stage0Criteria

    @model_validator(mode="after")
    def _check(self) -> PreRegistration:
        buckets = {b for b, w in self.curriculum.attempts.items() if w > 0}
        missing = sorted(buckets - set(self.predicted_yield.per_bucket))
        if missing:
            raise ValueError(f"predicted_yield.per_bucket lacks attempted bucket(s) {missing}")
        return self

    # -- loading and hashing ------------------------------------------------------------
    @classmethod
    def from_mapping(cls, data: Any, source: str = "spec") -> PreRegistration:
        """Validate a parsed spec; errors name every offending field."""
        if not isinstance(data, Mapping):
            raise SpecError(
                f"{source}: expected a mapping at the top level, got {type(data).__name__}"
            )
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

    # -- criteria -----------------------------------------------------------------------
    def criteria(self, stage: str) -> list[Criterion]:
        """The gate criteria of ``stage`` (one of ``STAGES``), thresholds from this spec only."""
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        out: list[Criterion] = []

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
            add("bc-val-loss", "bc/val_loss", "<=", self.bc.max_val_loss)
            add("bc-overfit", "bc/train_val_ratio", "<=", self.bc.max_train_val_ratio)
        elif stage == "dagger":
            if self.dagger is not None:
                add("dagger-success", "dagger/success_rate", ">=", self.dagger.min_success_rate)
                add("dagger-rounds", "dagger/rounds", ">=", self.dagger.rounds)
        elif stage == "critic":
            add(
                "critic-explained-variance", "critic/explained_variance", ">=",
                self.critic.min_explained_variance,
            )
        elif stage == "ppo":
            add("ppo-success", "ppo/success_rate", ">=", self.ppo.min_success_rate)
            add("ppo-collisions", "ppo/collisions", "<=", self.ppo.max_collisions)
            # the per-iteration monitors (approx KL, clip fraction, collisions) all held
            add("ppo-monitors", "ppo/monitor_halts", "<=", 0)
        else:
            add("stage0-success", "stage0/success_rate", ">=", self.stage0.min_success_rate)
            add("stage0-collisions", "stage0/collisions", "<=", self.stage0.max_collisions)
            add("stage0-out-of-arena", "stage0/out_of_arena", "<=",
                self.stage0.max_out_of_arena)
        return out

    def evaluate(self, metrics: Mapping[str, float], stage: str | None = None) -> CriteriaReport:
        """Per-criterion pass/fail of ``metrics`` against one stage's criteria, or every
        stage's when ``stage`` is None. Missing or NaN metrics fail."""
        stages = STAGES if stage is None else (stage,)
        return CriteriaReport(
            results=[check_criterion(c, metrics) for s in stages for c in self.criteria(s)]
        )
