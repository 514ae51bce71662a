"""Batched state and physics of N quadrotor episodes on ``mujoco.batch``; no gymnasium API.

One env step (``DT`` = 0.05 s, as Toy2D) is 5 MuJoCo steps of the model's 10 ms timestep; the
tracking controller is recomputed before every substep (100 Hz; 200 Hz tracked no better).

The safety contract: a tube around a certified reference
-------------------------------------------------------
The action is an acceleration command ``a`` in the box ``|a_i| <= ACCEL_LIMIT``. The env keeps a
reference state ``(p_ref, v_ref)`` that integrates it with ``dynamics.double_integrator_step``
(float32 torch, bit-identical to the filter's prediction), and the drone's rotors track that
reference (``controller``). ``safety_state()`` reports the reference, so the filter's
discrete-time guarantee holds for it exactly, with every barrier inflated by
``TRACKING_MARGIN``: obstacle clearance radii grow by it and the keep-in box shrinks by it. The
physical drone stays within ``TRACKING_MARGIN`` of the reference (the tests measure this on
the worst command sequences of the box), so a certified reference keeps the drone's bounding
sphere (``robot_radius``) off every obstacle, wall, floor and ceiling.

Pillars are vertical cylinders from floor to ceiling: ``safety_state()`` reports them as
static obstacles with ``obstacle_planar`` set, so only the horizontal distance to the axis
counts. Spheres are 3-D; moving ones travel at constant velocity and reflect specularly off
the walls, floor and ceiling (``dynamics.reflect_obstacles``, in the box where the sphere's
surface touches them), between the env's steps too (each MuJoCo substep places them on that
billiard path): the motion ``safety_state()`` gives the filter through ``obstacle_low`` /
``obstacle_high``. Spawns with moving spheres are drawn until the backup certificate holds
for the whole episode (``safety.backup``), as in Toy2D.

Ground truth comes from MuJoCo: the drone is the only body whose geoms collide, the model's
contact sensors count its contacts with the floor and with the walls or ceiling, and the rest of
``ncon`` are contacts with obstacles. Every substep state (and the final one) is checked.

``perception_noise`` (``envs.perception``): the obstacles' positions and velocities in the
observation and ``safety_state()`` carry Gaussian noise; MuJoCo and the true state decide
contacts (``true_safety_state()``).
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import mujoco.batch
import numpy as np
import torch
from torch import Tensor

from parallelcbf_core.dynamics import double_integrator_step, reflect_obstacles
from parallelcbf_core.envs.batched import (
    count_finished,
    episode_rates,
    new_counts,
    termination_reason,
)
from parallelcbf_core.envs.mujoco_uav.controller import (
    QuadrotorParams,
    TrackingController,
)
from parallelcbf_core.envs.perception import Perception
from parallelcbf_core.envs.scenes import (
    SCENE_IDS,
    SceneConfig,
    sample_layouts,
    sample_scene_ids,
    scene_weights,
)
from parallelcbf_core.safety.backup import DODGE_STEPS
from parallelcbf_core.types import ConstraintViolations, SafetyState

MODEL_PATH = Path(__file__).resolve().parent / "assets" / "uav.xml"

DT = 0.05
ACCEL_LIMIT = 1.0
MAX_STEPS = 200
GOAL_RADIUS = 0.15
ARENA_HALF_WIDTH = 3.0
ARENA_HEIGHT = 3.0
#: Bound on the distance between the drone and its reference, metres: more than twice the
#: worst tracking error measured over the box's worst command sequences (22 mm).
TRACKING_MARGIN = 0.05
#: Heights of spawns, goals and sphere centres (the 2-D scene sampler places x and y)
SPAWN_HEIGHT = (0.6, 2.4)
#: Moving spheres get a vertical speed uniform in +-this (m/s) on top of Toy2D's planar one
SPHERE_VERTICAL_SPEED = 0.2
NUM_SLOTS = 6
NUM_SPHERES = 3
#: Draws of a spawn with moving spheres before they are removed (``UAVWorld.respawn``)
SPAWN_TRIES = 16
#: Observation length: 3 D + 9 M with D = 3, M = 6
OBS_DIM = 9 + 9 * NUM_SLOTS

Scene = str | Mapping[str, float]


def _mirror(position: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """A point moved past a face of its box, mirrored back about it: where a sphere on its
    billiard path is within a step (at most one reflection per axis and step)."""
    position = np.where(position > high, 2.0 * high - position, position)
    return np.where(position < low, 2.0 * low - position, position)


def load_model() -> mujoco.MjModel:
    """The packaged MJCF model (``assets/uav.xml``)."""
    return mujoco.MjModel.from_xml_path(str(MODEL_PATH))


def bounding_radius(model: mujoco.MjModel) -> float:
    """Radius about the drone's centre of mass of a sphere holding all its collision geoms."""
    body = model.body("drone").id
    geoms = np.flatnonzero((model.geom_bodyid == body) & (model.geom_contype > 0))
    reach = np.linalg.norm(model.geom_pos[geoms] - model.body_ipos[body], axis=1)
    return float((reach + model.geom_rbound[geoms]).max())


def available_threads() -> int:
    """CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


@dataclass(frozen=True)
class ContactFlags:
    """Which envs' drones touched what during the last step (any substep), each (N,) bool."""

    obstacle: Tensor
    floor: Tensor
    walls: Tensor  # walls or ceiling


class UAVWorld:
    """N quadrotor episodes: scene sampling, batched MuJoCo physics, termination, ground truth.

    Positions are world metres with the floor at z = 0; the arena is
    ``[-3, 3] x [-3, 3] x [0, 3]``.

    ``perception_noise`` / ``perception_noise_velocity``: std of the Gaussian noise on the
    reported obstacle positions (m; pillars too, whose height the filter ignores) and moving
    spheres' velocities (m/s; None: the same number), drawn once per step from a generator of
    its own (``envs.perception``); MuJoCo simulates the true state.
    """

    #: length of one observation
    obs_dim: int = OBS_DIM

    def __init__(
        self,
        num_envs: int,
        scene: Scene = "single",
        seed: int | None = None,
        nthread: int | None = None,
        perception_noise: float = 0.0,
        perception_noise_velocity: float | None = None,
        scene_settings: Mapping[str, Any] | None = None,
    ):
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.num_envs = n = num_envs
        self.dim = 3
        self.dtype = torch.float32
        self.device = torch.device("cpu")
        self.weights = scene_weights(scene)
        self.generator = torch.Generator()
        seed = secrets.randbits(63) if seed is None else int(seed)
        self.generator.manual_seed(seed)
        self.perception = Perception(perception_noise, perception_noise_velocity, seed,
                                     self.device)

        self.model = load_model()
        substeps = DT / self.model.opt.timestep
        self.substeps = round(substeps)
        if abs(substeps - self.substeps) > 1e-9:
            raise ValueError(f"model timestep must divide DT={DT}, got {self.model.opt.timestep}")
        self.params = QuadrotorParams.from_model(self.model)
        self.controller = TrackingController(self.params)
        self.robot_radius = bounding_radius(self.model)
        #: the 2-D sampler's robot radius carries the margin, so spawns are certified for it;
        #: the model fixes the plane, the arena, the slots and the radius, ``scene_settings``
        #: (``envs.scenes.SpawnSettings``'s fields) the rest
        self.scene_config = SceneConfig(
            **dict(scene_settings or {}),
            dim=2,
            arena_half_width=ARENA_HALF_WIDTH,
            max_obstacles=NUM_SLOTS,
            robot_radius=self.robot_radius + TRACKING_MARGIN,
        )
        threads = min(nthread or available_threads(), n)
        self.batch = mujoco.batch.Batch(self.model, nsim=n, nthread=threads)
        self._bind_model()

        inset = self.robot_radius + TRACKING_MARGIN
        self.arena_low = torch.tensor([-ARENA_HALF_WIDTH, -ARENA_HALF_WIDTH, 0.0]) + inset
        self.arena_high = torch.tensor([ARENA_HALF_WIDTH, ARENA_HALF_WIDTH, ARENA_HEIGHT]) - inset
        self._box_low = np.array([-ARENA_HALF_WIDTH, -ARENA_HALF_WIDTH, 0.0])
        self._box_high = np.array([ARENA_HALF_WIDTH, ARENA_HALF_WIDTH, ARENA_HEIGHT])

        m, zeros = NUM_SLOTS, torch.zeros
        self.p_ref = zeros(n, 3)
        self.v_ref = zeros(n, 3)
        self.goal = zeros(n, 3)
        self.obstacle_position = zeros(n, m, 3)  # pillars: z is the cylinder's mid-height
        self.obstacle_velocity = zeros(n, m, 3)
        self.obstacle_radius = zeros(n, m)  # physical
        self.obstacle_mask = zeros(n, m, dtype=torch.bool)
        self.is_pillar = zeros(n, m, dtype=torch.bool)
        self.scene_id = zeros(n, dtype=torch.long)
        self.t = zeros(n, dtype=torch.int32)
        self.last_violations = ConstraintViolations(
            collision=zeros(n, dtype=torch.bool), out_of_arena=zeros(n, dtype=torch.bool)
        )
        self.last_contacts = ContactFlags(*(zeros(n, dtype=torch.bool) for _ in range(3)))
        self.counts = new_counts()
        #: spawns whose moving spheres were removed after SPAWN_TRIES uncertified draws
        self.spawns_without_moving = 0
        #: the backup library spawns are certified for (``certify_spawns_for``: the filter's)
        self.spawn_dodge_steps = DODGE_STEPS
        self.contact_counts = {"obstacle": 0, "floor": 0, "walls": 0}
        self.h_hard_min = float("inf")
        self.clearance_min = float("inf")
        self.tracking_error_max = 0.0

    def _bind_model(self) -> None:
        b, model = self.batch, self.model
        self._qpos = b.bind("qpos")
        self._qvel = b.bind("qvel")
        self._ctrl = b.bind("ctrl")
        self._act = b.bind("act")
        self._mocap = b.bind("mocap_pos")
        self._sensordata = b.bind("sensordata")
        self._ncon = b.bind("ncon")
        self._geom_size = b.expand("geom_size")
        self._geom_rbound = b.expand("geom_rbound")
        self._geom_aabb = b.expand("geom_aabb")

        def mocap(name: str) -> int:
            return int(model.body_mocapid[model.body(name).id])

        self._pillar_mocap = np.array([mocap(f"pillar{i}") for i in range(NUM_SLOTS)])
        self._sphere_mocap = np.array([mocap(f"sphere{i}") for i in range(NUM_SPHERES)])
        self._pillar_geom = np.array([model.geom(f"pillar{i}").id for i in range(NUM_SLOTS)])
        self._sphere_geom = np.array([model.geom(f"sphere{i}").id for i in range(NUM_SPHERES)])
        self._pillar_half_height = float(model.geom_size[self._pillar_geom[0], 1])
        bodies = np.flatnonzero(model.body_mocapid >= 0)
        self._parked = np.empty((model.nmocap, 3))  # the model's (outside-the-arena) places
        self._parked[model.body_mocapid[bodies]] = model.body_pos[bodies]
        self._floor_sensor = int(model.sensor_adr[model.sensor("floor").id])
        self._arena_sensor = int(model.sensor_adr[model.sensor("arena").id])

    def seed(self, seed: int) -> None:
        self.generator.manual_seed(int(seed))
        self.perception.seed(int(seed))

    def respawn(self, idx: Tensor | None = None) -> None:
        """New episodes in the envs ``idx`` (sorted; all when None) from the scene weights;
        a spawn with moving spheres is redrawn until it is certified for the whole episode
        (as ``Toy2DWorld.respawn``)."""
        if idx is None:
            idx = torch.arange(self.num_envs)
        n = int(idx.numel())
        if n == 0:
            return
        self.scene_id[idx] = sample_scene_ids(self.weights, n, self.generator)
        pending = idx
        for _ in range(SPAWN_TRIES):
            self._draw(pending)
            pending = pending[~self._spawn_certified(pending)]
            if pending.numel() == 0:
                break
        else:
            self.obstacle_mask[pending] &= (self.obstacle_velocity[pending] == 0).all(-1)
            self.spawns_without_moving += int(pending.numel())
        self.t[idx] = 0
        self._place(idx.numpy())
        if self.perception.active:
            self.perception.observe(self.obstacle_position, self.obstacle_velocity,
                                    self.obstacle_mask, None if n == self.num_envs else idx)

    def _draw(self, idx: Tensor) -> None:
        """Layouts for the envs ``idx`` of their (already drawn) scenes."""
        g = self.generator
        n = int(idx.numel())
        ids = self.scene_id[idx]
        layout = sample_layouts(ids, self.scene_config, g, self.dtype)
        lo, hi = SPAWN_HEIGHT
        heights = lo + (hi - lo) * torch.rand(n, 2 + NUM_SLOTS, generator=g)
        vz = SPHERE_VERTICAL_SPEED * (2.0 * torch.rand(n, NUM_SLOTS, generator=g) - 1.0)

        slot = torch.arange(NUM_SLOTS).unsqueeze(0)
        moving_scene = (ids == SCENE_IDS["dynamic"]) | (ids == SCENE_IDS["dynamic_fast"])
        sphere = layout.obstacle_mask & moving_scene.unsqueeze(1) & (slot < NUM_SPHERES)
        pillar = layout.obstacle_mask & ~sphere
        z = torch.where(sphere, heights[:, 2:], torch.full_like(vz, self._pillar_half_height))
        velocity = torch.cat(
            [layout.obstacle_velocity, torch.where(sphere, vz, 0.0).unsqueeze(-1)], dim=-1
        )
        self.p_ref[idx] = torch.cat([layout.start, heights[:, :1]], dim=1)
        self.v_ref[idx] = 0.0
        self.goal[idx] = torch.cat([layout.goal, heights[:, 1:2]], dim=1)
        self.obstacle_position[idx] = torch.cat([layout.obstacle_position, z.unsqueeze(-1)], -1)
        self.obstacle_velocity[idx] = velocity
        self.obstacle_radius[idx] = layout.obstacle_radius
        self.obstacle_mask[idx] = layout.obstacle_mask
        self.is_pillar[idx] = pillar

    def _spawn_certified(self, idx: Tensor) -> Tensor:
        """(len(idx),) whether the new spawns ``idx`` are certified for the whole episode."""
        from parallelcbf_core.safety.backup import certify

        moving = (self.obstacle_velocity[idx] != 0).any(-1) & self.obstacle_mask[idx]
        has = moving.any(1) & (self.scene_id[idx] != SCENE_IDS["dynamic_fast"])
        ok = torch.ones_like(has)
        if bool(has.any()):
            rows = idx[has]
            state = self.true_safety_state()
            low, high = self.obstacle_box()
            ok[has] = certify(SafetyState(
                position=state.position[rows], velocity=state.velocity[rows],
                obstacle_position=state.obstacle_position[rows],
                obstacle_velocity=state.obstacle_velocity[rows],
                obstacle_radius=state.obstacle_radius[rows],
                obstacle_mask=state.obstacle_mask[rows], arena_low=state.arena_low,
                arena_high=state.arena_high, accel_limit=state.accel_limit, dt=state.dt,
                obstacle_low=low[rows], obstacle_high=high[rows],
                obstacle_planar=self.is_pillar[rows],
                horizon=torch.full((rows.numel(),), MAX_STEPS, dtype=torch.int64)),
                dodge_steps=self.spawn_dodge_steps)
        return ok

    def _place(self, sims: np.ndarray) -> None:
        """Reset the MuJoCo state of ``sims`` to hover at the reference, obstacles in place."""
        self.batch.reset(sims, stage=mujoco.mjtStage.mjSTAGE_NONE)
        hover = self.params.hover_thrust
        self._qpos[sims, 0:3] = self.p_ref[sims].double().numpy()
        self._qpos[sims, 3:7] = (1.0, 0.0, 0.0, 0.0)
        self._qvel[sims] = 0.0
        self._act[sims] = hover
        self._ctrl[sims] = hover
        pos = self.obstacle_position[sims].double().numpy()
        radius = self.obstacle_radius[sims].double().numpy()
        pillar = self.is_pillar[sims].numpy()
        sphere = (self.obstacle_mask[sims] & ~self.is_pillar[sims])[:, :NUM_SPHERES].numpy()
        mocap = np.broadcast_to(self._parked, (len(sims), *self._parked.shape)).copy()
        mocap[:, self._pillar_mocap] = np.where(
            pillar[..., None], pos, mocap[:, self._pillar_mocap]
        )
        mocap[:, self._sphere_mocap] = np.where(
            sphere[..., None], pos[:, :NUM_SPHERES], mocap[:, self._sphere_mocap]
        )
        self._mocap[sims] = mocap
        self._resize(sims, self._pillar_geom, np.where(pillar, radius, 0.0), pillar=True)
        self._resize(sims, self._sphere_geom, np.where(sphere, radius[:, :NUM_SPHERES], 0.0))

    def _resize(
        self, sims: np.ndarray, geoms: np.ndarray, radius: np.ndarray, pillar: bool = False
    ) -> None:
        """Per-simulation radii of the obstacle geoms (and the bounds collision culling uses);
        slots of radius 0 are parked and keep their size."""
        keep = radius > 0
        rows = np.broadcast_to(sims[:, None], radius.shape)[keep]
        cols = np.broadcast_to(geoms, radius.shape)[keep]
        r = radius[keep]
        half = self._pillar_half_height if pillar else r
        self._geom_size[rows, cols, 0] = r
        self._geom_aabb[rows, cols, 3] = r
        self._geom_aabb[rows, cols, 4] = r
        self._geom_aabb[rows, cols, 5] = half
        self._geom_rbound[rows, cols] = np.hypot(r, half) if pillar else r

    def advance(self, action: Tensor, idle: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One env step of every env; returns ``(reward, termination_reason)``, each (N,).
        ``idle`` (N,) bool: envs whose step is discarded (they ended and are respawned next),
        left out of the contact counts and the running margins."""
        action = torch.clamp(action, -ACCEL_LIMIT, ACCEL_LIMIT)
        dist_before = torch.linalg.vector_norm(self.goal - self.position(), dim=-1)
        a = action.double().numpy()
        p0 = self.p_ref.double().numpy()
        v0 = self.v_ref.double().numpy()
        sphere_p = self.obstacle_position[:, :NUM_SPHERES].double().numpy()
        sphere_v = self.obstacle_velocity[:, :NUM_SPHERES].double().numpy()
        spheres_on = (self.obstacle_mask & ~self.is_pillar)[:, :NUM_SPHERES].numpy()[..., None]
        any_sphere = bool(spheres_on.any())
        box = self.obstacle_box()
        box_low = box[0][:, :NUM_SPHERES].double().numpy()
        box_high = box[1][:, :NUM_SPHERES].double().numpy()
        h = self.model.opt.timestep
        hits = np.zeros((self.num_envs, 3), dtype=np.int64)  # obstacle, floor, walls
        for j in range(self.substeps):
            t = j * h
            self._ctrl[:] = self.controller(
                self._qpos, self._qvel, p0 + v0 * t + (0.5 * t * t) * a, v0 + a * t, a
            )
            if any_sphere:
                spheres = self._mocap[:, self._sphere_mocap]
                self._mocap[:, self._sphere_mocap] = np.where(
                    spheres_on, _mirror(sphere_p + sphere_v * t, box_low, box_high), spheres
                )
            self.batch.step()  # its contact outputs describe the substep's starting state
            hits += self._contacts()
        self.p_ref, self.v_ref = double_integrator_step(self.p_ref, self.v_ref, action, DT)
        self._move_obstacles()
        if any_sphere:
            spheres = self._mocap[:, self._sphere_mocap]
            end = self.obstacle_position[:, :NUM_SPHERES].double().numpy()
            self._mocap[:, self._sphere_mocap] = np.where(spheres_on, end, spheres)
        self.batch.forward(stage=mujoco.mjtStage.mjSTAGE_POS)  # contacts of the final state
        hits += self._contacts()
        self.t += 1
        if self.perception.active:
            self.perception.observe(self.obstacle_position, self.obstacle_velocity,
                                    self.obstacle_mask)
        return self._judge(hits, dist_before, idle)

    def _contacts(self) -> np.ndarray:
        """(N, 3) bool: the drone touches an obstacle, the floor, the walls or ceiling."""
        floor = self._sensordata[:, self._floor_sensor]
        walls = self._sensordata[:, self._arena_sensor]
        obstacle = self._ncon - floor - walls
        return np.stack([obstacle, floor, walls], axis=1) > 0

    def _judge(self, hits: np.ndarray, dist_before: Tensor, idle: Tensor | None
               ) -> tuple[Tensor, Tensor]:
        flags = torch.from_numpy(hits > 0)
        self.last_contacts = ContactFlags(flags[:, 0], flags[:, 1], flags[:, 2])
        counted = hits if idle is None else hits[~idle.numpy()]
        for k, name in enumerate(("obstacle", "floor", "walls")):
            self.contact_counts[name] += int(counted[:, k].sum())
        qpos = self._qpos[:, 0:3]
        outside = ((qpos < self._box_low) | (qpos > self._box_high)).any(1)
        position = self.position()
        collision = self.last_contacts.obstacle
        out = self.last_contacts.floor | self.last_contacts.walls | torch.from_numpy(outside)
        dist = torch.linalg.vector_norm(self.goal - position, dim=-1)
        success = dist <= GOAL_RADIUS
        timeout = self.t >= MAX_STEPS
        reason = termination_reason(timeout, success, out, collision)
        self.last_violations = ConstraintViolations(collision=collision, out_of_arena=out)
        self._record_margins(position, idle)
        reward = (dist_before - dist) + success.to(self.dtype) - (collision | out).to(self.dtype)
        return reward, reason

    def _record_margins(self, position: Tensor, idle: Tensor | None = None) -> None:
        """Running minima of the physical barriers and maximum of the tracking error (over the
        envs not ``idle``)."""
        keep = slice(None) if idle is None else ~idle
        if idle is not None and bool(idle.all()):
            return
        rel = self._relative(position)
        dist = torch.linalg.vector_norm(rel, dim=-1)
        reach = self.obstacle_radius + self.robot_radius
        h_hard = torch.where(self.obstacle_mask, dist * dist - reach * reach, torch.inf)
        gap = torch.where(self.obstacle_mask, dist - reach, torch.inf).amin(1)
        lo = torch.from_numpy(self._box_low).to(self.dtype)
        hi = torch.from_numpy(self._box_high).to(self.dtype)
        walls = torch.cat([position - lo, hi - position], dim=1).amin(1) - self.robot_radius
        clearance = torch.minimum(gap, walls)[keep]
        self.clearance_min = min(self.clearance_min, float(clearance.min()))
        if h_hard.numel():
            self.h_hard_min = min(self.h_hard_min, float(h_hard[keep].min()))
        tracking = self.tracking_error()[keep]
        self.tracking_error_max = max(self.tracking_error_max, float(tracking.max()))

    def _move_obstacles(self) -> None:
        """Spheres: constant velocity, reflecting specularly off the walls, floor and ceiling
        (``dynamics.reflect_obstacles``, the law the filter predicts)."""
        low, high = self.obstacle_box()
        self.obstacle_position, self.obstacle_velocity = reflect_obstacles(
            self.obstacle_position, self.obstacle_velocity, DT, low, high)

    def obstacle_box(self) -> tuple[Tensor, Tensor]:
        """(N, M, 3) each obstacle centre's reflection box: the arena (floor to ceiling)
        shrunk by its physical radius."""
        r = self.obstacle_radius.unsqueeze(-1)
        high = torch.tensor([ARENA_HALF_WIDTH, ARENA_HALF_WIDTH, ARENA_HEIGHT]) - r
        low = torch.tensor([-ARENA_HALF_WIDTH, -ARENA_HALF_WIDTH, 0.0]) + r
        return low, high

    def record(self, reason: Tensor) -> None:
        """Add finished episodes to the running counts."""
        count_finished(self.counts, reason)

    def position(self) -> Tensor:
        """(N, 3) the drones' physical positions (centre of mass)."""
        return torch.from_numpy(self._qpos[:, 0:3].astype(np.float32))

    def velocity(self) -> Tensor:
        """(N, 3) the drones' physical linear velocities."""
        return torch.from_numpy(self._qvel[:, 0:3].astype(np.float32))

    def tracking_error(self) -> Tensor:
        """(N,) distance between each drone and its reference, metres."""
        error: Tensor = torch.linalg.vector_norm(self.position() - self.p_ref, dim=-1)
        return error

    def _relative(self, position: Tensor, obstacle_position: Tensor | None = None) -> Tensor:
        """(N, M, 3) obstacle (the true one, or ``obstacle_position``) minus ``position``;
        horizontal (z = 0) for pillars."""
        if obstacle_position is None:
            obstacle_position = self.obstacle_position
        rel = obstacle_position - position.unsqueeze(1)
        return torch.where(self.is_pillar.unsqueeze(-1), rel * torch.tensor([1.0, 1.0, 0.0]), rel)

    def observation(self, idx: Tensor | None = None) -> Tensor:
        """The (N, obs_dim) observation, or its rows ``idx`` (the physics dominates a UAV
        step, so rows are taken from the full one)."""
        if idx is not None:
            return self.observation()[idx]
        position = self.position()
        obstacle_position, obstacle_velocity = self.perceived_obstacles()
        mask = self.obstacle_mask.unsqueeze(-1)
        clearance = torch.where(self.obstacle_mask, self.obstacle_radius + self.robot_radius, 0.0)
        slots = torch.cat(
            [
                self._relative(position, obstacle_position) * mask,
                obstacle_velocity,
                clearance.unsqueeze(-1),
                mask.to(self.dtype),
                self.is_pillar.unsqueeze(-1).to(self.dtype),
            ],
            dim=-1,
        )
        return torch.cat(
            [position, self.velocity(), self.goal - position, slots.flatten(1)], dim=-1
        )

    def perceived_obstacles(self) -> tuple[Tensor, Tensor]:
        """(N, M, 3) the obstacle positions and velocities the env reports: the true ones, or
        with ``perception_noise`` their noisy copies of this step."""
        return self.perception.perceived(self.obstacle_position, self.obstacle_velocity)

    def safety_state(self) -> SafetyState:
        """The state the filter sees (with ``perception_noise``: the perceived obstacles)."""
        return self._safety_state(*self.perceived_obstacles())

    def true_safety_state(self) -> SafetyState:
        """The true state, without perception noise: what the contacts are checked against."""
        return self._safety_state(self.obstacle_position, self.obstacle_velocity)

    def _safety_state(self, obstacle_position: Tensor, obstacle_velocity: Tensor
                      ) -> SafetyState:
        low, high = self.obstacle_box()
        return SafetyState(
            position=self.p_ref,
            velocity=self.v_ref,
            obstacle_position=obstacle_position,
            obstacle_velocity=obstacle_velocity,
            obstacle_radius=torch.where(
                self.obstacle_mask,
                self.obstacle_radius + self.robot_radius + TRACKING_MARGIN,
                0.0,
            ),
            obstacle_mask=self.obstacle_mask,
            arena_low=self.arena_low,
            arena_high=self.arena_high,
            accel_limit=ACCEL_LIMIT,
            dt=DT,
            obstacle_low=low,
            obstacle_high=high,
            obstacle_planar=self.is_pillar,
            horizon=MAX_STEPS - self.t,
        )

    def safety_metrics(self) -> dict[str, float]:
        """Episode counts and rates, and the ground truth: ``h_hard_min`` and ``clearance_min``
        (the bounding sphere's least distance to an obstacle, wall, floor or ceiling) of the
        physical drone, ``tracking_error_max``, and ``*_contacts``, the number of MuJoCo
        contact checks (every substep state) that found the drone touching that class."""
        metrics = {**episode_rates(self.counts), "h_hard_min": self.h_hard_min}
        metrics["clearance_min"] = self.clearance_min
        metrics["tracking_error_max"] = self.tracking_error_max
        for name, count in self.contact_counts.items():
            metrics[f"{name}_contacts"] = float(count)
        return metrics
