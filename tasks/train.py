"""Training stages as coarse tasks: BC, DAgger, critic warmup, KL-anchored PPO, Stage-0.

Each stage re-verifies the committed spec, checks the SHA-256 of every input it reads against
the ledger (and refuses to start on a mismatch), builds its settings, watchdogs and safety
filter from the spec only (``build_filter(spec.safety)``: DAgger's rollouts and labels, the
critic's and PPO's rollouts and Stage-0 all run with the spec's filter; BC reads shards and
runs none), checkpoints atomically under a directory per spec and stage (so a stage
interrupted mid-way restarts from its last checkpoint), saves the resulting policy and records
it in the ledger with its lineage. It returns plain metrics; the flow's gate decides.

Every stage computes where the spec's ``device`` resolves on the machine it runs on
(``PreRegistration.compute_device``): its networks, and its envs and filter
(``environment(spec.environment, device)``). The ledger records that device with what the stage
produced (``metadata.device`` of the checkpoint, of DAgger's shards and of Stage-0's
evaluation: the device the network's parameters were on). Policies are saved as CPU tensors
(``Algorithm.save``) and load on the CPU (``algorithms.load``), whatever trained them.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from prefect import task

from ledger import Ledger
from parallelcbf_core.algorithms import ScriptedTeacher
from parallelcbf_core.algorithms.bc import BehaviorCloning
from parallelcbf_core.algorithms.critic import warmup_critic
from parallelcbf_core.algorithms.dagger import DAgger
from parallelcbf_core.algorithms.policies import NetworkSettings, PolicyAlgorithm
from parallelcbf_core.algorithms.ppo import KLAnchoredPPO
from parallelcbf_core.data.integrity import atomic_write_json, sha256_file
from parallelcbf_core.envs.factory import environment
from parallelcbf_core.evaluation import evaluate_policy
from parallelcbf_core.ops.forensics import FailureForensics
from parallelcbf_core.ops.prereg import PreRegistration
from parallelcbf_core.ops.safety_spec import build_filter
from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry
from parallelcbf_core.seeding import derive_seed
from tasks import progress
from tasks.artifacts import publish_table


@dataclass(frozen=True)
class StageResult:
    """What a training stage returns to the flow (its gate reads ``metrics``)."""

    stage: str
    #: the gate's inputs (``<stage>/<metric>``); NaN where a stage diverged
    metrics: dict[str, float]
    #: one row per epoch, iteration or round (plain floats), for the stage's plots
    history: list[dict[str, float]]
    #: why the stage's monitors halted it (None: they did not)
    halt_reason: str | None
    #: the policy the stage produced (Stage-0: the policy it evaluated) and its SHA-256
    policy_path: str
    policy_sha256: str
    #: BC: the actor's parameter count
    params: int | None = None
    #: Stage-0: one row per evaluated scene (gated and reported)
    rows: list[dict[str, Any]] = field(default_factory=list)
    #: Stage-0: the report's path
    report_path: str | None = None
    #: where the stage's network (and envs) computed, e.g. ``cpu`` or ``cuda:0``
    device: str = "cpu"
    #: wall-clock seconds (the flow sets it)
    seconds: float = 0.0


class InputIntegrityError(RuntimeError):
    """A stage input whose bytes no longer match the ledger's record: the stage refuses."""


@dataclass(frozen=True)
class StageContext:
    """What every training stage needs to find, check and record its work (plain data)."""

    runs_dir: str
    run_id: str
    prereg_path: str
    prereg_sha256: str
    dataset_sha256: str

    def spec(self) -> PreRegistration:
        return PreRegistration.verify(self.prereg_path, self.prereg_sha256)

    def ledger(self) -> Ledger:
        return Ledger.in_runs_dir(self.runs_dir)

    def stage_dir(self, stage: str) -> Path:
        """``runs/checkpoints/<campaign>-<sha12>/<stage>``: per spec, so reruns resume."""
        spec = self.spec()
        return Path(self.runs_dir) / "checkpoints" / f"{spec.name}-{self.prereg_sha256[:12]}" \
            / stage

    def forensics(self, stage: str) -> FailureForensics:
        return FailureForensics(
            Path(self.runs_dir) / "forensics", spec_sha256=self.prereg_sha256,
            dataset_sha256=self.dataset_sha256, config={"stage": stage, "run_id": self.run_id},
        )


def verify_inputs(ledger: Ledger, paths: Iterable[str | os.PathLike[str]]) -> dict[str, str]:
    """Hash every input and compare it with the ledger's record of that path; returns
    ``{path: sha256}``. Raises ``InputIntegrityError`` naming each input that is missing,
    unrecorded or changed, before anything reads it."""
    wanted = [Path(p) for p in paths]
    recorded: dict[str, str] = {}
    for row in ledger.query("SELECT path, sha256 FROM artifacts").to_pylist():
        recorded[str(ledger.resolve_path(row["path"]).resolve())] = row["sha256"]
    problems: list[str] = []
    hashes: dict[str, str] = {}
    for path in wanted:
        key = str(path.resolve())
        if not path.exists():
            problems.append(f"{path}: missing")
        elif key not in recorded:
            problems.append(f"{path}: not recorded in the ledger")
        else:
            actual = sha256_file(path)
            if actual != recorded[key]:
                problems.append(f"{path}: sha256 {actual[:12]}… but the ledger records "
                                f"{recorded[key][:12]}…")
            hashes[str(path)] = actual
    if problems:
        raise InputIntegrityError("refusing to start on inputs that do not verify: "
                                  + "; ".join(problems))
    return hashes


def make_policy(spec: PreRegistration, network: NetworkSettings | None = None) -> PolicyAlgorithm:
    """The spec's policy network (``network``, default ``spec.policy``) for its environment's
    observation and action spaces, initialised on the CPU from ``derive_seed(spec.seed,
    "policy")`` (so a rerun of the pipeline trains the same policy, and every backbone of a
    substitution starts from the same generator state, on any device), then moved to the
    spec's device (``spec.compute_device()``)."""
    env = environment(spec.environment)
    settings = spec.policy if network is None else network
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(spec.seed, "policy"))
        policy = PolicyAlgorithm(obs_dim=env.obs_dim, action_dim=env.dim,
                                 accel_limit=env.accel_limit, **settings.model_dump())
    return policy.to(spec.compute_device())


def _load_policy(path: str, device: torch.device) -> PolicyAlgorithm:
    return PolicyAlgorithm.load(path).to(device)


def _device(policy: PolicyAlgorithm) -> str:
    """Where ``policy``'s parameters are (what the ledger records as the stage's device)."""
    return str(policy.network.device)


def _record_policy(
    ctx: StageContext, policy: PolicyAlgorithm, stage: str, parents: Sequence[str],
    metadata: Mapping[str, Any],
) -> tuple[str, str]:
    path = ctx.stage_dir(stage) / "policy.pt"
    sha = policy.save(path)
    # JSON has no NaN: a diverged metric is recorded as null (its gate row keeps the NaN)
    metadata = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in {**metadata, "device": _device(policy)}.items()}
    with ctx.ledger().writer() as writer:
        writer.record_artifact(path, "checkpoint", sha256=sha, run_id=ctx.run_id, stage=stage,
                               parents=list(dict.fromkeys(parents)), metadata=dict(metadata))
    return str(path), sha


def _plain(history: Sequence[Mapping[str, Any]]) -> list[dict[str, float]]:
    return [{k: float(v) for k, v in row.items() if isinstance(v, (int, float))}
            for row in history]


def _units(stage: str, total: int) -> Callable[..., None]:
    """A progress callback that counts one unit of ``stage`` per call (an epoch, a shard, an
    iteration), for the CLI's bars and the dashboard's progress artifact."""
    done = 0
    progress.training(stage, 0, total)

    def step(*_: Any) -> None:
        nonlocal done
        done += 1
        progress.training(stage, min(done, total), total)

    return step


def bc_stage_fn(
    ctx: StageContext,
    shard_paths: Sequence[str],
    stage: str = "bc",
    network: NetworkSettings | None = None,
    parents: Sequence[str] | None = None,
) -> StageResult:
    """Behaviour cloning on the accepted episodes of the audited shards.

    Args:
        ctx: the run's context.
        shard_paths: the audited shards (each verified against the ledger first).
        stage: the name the checkpoints (``ctx.stage_dir(stage)``), forensics, progress and the
            ledger record go under: ``bc``, or ``bc-<backbone>`` in a substitution.
        network: the policy network (default: the spec's ``policy``); the settings
            (``stages.bc``), watchdogs (``gates.bc``) and seeds are the spec's whatever it is.
        parents: the checkpoint's lineage parents (default: the shards and the spec).
    """
    spec = ctx.spec()
    hashes = verify_inputs(ctx.ledger(), shard_paths)
    policy = make_policy(spec, network)
    monitors = DefaultWatchdogRegistry.from_preregistration(
        spec, "bc", committed_sha256=ctx.prereg_sha256, during_training=True
    )
    config = spec.stages.bc
    bc = BehaviorCloning(policy, config, ctx.stage_dir(stage) / "checkpoints",
                         watchdogs=monitors, forensics=ctx.forensics(stage),
                         progress=_units(stage, config.epochs),
                         seed=derive_seed(spec.seed, "bc")).learn(shard_paths)
    lineage = [*hashes.values(), ctx.prereg_sha256] if parents is None else list(parents)
    path, sha = _record_policy(ctx, policy, stage, lineage,
                               {"backbone": policy.network.config.backbone, **bc.metrics()})
    return StageResult(stage=stage, metrics=bc.metrics(), history=_plain(bc.history),
                       halt_reason=bc.halt_reason, policy_path=path, policy_sha256=sha,
                       params=policy.network.num_actor_parameters(), device=_device(policy))


def dagger_stage_fn(
    ctx: StageContext, policy_path: str, shard_paths: Sequence[str]
) -> StageResult:
    """DAgger rounds from the BC policy; every aggregated shard is recorded in the ledger."""
    spec = ctx.spec()
    hashes = verify_inputs(ctx.ledger(), [policy_path, *shard_paths])
    device = spec.compute_device()
    policy = _load_policy(policy_path, device)
    d = spec.stages.dagger
    if d is None:
        raise ValueError(f"campaign {spec.name!r} has no stages.dagger section")
    env = environment(spec.environment, device)
    ledger = ctx.ledger()
    recorded: list[str] = []
    shard_landed = _units("dagger", d.rounds * sum(w > 0 for w in d.scenes.values()))

    def record_shard(info: Any, round_index: int) -> None:
        with ledger.writer() as writer:
            writer.record_artifact(
                info.path, "shard", sha256=info.sha256, rows=info.rows, run_id=ctx.run_id,
                stage="dagger", parents=[hashes[policy_path]],
                metadata={"prereg_sha256": ctx.prereg_sha256, "bucket": info.scene,
                          "round": round_index, "episodes": info.episodes, "dagger": True,
                          "device": _device(policy)},
            )
        recorded.append(info.sha256)
        shard_landed()

    dagger = DAgger(
        policy, ScriptedTeacher.for_environment(env.name), d, spec.stages.bc,
        ctx.stage_dir("dagger") / "work",
        watchdogs_factory=lambda: DefaultWatchdogRegistry.from_preregistration(
            spec, "dagger", committed_sha256=ctx.prereg_sha256, during_training=True),
        forensics=ctx.forensics("dagger"), on_shard=record_shard,
        make_env=env.make,
        safety_filter=build_filter(spec.safety),  # the rollouts' filter and the labels'
        seed=derive_seed(spec.seed, "dagger"),
    ).learn(shard_paths)
    parents = [*hashes.values(), *recorded]  # the BC policy, its shards, the DAgger shards
    path, sha = _record_policy(ctx, policy, "dagger", parents, dagger.metrics())
    return StageResult(stage="dagger", metrics=dagger.metrics(),
                       history=_plain(dagger.history), halt_reason=dagger.halt_reason,
                       policy_path=path, policy_sha256=sha, device=_device(policy))


def critic_stage_fn(ctx: StageContext, policy_path: str) -> StageResult:
    """Fit the value function on rollouts of the frozen policy."""
    spec = ctx.spec()
    hashes = verify_inputs(ctx.ledger(), [policy_path])
    device = spec.compute_device()
    policy = _load_policy(policy_path, device)
    config = spec.stages.critic
    result = warmup_critic(policy, config, make_env=environment(spec.environment, device).make,
                           progress=_units("critic", config.iterations),
                           safety_filter=build_filter(spec.safety),
                           seed=derive_seed(spec.seed, "critic"))
    metrics = result.metrics()
    path, sha = _record_policy(ctx, policy, "critic", [hashes[policy_path]], metrics)
    return StageResult(stage="critic", metrics=metrics, history=[],
                       halt_reason=result.halt_reason, policy_path=path, policy_sha256=sha,
                       device=_device(policy))


#: the PPO rollout env factory; tests swap it to inject faults (e.g. a collision)
ppo_env_factory: Callable[..., Any] | None = None


def ppo_stage_fn(ctx: StageContext, policy_path: str) -> StageResult:
    """KL-anchored PPO from the warmed-up policy, anchored to a frozen copy of it."""
    spec = ctx.spec()
    hashes = verify_inputs(ctx.ledger(), [policy_path])
    device = spec.compute_device()
    policy = _load_policy(policy_path, device)
    anchor = copy.deepcopy(policy)  # on the same device
    config = spec.stages.ppo
    monitors = DefaultWatchdogRegistry.from_preregistration(
        spec, "ppo", committed_sha256=ctx.prereg_sha256, during_training=True
    )
    make_env = ppo_env_factory or environment(spec.environment, device).make
    ppo = KLAnchoredPPO(policy, anchor, config, ctx.stage_dir("ppo") / "checkpoints",
                        watchdogs=monitors, forensics=ctx.forensics("ppo"),
                        progress=_units("ppo", config.iterations), make_env=make_env,
                        safety_filter=build_filter(spec.safety),
                        seed=derive_seed(spec.seed, "ppo")).learn()
    metrics = {**ppo.metrics(), "ppo/monitor_halts": float(len(monitors.events))}
    path, sha = _record_policy(ctx, policy, "ppo", [hashes[policy_path]], metrics)
    return StageResult(stage="ppo", metrics=metrics, history=_plain(ppo.history),
                       halt_reason=ppo.halt_reason, policy_path=path, policy_sha256=sha,
                       device=_device(policy))


def stage0_stage_fn(ctx: StageContext, policy_path: str, stage: str = "stage0") -> StageResult:
    """Stage-0: the final policy, deterministic, filter in the loop, on fresh seeds; the gated
    scenes and the reported ones. ``stage`` names its ledger records, report
    (``reports/<run>/<stage>.json``) and progress: ``stage0``, or ``stage0-<backbone>`` in a
    substitution (the evaluations view then holds ``<stage>`` and ``<stage>-report`` rows)."""
    spec = ctx.spec()
    hashes = verify_inputs(ctx.ledger(), [policy_path])
    device = spec.compute_device()
    policy = _load_policy(policy_path, device)
    seed = derive_seed(spec.seed, "stage0")
    settings = spec.stages.stage0
    make_env = environment(spec.environment, device).make
    with_report = sum(settings.report_episodes.values()) > 0
    evaluated = _units(stage, 2 if with_report else 1)  # the gated scenes, the reported
    shield = build_filter(spec.safety)
    gated = evaluate_policy(policy, settings.episodes, seed=derive_seed(seed, "gated"),
                            safety_filter=shield, make_env=make_env)
    evaluated()
    reported = evaluate_policy(policy, settings.report_episodes,
                               seed=derive_seed(seed, "reported"), safety_filter=shield,
                               make_env=make_env) if with_report else {}
    if with_report:
        evaluated()
    rows = [{"gated": True, **asdict(o)} for o in gated.values()]
    rows += [{"gated": False, **asdict(o)} for o in reported.values()]
    for row in rows:
        row["success_rate"] = row["success"] / max(row["episodes"], 1)
    ledger = ctx.ledger()
    report_path = Path(ctx.runs_dir) / "reports" / ctx.run_id / f"{stage}.json"
    report_sha = atomic_write_json(report_path, {"policy_sha256": hashes[policy_path],
                                                 "seed": seed, "scenes": rows})
    with ledger.writer() as writer:
        for row in rows:
            writer.record_evaluation(
                ctx.run_id, stage if row["gated"] else f"{stage}-report", row["scene"],
                row["episodes"], row["success"], row["collision"], row["out_of_arena"],
                row["timeout"],
            )
        writer.record_artifact(report_path, "evaluation", sha256=report_sha, run_id=ctx.run_id,
                               stage=stage, parents=[hashes[policy_path]],
                               metadata={"seed": seed, "device": _device(policy)})
    publish_table(f"{stage}-evaluation", rows,
                  "Stage-0 evaluation per scene (gated and reported)")
    total = sum(o.episodes for o in gated.values())
    every = [*gated.values(), *reported.values()]
    metrics = {
        # success over the gated scenes; safety over every episode, reported scenes too (every
        # scene's obstacles lie inside the filter's guarantee)
        "stage0/success_rate": sum(o.success for o in gated.values()) / max(total, 1),
        "stage0/collisions": float(sum(o.collision for o in every)),
        "stage0/out_of_arena": float(sum(o.out_of_arena for o in every)),
        "stage0/timeouts": float(sum(o.timeout for o in gated.values())),
        "stage0/episodes": float(total),
    }
    return StageResult(stage=stage, metrics=metrics, history=[], halt_reason=None,
                       policy_path=policy_path, policy_sha256=hashes[policy_path], rows=rows,
                       report_path=str(report_path), device=_device(policy))


bc_stage = task(name="bc")(bc_stage_fn)
dagger_stage = task(name="dagger")(dagger_stage_fn)
critic_stage = task(name="critic-warmup")(critic_stage_fn)
ppo_stage = task(name="ppo")(ppo_stage_fn)
stage0_stage = task(name="stage0-evaluation")(stage0_stage_fn)
