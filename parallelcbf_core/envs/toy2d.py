"""Toy2D avoidance: a 2-D double integrator reaching a goal among obstacles, batched in torch.

``Toy2DWorld`` holds the batched state and does the physics, termination and respawning as
tensor operations; its per-step work is two pure functions of the state, ``physics_step`` and
``observe``, which ``compile=True`` fuses with ``torch.compile``. On CPU float32 the default
(``native=None``) runs them, and the arithmetic of the respawns, in a C kernel instead
(``envs.native_step``), with the same results bit for bit; they stay the reference.
``Toy2DAvoidanceVecEnv`` composes the world with same-step autoreset into a
``gymnasium.vector.VectorEnv``;
``Toy2DAvoidanceEnv`` is the one-env view without autoreset.

Observation (float32, length ``3 D + 6 M`` with D = 2, M = 6 obstacle slots)::

    [position (D), velocity (D), goal - position (D),
     per slot: obstacle - position (D), obstacle velocity (D), clearance radius R, mask]

Reward: progress toward the goal per step, +1 on success, -1 on collision or leaving the arena.

``perception_noise`` (``envs.perception``): the obstacles' positions and velocities in the
observation and ``safety_state()`` carry Gaussian noise; the true state decides collisions
(``true_safety_state()``).
"""

from __future__ import annotations

import secrets
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from gymnasium.vector import AutoresetMode
from torch import Tensor

from parallelcbf_core.dynamics import double_integrator_step, reflect_obstacles
from parallelcbf_core.envs import native_step
from parallelcbf_core.envs.batched import (
    WorldEnv,
    WorldVecEnv,
    count_codes,
    count_finished,
    episode_rates,
    new_counts,
    termination_reason,
)
from parallelcbf_core.envs.perception import Perception
from parallelcbf_core.envs.scenes import (
    SCENE_IDS,
    CounterStream,
    Layout,
    SceneConfig,
    draw_spawns,
    layouts_from_draws,
    sample_scene_ids,
    scene_weights,
)
from parallelcbf_core.safety.backup import DODGE_STEPS
from parallelcbf_core.types import ConstraintViolations, SafetyState

DT = 0.05
ACCEL_LIMIT = 1.0
MAX_STEPS = 200
GOAL_RADIUS = 0.15
#: Draws of a spawn with moving obstacles before they are removed (``Toy2DWorld.respawn``)
SPAWN_TRIES = 16

Scene = str | Mapping[str, float]
Tensors = tuple[Tensor, ...]


def physics_step(
    position: Tensor,
    velocity: Tensor,
    goal: Tensor,
    obstacle_position: Tensor,
    obstacle_velocity: Tensor,
    obstacle_radius: Tensor,
    obstacle_mask: Tensor,
    t: Tensor,
    action: Tensor,
    arena_low: Tensor,
    arena_high: Tensor,
    robot_radius: float,
) -> Tensors:
    """One step of every env, as a pure function of the batched state.

    Returns ``(position, velocity, obstacle_position, obstacle_velocity, t, reward, reason,
    collision, out_of_arena, h_hard_min)``: the next state, the (N,) reward and
    ``TerminationReason`` codes, the step's hard violations and each env's smallest
    ``h_hard`` ((N,), +inf without obstacle slots).
    """
    action = torch.clamp(action, -ACCEL_LIMIT, ACCEL_LIMIT)
    dist_before = torch.linalg.vector_norm(goal - position, dim=-1)
    position, velocity = double_integrator_step(position, velocity, action, DT)
    # Obstacles: constant velocity, reflecting specularly off the arena walls (the law the
    # filter predicts, in the box where the obstacle's surface touches a wall).
    low, high = obstacle_box(obstacle_radius, arena_low, arena_high)
    moved, obstacle_velocity = reflect_obstacles(obstacle_position, obstacle_velocity, DT, low,
                                                 high)
    t = t + 1

    clearance = obstacle_radius + robot_radius
    gap = torch.linalg.vector_norm(position.unsqueeze(1) - moved, dim=-1)
    h_hard = torch.where(obstacle_mask, gap * gap - clearance * clearance, torch.inf)
    collision = (h_hard < 0).any(-1)
    out = ((position < arena_low) | (position > arena_high)).any(-1)
    dist = torch.linalg.vector_norm(goal - position, dim=-1)
    success = dist <= GOAL_RADIUS
    reason = termination_reason(t >= MAX_STEPS, success, out, collision)
    h_min = (h_hard.amin(-1) if h_hard.shape[-1] else
             torch.full(t.shape, torch.inf, dtype=position.dtype, device=t.device))
    reward = (dist_before - dist) + success.to(position.dtype) - (collision | out).to(
        position.dtype
    )
    return position, velocity, moved, obstacle_velocity, t, reward, reason, collision, out, h_min


def obstacle_box(obstacle_radius: Tensor, arena_low: Tensor, arena_high: Tensor
                 ) -> tuple[Tensor, Tensor]:
    """(N, M, D) each obstacle centre's reflection box: the arena shrunk by its (physical)
    radius."""
    r = obstacle_radius.unsqueeze(-1)
    return arena_low + r, arena_high - r


def observe(
    position: Tensor,
    velocity: Tensor,
    goal: Tensor,
    obstacle_position: Tensor,
    obstacle_velocity: Tensor,
    obstacle_radius: Tensor,
    obstacle_mask: Tensor,
    robot_radius: float,
) -> Tensor:
    """The (N, 3 D + (2 D + 2) M) observation of the batched state (layout: module doc).

    Under ``torch.compile`` in 2-D it is built by column (``_by_column``), the same values bit
    for bit in a form inductor writes in one pass; eager, as nested cats, fewer ops.
    """
    rel = (obstacle_position - position.unsqueeze(1)) * obstacle_mask.unsqueeze(-1)
    clearance = torch.where(obstacle_mask, obstacle_radius + robot_radius, 0.0)
    robot = (position, velocity, goal - position)
    slot = (rel, obstacle_velocity, clearance.unsqueeze(-1),
            obstacle_mask.unsqueeze(-1).to(position.dtype))
    if torch.compiler.is_compiling() and position.shape[-1] == 2:
        return _by_column(robot, slot)
    return torch.cat([*robot, torch.cat(slot, dim=-1).flatten(1)], dim=-1)


def _by_column(robot: tuple[Tensor, ...], slot: tuple[Tensor, ...]) -> Tensor:
    """The observation from its robot fields (N, 2) and slot fields (N, M, w), in 2-D.

    There the robot's part and an obstacle slot are both 6 wide, so the observation is an
    (N, M + 1, 6) block with the robot in row 0. Built as one stack of its 6 columns, each a
    pointwise select (row 0 the robot's value, the rest its slot field padded by one row),
    inductor writes it in one pass: 1.6 ms against 2.2 at N = 65,536 with 6 slots, where the
    cat nested in a cat is materialised and then copied. Eager, the extra ops make it slower.
    """
    n, m = slot[0].shape[:2]
    robot_row = torch.arange(m + 1, device=slot[0].device) == 0
    robot_columns = [field[:, i] for field in robot for i in range(field.shape[-1])]
    slot_columns = [field[..., i] for field in slot for i in range(field.shape[-1])]
    columns = [torch.where(robot_row, value.unsqueeze(1), F.pad(column, (1, 0)))
               for value, column in zip(robot_columns, slot_columns, strict=True)]
    return torch.stack(columns, dim=-1).reshape(n, len(columns) * (m + 1))


_COMPILED: dict[tuple[str, int], Callable[..., Any]] = {}


def _compiled(fn: Callable[..., Any], num_envs: int) -> Callable[..., Any]:
    """One ``torch.compile`` of ``fn`` per process and batch size, shared by the worlds of
    that size: specialised to N (a world's N never changes), which runs 2-3x faster than code
    dynamic in N. Past torch's recompile limit (8 sizes per function by default), further
    sizes run eager, with torch's warning."""
    key = (fn.__name__, num_envs)
    if key not in _COMPILED:
        _COMPILED[key] = torch.compile(fn, dynamic=False)
    return _COMPILED[key]


class _Fused(NamedTuple):
    """What the kernel computed with a step besides its state (``Toy2DWorld.advance``)."""

    reason: Tensor
    counts: list[int]
    flags: tuple[Tensor, Tensor, Tensor, Tensor] | None
    obs: Tensor | None
    versions: tuple[int, ...] | None
    obs_copy: Tensor | None = None
    #: the observation ``observation`` handed out, and its version then
    handed: Tensor | None = None
    handed_version: int = -1


class Toy2DWorld:
    """Batched state and physics of N Toy2D episodes; no gymnasium API, no autoreset policy.

    ``compile=True`` runs ``physics_step`` and ``observe`` through ``torch.compile``: the same
    arithmetic fused into a few loops (several times faster per step at large N; the first
    step of a process compiles for 10-30 s).

    ``perception_noise`` / ``perception_noise_velocity``: std of the Gaussian noise on the
    reported obstacle positions (m) and moving obstacles' velocities (m/s; None: the same
    number), drawn once per step from a generator of its own (``envs.perception``); the
    physics uses the true state.
    """

    def __init__(
        self,
        num_envs: int,
        scene: Scene = "single",
        seed: int | None = None,
        device: str | torch.device = "cpu",
        config: SceneConfig | None = None,
        compile: bool = False,
        perception_noise: float = 0.0,
        perception_noise_velocity: float | None = None,
        native: bool | None = None,
    ):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.num_envs = num_envs
        self.config = config or SceneConfig()
        self.dim = self.config.dim
        self.device = torch.device(device)
        self.dtype = torch.float32
        self.native = self._resolve_native(native)
        self.weights = scene_weights(scene)
        #: the scene of every episode where the weights name one (``sample_scene_ids``'s)
        self._only_scene = (int(self.weights.argmax()) if int((self.weights > 0).sum()) == 1
                            else None)
        self.generator = torch.Generator(device=self.device)
        seed = secrets.randbits(63) if seed is None else int(seed)
        self.generator.manual_seed(seed)
        #: the spawns' bulk uniform draws (``scenes.CounterStream``; in the kernel where
        #: ``native``, the same numbers)
        self.spawn_stream = CounterStream(seed)
        self.perception = Perception(perception_noise, perception_noise_velocity, seed,
                                     self.device)
        half = self.config.arena_half_width
        self.arena_low = torch.full((self.dim,), -half, dtype=self.dtype, device=self.device)
        self.arena_high = torch.full((self.dim,), half, dtype=self.dtype, device=self.device)
        n, m, d = num_envs, self.config.max_obstacles, self.dim
        zeros = torch.zeros
        self.position = zeros(n, d, dtype=self.dtype, device=self.device)
        self.velocity = zeros(n, d, dtype=self.dtype, device=self.device)
        self.goal = zeros(n, d, dtype=self.dtype, device=self.device)
        self.obstacle_position = zeros(n, m, d, dtype=self.dtype, device=self.device)
        self.obstacle_velocity = zeros(n, m, d, dtype=self.dtype, device=self.device)
        self.obstacle_radius = zeros(n, m, dtype=self.dtype, device=self.device)
        self.obstacle_mask = zeros(n, m, dtype=torch.bool, device=self.device)
        self.scene_id = zeros(n, dtype=torch.long, device=self.device)
        self.t = zeros(n, dtype=torch.int32, device=self.device)
        self.last_violations = ConstraintViolations(
            collision=zeros(n, dtype=torch.bool, device=self.device),
            out_of_arena=zeros(n, dtype=torch.bool, device=self.device),
        )
        self.counts = new_counts()
        self.h_hard_min = float("inf")
        self._fused: _Fused | None = None
        #: write each step's observation twice in the kernel (``copy_observation`` hands
        #: out the second): set by a same-step-autoreset vector env, which copies it anyway
        self.observation_copies = False
        self._derived = (self.obstacle_radius, self.obstacle_position, self.obstacle_position)
        self._derived_of: tuple[Tensor, Tensor, tuple[int, int]] | None = None
        #: spawns whose moving obstacles were removed after SPAWN_TRIES uncertified draws
        self.spawns_without_moving = 0
        #: the backup library spawns are certified for (``certify_spawns_for``: the filter's)
        self.spawn_dodge_steps = DODGE_STEPS
        self._layout_consts = (native_step.layout_consts(self.config, native_step.norm_mode() or 0)
                               if self.native else None)
        #: the kernel's output tensors, reused once no one holds them (``native_step``)
        self._recycler = native_step.Recycler()
        self.set_compiled(compile)

    def _resolve_native(self, native: bool | None) -> bool:
        """Whether the step runs in the C kernel (``envs.native_step``): on CPU float32 where
        it is available (``None``), required (``True``: ``RuntimeError`` where it cannot run,
        ``ValueError`` off the CPU), or never (``False``)."""
        if native is False:
            return False
        fits = native_step.supports(self.config.max_obstacles, self.dim)
        if native is None:
            return self.device.type == "cpu" and fits and native_step.available()
        if self.device.type != "cpu" or not fits:
            raise ValueError(f"native=True needs a CPU world with 1-{native_step.MAX_SLOTS} "
                             f"obstacle slots in D = 2 or 3, got {self.device} "
                             f"M = {self.config.max_obstacles} D = {self.dim}")
        if not native_step.available():
            raise RuntimeError(f"native=True, but the env kernel is unavailable: "
                               f"{native_step.unavailable_reason()}")
        return True

    def set_compiled(self, enabled: bool) -> None:
        """Run the per-step functions compiled (``torch.compile``) or eager from now on (eager:
        in the C kernel where ``native``; the respawns' arithmetic stays in the kernel
        either way)."""
        self.compiled = enabled
        self._physics = _compiled(physics_step, self.num_envs) if enabled else physics_step
        self._observe = _compiled(observe, self.num_envs) if enabled else observe
        self._native_step = self.native and not enabled
        self._fused = None

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        self.spawn_stream.seed(int(seed))
        self.perception.seed(int(seed))

    def respawn_into(self, idx: Tensor, out: Tensor) -> None:
        """``respawn(idx)``, then ``out[idx] = observation(idx)`` (``out``: an (N, obs_dim)
        observation); in the spawn's own kernel call where the world observes the true
        obstacles."""
        self.respawn(idx, observe_into=out)

    def respawn(self, idx: Tensor | None = None, observe_into: Tensor | None = None) -> None:
        """New episodes in the envs ``idx`` (all when None), drawn from the scene weights;
        with ``observe_into``, their rows of that (N, obs_dim) observation observed afresh.

        Every spawn is certified: the static scenes by construction (``scenes``); a spawn with
        moving obstacles is redrawn until the backup certificate holds for the whole episode
        (``safety.backup``: some maneuver of the filter's library keeps clear of every
        predicted obstacle path for ``MAX_STEPS`` steps). About 1 in 60 ``dynamic`` draws is
        redrawn; after ``SPAWN_TRIES`` draws (never seen) the moving obstacles are removed.
        """
        if idx is None:
            idx = torch.arange(self.num_envs, device=self.device)
        count = int(idx.numel())
        if count == 0:
            return
        if self._fused is not None:  # the kernel writes behind the version counters
            self._fused = self._fused._replace(obs=None)
        # the kernel draws from the stream itself (``native_step.spawn``); the scenes' ids are
        # made only where they are needed
        in_kernel = self.native and self._spawn_uniforms is not None
        ids: Tensor | None = None
        if self._only_scene is None:
            ids = sample_scene_ids(self.weights, count, self.generator)
        elif not in_kernel:
            ids = torch.full((count,), self._only_scene, dtype=torch.long, device=self.device)
        if not self.native:  # the kernel writes the ids (and zeroes t) with the layouts
            assert ids is not None
            self.scene_id[idx] = ids
        # the kernel observes the rows it lays out (the last layout of each row is observed)
        observed = in_kernel and observe_into is not None and not self.perception.active
        pending = idx
        for _ in range(SPAWN_TRIES):
            scene_ids = ids if pending is idx else self.scene_id[pending]
            if in_kernel:
                if self._spawn_native(pending, scene_ids,
                                      observe_into if observed else None) == 0:
                    break  # nothing to certify
            else:
                assert scene_ids is not None  # made where the kernel does not draw
                draws = draw_spawns(int(pending.numel()), self.config, self.generator,
                                    self.dtype, self.device, uniforms=self._spawn_uniforms)
                if self.native:
                    if self._place_native(pending, scene_ids, draws) == 0:
                        break  # nothing to certify
                else:
                    self._place(pending, layouts_from_draws(scene_ids, self.config, draws))
            pending = pending[~self._spawn_certified(pending)]
            if pending.numel() == 0:
                break
        else:
            self.obstacle_mask[pending] &= (self.obstacle_velocity[pending] == 0).all(-1)
            self.spawns_without_moving += int(pending.numel())
            if observed and observe_into is not None:  # observed before their moving
                self.observe_rows_into(observe_into, pending)  # obstacles were removed
        if not self.native:
            self.t[idx] = 0
        if self.perception.active:
            self.perception.observe(self.obstacle_position, self.obstacle_velocity,
                                    self.obstacle_mask, None if idx.numel() == self.num_envs
                                    else idx)
        if observe_into is not None and not observed:
            self.observe_rows_into(observe_into, idx)

    def _spawn_uniforms(self, count: int) -> Tensor:
        """The spawns' next ``count`` uniform draws (``spawn_stream``)."""
        if self.native:
            return native_step.uniforms(self.spawn_stream, count)
        return self.spawn_stream.uniforms(count, self.device, self.dtype)

    def _spawn_native(self, idx: Tensor, scene_ids: Tensor | None,
                      observe_into: Tensor | None = None) -> int:
        """New spawns in the envs ``idx`` drawn from ``spawn_stream`` and laid out in the C
        kernel (``native_step.spawn``: the draws of ``_spawn_uniforms``, never held; scene
        ``_only_scene`` where ``scene_ids`` is None), in place as ``_place_native``, their
        rows observed into ``observe_into`` when given; returns how many have moving
        obstacles to certify."""
        cached = self._derived_fresh()
        state = (self.position, self.velocity, self.goal, self.obstacle_position,
                 self.obstacle_velocity, self.obstacle_radius, self.obstacle_mask)
        assert self._layout_consts is not None
        moving = native_step.spawn(idx, scene_ids, -1 if self._only_scene is None
                                   else self._only_scene, self.spawn_stream,
                                   self._layout_consts, state,
                                   self._derived if cached else None, self.arena_low,
                                   self.arena_high, self.scene_id, self.t, obs=observe_into,
                                   robot_radius=self.config.robot_radius)
        self._derived_of = (self.obstacle_radius, self.obstacle_mask, self._versions()) \
            if cached else None
        return moving

    def _place_native(self, idx: Tensor, scene_ids: Tensor, draws: Any) -> int:
        """``_place`` of the layouts of ``draws`` in the C kernel (in place, the kept derived
        tensors too); returns how many of the spawns have moving obstacles to certify."""
        cached = self._derived_fresh()
        state = (self.position, self.velocity, self.goal, self.obstacle_position,
                 self.obstacle_velocity, self.obstacle_radius, self.obstacle_mask)
        assert self._layout_consts is not None
        moving = native_step.place_layouts(idx, scene_ids, draws, self._layout_consts, state,
                                           self._derived if cached else None, self.arena_low,
                                           self.arena_high, self.scene_id, self.t)
        # written behind torch's back: the version counters did not move, so the kept derived
        # tensors are fresh only where the kernel wrote them too
        self._derived_of = (self.obstacle_radius, self.obstacle_mask, self._versions()) \
            if cached else None
        return moving

    def _place(self, idx: Tensor, layout: Layout) -> None:
        cached = self._derived_fresh()
        self.position[idx] = layout.start
        self.velocity[idx] = 0.0
        self.goal[idx] = layout.goal
        self.obstacle_position[idx] = layout.obstacle_position
        self.obstacle_velocity[idx] = layout.obstacle_velocity
        self.obstacle_radius[idx] = layout.obstacle_radius
        self.obstacle_mask[idx] = layout.obstacle_mask
        if cached:  # the respawned rows only
            clearance, low, high = self._derived
            clearance[idx] = torch.where(
                layout.obstacle_mask, layout.obstacle_radius + self.config.robot_radius, 0.0
            )
            low[idx], high[idx] = obstacle_box(layout.obstacle_radius, self.arena_low,
                                               self.arena_high)
            self._derived_of = (self.obstacle_radius, self.obstacle_mask, self._versions())

    def _spawn_certified(self, idx: Tensor) -> Tensor:
        """(len(idx),) whether the new spawns ``idx`` are certified for the whole episode
        (static-only spawns are, by construction; ``dynamic_fast`` spawns are not required
        to be: that scene lies outside the guarantee)."""
        from parallelcbf_core.safety.backup import certify

        moving = (self.obstacle_velocity[idx] != 0).any(-1) & self.obstacle_mask[idx]
        has = moving.any(1) & (self.scene_id[idx] != SCENE_IDS["dynamic_fast"])
        ok = torch.ones_like(has)
        if bool(has.any()):
            rows = idx[has]
            state = self.true_safety_state()
            sub = SafetyState(
                position=state.position[rows], velocity=state.velocity[rows],
                obstacle_position=state.obstacle_position[rows],
                obstacle_velocity=state.obstacle_velocity[rows],
                obstacle_radius=state.obstacle_radius[rows],
                obstacle_mask=state.obstacle_mask[rows], arena_low=state.arena_low,
                arena_high=state.arena_high, accel_limit=state.accel_limit, dt=state.dt,
                obstacle_low=self._derived[1][rows], obstacle_high=self._derived[2][rows],
                horizon=torch.full((rows.numel(),), MAX_STEPS, dtype=torch.int64,
                                   device=self.device))
            ok[has] = certify(sub, dodge_steps=self.spawn_dodge_steps)
        return ok

    def advance(self, action: Tensor, idle: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One physics step of every env; returns ``(reward, termination_reason)``, each (N,).
        ``idle`` (N,) bool: envs whose step is discarded (they ended and are respawned next),
        left out of the running barrier minimum."""
        state = (self.position, self.velocity, self.goal, self.obstacle_position,
                 self.obstacle_velocity, self.obstacle_radius, self.obstacle_mask, self.t, action,
                 self.arena_low, self.arena_high, self.config.robot_radius)
        fused = None
        if self._native_step:  # physics, flags and (without noise) the observation at once
            step = native_step.physics(*state, DT, ACCEL_LIMIT, MAX_STEPS, GOAL_RADIUS,
                                       recycler=self._recycler,
                                       observe=not self.perception.active, flags=True,
                                       observe_twice=self.observation_copies, idle=idle,
                                       h_min=False)
            outputs = step.outputs
        else:
            outputs = self._physics(*state)
        (self.position, self.velocity, self.obstacle_position, self.obstacle_velocity, self.t,
         reward, reason, collision, out, h_min) = outputs
        if self._native_step:
            #: the kernel's count and flags of this step's reasons (``record``, ``step_flags``
            #: of these very reasons) and its observation (``observation``, while the state
            #: it observed is unchanged)
            fused = _Fused(reason, step.counts, step.flags, step.obs,
                           self._observed_versions() if step.obs is not None else None,
                           step.obs_copy)
        self._fused = fused
        self.last_violations = ConstraintViolations(collision=collision, out_of_arena=out)
        if self._native_step:  # the kernel's amin of the kept envs' h_hard
            if step.kept:
                self.h_hard_min = min(self.h_hard_min, step.kept_h_min)
        else:
            kept = h_min if idle is None else h_min[~idle]
            if kept.numel():
                self.h_hard_min = min(self.h_hard_min, float(kept.amin()))
        if self.perception.active:
            self.perception.observe(self.obstacle_position, self.obstacle_velocity,
                                    self.obstacle_mask)
        return reward, reason

    @property
    def zeroes_nonfinite_actions(self) -> bool:
        """Whether ``advance`` itself counts a non-finite action entry as 0 (the C kernel
        does), so that ``batched.as_action`` need not (``finite=False``)."""
        return self._native_step

    def record(self, reason: Tensor) -> None:
        """Add finished episodes to the running counts."""
        fused = self._fused
        if fused is not None and fused.reason is reason:  # the kernel counted them
            count_codes(self.counts, fused.counts)
        else:
            count_finished(self.counts, reason)

    def step_flags(self, reason: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor] | None:
        """``(done, terminated, truncated, ended envs)`` of the last step's ``reason`` as the
        kernel wrote them; None for any other tensor (``WorldVecEnv.step`` computes them)."""
        fused = self._fused
        return fused.flags if fused is not None and fused.reason is reason else None

    def _observed_versions(self) -> tuple[int, ...]:
        """The version counters of the tensors an observation reads (spelled out: read every
        step, and a generator over them costs more than the reads)."""
        return (self.position._version, self.velocity._version, self.goal._version,
                self.obstacle_position._version, self.obstacle_velocity._version,
                self.obstacle_radius._version, self.obstacle_mask._version)

    def observation(self, idx: Tensor | None = None) -> Tensor:
        """The (N, obs_dim) observation (layout: module doc), or its rows ``idx`` (eager:
        their number changes from call to call)."""
        fused = self._fused
        if idx is None and fused is not None and fused.obs is not None:
            # the step's own observation, handed out once, while nothing changed the state
            if fused.versions == self._observed_versions():
                self._fused = fused._replace(obs=None, handed=fused.obs,
                                             handed_version=fused.obs._version)
                return fused.obs
            self._fused = fused._replace(obs=None, obs_copy=None)
        obstacle_position, obstacle_velocity = self.perceived_obstacles()
        state = (self.position, self.velocity, self.goal, obstacle_position,
                 obstacle_velocity, self.obstacle_radius, self.obstacle_mask)
        if self._native_step:
            return native_step.observe(*state, self.config.robot_radius, rows=idx,
                                       recycler=self._recycler if idx is None else None)
        if idx is None:
            full: Tensor = self._observe(*state, self.config.robot_radius)
            return full
        p, v, goal, o, ov, radius, mask = (x[idx] for x in state)
        return observe(p, v, goal, o, ov, radius, mask, self.config.robot_radius)

    def copy_observation(self, obs: Tensor) -> Tensor:
        """A copy of the observation ``obs`` (a reused buffer where ``native``)."""
        if not self._native_step:
            return obs.clone()
        fused = self._fused
        if (fused is not None and fused.obs_copy is not None and fused.handed is obs
                and obs._version == fused.handed_version):
            # the kernel wrote the step's observation twice; hand the second copy out once
            self._fused = fused._replace(obs_copy=None)
            return fused.obs_copy
        copy = self._recycler.empty(*obs.shape, dtype=obs.dtype)
        copy.copy_(obs)
        return copy

    def observe_rows_into(self, out: Tensor, idx: Tensor) -> None:
        """``out[idx] = observation(idx)``, in place (in the kernel without the copies)."""
        if not self._native_step:
            out[idx] = self.observation(idx)
            return
        obstacle_position, obstacle_velocity = self.perceived_obstacles()
        native_step.observe(self.position, self.velocity, self.goal, obstacle_position,
                            obstacle_velocity, self.obstacle_radius, self.obstacle_mask,
                            self.config.robot_radius, rows=idx, out=out, out_rows=idx)

    @property
    def obs_dim(self) -> int:
        return 3 * self.dim + (2 * self.dim + 2) * self.config.max_obstacles

    def clearance_radius(self) -> Tensor:
        """(N, M) obstacle radius + robot radius, 0 in empty slots (kept between calls:
        ``_fresh_derived``)."""
        return self._fresh_derived()[0]

    def obstacle_box(self) -> tuple[Tensor, Tensor]:
        """(N, M, D) each obstacle centre's reflection box (``obstacle_box``)."""
        _, low, high = self._fresh_derived()
        return low, high

    def _fresh_derived(self) -> tuple[Tensor, Tensor, Tensor]:
        """The clearance radii and reflection boxes, recomputed only when the radii or the
        mask changed (their version counters say so: respawns and in-place edits both count),
        since they change only with the episodes."""
        if not self._derived_fresh():
            clearance = torch.where(
                self.obstacle_mask, self.obstacle_radius + self.config.robot_radius, 0.0
            )
            low, high = obstacle_box(self.obstacle_radius, self.arena_low, self.arena_high)
            self._derived = (clearance, low.contiguous(), high.contiguous())
            self._derived_of = (self.obstacle_radius, self.obstacle_mask, self._versions())
        return self._derived

    def _versions(self) -> tuple[int, int]:
        return (self.obstacle_radius._version, self.obstacle_mask._version)

    def _derived_fresh(self) -> bool:
        """Whether the kept clearance radii and boxes are those of the current radii and
        mask."""
        cached = self._derived_of
        return (cached is not None and cached[0] is self.obstacle_radius
                and cached[1] is self.obstacle_mask and cached[2] == self._versions())

    def perceived_obstacles(self) -> tuple[Tensor, Tensor]:
        """(N, M, D) the obstacle positions and velocities the env reports: the true ones, or
        with ``perception_noise`` their noisy copies of this step."""
        return self.perception.perceived(self.obstacle_position, self.obstacle_velocity)

    def safety_state(self) -> SafetyState:
        """The state the filter sees (with ``perception_noise``: the perceived obstacles)."""
        return self._safety_state(*self.perceived_obstacles())

    def true_safety_state(self) -> SafetyState:
        """The true state, without perception noise: what decides collisions."""
        return self._safety_state(self.obstacle_position, self.obstacle_velocity)

    def _safety_state(self, obstacle_position: Tensor, obstacle_velocity: Tensor
                      ) -> SafetyState:
        clearance, low, high = self._fresh_derived()
        return SafetyState(
            position=self.position,
            velocity=self.velocity,
            obstacle_position=obstacle_position,
            obstacle_velocity=obstacle_velocity,
            obstacle_radius=clearance,
            obstacle_mask=self.obstacle_mask,
            arena_low=self.arena_low,
            arena_high=self.arena_high,
            accel_limit=ACCEL_LIMIT,
            dt=DT,
            obstacle_low=low,
            obstacle_high=high,
            horizon=(native_step.horizon(self.t, MAX_STEPS, self._recycler)
                     if self.native and self.t.dtype == torch.int32
                     else MAX_STEPS - self.t),
        )

    def safety_metrics(self) -> dict[str, float]:
        return {**episode_rates(self.counts), "h_hard_min": self.h_hard_min}


class Toy2DAvoidanceVecEnv(WorldVecEnv):
    """N Toy2D episodes stepped as one batch (``WorldVecEnv``).

    Args:
        num_envs: batch size N.
        scene: ``open``, ``single``, ``multi``, ``dynamic``, ``dynamic_fast``, or a dict of
            weights over them.
        seed: seed of the env's torch generator (``reset(seed=...)`` reseeds it).
        device: torch device of every tensor the env returns.
        compile: fuse the per-step physics and observation with ``torch.compile``
            (``Toy2DWorld``): same results, several times faster at large N.
        config: the scenes' geometry and speeds (``SceneConfig``; default its defaults).
        perception_noise: std (m) of the Gaussian noise on the obstacle positions reported in
            the observation and ``safety_state()`` (``envs.perception``); 0: exact.
        perception_noise_velocity: std (m/s) of the noise on moving obstacles' velocities;
            None: the same number as ``perception_noise``.
        autoreset_mode: ``SAME_STEP`` (default), ``NEXT_STEP`` (for gymnasium's stateful
            vector wrappers) or ``DISABLED``; an ``AutoresetMode`` or its name
            (``WorldVecEnv``).
        native: run the step (physics, observation, the respawns' arithmetic) in the C kernel
            (``envs.native_step``): the same results bit for bit, several times faster than
            eager torch. ``None`` (default): on CPU where it is available, else torch;
            ``True``: required (an error where it cannot run); ``False``: torch. With
            ``compile=True`` the physics and observation are the compiled ones and only the
            respawns run in the kernel.
    """

    world: Toy2DWorld

    def __init__(
        self,
        num_envs: int,
        scene: Scene = "single",
        seed: int | None = None,
        device: str | torch.device = "cpu",
        compile: bool = False,
        config: SceneConfig | None = None,
        perception_noise: float = 0.0,
        perception_noise_velocity: float | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
        native: bool | None = None,
    ):
        world = Toy2DWorld(num_envs, scene=scene, seed=seed, device=device, config=config,
                           compile=compile, perception_noise=perception_noise,
                           perception_noise_velocity=perception_noise_velocity, native=native)
        super().__init__(world, scene, accel_limit=ACCEL_LIMIT, max_episode_steps=MAX_STEPS,
                         autoreset=autoreset_mode)


class Toy2DAvoidanceEnv(WorldEnv):
    """One Toy2D episode with the gymnasium single-env API (``WorldEnv``); the arguments are
    those of ``Toy2DAvoidanceVecEnv``."""

    world: Toy2DWorld

    def __init__(
        self, scene: Scene = "single", seed: int | None = None,
        device: str | torch.device = "cpu", perception_noise: float = 0.0,
        perception_noise_velocity: float | None = None, native: bool | None = None,
    ):
        super().__init__(Toy2DWorld(1, scene=scene, seed=seed, device=device,
                                    perception_noise=perception_noise,
                                    perception_noise_velocity=perception_noise_velocity,
                                    native=native),
                         accel_limit=ACCEL_LIMIT, max_episode_steps=MAX_STEPS)
