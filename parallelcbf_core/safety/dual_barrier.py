"""DualBarrierCBF: the reference safety filter, safe by construction in discrete time.

Per call, for a batch of N envs with M obstacle slots:

1. Check the nominal action against the exact discrete-time CBF conditions
   ``h(x_{k+1}) >= (1 - gamma) h(x_k)`` for both barriers of every obstacle and wall and the
   actuator box. Where they hold, the nominal action is executed unchanged: it is what the QP
   would return.
2. Elsewhere, linearise the conditions at the box-clipped nominal action (``2 (M + 2D)``
   half-spaces in u) and solve ``min ½||u - u_nom||²`` under them and the box, exactly
   (``qp.solve_box_qp``, batched torch) or with per-env OSQP (``backend="osqp"``).
3. Verify the exact next state of the QP's action: every barrier must satisfy
   ``h(x_{k+1}) >= min(h(x_k), 0)`` (certified stays certified; an uncertified barrier must not
   get worse). Envs that fail are re-linearised at the QP action and solved again
   (``refinements`` times); envs whose linearised QP is infeasible are re-linearised once at
   the braking action, where the linearisation is exact and braking satisfies it.
4. Where the QP is infeasible, verification still fails or the nominal action is not finite,
   execute the backup braking action (``dynamics.braking_action``) and flag ``fallback``.

On CPU float32 the whole algorithm runs per env in a compiled C kernel (``safety.native``,
the same steps and the same float32 barrier arithmetic, several times faster than the batched
torch ops); everywhere else (CUDA, float64, or ``native=False``) it runs as batched torch.

Braking never decreases a static-obstacle or wall ``h_soft`` (see ``barriers``), so from the
certified set the executed action always keeps every ``h_soft >= 0`` and hence ``h_hard > 0``.
Dynamic obstacles use relative position and velocity under the obstacles' known constant
velocity; no braking guarantee is claimed for them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any

import torch
from torch import Tensor

from parallelcbf_core.dynamics import braking_action, double_integrator_step
from parallelcbf_core.safety import native as native_kernel
from parallelcbf_core.safety.backup import (
    BLENDS,
    MARGIN_EPS,
    MARGIN_GROWTH,
    MAX_HORIZON,
    GateMemory,
    Library,
    backup_gate,
    moving_hard_next,
    moving_slots,
    prepare,
    resolve_horizon,
    static_view,
)
from parallelcbf_core.safety.barriers import (
    barrier_rows,
    evaluate_step,
    linearised_constraints,
    next_barriers,
)
from parallelcbf_core.safety.base import SafetyFilter
from parallelcbf_core.safety.config import Backend, DualBarrierSettings, resolve_settings
from parallelcbf_core.safety.osqp_backend import OSQPBatchSolver
from parallelcbf_core.safety.qp import FEAS_TOL, solve_box_qp
from parallelcbf_core.safety.validation import (
    state_values_ok,
    validate_motion_values,
    validate_structure,
    validate_values,
)
from parallelcbf_core.types import SafetyFilterResult, SafetyState

#: position, velocity, obstacle position/velocity/radius/mask, arena low/high (all batched)
Fields = tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]


def screen_nominal(
    position: Tensor,
    velocity: Tensor,
    obstacle_position: Tensor,
    obstacle_velocity: Tensor,
    obstacle_radius: Tensor,
    obstacle_mask: Tensor,
    arena_low: Tensor,
    arena_high: Tensor,
    nominal: Tensor,
    accel_limit: float,
    dt: float,
    gamma: float,
    planar: Tensor | None = None,
) -> tuple[Tensor, ...]:
    """The full-batch pass of every call: the state's values checked, current barriers and
    the exact check of the nominal (``planar``: the state's ``obstacle_planar``).

    Returns ``(state_ok, all_ok, finite, target, action, h_now, cbf_ok, h_hard_next,
    h_soft_next, intervened)``: ``state_ok`` a 0-d bool (every state value finite, radii
    >= 0), ``all_ok`` a 0-d bool (that, and every nominal certified: the call is done),
    ``target`` the nominal with non-finite rows zeroed, ``action`` it clipped to the box, and
    ``intervened`` where that differs from the nominal. One fixed structure for every call, so
    it is what ``compile=True`` fuses.
    """
    fields = (
        position,
        velocity,
        obstacle_position,
        obstacle_velocity,
        obstacle_radius,
        obstacle_mask,
        arena_low,
        arena_high,
    )
    state_ok = state_values_ok(fields[:5] + fields[6:], obstacle_radius)
    finite = torch.isfinite(nominal).all(1)
    target = torch.where(finite.unsqueeze(1), nominal, torch.zeros_like(nominal))
    h_now = torch.cat(barrier_rows(*fields, accel_limit, dt, planar), dim=1)
    cbf_ok, h_hard, h_soft = evaluate_step(*fields, target, h_now, accel_limit, dt, gamma,
                                           planar)
    accepted = cbf_ok & finite
    action = torch.clamp(target, -accel_limit, accel_limit)
    intervened = (action != nominal).any(1) | ~finite
    return (state_ok, state_ok & accepted.all(), finite, target, action, h_now, accepted,
            h_hard, h_soft, intervened)


_COMPILED: dict[str, Callable[..., Any]] = {}


def _compiled(fn: Callable[..., Any]) -> Callable[..., Any]:
    """One ``torch.compile`` of ``fn`` per process, shared by every filter: specialised to the
    first batch size (the fastest code for a fixed N), and dynamic in N from the second."""
    name = fn.__name__
    if name not in _COMPILED:
        _COMPILED[name] = torch.compile(fn, dynamic=None)
    return _COMPILED[name]


def _result(
    action: Tensor, nominal: Tensor, nominal_action: Tensor, accepted: Tensor, finite: Tensor,
    h_hard: Tensor, h_soft: Tensor,
) -> SafetyFilterResult:
    """The filter's answer: envs not ``accepted`` (certified) executed the backup."""
    return SafetyFilterResult(
        action=action,
        nominal_action=nominal_action,
        intervened=(action != nominal).any(1) | ~finite,
        fallback=~accepted,
        barriers={"h_hard": h_hard, "h_soft": h_soft},
    )


def _rows(fields: Fields, idx: Tensor) -> Fields:
    p, v, op, ov, r, m, lo, hi = fields
    return (p[idx], v[idx], op[idx], ov[idx], r[idx], m[idx], lo[idx], hi[idx])


class DualBarrierCBF(SafetyFilter):
    """Hard barrier ``||r||² - R²`` plus predictive barrier ``||r|| - R - D(v)``, QP-filtered;
    around moving obstacles, the backup gate (``safety.backup``).

    Settings (``config.DualBarrierSettings``, where every default is defined), given as a
    settings object, as keyword arguments, or both (the keywords win):

    * ``gamma``: class-K rate of the discrete-time condition, in (0, 1]; smaller is smoother.
    * ``backend``: ``"torch"`` (batched, CPU or CUDA) or ``"osqp"`` (per env, the oracle).
    * ``refinements``: re-linearise-and-solve passes for envs whose QP action fails
      verification.
    * ``compile``: on the torch path, fuse the full-batch pass (current barriers and the
      nominal check) with ``torch.compile``: 2-6x faster for that pass at every N; the first
      calls in a process compile for 10-20 s (once more at the first new batch size). The
      per-env QP path stays eager either way.
    * ``native``: the C kernels for CPU float32 batches (``safety.native``). ``None``
      (default): use them where they apply and are available, else the torch path; ``True``:
      require them (``RuntimeError`` here if they cannot be built); ``False``: always torch.
    * ``horizon``: the steps kept safe around moving obstacles when the state carries no
      ``horizon`` (then applied afresh at every call: a rolling horizon, which is a lookahead
      rather than a guarantee).
    * ``dodge_steps``: the longest dodge of the backup library.
    * ``backup_slack``: metres a new acceptance needs above the margin a committed backup
      maneuver is re-verified with (``filter_state``): commitments survive estimate errors up
      to half this per step.
    * ``moving_obstacles``: ``"backup"`` (the gate) or ``"relative"``: the filter as it was
      before the gate, moving obstacles as relative-velocity barriers with braking as the
      backup, which carries no guarantee for them; kept as the baseline the gate is measured
      against.
    """

    settings_model: type[DualBarrierSettings] = DualBarrierSettings

    def __init__(self, settings: DualBarrierSettings | None = None, /, **overrides: Any):
        self.settings: DualBarrierSettings = resolve_settings(self.settings_model, settings,
                                                              overrides)
        cfg = self.settings
        self.gamma = cfg.gamma
        self.backend: Backend = cfg.backend
        self.refinements = cfg.refinements
        self.compile = cfg.compile
        self.horizon = cfg.horizon
        self.dodge_steps = cfg.dodge_steps
        native = cfg.native
        if native and cfg.backend != "torch":
            raise ValueError("native=True needs backend='torch' (the kernel is its CPU path)")
        if native and not native_kernel.available():
            reason = native_kernel.unavailable_reason()
            raise RuntimeError(f"native=True, but the C kernel is unavailable: {reason}")
        self.native = native
        self._libraries: dict[tuple[int, str], Library] = {}
        #: the backup maneuvers committed to at the last call (``filter_state``)
        self._memory: GateMemory | native_kernel.GateMemory | None = None
        self._osqp = OSQPBatchSolver() if cfg.backend == "osqp" else None
        #: the kernel's answers, reused once no one holds them (``native.Recycler``)
        self._answers = native_kernel.Recycler()
        compile_ = cfg.compile
        self._screen: Callable[..., Any] = _compiled(screen_nominal) if compile_ else screen_nominal
        self._linearise: Callable[..., Any] = (
            _compiled(linearised_constraints) if compile_ else linearised_constraints
        )
        self._evaluate: Callable[..., Any] = _compiled(evaluate_step) if compile_ else evaluate_step

    def filter_action(
        self, observation: Tensor | None, nominal_action: Tensor, safety_state: SafetyState
    ) -> SafetyFilterResult:
        return self.filter_state(nominal_action, safety_state, remember=True)

    def forget(self) -> None:
        """Drop the backup maneuvers committed to (``filter_state``)."""
        self._memory = None

    def backup_slack(self, state: SafetyState) -> float:
        """What a new acceptance needs above the committed margin (``backup_slack``)."""
        return float(self.settings.backup_slack)

    def filter_state(self, nominal_action: Tensor, safety_state: SafetyState,
                     remember: bool = True) -> SafetyFilterResult:
        """``filter_action``. Around moving obstacles the filter remembers, per env, the backup
        maneuver that certified its last action (``remember``; ``False``: neither read nor
        written, for a call on some other batch). Where a call's state is exactly the one
        that action led to (the same batch size, position and velocity bit for bit, the
        horizon one step on), that maneuver is re-verified first, with the committed margin:
        a commitment survives estimate errors up to half ``backup_slack`` per step. Anywhere
        else the memory is ignored; it never makes the filter accept what it would refuse.
        A filter shared by two environments whose calls alternate keeps neither's
        commitments: under perception noise give each its own filter."""
        validate_structure(nominal_action, safety_state)
        st = safety_state
        if self._runs_native(st):
            return self._filter_native_gated(nominal_action, st, remember)
        moving = moving_slots(st)
        if self.settings.moving_obstacles == "relative":  # the earlier filter, no gate
            return self._filter_static(nominal_action, st)
        gated = moving.any(1)
        planar = st.obstacle_planar is not None and bool(st.obstacle_planar.any())
        if not planar and not bool(gated.any()):
            return self._filter_static(nominal_action, st)  # nothing moves: the static filter
        validate_motion_values(st, moving)
        result = self._filter_static(nominal_action, static_view(st, moving))
        if not bool(gated.any()):
            return result
        return self._gate(nominal_action, st, moving, gated, result, remember)

    def _filter_native_gated(self, nominal_action: Tensor, st: SafetyState, remember: bool
                             ) -> SafetyFilterResult:
        """The whole filter in the C kernels: the moving slots and the static view
        (``native.split``), the static filter, then the backup gate, which merges its answer
        into the static one in place. No torch op runs on the batch (safe in a forked
        child, where torch's OpenMP team is gone)."""
        cut = native_kernel.split(st)
        counts: tuple[int, int] | None = None
        if self.settings.moving_obstacles == "relative" or cut.gated_envs == 0:
            out = self._native_static(nominal_action, st)  # nothing moves: the static filter
            counts = out.flag_counts
        else:  # (the gate changes flags in place: the kernel's counts are the static layer's)
            out = self._native_static(nominal_action, replace(st, obstacle_mask=cut.static_mask))
            memory = self._memory if remember and isinstance(
                self._memory, native_kernel.GateMemory) else None
            _, _, new_memory = native_kernel.backup_gate(
                st, cut.moving, self.horizon, MAX_HORIZON, self.dodge_steps, MARGIN_EPS,
                MARGIN_GROWTH, BLENDS, nominal=nominal_action, result=out,
                slack=self.backup_slack(st), memory=memory)
            if remember:
                self._memory = new_memory
        return SafetyFilterResult(action=out.action, nominal_action=nominal_action,
                                  intervened=out.intervened, fallback=out.fallback,
                                  barriers={"h_hard": out.h_hard, "h_soft": out.h_soft},
                                  flag_counts=counts)

    def _gate(self, nominal_action: Tensor, st: SafetyState, moving: Tensor, gated: Tensor,
              result: SafetyFilterResult, remember: bool = False) -> SafetyFilterResult:
        """The backup gate (``safety.backup``) over the static layer's answer, in the envs
        with moving obstacles and horizon left."""
        horizon = resolve_horizon(st, self.horizon)
        nominal = nominal_action.to(st.position.dtype)
        h_hard, h_soft = result.barriers["h_hard"], result.barriers["h_soft"]
        memory = self._memory if remember and isinstance(self._memory, GateMemory) else None
        hint = memory.hint_for(st, horizon) if memory is not None else None
        action, changed, gate_fallback, moving_hard, commit = self._gate_torch(
            st, moving, gated, horizon, result.action, hint)
        if remember:
            p1, v1 = double_integrator_step(st.position, st.velocity, action, st.dt)
            self._memory = GateMemory(commit, p1, v1,
                                      horizon if st.horizon is None else horizon - 1)
        rows = changed.nonzero().squeeze(1)
        if rows.numel():
            h_hard, h_soft = h_hard.clone(), h_soft.clone()
            view = static_view(st, moving)
            n, d = st.position.shape
            h_hard[rows], h_soft[rows] = next_barriers(
                st.position[rows], st.velocity[rows], action[rows],
                view.obstacle_position[rows], view.obstacle_velocity[rows],
                view.obstacle_radius[rows], view.obstacle_mask[rows],
                st.arena_low.expand(n, d)[rows], st.arena_high.expand(n, d)[rows],
                st.accel_limit, st.dt,
                None if st.obstacle_planar is None or d != 3 else st.obstacle_planar[rows])
        fallback = torch.where(changed, gate_fallback, result.fallback)
        intervened = (action != nominal).any(1) | ~torch.isfinite(nominal).all(1)
        return SafetyFilterResult(action=action, nominal_action=nominal_action,
                                  intervened=intervened, fallback=fallback,
                                  barriers={"h_hard": torch.minimum(h_hard, moving_hard),
                                            "h_soft": h_soft})

    def _gate_torch(self, st: SafetyState, moving: Tensor, gated: Tensor, horizon: Tensor,
                    u_static: Tensor, hint: Tensor | None = None
                    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """``backup.backup_gate`` on the envs that have moving obstacles and horizon left,
        scattered back to the batch: ``(action, changed, fallback, moving_hard, commit)``;
        ``hint`` (N,) the committed maneuvers to start from (-1: none)."""
        n = st.num_envs
        action = u_static.clone()
        changed = torch.zeros(n, dtype=torch.bool, device=u_static.device)
        fallback = torch.zeros_like(changed)
        moving_hard = torch.full((n,), torch.inf, dtype=u_static.dtype,
                                 device=u_static.device)
        commit = torch.full((n,), -1, dtype=torch.long, device=u_static.device)
        envs = (gated & (horizon > 0)).nonzero().squeeze(1)
        if envs.numel():
            g = prepare(st, envs, moving, horizon, self.backup_slack(st))
            decision = backup_gate(g, u_static[envs], self._library(st),
                                   None if hint is None else hint[envs])
            action[envs] = decision.action
            changed[envs] = decision.changed
            fallback[envs] = decision.fallback
            moving_hard[envs] = moving_hard_next(g, decision.action)
            commit[envs] = decision.commit
        return action, changed, fallback, moving_hard, commit

    def _library(self, st: SafetyState) -> Library:
        key = (st.dim, str(st.position.device))
        if key not in self._libraries:
            self._libraries[key] = Library.build(st.dim, self.dodge_steps, st.position.device)
        return self._libraries[key]

    def _filter_static(self, nominal_action: Tensor, st: SafetyState) -> SafetyFilterResult:
        """The filter of static obstacles and walls, on the torch path: the CBF-QP of the
        module doc."""
        n, d = st.position.shape
        a = st.accel_limit
        fields: Fields = (
            st.position,
            st.velocity,
            st.obstacle_position,
            st.obstacle_velocity,
            st.obstacle_radius,
            st.obstacle_mask,
            st.arena_low.expand(n, d),
            st.arena_high.expand(n, d),
        )
        nominal = nominal_action.to(st.position.dtype)
        planar = st.obstacle_planar if st.dim == 3 else None
        (state_ok, all_ok, finite, target, action, h_now, accepted, h_hard, h_soft,
         intervened) = self._screen(*fields, nominal, a, st.dt, self.gamma, planar)
        if bool(all_ok):  # every nominal action certified as it is: nothing to solve
            return SafetyFilterResult(action=action, nominal_action=nominal_action,
                                      intervened=intervened, fallback=~accepted,
                                      barriers={"h_hard": h_hard, "h_soft": h_soft})
        if not bool(state_ok):
            validate_values(st)  # raises, naming the field

        brake = braking_action(st.velocity, a, st.dt)
        pending = (~accepted & finite).nonzero().squeeze(1)
        at_brake = torch.zeros_like(accepted)  # re-linearised at the braking action already
        candidate = torch.zeros_like(accepted)  # action holds a QP answer awaiting verification
        half = h_now.shape[1] // 2  # hard rows, then soft rows
        passes = self.refinements + 2  # QP solves; one more pass verifies the last answers
        for k in range(passes + 1):
            if pending.numel() == 0:
                break
            sub = _rows(fields, pending)
            h_sub = h_now[pending]
            # Linearising at a candidate yields its exact next-state rows: verify it for free.
            G, b, h_next = self._linearise(*sub, action[pending], h_sub, a, st.dt, self.gamma,
                                           None if planar is None else planar[pending])
            ok = candidate[pending] & (h_next >= torch.clamp(h_sub, max=0.0)).all(1)
            accepted[pending] = ok
            h_hard[pending] = torch.where(ok, h_next[:, :half].amin(1), h_hard[pending])
            h_soft[pending] = torch.where(ok, h_next[:, half:].amin(1), h_soft[pending])
            keep = ~ok
            pending, G, b = pending[keep], G[keep], b[keep]
            if k == passes or pending.numel() == 0:
                break
            u, qp_ok = self._solve(target[pending], G, b, a)
            u = torch.clamp(u, -a, a)  # the solvers' box tolerance must not reach the actuator
            # Failed verification: re-linearise at the QP's new answer. Infeasible
            # linearisation: once, re-linearise at the braking action, where the linearisation
            # is exact and braking itself satisfies it, so the QP there is feasible up to
            # rounding.
            retry_at_brake = ~qp_ok & ~at_brake[pending]
            point = torch.where(retry_at_brake.unsqueeze(1), brake[pending], u)
            action[pending] = torch.where(
                (qp_ok | retry_at_brake).unsqueeze(1), point, action[pending]
            )
            candidate[pending] = qp_ok
            at_brake[pending[retry_at_brake]] = True
            pending = pending[qp_ok | retry_at_brake]

        backup = (~accepted).nonzero().squeeze(1)
        if backup.numel():
            sub = _rows(fields, backup)
            action[backup] = brake[backup]
            _, h_hard[backup], h_soft[backup] = self._evaluate(
                *sub, brake[backup], h_now[backup], a, st.dt, 1.0,
                None if planar is None else planar[backup]
            )
        return _result(action, nominal, nominal_action, accepted, finite, h_hard, h_soft)

    def _runs_native(self, st: SafetyState) -> bool:
        return (
            self.backend == "torch"
            and self.native is not False
            and st.position.device.type == "cpu"
            and st.position.dtype == torch.float32
            and native_kernel.supports(st.obstacle_position.shape[1], st.position.shape[1])
            and native_kernel.available()
        )

    def _native_static(self, nominal_action: Tensor, st: SafetyState
                       ) -> native_kernel.NativeResult:
        """The static filter in the C kernel."""
        nominal = nominal_action
        if (nominal.requires_grad or nominal.dtype != torch.float32
                or nominal.device.type != "cpu"):
            nominal = nominal.detach().to(device="cpu", dtype=torch.float32)
        out = native_kernel.dual_barrier_filter(
            st.position, st.velocity, st.obstacle_position, st.obstacle_velocity,
            st.obstacle_radius, st.obstacle_mask, st.arena_low, st.arena_high, nominal,
            st.accel_limit, st.dt, self.gamma, self.refinements, FEAS_TOL[torch.float32],
            obstacle_planar=st.obstacle_planar, recycler=self._answers,
        )
        if out.invalid_envs:
            validate_values(st)  # raises, naming the field
        return out

    def _solve(self, target: Tensor, G: Tensor, b: Tensor, a: float) -> tuple[Tensor, Tensor]:
        if self._osqp is not None:
            return self._osqp.solve(target, G, b, a)
        return solve_box_qp(target, G, b, a)
