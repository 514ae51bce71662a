"""The backup certificate: what keeps ``DualBarrierCBF`` safe around moving obstacles.

Braking is no backup against an obstacle that comes to you, so for moving obstacles the filter
is a backup-based safety filter (model predictive shielding with a library of backup
maneuvers; Kim, Menon, Trivedi and Panagou, arXiv 2604.02401, compare it with backup CBFs and
gatekeeper): an action runs only if, from the state it leads to, some backup maneuver of a
fixed library is verified collision-free against the obstacles' predicted motion and inside
the arena for the rest of the horizon.

The class of obstacles (what the guarantee covers)
--------------------------------------------------
* static obstacles (spheres, or in 3-D vertical cylinders, ``SafetyState.obstacle_planar``);
* moving obstacles whose future the filter knows: constant velocity, reflecting specularly off
  the faces of a known box (``dynamics.reflect_obstacles``, ``SafetyState.obstacle_low`` /
  ``obstacle_high``), any speed below one box width per step;
* over a known horizon of ``k`` steps (``SafetyState.horizon``: the episode's remaining steps).

The library ``L``
-----------------
``brake`` (the static filter's backup: per-axis full braking to rest, ``dynamics
.braking_action``, then rest), and for every direction ``d`` of ``{-1, 0, 1}^D \\ {0}`` and
``1 <= tau <= T`` (``dodge_steps``), the *dodge* ``(d, tau)``: full acceleration ``a d`` (a corner
or edge of the actuator box) for ``tau`` steps, then ``brake``. 8 directions in 2-D, 26 in 3-D.
``L`` is *tail-closed*: one step of ``(d, tau)`` leaves exactly the maneuver ``(d, tau - 1)``
(``(d, 0)`` is ``brake``), and one step of ``brake`` leaves ``brake``, because every phase is a
feedback of the current state or a count of steps.

The certified set
-----------------
``Safe_c(x, k)`` for a maneuver ``c`` from state ``x`` over ``k`` steps, with the trajectory
``x_0 = x, x_{j+1} = f(x_j, c)`` computed with the environment's own float32 dynamics
(``dynamics.double_integrator_step``, bit for bit):

* (S) static obstacles and walls: every state ``x_j`` the maneuver accelerates through,
  ``1 <= j <= min(tau, k)``, is in the static certified set (every braking barrier
  ``h_soft >= 0``, ``barriers.barrier_rows``, up to the float32 rounding ``STATIC_TOL``), so
  braking from ``x_tau`` keeps clear of them forever (the braking-box argument). The current
  state ``x_0``'s static safety is the static layer's invariant (braking never lowers a static
  barrier); ``certify`` checks it beside the maneuvers;
* (M) moving obstacles while the robot moves: for every step ``j = 1 .. min(J, k)`` (``J`` the
  step at which the robot is at rest: exactly zero velocity, which float32 braking reaches),
  the relative chord ``r_{j-1} -> r_j`` clears ``R + m + dev``, checked at its ends as
  ``|r|^2 >= (R + m + dev)^2 + |r_j - r_{j-1}|^2 / 4``; ``dev`` bounds the path's departure
  from the chord within the step (``a sqrt(D) dt^2 / 8`` for the robot, plus, where the
  obstacle reflects in it, ``2 a b / (a + b)`` per reflecting axis, ``a`` and ``b`` its travel
  before and after the face: continuous in its position), so the whole continuous path
  clears ``R + m``;
* (R) at rest: the robot's rest point clears every moving obstacle's continuous polyline
  (its billiard path, exactly, in float64) by ``R + m`` from step ``J`` to step ``k``.

``Cert(x, k)``: ``x`` is in the static certified set and some ``c`` in ``L`` has
``Safe_c(x, k)``. The margin ``m = eps + growth k``
(``MARGIN_EPS``, ``MARGIN_GROWTH``) shrinks by ``growth`` each step as ``k`` does, which covers
the float32 rounding of the env's obstacle step (a few 1e-7 m, against 1e-6): the prediction
made one step later differs from this one's by less than that.

The theorem
-----------
If ``Cert(x_t, k)`` holds, the action the filter executes leads to ``x_{t+1}`` with
``Cert(x_{t+1}, k - 1)`` (as seen by the next call, with its own prediction). Proof: the
filter executes ``u`` only after verifying (M) for the step ``x_t -> x_{t+1}(u)`` and some
``Safe_c(x_{t+1}, k - 1)`` (with the margin ``m(k)``, one ``growth`` above what the next call
needs); otherwise it executes the first action of a maneuver ``c*`` with ``Safe_{c*}(x_t, k)``
(found by a complete search of ``L``: ``x_t`` is certified), whose tail is in ``L`` (tail
closure) and certifies ``x_{t+1}``. By induction: from a certified start, no collision with
any obstacle of the class and no exit from the arena for ``k`` steps (between samples too).
When nothing moves, (M) and (R) are void, ``brake`` certifies every state the static filter
keeps certified, and the filter is exactly the static one.

Commitments and estimate errors
-------------------------------
The proof needs the next call to see the same obstacles as this one, up to ``growth``. Under
perception noise it does not, and a state certified with zero slack by one estimate is not by
the next: the robot can lose its backup at a distance of a fraction of a millimetre. So new
acceptances (the nominal action, a blend, the search) need the margin ``m + s`` (``s``,
``DualBarrierSettings.backup_slack``, 1 mm by default), and the filter remembers per env the
maneuver that certified the state its action leads to (``GateMemory``; the tail of that
maneuver under tail closure). Where the next call's state is exactly that state, the committed
maneuver is re-verified first with the margin ``m`` alone. The maneuver's clearance in truth is
the same at both calls, so while every estimate errs by less than ``s / 2`` the commitment is
never lost and the theorem holds against the true obstacles. Without noise nothing changes but
``m`` (a state is certified with ``m`` and new actions are accepted with ``m + s``).

Outside the class: obstacles that move otherwise (noisy perception:
``ChanceConstrainedDualBarrierCBF``), states no maneuver certifies (obstacles faster than the
robot can evade, spawns the env did not certify), or beyond the horizon. There the filter
makes a best effort (the maneuver whose first violation is latest) and flags ``fallback``.

This module is the batched torch implementation (CUDA, float64, and the reference the C kernel
``native/backup.c`` is tested against); the filter's decision procedure is ``backup_gate``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from parallelcbf_core.dynamics import braking_action, double_integrator_step
from parallelcbf_core.safety.barriers import barrier_rows
from parallelcbf_core.types import SafetyState

#: Base clearance margin of the backup checks, metres (as the barriers' numerical buffer).
MARGIN_EPS = 1e-3
#: (S) accepts a braking barrier down to -STATIC_TOL: float32 rounding of the positions lets
#: a braking step lower h_soft by ~1e-7 m where exact arithmetic cannot (the static filter's
#: own tests allow 1e-5); 0.1 mm is far above that and far below the 1 mm buffer inside
#: h_soft that keeps h_hard > 0.
STATIC_TOL = 1e-4
#: Growth of that margin per step of horizon, metres: above the float32 rounding of one env
#: step of an obstacle (about 2.4e-7 m per operation in a 6 m arena).
MARGIN_GROWTH = 1e-6
#: Default dodge length T of the library (steps of full acceleration), and rolling horizon.
DODGE_STEPS = 20
HORIZON = 200
#: The longest dodge the library may hold.
MAX_DODGE_STEPS = 200
#: The longest horizon the filter accepts (the margin grows by MARGIN_GROWTH per step).
MAX_HORIZON = 100_000
#: The blends of the static action into the backup's first action that are tried, largest
#: first (the executed action is u_backup + lam (u_static - u_backup)).
BLENDS = (0.5, 0.25)
#: Work per chunk of the torch path: envs x candidates x moving slots x steps.
_CHUNK_ELEMENTS = 1 << 23


def directions(dim: int, dtype: torch.dtype = torch.float32,
               device: str | torch.device = "cpu") -> Tensor:
    """(K, D) the dodge directions ``{-1, 0, 1}^D \\ {0}``: the axes first (+x, -x, +y, ...),
    then the rest in lexicographic order. K = 8 in 2-D, 26 in 3-D."""
    axes = []
    for i in range(dim):
        for sign in (1.0, -1.0):
            axis = [0.0] * dim
            axis[i] = sign
            axes.append(tuple(axis))
    rest = [tuple(float(x) for x in c) for c in itertools.product((-1, 0, 1), repeat=dim)
            if sum(x != 0 for x in c) > 1]
    return torch.tensor(axes + rest, dtype=dtype, device=device)


def num_candidates(dim: int, dodge_steps: int) -> int:
    """|L| = 1 + K T."""
    return 1 + (int(3**dim) - 1) * dodge_steps


def moving_slots(state: SafetyState) -> Tensor:
    """(N, M) bool: real slots with a non-zero velocity (the obstacles the backup checks)."""
    return state.obstacle_mask & (state.obstacle_velocity != 0).any(-1)


def static_view(state: SafetyState, moving: Tensor) -> SafetyState:
    """The state as the static layer sees it: the moving obstacles masked off."""
    return replace(state, obstacle_mask=state.obstacle_mask & ~moving)


@dataclass(frozen=True)
class GateInputs:
    """One batch prepared for the backup checks (envs that have moving obstacles only).

    Static part (float32, the static barriers' arithmetic): the obstacles with ``moving``
    masked off; moving part in float64, compacted to the envs' ``W`` moving slots.
    """

    position: Tensor  # (n, D) float32
    velocity: Tensor
    static_position: Tensor  # (n, M, D)
    static_velocity: Tensor
    static_radius: Tensor  # (n, M)
    static_mask: Tensor  # (n, M)
    planar: Tensor  # (n, M) bool
    arena_low: Tensor  # (n, D)
    arena_high: Tensor
    moving_position: Tensor  # (n, W, D) float64: offset into the box, o - low
    moving_velocity: Tensor  # (n, W, D) float64
    moving_radius: Tensor  # (n, W) float64
    moving_mask: Tensor  # (n, W) bool
    box_low: Tensor  # (n, W, D) float64 (0 width: no box)
    box_width: Tensor  # (n, W, D) float64, +inf without a box
    inv_width: Tensor  # (n, W, D) float64, 1 / box_width (0 without a box)
    horizon: Tensor  # (n,) int64
    margin: Tensor  # (n,) float64: the certified set's (a committed maneuver's) margin
    accel_limit: float
    dt: float
    #: what a new acceptance or search needs above ``margin`` (``DualBarrierSettings
    #: .backup_slack``)
    slack: float = 0.0
    #: (S) at a burn state: every static braking barrier at least this (-STATIC_TOL, and the
    #: slack above it with the acceptance margin; a float32 value, as the C kernel's)
    static_need: float = -STATIC_TOL

    def robust(self) -> GateInputs:
        """The same batch, checked with the acceptance margin ``margin + slack``."""
        need = torch.tensor(-STATIC_TOL, dtype=torch.float32) + torch.tensor(
            self.slack, dtype=torch.float32)
        return replace(self, margin=self.margin + self.slack, static_need=float(need))


def prepare(state: SafetyState, envs: Tensor, moving: Tensor, horizon: Tensor,
            slack: float = 0.0) -> GateInputs:
    """The gate's inputs for the envs ``envs`` (indices) of ``state``; ``moving`` (N, M) from
    ``moving_slots``, ``horizon`` (N,) int64 (the state's, or the filter's default)."""
    n_all, d = state.position.shape
    sel = moving[envs]
    width = max(int(sel.sum(1).max()), 1) if envs.numel() else 1
    order = torch.argsort((~sel).to(torch.int8), dim=1, stable=True)[:, :width]  # moving first
    take = order.unsqueeze(-1).expand(-1, -1, d)
    o = state.obstacle_position[envs]
    ov = state.obstacle_velocity[envs]
    f64 = torch.float64
    m_pos = torch.gather(o, 1, take).to(f64)
    m_vel = torch.gather(ov, 1, take).to(f64)
    m_rad = torch.gather(state.obstacle_radius[envs], 1, order).to(f64)
    m_mask = torch.gather(sel, 1, order)
    low, high = _box(state, n_all)
    if low is None or high is None:
        box_low = torch.zeros_like(m_pos)
        box_width = torch.full_like(m_pos, torch.inf)
    else:
        box_low = torch.gather(low[envs], 1, take).to(f64)
        box_width = torch.gather(high[envs], 1, take).to(f64) - box_low
    box_low = torch.where(torch.isfinite(box_width), box_low, torch.zeros_like(box_low))
    m_pos = torch.where(m_mask.unsqueeze(-1), m_pos - box_low, torch.zeros_like(m_pos))
    m_vel = torch.where(m_mask.unsqueeze(-1), m_vel, torch.zeros_like(m_vel))
    planar = (state.obstacle_planar[envs] if state.obstacle_planar is not None
              else torch.zeros_like(sel))
    k = horizon[envs].to(torch.int64)
    return GateInputs(
        position=state.position[envs],
        velocity=state.velocity[envs],
        static_position=o,
        static_velocity=ov,
        static_radius=state.obstacle_radius[envs],
        static_mask=state.obstacle_mask[envs] & ~moving[envs],
        planar=planar,
        arena_low=state.arena_low.expand(n_all, d)[envs],
        arena_high=state.arena_high.expand(n_all, d)[envs],
        moving_position=m_pos,
        moving_velocity=m_vel,
        moving_radius=m_rad,
        moving_mask=m_mask,
        box_low=box_low,
        box_width=box_width,
        inv_width=torch.where(torch.isfinite(box_width), 1.0 / box_width,
                              torch.zeros_like(box_width)),
        horizon=k,
        margin=MARGIN_EPS + MARGIN_GROWTH * k.to(f64),
        accel_limit=float(state.accel_limit),
        dt=float(state.dt),
        slack=float(slack),
    )


def _box(state: SafetyState, n: int) -> tuple[Tensor | None, Tensor | None]:
    """The reflection box broadcast to (N, M, D), or (None, None)."""
    if state.obstacle_low is None or state.obstacle_high is None:
        return None, None
    m, d = state.obstacle_position.shape[1:]

    def full(x: Tensor) -> Tensor:
        if x.dim() == 2:  # (N, D): one box per env
            x = x.unsqueeze(1)
        return x.expand(n, m, d)

    return full(state.obstacle_low), full(state.obstacle_high)


def fold(y: Tensor, width: Tensor, inv_width: Tensor) -> tuple[Tensor, Tensor]:
    """The billiard of an unfolded coordinate ``y`` (offset from the box's low face) in a box
    of ``width`` (``inv_width`` its reciprocal, 0 for an infinite width: no fold):
    ``(position offset, cell)``; the cell ``floor(y / width)`` is odd where the motion runs
    backwards, and changes between two times iff a face was met."""
    finite = torch.isfinite(width)
    cell = torch.floor(y * inv_width)
    z = y - torch.where(finite, width, torch.zeros_like(width)) * cell
    odd = torch.remainder(cell, 2.0) != 0
    return torch.where(finite & odd, width - z, z), cell


def _static_soft_min(g: GateInputs, p: Tensor, v: Tensor, rows: Tensor) -> Tensor:
    """Min static braking barrier ``h_soft`` (static obstacles and walls) at states ``p, v``
    (..., D), whose env is ``rows`` (...,) (indices into g). Planar slots: horizontal."""
    shape = p.shape[:-1]
    d = p.shape[-1]
    pf, vf, rf = p.reshape(-1, d), v.reshape(-1, d), rows.reshape(-1)
    _, soft = barrier_rows(pf, vf, g.static_position[rf], g.static_velocity[rf],
                           g.static_radius[rf], g.static_mask[rf], g.arena_low[rf],
                           g.arena_high[rf], g.accel_limit, g.dt,
                           g.planar[rf] if d == 3 else None)
    return soft.amin(1).reshape(shape)


@dataclass(frozen=True)
class Verdict:
    """The checks of a set of maneuvers: ``ok`` (n, C) and ``first_violation`` (n, C), the
    time of each one's first violation in steps from now (+inf where ``ok``); ``threat``
    (n, C), the moving obstacle of that violation (-1: a static one, or none), and
    ``threat_at`` (n, C, D) the robot's position less that obstacle's then."""

    ok: Tensor
    first_violation: Tensor
    threat: Tensor
    threat_at: Tensor


def check_maneuvers(g: GateInputs, p: Tensor, v: Tensor, t0: int, dirs: Tensor,
                    taus: Tensor) -> Verdict:
    """``Safe_c`` for the maneuvers ``(dirs[:, c], taus[:, c])`` (n, C, D) and (n, C) from the
    states ``p, v`` (n, D) reached ``t0`` steps from now (0 or 1), within the horizon, with
    the batch's ``margin``."""
    n, c = taus.shape
    d = p.shape[1]
    ok = torch.zeros(n, c, dtype=torch.bool, device=p.device)
    first = torch.zeros(n, c, dtype=torch.float64, device=p.device)
    threat = torch.full((n, c), -1, dtype=torch.long, device=p.device)
    at = torch.zeros(n, c, d, dtype=torch.float64, device=p.device)
    if n == 0 or c == 0:
        return Verdict(ok, first, threat, at)
    per_env = c * max(g.moving_mask.shape[1], 1) * (int(taus.max()) + 64)
    chunk = max(1, _CHUNK_ELEMENTS // per_env)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        rows = torch.arange(lo, hi, device=p.device)
        ok[lo:hi], first[lo:hi], threat[lo:hi], at[lo:hi] = _check_chunk(
            g, rows, p[lo:hi], v[lo:hi], t0, dirs[lo:hi], taus[lo:hi])
    return Verdict(ok, first, threat, at)


def _obstacles_at(g: GateInputs, rows: Tensor, step: int) -> tuple[Tensor, Tensor, Tensor]:
    """(n, W, D) the moving obstacles' predicted positions ``step`` steps from now, the cell
    per axis (it changes between two samples iff the obstacle reflected) and the unfolded
    coordinate (offset from the box's low face)."""
    y = g.moving_position[rows] + g.moving_velocity[rows] * (step * g.dt)
    pos, cell = fold(y, g.box_width[rows], g.inv_width[rows])
    return pos + g.box_low[rows], cell, y


def _bend(g: GateInputs, rows: Tensor, prev: tuple[Tensor, Tensor, Tensor],
          now: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """(n, W) how far an obstacle's path between two samples can stray from its chord
    because it reflected in between: per reflecting axis ``2 a b / (a + b)``, ``a`` and ``b``
    the distances travelled before and after the face (exactly the kink's distance from the
    chord along that axis; 0 when the reflection is at either end, so it is continuous in the
    obstacle's position), summed over the axes."""
    _, cell0, y0 = prev
    _, cell1, y1 = now
    crossed = cell1 != cell0
    face = g.box_width[rows] * torch.maximum(cell0, cell1)
    a, b = (face - y0).abs(), (y1 - face).abs()
    total = a + b
    bend = torch.where(crossed & (total > 0), 2.0 * a * b / torch.where(
        total > 0, total, torch.ones_like(total)), torch.zeros_like(total))
    out = bend[..., 0]
    for i in range(1, bend.shape[-1]):
        out = out + bend[..., i]
    return out


def _chord_clear(g: GateInputs, rows: Tensor, r_prev: Tensor, r_now: Tensor,
                 bend: Tensor) -> Tensor:
    """(n, c, W) whether the step between relative positions ``r_prev`` and ``r_now``
    (n, c, W, D) clears each moving obstacle, between the samples too (check (M)); padding
    slots clear; ``bend`` (n, W): how far the obstacle strays from its chord (``_bend``)."""
    d = int(r_now.shape[-1])
    a, dt = g.accel_limit, g.dt
    dev = a * math.sqrt(d) * dt * dt / 8.0 + bend
    reach = g.moving_radius[rows] + g.margin[rows].unsqueeze(1) + dev  # (n, W)
    need = (reach * reach).unsqueeze(1) + 0.25 * ((r_now - r_prev) ** 2).sum(-1)
    clear = ((r_prev * r_prev).sum(-1) >= need) & ((r_now * r_now).sum(-1) >= need)
    each: Tensor = clear | ~g.moving_mask[rows].unsqueeze(1)
    return each


def moving_hard_next(g: GateInputs, action: Tensor) -> Tensor:
    """(n,) the smallest hard barrier ``|r|^2 - R^2`` of the moving obstacles after
    ``action`` (+inf without any), at their predicted next positions."""
    n = action.shape[0]
    rows = torch.arange(n, device=action.device)
    p1, _ = double_integrator_step(g.position, g.velocity, action, g.dt)
    o1 = _obstacles_at(g, rows, 1)[0]
    r = p1.to(torch.float64).unsqueeze(1) - o1
    hard = (r * r).sum(-1) - g.moving_radius**2
    hard = torch.where(g.moving_mask, hard, torch.full_like(hard, torch.inf))
    return hard.amin(1).to(g.position.dtype) if hard.shape[1] else torch.full(
        (n,), torch.inf, dtype=g.position.dtype, device=action.device)


def first_step_clear(g: GateInputs, action: Tensor) -> Tensor:
    """(n,) whether executing ``action`` (n, D) now passes (M) for its step (the static
    obstacles and walls are the static layer's, and (S) at the next state the maneuvers')."""
    n = action.shape[0]
    rows = torch.arange(n, device=action.device)
    p1, _ = double_integrator_step(g.position, g.velocity, action, g.dt)
    at0, at1 = _obstacles_at(g, rows, 0), _obstacles_at(g, rows, 1)
    r0 = (g.position.to(torch.float64).unsqueeze(1) - at0[0]).unsqueeze(1)
    r1 = (p1.to(torch.float64).unsqueeze(1) - at1[0]).unsqueeze(1)
    return _chord_clear(g, rows, r0, r1, _bend(g, rows, at0, at1)).all(-1).squeeze(1)


def _check_chunk(g: GateInputs, rows: Tensor, p0: Tensor, v0: Tensor, t0: int, dirs: Tensor,
                 taus: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    n, c = taus.shape
    d = p0.shape[1]
    a, dt = g.accel_limit, g.dt
    f64 = torch.float64
    steps = (g.horizon[rows] - t0).clamp_min(0)  # the maneuver's samples j = 1 .. steps
    env = rows.unsqueeze(1).expand(n, c)
    p = p0.unsqueeze(1).expand(n, c, d).contiguous()
    v = v0.unsqueeze(1).expand(n, c, d).contiguous()
    threat = torch.full((n, c), -1, dtype=torch.long, device=p0.device)
    at = torch.zeros(n, c, d, dtype=f64, device=p0.device)
    # (S) from j = 1: the current state's static safety is the static layer's (certify
    # checks it), which keeps a commitment from being lost to noise on a static obstacle
    first = torch.full((n, c), torch.inf, dtype=f64, device=p0.device)
    accel = dirs * a
    sample_prev = _obstacles_at(g, rows, t0)
    r_prev = p.unsqueeze(2).to(f64) - sample_prev[0].unsqueeze(1)  # (n, c, W, D)

    def rest_phase(which: Tensor, start: float) -> None:
        nonlocal first, threat, at
        t_rest, w_rest, at_rest = _rest_first_violation(g, rows, p, start, which)
        earlier = which & (t_rest < first)
        first = torch.where(earlier, t_rest, first)
        threat = torch.where(earlier, w_rest, threat)
        at = torch.where(earlier.unsqueeze(-1), at_rest, at)

    # at rest from the start (J = 0): straight to the rest phase, which is then checked as
    # the same polyline a longer maneuver reaching this state would have had checked
    moving = ~((taus == 0) & (v0 == 0).all(-1).unsqueeze(1))
    still = ~moving & torch.isinf(first)
    if bool(still.any()):
        rest_phase(still, float(t0))
    j = 0
    while True:
        j += 1
        live = moving & (j <= steps).unsqueeze(1) & torch.isinf(first)
        if not bool(live.any()):
            break
        u = torch.where((j <= taus).unsqueeze(-1), accel, braking_action(v, a, dt))
        p, v = double_integrator_step(p, v, u, dt)
        sample_now = _obstacles_at(g, rows, t0 + j)
        r_now = p.unsqueeze(2).to(f64) - sample_now[0].unsqueeze(1)
        clear = _chord_clear(g, rows, r_prev, r_now, _bend(g, rows, sample_prev, sample_now))
        chord_fail = ~clear.all(-1)
        burning = (j <= taus) & live  # (S) at the burn states
        fail = chord_fail.clone()
        if bool(burning.any()):
            idx = burning.nonzero(as_tuple=True)
            soft_fail = torch.zeros_like(live)
            soft_fail[idx] = _static_soft_min(g, p[idx], v[idx], env[idx]) < g.static_need
            fail = fail | soft_fail
        fail = fail & live
        first = torch.where(fail, torch.full_like(first, float(t0 + j)), first)
        by_chord = fail & chord_fail  # the first obstacle whose chord fails names the threat
        which = (~clear).to(torch.int8).argmax(-1)
        threat = torch.where(by_chord, which, threat)
        at = torch.where(by_chord.unsqueeze(-1), torch.gather(
            r_now, 2, which.view(n, c, 1, 1).expand(n, c, 1, d)).squeeze(2), at)
        stopped = live & ~fail & (v == 0).all(-1) & (j >= taus)
        if bool(stopped.any()):  # (R) from here to the horizon
            rest_phase(stopped, float(t0 + j))
        moving = moving & ~stopped
        r_prev, sample_prev = r_now, sample_now
    return torch.isinf(first), first, threat, at


def _rest_first_violation(g: GateInputs, rows: Tensor, p_rest: Tensor, start: float,
                          which: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(n, c) the first time (steps from now) in ``[start, horizon]`` at which a moving
    obstacle's polyline comes within ``R + m`` of the rest point ``p_rest`` (n, c, D); +inf if
    never (or where ``which`` is False); with the obstacle (-1: none) and the rest point less
    its position then (0 where ``which`` is False).

    The obstacles' polylines are per env (n); the distance tests run only for the (env,
    maneuver) pairs in ``which`` (usually a few of the n c: those that came to rest at this
    step), each pair's numbers exactly as a dense pass over all n c would compute them."""
    n, c, d = p_rest.shape
    f64 = torch.float64
    dt = g.dt
    best_all = torch.full((n, c), torch.inf, dtype=f64, device=p_rest.device)
    threat_all = torch.full((n, c), -1, dtype=torch.long, device=p_rest.device)
    at_all = torch.zeros(n, c, d, dtype=f64, device=p_rest.device)
    pair_env, pair_man = which.nonzero(as_tuple=True)
    pairs = int(pair_env.numel())
    if pairs == 0:
        return best_all, threat_all, at_all
    end = g.horizon[rows].to(f64) * dt  # (n,)
    t_start = start * dt
    pos0 = g.moving_position[rows]  # (n, W, D) offsets into the box
    vel = g.moving_velocity[rows]
    width, inv_width = g.box_width[rows], g.inv_width[rows]
    low = g.box_low[rows]
    w_mask = g.moving_mask[rows]
    radius = g.moving_radius[rows] + g.margin[rows].unsqueeze(1)  # (n, W)
    breaks = _breakpoints(pos0, vel, width, inv_width, t_start, end)  # (n, W, S) sorted
    lo_t = torch.cat([torch.full_like(breaks[..., :1], t_start), breaks], -1)
    hi_t = torch.cat([breaks, torch.full_like(breaks[..., :1], torch.inf)], -1)
    hi_t = torch.minimum(hi_t, end.view(n, 1, 1))
    seg = lo_t < hi_t  # (n, W, S+1)
    mid = 0.5 * (lo_t + torch.where(seg, hi_t, lo_t))
    w = width.unsqueeze(2).expand(n, -1, lo_t.shape[-1], d)
    iw = inv_width.unsqueeze(2).expand_as(w)
    at_lo, _ = fold(pos0.unsqueeze(2) + vel.unsqueeze(2) * lo_t.unsqueeze(-1), w, iw)
    _, mid_cell = fold(pos0.unsqueeze(2) + vel.unsqueeze(2) * mid.unsqueeze(-1), w, iw)
    at_lo = at_lo + low.unsqueeze(2)
    backwards = torch.isfinite(w) & (torch.remainder(mid_cell, 2.0) != 0)
    seg_vel = torch.where(backwards, -vel.unsqueeze(2), vel.unsqueeze(2))  # (n, W, S+1, D)
    length = torch.where(seg, hi_t - lo_t, torch.zeros_like(lo_t))
    vv = (seg_vel * seg_vel).sum(-1)  # (n, W, S+1)
    # from here on one row per pair: its env's polylines, its maneuver's rest point
    seg_vel, lo_t, vv = seg_vel[pair_env], lo_t[pair_env], vv[pair_env]
    q = p_rest[pair_env, pair_man].to(f64).view(pairs, 1, 1, d) - at_lo[pair_env]
    qv = (q * seg_vel).sum(-1)  # (P, W, S+1)
    qq = (q * q).sum(-1)
    rho = (radius * radius)[pair_env].unsqueeze(-1)
    # first s in [0, length] with |q - V s|^2 < rho: s = 0 if inside at once, else the
    # smaller root of |V|^2 s^2 - 2 (q.V) s + |q|^2 - rho = 0
    disc = qv * qv - vv * (qq - rho)
    safe_vv = torch.where(vv > 0, vv, torch.ones_like(vv))
    root = (qv - torch.sqrt(torch.clamp(disc, min=0.0))) / safe_vv
    hit_s = torch.where(qq < rho, torch.zeros_like(qq),
                        torch.where((disc > 0) & (root >= 0) & (vv > 0), root,
                                    torch.full_like(qq, torch.inf)))
    real = seg[pair_env] & w_mask[pair_env].unsqueeze(-1)
    hit = real & (hit_s <= length[pair_env])
    t_hit = torch.where(hit, lo_t + hit_s, torch.full_like(hit_s, torch.inf))
    flat = t_hit.reshape(pairs, -1)  # (W, S+1) in obstacle order, segments in time order
    best, where = flat.min(-1)
    segments = t_hit.shape[-1]
    threat = torch.where(torch.isinf(best), torch.full_like(where, -1), where // segments)
    q_at = q.reshape(pairs, -1, d) - (seg_vel.reshape(pairs, -1, d) * torch.where(
        torch.isinf(hit_s), 0.0, hit_s).reshape(pairs, -1, 1))
    at = torch.gather(q_at, 1, where.view(pairs, 1, 1).expand(pairs, 1, d)).squeeze(1)
    best_all[pair_env, pair_man] = best / dt
    threat_all[pair_env, pair_man] = threat
    at_all[pair_env, pair_man] = at
    return best_all, threat_all, at_all


def _breakpoints(pos0: Tensor, vel: Tensor, width: Tensor, inv_width: Tensor, t_start: float,
                 end: Tensor) -> Tensor:
    """(n, W, S): the times in (t_start, end) at which some axis reflects, sorted, padded
    with +inf: where the unfolded coordinate ``pos0 + vel t`` meets a multiple of the width,
    ``t = (face width - pos0) / vel`` counted from now."""
    n, w, d = pos0.shape
    finite = torch.isfinite(width) & (vel != 0)
    safe_width = torch.where(finite, width, torch.ones_like(width))
    span = vel.abs() * end.view(n, 1, 1)
    count = int(torch.where(finite, torch.ceil(span / safe_width) + 1, 0.0).max()) \
        if pos0.numel() else 0
    if count == 0:
        return torch.full((n, w, 1), torch.inf, dtype=pos0.dtype, device=pos0.device)
    cell = torch.floor(pos0 * inv_width)
    up = vel > 0
    k = torch.arange(count, dtype=pos0.dtype, device=pos0.device)
    first_face = torch.where(up, cell + 1, torch.where(pos0 == cell * safe_width, cell - 1,
                                                         cell))
    faces = first_face.unsqueeze(-1) + torch.where(up, 1.0, -1.0).unsqueeze(-1) * k
    safe_vel = torch.where(vel != 0, vel, torch.ones_like(vel))
    times = (faces * safe_width.unsqueeze(-1) - pos0.unsqueeze(-1)) / safe_vel.unsqueeze(-1)
    valid = finite.unsqueeze(-1) & (times > t_start) & (times < end.view(n, 1, 1, 1))
    times = torch.where(valid, times, torch.full_like(times, torch.inf))
    return torch.sort(times.reshape(n, w, d * count), dim=-1).values


@dataclass(frozen=True)
class GateMemory:
    """What the gate committed to at a call, for the next one (the torch path's): per env the
    maneuver (library index, -1: none) and the state the executed action leads to."""

    hint: Tensor  # (N,) int64
    position: Tensor  # (N, D)
    velocity: Tensor  # (N, D)
    horizon: Tensor  # (N,) int64: the next call's horizon

    def hint_for(self, state: SafetyState, horizon: Tensor) -> Tensor | None:
        """(N,) the commitments that apply to ``state`` (-1 elsewhere): where it is exactly
        the state the last call's action led to; None for a batch of another size."""
        if self.hint.shape[0] != state.num_envs or self.position.shape != state.position.shape:
            return None
        same = ((state.position == self.position).all(1)
                & (state.velocity == self.velocity).all(1) & (horizon == self.horizon))
        return torch.where(same, self.hint, torch.full_like(self.hint, -1))


@dataclass(frozen=True)
class Library:
    """The maneuvers of ``L`` as (C, D) directions and (C,) dodge lengths: index 0 is
    ``brake`` (tau = 0), then ``(d_k, tau)`` for each direction k and tau = 1 .. T."""

    dirs: Tensor
    taus: Tensor
    #: (C,) which first action each maneuver has: 0 for brake, 1 + k for direction k
    group: Tensor
    dodge_steps: int

    @classmethod
    def build(cls, dim: int, dodge_steps: int, device: torch.device) -> Library:
        base = directions(dim, device=device)
        k = base.shape[0]
        t = dodge_steps
        dirs = torch.cat([torch.zeros(1, dim, device=device), base.repeat_interleave(t, 0)])
        taus = torch.cat([torch.zeros(1, dtype=torch.long, device=device),
                          torch.arange(1, t + 1, device=device).repeat(k)])
        group = torch.cat([torch.zeros(1, dtype=torch.long, device=device),
                           torch.arange(1, k + 1, device=device).repeat_interleave(t)])
        return cls(dirs, taus, group, t)


@dataclass(frozen=True)
class GateResult:
    """The gate's decision for each env of a ``GateInputs`` batch."""

    action: Tensor  # (n, D)
    #: the static layer's action was rejected (the gate's own action runs)
    changed: Tensor  # (n,) bool
    #: the backup maneuver's own first action runs (no blend found), or a best effort
    fallback: Tensor  # (n,) bool
    #: no maneuver certified the state: outside the class, best effort
    uncertified: Tensor  # (n,) bool
    #: the maneuver committed to for the next step (index into the library, -1: none): the
    #: one that certified the state the action leads to
    commit: Tensor  # (n,) int64


def search_order(g: GateInputs, lib: Library, u_static: Tensor) -> Tensor:
    """(n, C) each maneuver's rank in the search from the current state: maneuvers whose
    first action is nearer the static action first (ties by index), then shorter dodges."""
    n, d = u_static.shape
    brake = braking_action(g.velocity, g.accel_limit, g.dt)
    firsts = torch.cat([brake.unsqueeze(1), (directions(d, device=u_static.device)
                                             * g.accel_limit).expand(n, -1, d)], 1)
    dist = ((firsts - u_static.unsqueeze(1)) ** 2).sum(-1)  # (n, 1 + K)
    rank = torch.argsort(torch.argsort(dist, dim=1, stable=True), dim=1)
    return rank[:, lib.group] * (lib.dodge_steps + 1) + lib.taus


def first_safe(g: GateInputs, p: Tensor, v: Tensor, t0: int, lib: Library) -> Tensor:
    """(n,) the first maneuver (library index) safe from ``p, v`` (``t0`` steps from now), or
    -1: ``brake``; else, where brake fails later than now, the dodges, the longest first,
    directions ranked by how far they lead from the obstacle brake ran into (at the time it
    did); ties by index (as the C kernel's ``first_safe``, whose pruning skips only maneuvers
    that fail)."""
    n, d = p.shape
    c = lib.taus.shape[0]
    found = torch.full((n,), -1, dtype=torch.long, device=p.device)
    brake = check_maneuvers(g, p, v, t0, lib.dirs[:1].expand(n, 1, d), lib.taus[:1].expand(n, 1))
    found[brake.ok[:, 0]] = 0
    rest = (~brake.ok[:, 0] & (brake.first_violation[:, 0] > t0)).nonzero().squeeze(1)
    if rest.numel() == 0:
        return found
    base = directions(d, device=p.device)  # (K, D)
    k = base.shape[0]
    at = brake.threat_at[rest, 0].to(torch.float32)  # (r, D)
    named = (brake.threat[rest, 0] >= 0).unsqueeze(-1)
    terms = torch.where(named.unsqueeze(1), base.unsqueeze(0) * at.unsqueeze(1),
                        torch.zeros(1, 1, 1, device=p.device))  # (r, K, D)
    score = terms[..., 0]
    for i in range(1, d):
        score = score + terms[..., i]
    score = score / torch.sqrt((base * base).sum(-1))
    rank = torch.argsort(torch.argsort(-score, dim=1, stable=True), dim=1)  # (r, K)
    ver = check_maneuvers(_rows(g, rest), p[rest], v[rest], t0, lib.dirs[1:].expand(
        rest.numel(), c - 1, d), lib.taus[1:].expand(rest.numel(), c - 1))
    taus, groups = lib.taus[1:], lib.group[1:] - 1  # (C - 1,)
    key = (lib.dodge_steps - taus).unsqueeze(0) * k + torch.gather(
        rank, 1, groups.unsqueeze(0).expand(rest.numel(), -1))
    big = torch.iinfo(torch.long).max
    pick = torch.where(ver.ok, key, torch.full_like(key, big)).argmin(1)
    found[rest] = torch.where(ver.ok.any(1), pick + 1, found[rest])
    return found


def backup_gate(g: GateInputs, u_static: Tensor, lib: Library,
                hint: Tensor | None = None) -> GateResult:
    """The filter's decision around moving obstacles (module doc), given the static layer's
    action ``u_static`` (n, D), in the actuator box, and ``hint`` (n,), the maneuver the last
    call committed to where this call continues it exactly (-1 elsewhere; None: none).

    New acceptances and searches use the margin plus ``g.slack``; the committed maneuver is
    re-verified with the margin alone (its clearance in truth does not change from step to
    step, so an estimate that errs by less than half the slack cannot lose it)."""
    n, d = u_static.shape
    device = u_static.device
    a, dt = g.accel_limit, g.dt
    c = lib.taus.shape[0]
    robust = g.robust()
    p1, v1 = double_integrator_step(g.position, g.velocity, u_static, dt)
    commit = torch.full((n,), -1, dtype=torch.long, device=device)
    clear = first_step_clear(robust, u_static)
    if bool(clear.any()):
        idx = clear.nonzero().squeeze(1)
        commit[idx] = first_safe(_rows(robust, idx), p1[idx], v1[idx], 1, lib)
    action = u_static.clone()
    changed = commit < 0
    fallback = torch.zeros(n, dtype=torch.bool, device=device)
    uncertified = torch.zeros_like(fallback)
    todo = changed.nonzero().squeeze(1)
    if todo.numel() == 0:
        return GateResult(action, changed, fallback, uncertified, commit)

    sub, sub_robust = _rows(g, todo), _rows(robust, todo)
    m = todo.numel()
    big = torch.iinfo(torch.long).max
    pick = torch.zeros(m, dtype=torch.long, device=device)
    found = torch.zeros(m, dtype=torch.bool, device=device)
    # 1. the committed maneuver, re-verified with the margin alone
    if hint is not None:
        h = hint[todo]
        has = (h >= 0).nonzero().squeeze(1)
        if has.numel():
            ver = check_maneuvers(_rows(sub, has), sub.position[has], sub.velocity[has], 0,
                                  lib.dirs[h[has]].unsqueeze(1), lib.taus[h[has]].unsqueeze(1))
            ok = ver.ok[:, 0]
            found[has[ok]] = True
            pick[has[ok]] = h[has[ok]]
    # 2. the search with the acceptance margin, then with the margin alone
    key = search_order(sub, lib, u_static[todo])
    all_dirs, all_taus = lib.dirs.expand(m, c, d), lib.taus.expand(m, c)
    latest_first = torch.zeros(m, c, dtype=torch.float64, device=device)
    for checked in (sub_robust, sub):
        left = (~found).nonzero().squeeze(1)
        if left.numel() == 0:
            break
        ver = check_maneuvers(_rows(checked, left), checked.position[left],
                              checked.velocity[left], 0, all_dirs[left], all_taus[left])
        any_ok = ver.ok.any(1)
        pick[left] = torch.where(any_ok, torch.where(ver.ok, key[left], torch.full_like(
            key[left], big)).argmin(1), pick[left])
        found[left] = any_ok
        latest_first[left] = ver.first_violation
    # best effort where none was found: the latest first violation (at the margin alone),
    # ties by the search order
    lost = ~found
    if bool(lost.any()):
        firsts = latest_first[lost]
        latest = firsts.amax(1, keepdim=True)
        pick[lost] = torch.where(firsts == latest, key[lost], torch.full_like(key[lost], big)
                                 ).argmin(1)
    tau = lib.taus[pick]
    u_backup = torch.where((tau > 0).unsqueeze(1), lib.dirs[pick] * a,
                           braking_action(sub.velocity, a, dt))
    chosen = u_backup.clone()
    blended = torch.zeros(m, dtype=torch.bool, device=device)
    new_commit = torch.full((m,), -1, dtype=torch.long, device=device)
    # the nearest maneuvers to try from a blend's next state: brake, the backup's tail, itself
    near_taus = torch.stack([torch.zeros_like(tau), (tau - 1).clamp_min(0), tau], 1)
    near_index = torch.where(near_taus == 0, torch.zeros_like(near_taus),
                             pick.unsqueeze(1) - tau.unsqueeze(1) + near_taus)
    near_dirs = lib.dirs[pick].unsqueeze(1).expand(-1, 3, d)
    for lam in BLENDS:
        open_ = found & ~blended
        if not bool(open_.any()):
            break
        u = u_backup + lam * (u_static[todo] - u_backup)
        ok = open_ & first_step_clear(sub_robust, u)
        if bool(ok.any()):  # a new action: its next state must be static-certified
            i = ok.nonzero().squeeze(1)
            q1, w1 = double_integrator_step(sub.position[i], sub.velocity[i], u[i], dt)
            ok[i] = _static_soft_min(sub, q1, w1, i) >= -STATIC_TOL
        if bool(ok.any()):
            i = ok.nonzero().squeeze(1)
            q1, w1 = double_integrator_step(sub.position[i], sub.velocity[i], u[i], dt)
            ver = check_maneuvers(_rows(sub_robust, i), q1, w1, 1, near_dirs[i], near_taus[i])
            ok[i] = ver.ok.any(1)
            first_ok = torch.where(ver.ok, torch.arange(3, device=device), 3).amin(1)
            took = ver.ok.any(1)
            new_commit[i[took]] = near_index[i[took], first_ok[took]]
        chosen = torch.where(ok.unsqueeze(1), u, chosen)
        blended |= ok
    tail = torch.where(tau <= 1, torch.zeros_like(pick), pick - 1)  # the backup's tail
    new_commit = torch.where(found & ~blended, tail, new_commit)
    action[todo] = chosen
    fallback[todo] = ~blended
    uncertified[todo] = ~found
    commit[todo] = new_commit
    return GateResult(action, changed, fallback, uncertified, commit)


def any_safe(g: GateInputs, p: Tensor, v: Tensor, t0: int, lib: Library) -> Tensor:
    """(n,) whether some maneuver of the library is safe from ``p, v`` (``t0`` steps from
    now)."""
    return first_safe(g, p, v, t0, lib) >= 0


def certified(g: GateInputs, lib: Library) -> Tensor:
    """(n,) ``Cert(x, k)``: some maneuver of the library is safe from the current state."""
    return any_safe(g, g.position, g.velocity, 0, lib)


def _rows(g: GateInputs, idx: Tensor) -> GateInputs:
    """The envs ``idx`` of a prepared batch."""
    fields = {name: getattr(g, name) for name in g.__dataclass_fields__}
    for name, value in fields.items():
        if isinstance(value, Tensor):
            fields[name] = value[idx]
    return GateInputs(**fields)


def resolve_horizon(state: SafetyState, default: int) -> Tensor:
    """(N,) int64 the steps each env must be kept safe: ``state.horizon``, else ``default``;
    ``ValueError`` naming the field outside ``[0, MAX_HORIZON]``."""
    n = state.num_envs
    if state.horizon is None:
        return torch.full((n,), int(default), dtype=torch.int64, device=state.position.device)
    horizon = state.horizon
    if horizon.dtype.is_floating_point or horizon.dtype == torch.bool or tuple(
            horizon.shape) != (n,):
        raise ValueError(f"safety_state.horizon must be an integer tensor of shape ({n},), got "
                         f"{horizon.dtype} {tuple(horizon.shape)}")
    if n and bool(((horizon < 0) | (horizon > MAX_HORIZON)).any()):
        raise ValueError(f"safety_state.horizon must be in [0, {MAX_HORIZON}], got values in "
                         f"[{int(horizon.min())}, {int(horizon.max())}]")
    return horizon.to(torch.int64)


def certify(state: SafetyState, dodge_steps: int = DODGE_STEPS, horizon: int = HORIZON,
            native: bool | None = None) -> Tensor:
    """(N,) ``Cert(x, k)`` of every env of ``state`` (envs without moving obstacles: the
    static certificate, every braking barrier ``h_soft >= 0``). ``horizon`` is used where the
    state carries none. On the C kernel where it applies (``native=False``: never), else in
    torch, ``brake`` first and the whole library only where it fails."""
    n, d = state.position.shape
    if native is not False and _native_applies(state):
        from parallelcbf_core.safety import native as kernel

        cut = kernel.split(state)
        moving = cut.moving if cut.gated_envs else torch.zeros(state.obstacle_mask.shape,
                                                               dtype=torch.bool)
        ok: Tensor = kernel.backup_gate(state, moving, horizon, MAX_HORIZON, dodge_steps,
                                        MARGIN_EPS, MARGIN_GROWTH, BLENDS)[0]
        return ok
    moving = moving_slots(state)
    k = resolve_horizon(state, horizon)
    everything = torch.arange(n, device=state.position.device)
    g = prepare(state, everything, moving, k)
    static_ok = _static_soft_min(g, g.position, g.velocity, everything) >= -STATIC_TOL
    todo = (static_ok & moving.any(1) & (k > 0)).nonzero().squeeze(1)
    if todo.numel() == 0:
        return static_ok
    lib = Library.build(d, dodge_steps, state.position.device)
    static_ok[todo] = certified(_rows(g, todo), lib)
    return static_ok


def _native_applies(state: SafetyState) -> bool:
    from parallelcbf_core.safety import native

    return (state.position.device.type == "cpu" and state.position.dtype == torch.float32
            and state.obstacle_position.shape[1] <= 128 and native.available())
