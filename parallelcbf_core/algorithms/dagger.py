"""DAgger: the learner drives, the teacher labels every state it visits, BC refits on the union.

Behaviour cloning only sees the teacher's states; once the learner makes a small mistake it is
somewhere the teacher never was, and the errors compound. DAgger (Ross et al., 2011) closes
that loop. Each round:

1. **Rollout.** The learner (``beta = 0``: always the learner; with ``beta > 0`` each env-step
   executes the teacher's nominal action instead with that probability) drives one episode per
   env through ``SafetyWrapper``, ``num_envs`` envs split over ``scenes``. The learner acts with
   its mean action (``deterministic = True``, the default): those are exactly the states a
   deterministic Stage-0 evaluation visits, and the rollout is reproducible whatever the policy's
   sampler does. (With ``deterministic = False`` it samples, under a seeded global RNG.)
2. **Relabel.** At every visited state the teacher's nominal action is computed from the
   observation, and the label is what the safety filter would execute for it *at that state*:
   ``safety_filter.filter_action(obs, teacher_nominal, env.safety_state())``, the same
   filtered-action semantics as the collection shards' ``action`` columns. ``nominal`` holds the
   teacher's nominal action; every other column (reward, termination, intervened, fallback,
   barriers) is the learner's actual step.
3. **Aggregate.** One shard per (round, scene), ``work_dir/shards/scene=<scene>/
   dagger-round-XXX.parquet``, in the shard schema (every shard stays one scene, as the schema
   and the audit assume). **Every row has ``accepted = True``**: acceptance filters the
   *teacher's* demonstrations by outcome, whereas here every visited state carries a correct
   teacher label, and the states of failed episodes (the learner's mistakes) are precisely the
   ones DAgger exists to add. Episode ids are ``episode_id_offset + round * 10**6 + env index``
   (env index over the round's scenes in order), so they never collide with the collection's.
4. **Retrain.** ``BehaviorCloning`` on the base shards plus every DAgger shard so far, for
   ``epochs_per_round`` epochs, continuing from the current weights, with checkpoints in a fresh
   ``work_dir/round-XXX/bc`` and a fresh BC monitor registry from ``watchdogs_factory``. If BC
   halts, DAgger halts (``halted``, ``halt_reason``) and no further round runs.

The gate reads ``metrics()["dagger/success_rate"]``: the learner's success in the *last*
round's rollout, i.e. of the policy after ``rounds - 1`` retrainings; the final policy's own
closed-loop figure is Stage-0's (``evaluate_policy``).

Resume. A finished round leaves ``work_dir/round-XXX/policy.pt`` and, last,
``round-XXX/done.json`` (its history row, its shards with their hashes, the policy's hash, and
a fingerprint of the run: the configs except ``rounds``, the teacher, the base shards and the
policy's weights as ``learn`` received them). ``learn`` skips the longest prefix of rounds whose
marker and files check out, loading the policy of the last one, and redoes everything after it
(the same seeds give the same shards again); a retraining interrupted mid-way resumes from its
last BC epoch. A marker with another fingerprint is refused (``ValueError``), so a work
directory never mixes two runs; asking for more rounds continues a finished run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import torch
from pydantic import Field, model_validator
from torch import Tensor

from parallelcbf_core.algorithms.base import Algorithm, load
from parallelcbf_core.algorithms.bc import BCConfig, BehaviorCloning
from parallelcbf_core.algorithms.callbacks import Callback, training_callbacks
from parallelcbf_core.algorithms.policies import PolicyAlgorithm
from parallelcbf_core.data.episodes import EpisodeBuffers
from parallelcbf_core.data.integrity import (
    atomic_write_json,
    canonical_json,
    sha256_bytes,
    sha256_file,
)
from parallelcbf_core.data.shards import ShardInfo, shard_path, write_shard
from parallelcbf_core.envs.factory import EnvFactory, nominal_dim, toy2d_factory
from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.limits import MAX_EPOCHS, MAX_ITERATIONS
from parallelcbf_core.ops.forensics import FailureForensics
from parallelcbf_core.rollouts import Act, Step, episode_horizon, filtered_env, run_episodes
from parallelcbf_core.safety.base import SafetyFilter
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.seeding import derive_seed
from parallelcbf_core.settings import Settings, check_scene_weights

if TYPE_CHECKING:
    from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry

#: episode ids of one round occupy ``[offset + round * ROUND_ID_STRIDE, ... + num_envs)``
ROUND_ID_STRIDE = 10**6
#: the file a finished round writes last
DONE_NAME = "done.json"
#: the file a round writes before its retraining starts
STARTED_NAME = "started.json"


class DAggerConfig(Settings):
    """The settings of DAgger's rounds (a campaign spec's ``stages.dagger``; the retraining
    takes ``BCConfig`` with ``epochs = epochs_per_round``)."""

    rounds: int = Field(default=2, ge=0, le=MAX_ITERATIONS,
                        description="rounds of rollout -> relabel -> aggregate -> retrain "
                                    "(0 disables DAgger)")
    num_envs: int = Field(default=256, gt=0, le=ROUND_ID_STRIDE,
                          description="envs (one learner episode each) per round, split over "
                                      "scenes")
    scenes: dict[str, float] = Field(default={"open": 0.3, "single": 0.4, "multi": 0.3},
                                     description="fraction of each round's envs per scene "
                                                 "(normalised; largest-remainder rounding)")
    epochs_per_round: int = Field(default=5, gt=0, le=MAX_EPOCHS,
                                  description="BC epochs over the aggregated data per round")
    beta: float = Field(default=0.0, ge=0, le=1,
                        description="probability the teacher's action is executed instead of "
                                    "the learner's, drawn per env-step (0: the learner drives)")
    deterministic: bool = Field(default=True,
                                description="the learner drives with its mean action (True) or "
                                            "samples from its policy (False)")
    episode_id_offset: int = Field(default=10**9, ge=0, le=2**62,
                                   description="DAgger episode ids start here (collection ids "
                                               "are attempt numbers from 0)")

    @model_validator(mode="after")
    def _check(self) -> DAggerConfig:
        check_scene_weights(self.scenes, "scenes", SCENES)
        return self

    def envs_per_scene(self) -> dict[str, int]:
        """``num_envs`` split over ``scenes`` by largest remainder (scenes in ``SCENES`` order;
        scenes that get no env are left out)."""
        names = [s for s in SCENES if s in self.scenes]
        total = sum(self.scenes[s] for s in names)
        exact = [self.num_envs * self.scenes[s] / total for s in names]
        counts = [math.floor(x) for x in exact]
        by_remainder = sorted(range(len(names)), key=lambda i: (counts[i] - exact[i], i))
        for i in by_remainder[: self.num_envs - sum(counts)]:
            counts[i] += 1
        return {s: n for s, n in zip(names, counts, strict=True) if n > 0}


@dataclass(frozen=True)
class RelabelledRollout:
    """One scene's learner episodes with teacher labels, and how they ended."""

    table: pa.Table
    scene: str
    episodes: int
    #: episodes per termination reason name (lower case)
    outcomes: dict[str, int]
    #: env-steps of the recorded episodes (= rows)
    env_steps: int


def relabelled_rollout(
    learner: Algorithm,
    teacher: Algorithm,
    scene: str,
    num_envs: int,
    seed: int,
    first_episode_id: int,
    beta: float = 0.0,
    deterministic: bool = True,
    safety_filter: SafetyFilter | None = None,
    make_env: EnvFactory = toy2d_factory,
    progress: Callable[[int], None] | None = None,
) -> RelabelledRollout:
    """One learner episode per env, every visited state labelled by the filtered teacher.

    Rows come out in the shard schema, each episode contiguous and in step order (as in
    ``collect_episodes``); see the module docstring for what each column holds. The same
    arguments give the same table, bit for bit.
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    shield = safety_filter or DualBarrierCBF()
    env = filtered_env(make_env, num_envs, scene, seed, shield)
    horizon = episode_horizon(env)
    obs, _ = env.reset(seed=seed)
    n, obs_dim = obs.shape
    device = obs.device
    mixing = torch.Generator(device=device)
    mixing.manual_seed(seed)
    buffers = EpisodeBuffers(horizon, n, obs_dim, nominal_dim(env))

    def act(obs: Tensor, episode_start: Tensor, states: Any) -> Act:
        learner_state, teacher_state = states
        # the teacher's label at this state: its nominal action, filtered here and now
        teacher_nominal, teacher_state = teacher.predict(
            obs, teacher_state, episode_start, deterministic=True
        )
        label = shield.filter_action(obs, teacher_nominal, env.safety_state()).action
        # the learner's own action is what gets executed (except with probability beta)
        executed, learner_state = learner.predict(obs, learner_state, episode_start, deterministic)
        if beta > 0.0:
            use_teacher = torch.rand(n, generator=mixing, device=device) < beta
            executed = torch.where(use_teacher.unsqueeze(1), teacher_nominal, executed)
        return Act(executed, (learner_state, teacher_state), extras=(label, teacher_nominal))

    def record(step: Step) -> None:
        label, teacher_nominal = step.act.extras
        buffers.record(step, action=label, nominal=teacher_nominal)

    run = run_episodes(env, act, obs, (None, None), record=record, rng_seed=seed,
                       progress=progress)
    return RelabelledRollout(
        # every relabelled state is training data
        table=buffers.table(run, first_episode_id, scene, accepted=np.ones(n, dtype=np.bool_)),
        scene=scene,
        episodes=n,
        outcomes=run.outcomes,
        env_steps=int(run.length.sum()),
    )


class DAgger:
    """Dataset aggregation on top of ``BehaviorCloning``; see the module docstring.

    Args:
        policy: the learner; trained in place (``self.policy``).
        teacher: labels every visited state (``ScriptedTeacher`` reads only the observation).
        config: the rounds.
        bc_config: the retraining; its epoch count is replaced by ``epochs_per_round``.
        work_dir: shards, per-round BC checkpoints, policies and completion markers.
        watchdogs_factory: a fresh BC monitor registry for each round's retraining.
        forensics: receives every round's metrics (stage ``"dagger"``) and is passed to BC.
        on_shard: called as ``on_shard(info, round)`` for each shard this call writes (not for
            shards of rounds skipped on resume: those are in ``shards`` from the start).
        make_env: ``(num_envs, scene, seed) -> vector env``.
        progress: called as ``progress(scene, n)`` with the episodes that finished at a step.
        safety_filter: the filter in the loop and for the labels (default ``DualBarrierCBF()``;
            the pipeline passes its spec's, ``ops.safety_spec.build_filter(spec.safety)``).
        seed: scene s of round r rolls out with ``derive_seed(seed, "round", r, s)`` and the
            retraining runs with ``derive_seed(seed, "bc")``; the pipeline passes
            ``derive_seed(spec.seed, "dagger")``.
        callbacks: more ``Callback``s, run after each round (``callbacks``: forensics first, the
            round's metrics; a reason they return halts DAgger before the round is marked done).

    After ``learn``: ``history`` has one row per round that ran or was resumed ("dagger/round",
    "dagger/success_rate": the learner's success in that round's own rollout, before the
    round's retraining, "dagger/collisions", "dagger/steps", "dagger/bc_val_loss",
    "dagger/seconds", and success per scene); ``shards`` the shards of every round.
    """

    def __init__(
        self,
        policy: PolicyAlgorithm,
        teacher: Algorithm,
        config: DAggerConfig,
        bc_config: BCConfig,
        work_dir: str | Path,
        watchdogs_factory: Callable[[], DefaultWatchdogRegistry] | None = None,
        forensics: FailureForensics | None = None,
        on_shard: Callable[[ShardInfo, int], None] | None = None,
        make_env: EnvFactory = toy2d_factory,
        progress: Callable[[str, int], None] | None = None,
        safety_filter: SafetyFilter | None = None,
        seed: int = 0,
        callbacks: Iterable[Callback] = (),
    ) -> None:
        self.policy = policy
        self.teacher = teacher
        self.config = config
        self.seed = seed
        self.bc_config = bc_config
        self.work_dir = Path(work_dir)
        self.watchdogs_factory = watchdogs_factory
        self.forensics = forensics  # the rounds' BC records into it too
        self.callbacks = training_callbacks("dagger", forensics=forensics, callbacks=callbacks)
        self.on_shard = on_shard
        self.make_env = make_env
        self.progress = progress
        self.safety_filter = safety_filter or DualBarrierCBF()
        self.history: list[dict[str, float]] = []
        self.shards: list[ShardInfo] = []
        #: rounds restored from disk by the last ``learn`` instead of being run
        self.resumed_rounds: list[int] = []
        self.halted = False
        self.halt_reason: str | None = None

    # -- the loop -----------------------------------------------------------------------
    def learn(self, base_shards: Sequence[str | Path]) -> DAgger:
        """Run (or resume) every round; returns self. Stops early if BC halts."""
        if isinstance(base_shards, (str, Path)):
            raise TypeError("base_shards must be a sequence of paths, not a single path")
        base = [Path(p) for p in base_shards]
        fingerprint = self._fingerprint(base)
        self.history, self.shards, self.resumed_rounds = [], [], []
        self.halted, self.halt_reason = False, None
        resuming = True
        for r in range(self.config.rounds):
            if resuming:
                if self._resume_round(r, fingerprint):
                    self.resumed_rounds.append(r)
                    continue
                resuming = False
                self._discard_rounds_from(r)
            if not self._run_round(r, base, fingerprint):
                break
        return self

    def _run_round(self, r: int, base: list[Path], fingerprint: str) -> bool:
        """Rollout, relabel, write, retrain, mark done. False if BC halted."""
        cfg = self.config
        started = time.perf_counter()
        round_dir = self._round_dir(r)
        (round_dir / DONE_NAME).unlink(missing_ok=True)

        # 1-3. the learner drives, the teacher labels, one shard per scene
        self.policy.network.eval()
        episodes = success = collisions = steps = 0
        round_shards: list[ShardInfo] = []
        per_scene: dict[str, float] = {}
        first_id = cfg.episode_id_offset + r * ROUND_ID_STRIDE
        for scene, n in cfg.envs_per_scene().items():
            rollout = relabelled_rollout(
                self.policy,
                self.teacher,
                scene,
                n,
                seed=derive_seed(self.seed, "round", r, scene),
                first_episode_id=first_id,
                beta=cfg.beta,
                deterministic=cfg.deterministic,
                safety_filter=self.safety_filter,
                make_env=self.make_env,
                progress=self._scene_progress(scene),
            )
            first_id += n
            path = shard_path(self.work_dir / "shards", scene, f"dagger-round-{r:03d}")
            info = write_shard(rollout.table, path, scene=scene)
            round_shards.append(info)
            self.shards.append(info)
            if self.on_shard is not None:
                self.on_shard(info, r)
            episodes += rollout.episodes
            success += rollout.outcomes["success"]
            collisions += rollout.outcomes["collision"]
            steps += rollout.env_steps
            per_scene[f"dagger/success_rate/{scene}"] = rollout.outcomes["success"] / n
        rollout_s = time.perf_counter() - started

        # 4. retrain on everything so far, from the current weights, checkpoints of this round.
        # An interrupted retraining of this same configuration resumes from its last epoch (BC
        # resumes bit for bit, and the rollout above rewrote the same shards); anything else
        # in the directory is removed first.
        bc_dir = round_dir / "bc"
        started_marker = round_dir / STARTED_NAME
        if bc_dir.exists() and self._marker_fingerprint(started_marker) != fingerprint:
            shutil.rmtree(bc_dir)
        atomic_write_json(started_marker, {"round": r, "fingerprint": fingerprint})
        bc = BehaviorCloning(
            self.policy,
            self.bc_config.model_copy(update={"epochs": cfg.epochs_per_round}),
            checkpoint_dir=bc_dir,
            watchdogs=None if self.watchdogs_factory is None else self.watchdogs_factory(),
            forensics=self.forensics,
            seed=derive_seed(self.seed, "bc"),
        ).learn([*base, *(Path(s.path) for s in self.shards)])
        bc_metrics = bc.metrics()

        row: dict[str, float] = {
            "dagger/round": float(r),
            "dagger/success_rate": success / episodes,
            "dagger/collisions": float(collisions),
            "dagger/steps": float(steps),
            "dagger/bc_val_loss": float(bc_metrics.get("bc/val_loss", math.nan)),
            "dagger/rollout_seconds": rollout_s,
            "dagger/seconds": time.perf_counter() - started,
            **per_scene,
        }
        self.history.append(row)
        reason = self.callbacks.on_update(row, r)
        if bc.halted:
            reason = f"DAgger round {r}: behaviour cloning halted: {bc.halt_reason}"
        if reason is not None:  # a halted round writes no marker: a rerun redoes it
            self.halted, self.halt_reason = True, reason
            self.callbacks.on_saved(row, r)
            return False

        # the marker goes last: a round is done only once everything it names is durable
        policy_sha = self.policy.save(round_dir / "policy.pt")
        atomic_write_json(
            round_dir / DONE_NAME,
            {
                "round": r,
                "fingerprint": fingerprint,
                "policy_sha256": policy_sha,
                "history": {k: _json_float(v) for k, v in row.items()},
                # paths relative to work_dir: a moved work_dir still resumes
                "shards": [
                    {**dataclasses.asdict(s), "path": self._relative(s.path)} for s in round_shards
                ],
            },
        )
        self.callbacks.on_saved(row, r)
        return True

    # -- resume -------------------------------------------------------------------------
    def _discard_rounds_from(self, first: int) -> None:
        """Remove the completion markers of rounds ``first``, ``first + 1``, ... (their results
        hang on a round that is being redone), and the retraining of every round after
        ``first``. Round ``first``'s own retraining is kept if it belongs to this run: that is
        an interrupted retraining, which BC resumes (see ``_run_round``)."""
        for path in sorted(self.work_dir.glob("round-[0-9][0-9][0-9]")):
            r = int(path.name.removeprefix("round-"))
            if r < first:
                continue
            (path / DONE_NAME).unlink(missing_ok=True)
            if r > first:
                shutil.rmtree(path)

    def _resume_round(self, r: int, fingerprint: str) -> bool:
        """Restore round ``r`` from its marker if it and every file it names check out."""
        round_dir = self._round_dir(r)
        marker = round_dir / DONE_NAME
        if not marker.exists():
            return False
        done = json.loads(marker.read_text(encoding="utf-8"))
        self._check_fingerprint(marker, done.get("fingerprint"), fingerprint)
        policy_path = round_dir / "policy.pt"
        shards = [
            ShardInfo(**{**s, "path": str(self.work_dir / s["path"])}) for s in done["shards"]
        ]
        files = [(policy_path, done["policy_sha256"])] + [(Path(s.path), s.sha256) for s in shards]
        if any(not p.exists() or sha256_file(p) != sha for p, sha in files):
            return False
        self.policy.load_state_dict(load(policy_path).state_dict())
        self.shards.extend(shards)
        self.history.append({k: float(v) for k, v in done["history"].items()})
        self.callbacks.on_restored(self.history[-1], r)
        return True

    def _check_fingerprint(self, marker: Path, found: Any, fingerprint: str) -> None:
        if found != fingerprint:
            raise ValueError(
                f"{marker} was written by a different DAgger run (initial weights, teacher, "
                f"configs or base shards differ); use another work_dir or remove {self.work_dir}"
            )

    @staticmethod
    def _marker_fingerprint(marker: Path) -> str | None:
        if not marker.exists():
            return None
        found = json.loads(marker.read_text(encoding="utf-8")).get("fingerprint")
        return found if isinstance(found, str) else None

    def _fingerprint(self, base: list[Path]) -> str:
        """What the rounds' results depend on: configs, teacher, base shards and the policy's
        weights as ``learn`` received them."""
        weights = hashlib.sha256()
        _state_digest(self.policy.state_dict(), weights)
        described = {
            "weights": weights.hexdigest(),
            # more rounds later continue the same run
            "dagger": self.config.model_dump(mode="json", exclude={"rounds"}),
            "bc": self.bc_config.model_dump(mode="json", exclude={"epochs"}),
            "seed": self.seed,
            "policy": self.policy.config(),
            "teacher": {"name": self.teacher.algorithm_name, "config": self.teacher.config()},
            "base_shards": [str(p.resolve()) for p in base],
        }
        return sha256_bytes(canonical_json(_jsonable(described)).encode())

    # -- helpers ------------------------------------------------------------------------
    def _relative(self, path: str) -> str:
        return Path(path).relative_to(self.work_dir).as_posix()

    def _round_dir(self, r: int) -> Path:
        return self.work_dir / f"round-{r:03d}"

    def _scene_progress(self, scene: str) -> Callable[[int], None] | None:
        report = self.progress
        if report is None:
            return None
        return lambda n: report(scene, n)

    def metrics(self) -> dict[str, float]:
        """Gate input. ``dagger/success_rate`` is the learner's success in the LAST round's
        rollout, i.e. of the policy after ``rounds - 1`` retrainings (the final policy's own
        figure is Stage-0's ``evaluate_policy``); NaN before any round. Also
        ``dagger/rounds`` (rounds completed), and the last round's collisions, steps, BC
        validation loss and ``dagger/halted``."""
        last = self.history[-1] if self.history else {}
        completed = len(self.history) - (1 if self.halted else 0)
        return {
            "dagger/success_rate": last.get("dagger/success_rate", math.nan),
            "dagger/rounds": float(completed),
            "dagger/collisions": last.get("dagger/collisions", math.nan),
            "dagger/steps": last.get("dagger/steps", math.nan),
            "dagger/bc_val_loss": last.get("dagger/bc_val_loss", math.nan),
            "dagger/halted": float(self.halted),
        }


def _json_float(value: float) -> float | str:
    """canonical JSON has no NaN or infinity: spell those as strings."""
    return value if math.isfinite(value) else str(value)


def _state_digest(state: Any, digest: Any) -> None:
    """Feed a (nested) state dict into ``digest``: keys, dtypes, shapes and tensor bytes."""
    if isinstance(state, torch.Tensor):
        tensor = state.detach().cpu().contiguous()
        digest.update(f"{tensor.dtype}{tuple(tensor.shape)}".encode())
        digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
    elif isinstance(state, dict):
        for key in sorted(state, key=str):
            digest.update(str(key).encode())
            _state_digest(state[key], digest)
    elif isinstance(state, (list, tuple)):
        for item in state:
            _state_digest(item, digest)
    else:
        digest.update(repr(state).encode())


def _jsonable(value: Any) -> Any:
    """Plain JSON values for the fingerprint (tuples as lists, odd objects as their repr)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float):
        return _json_float(value)
    if value is None or isinstance(value, (bool, int, str)):
        return value
    return repr(value)
