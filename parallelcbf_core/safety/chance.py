"""ChanceConstrainedDualBarrierCBF: the dual-barrier filter for obstacles seen through noise.

The noise model (the env option ``perception_noise``, ``envs.perception``)
------------------------------------------------------------------------
The filter sees every real obstacle centre as ``ô = o + e``, ``e ~ N(0, sigma^2 I_D)``, and
every moving obstacle's velocity as ``v̂ = v + e_v``, ``e_v ~ N(0, sigma_velocity^2 I_D)``,
drawn afresh at every step, independent of everything before (static obstacles are known to
be static: exact zero velocity). The robot's own state, the radii and the walls are exact.

The method
----------
Inflate every real obstacle's clearance radius ``R_i`` by ``kappa_i s_i`` and run the parent
``DualBarrierCBF.filter_action`` unchanged on that state (the same C kernels or batched torch
path), where

* ``s_i = sigma`` for a static obstacle and ``s_i = sigma_1 = sqrt(sigma^2 + (sigma_velocity
  dt)^2)`` for a moving one: the per-axis std of the error of its one-step prediction
  ``ô + v̂ dt``;
* ``bound="norm"`` (default, rigorous): ``kappa_i = q_D(1 - delta)``, the ``1 - delta``
  quantile of the norm of a standard Gaussian vector in ``D`` dimensions (the chi
  distribution, ``chi_quantile``: ``sqrt(-2 ln delta)`` for D = 2), with ``D`` the state's
  dimension, or 2 for a planar obstacle (a 3-D pillar, whose barriers read only the
  horizontal coordinates of its centre);
* ``bound="gaussian"`` (first-order): ``kappa_i = z(1 - delta)``, the standard normal
  quantile.

One step is added to the parent's answer (the *static backup*): an env whose answer leaves
some inflated static barrier negative at the next state (``barriers["h_soft"] < 0``: by the
parent's invariant, only where the perceived state already looked uncertified, which noise
makes common at the boundary) executes the braking action instead; with moving obstacles,
only where the parent's own backup gate accepts braking (its check of the step and a
continuation against the moving obstacles, ``safety.backup``). Without it the parent would
merely keep that (perceived, negative) barrier from decreasing, which bounds nothing about
the true one.

Why each barrier condition holds with probability at least ``1 - delta``
-----------------------------------------------------------------------
*Static obstacle i* (the condition: a true state in the true certified set, ``h_i(x_k) >= 0``,
stays there, ``h_i(x_{k+1}) >= 0``). Its braking barrier is
``h_i(x) = dist(o_i, p + B(v)) - R_i - eps`` (``barriers``: ``B(v)`` the braking box), the
distance from the obstacle centre to a set fixed by the robot's state: 1-Lipschitz in
``o_i``. So for every robot state x, with ``h_I`` the inflated barrier of the perceived
obstacle the filter evaluates, ``h_i(x) >= h_I(x) + kappa sigma - |e_i|`` (for a planar
obstacle ``|e_i|`` is the horizontal part). The executed action is either

(a) braking: braking never decreases ``h_soft`` of a static obstacle, wherever it is
    (``barriers``), so ``h_i(x_{k+1}) >= h_i(x_k) >= 0`` whatever the noise; or
(b) an action with ``h_I(x_{k+1}) >= 0`` (the parent's verified answer, or the gate's; the
    static backup replaced every other), hence ``h_i(x_{k+1}) >= kappa sigma - |e_i|``;

except in an env with moving obstacles whose gate rejects braking at that step: there the
parent's answer stands and the step is not covered (the Monte Carlo counts what happens).

The bound in (b) holds for every action at once, so it does not matter that the action
depends on the noise: the condition can fail only on ``{|e_i| > kappa sigma}``, whose
probability is ``P(chi_D > kappa) = delta`` with the chi quantile. ``e_i`` is independent
of the past, so the bound holds conditionally on the past, on the current true state, and on
any event fixed by them (as "this barrier is near-active", which the Monte Carlo uses). The
walls are exact: their conditions hold surely, as for ``DualBarrierCBF``.

*Moving obstacle j* (the condition: the true clearance at the next sample is at least
``R_j``). The backup gate executes an action only after checking (M) for its step: the
predicted next position ``ô_{k+1} = fold(ô + v̂ dt)`` (the billiard in the reflection box)
clears ``p_{k+1}`` by ``R_j + kappa sigma_1`` and more. The true next position is
``fold(o + v dt)``, and ``fold`` is 1-Lipschitz, so the error is at most
``|e + e_v dt|``, a Gaussian vector of per-axis std ``sigma_1``: the condition fails with
probability at most ``delta``. This covers the actions the gate checked: its accepted,
blended or certified-backup actions, and the static backup; precisely, ``P(the condition
fails and the step was certified) <= delta`` (certification depends on the noise, so this is
not a bound conditional on it). Not covered: steps where no maneuver certified the perceived
state (the gate's best effort, ``fallback``). The recursive feasibility of the backup
certificate is kept by its commitments (``safety.backup``, "Commitments and estimate
errors"): the maneuver committed to at one step is re-verified at the next with the margin
alone, new acceptances need the margin plus the slack, and this filter's slack is the base
``backup_slack`` plus ``2 kappa sigma``, so a commitment is lost to position noise only where
one of two estimates errs by more than ``kappa sigma`` (probability at most ``2 delta``).
Not covered: velocity noise, which moves the prediction ``t`` seconds ahead by
``sigma_velocity t``, more than any fixed slack over a long horizon. Measured, not claimed
(``benchmarks/bench_chance.py``, ``docs/chance_constrained.md``).

*The Gaussian quantile*. ``dist(., S)`` of a convex set S (the braking box is one) is convex,
so ``h_i >= ĥ_i - n·e_i`` with ``n`` the unit gradient at the perceived centre: for a
half-space barrier with a normal that does not depend on the noise, ``n·e ~ N(0, sigma^2)``
and ``z(1 - delta)`` is exact. Here ``n`` (and the action) depend on ``e``, so the Gaussian
tightening is a first-order approximation, tighter than the chi bound (in 2-D 3.09 sigma
against 3.72 sigma at ``delta = 0.001``) and without its guarantee.

Per env-step, with ``M`` real obstacles, a union bound gives ``M delta``.

With ``sigma = sigma_velocity = 0`` the filter is exactly ``DualBarrierCBF`` (the same call).
"""

from __future__ import annotations

import math
from dataclasses import replace
from statistics import NormalDist
from typing import Any

import torch
from torch import Tensor

from parallelcbf_core.dynamics import braking_action
from parallelcbf_core.safety.backup import moving_slots, static_view
from parallelcbf_core.safety.barriers import next_barriers
from parallelcbf_core.safety.config import ChanceConstrainedSettings
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.safety.validation import validate_structure, validate_values
from parallelcbf_core.types import SafetyFilterResult, SafetyState


def chi_cdf(r: float, dim: int) -> float:
    """``P(|X| <= r)`` for X a standard Gaussian vector in ``dim`` dimensions: the regularised
    lower incomplete gamma function ``P(dim / 2, r^2 / 2)``, by the recursion
    ``P(a + 1, x) = P(a, x) - x^a e^-x / Gamma(a + 1)`` from ``P(1/2, x) = erf(sqrt x)`` or
    ``P(1, x) = 1 - e^-x``."""
    if dim < 1:
        raise ValueError(f"dim must be >= 1, got {dim}")
    if r <= 0:
        return 0.0
    x = 0.5 * r * r
    if dim % 2:
        a, p = 0.5, math.erf(math.sqrt(x))
    else:
        a, p = 1.0, -math.expm1(-x)
    while a < 0.5 * dim:
        p -= math.exp(a * math.log(x) - x - math.lgamma(a + 1.0))
        a += 1.0
    return min(max(p, 0.0), 1.0)


def chi_quantile(probability: float, dim: int) -> float:
    """The ``probability`` quantile of the norm of a standard Gaussian vector in ``dim``
    dimensions (closed form in 2-D; bisection on ``chi_cdf`` otherwise, to 1e-12)."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    if dim == 2:
        return math.sqrt(-2.0 * math.log1p(-probability))
    if dim == 1:
        return NormalDist().inv_cdf(0.5 + 0.5 * probability)
    lo, hi = 0.0, 1.0
    while chi_cdf(hi, dim) < probability:
        hi *= 2.0
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        if chi_cdf(mid, dim) < probability:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def tightening_quantile(delta: float, dim: int, bound: str) -> float:
    """``kappa``: the multiple of the noise std by which a barrier is tightened so that it
    holds with probability ``1 - delta`` (module doc): the chi quantile in ``dim`` dimensions
    (``bound="norm"``) or the standard normal one (``"gaussian"``)."""
    if bound == "norm":
        return chi_quantile(1.0 - delta, dim)
    if bound == "gaussian":
        return NormalDist().inv_cdf(1.0 - delta)
    raise ValueError(f"bound must be 'norm' or 'gaussian', got {bound!r}")


def take_rows(state: SafetyState, idx: Tensor) -> SafetyState:
    """The envs ``idx`` of ``state`` (its unbatched fields as they are)."""

    def rows(x: Tensor | None, batched_from: int) -> Tensor | None:
        return x if x is None or x.dim() < batched_from else x[idx]

    return replace(
        state, position=state.position[idx], velocity=state.velocity[idx],
        obstacle_position=state.obstacle_position[idx],
        obstacle_velocity=state.obstacle_velocity[idx],
        obstacle_radius=state.obstacle_radius[idx], obstacle_mask=state.obstacle_mask[idx],
        arena_low=state.arena_low if state.arena_low.dim() < 2 else state.arena_low[idx],
        arena_high=state.arena_high if state.arena_high.dim() < 2 else state.arena_high[idx],
        obstacle_low=rows(state.obstacle_low, 2), obstacle_high=rows(state.obstacle_high, 2),
        obstacle_planar=rows(state.obstacle_planar, 1), horizon=rows(state.horizon, 1))


class ChanceConstrainedDualBarrierCBF(DualBarrierCBF):
    """``DualBarrierCBF`` whose every barrier condition holds with probability at least
    ``1 - delta`` when the obstacles are observed with Gaussian noise (module doc).

    Settings (``config.ChanceConstrainedSettings``): those of ``DualBarrierCBF`` and

    * ``delta``: the allowed failure probability of one barrier condition, in (0, 0.5);
    * ``sigma``: std of the observed obstacle positions (m, per axis), >= 0;
    * ``sigma_velocity``: std of the observed velocities of moving obstacles (m/s, per axis);
      None: ``sigma``;
    * ``bound``: ``"norm"`` (the chi quantile: rigorous) or ``"gaussian"`` (the normal
      quantile: first-order).

    ``ChanceConstrainedDualBarrierCBF(delta=0.01, sigma=0.02)`` and
    ``ChanceConstrainedDualBarrierCBF(ChanceConstrainedSettings(delta=0.01, sigma=0.02))``
    build the same filter. The result's ``barriers`` are those of the tightened (inflated)
    perceived state, the ones the filter certifies.
    """

    settings_model = ChanceConstrainedSettings
    settings: ChanceConstrainedSettings

    def __init__(self, settings: ChanceConstrainedSettings | None = None, /, **overrides: Any):
        super().__init__(settings, **overrides)
        cfg = self.settings
        self.delta = cfg.delta
        self.sigma = cfg.sigma
        self.sigma_velocity = cfg.sigma if cfg.sigma_velocity is None else cfg.sigma_velocity
        self.bound = cfg.bound
        self._kappa: dict[int, float] = {}

    def kappa(self, dim: int) -> float:
        """The tightening quantile for noise in ``dim`` dimensions (``tightening_quantile``)."""
        if dim not in self._kappa:
            self._kappa[dim] = tightening_quantile(self.delta, dim, self.bound)
        return self._kappa[dim]

    def margins(self, state: SafetyState) -> Tensor:
        """(N, M) how much each real obstacle's clearance radius grows: ``kappa sigma`` for a
        static obstacle (``kappa`` of 2 dimensions for a planar one), ``kappa sigma_1`` for a
        moving one; 0 in padding slots."""
        d = state.dim
        sigma_1 = math.hypot(self.sigma, self.sigma_velocity * state.dt)
        moving = moving_slots(state)
        margin = torch.where(moving, self.kappa(d) * sigma_1, self.kappa(d) * self.sigma)
        if state.obstacle_planar is not None and d == 3:
            margin = torch.where(state.obstacle_planar & ~moving, self.kappa(2) * self.sigma,
                                 margin)
        margin = margin.to(dtype=state.obstacle_radius.dtype, device=state.obstacle_radius.device)
        return torch.where(state.obstacle_mask, margin, torch.zeros_like(margin))

    def backup_slack(self, state: SafetyState) -> float:
        """The committed-backup slack plus ``2 kappa sigma``: a maneuver accepted against one
        step's estimate is re-verified against later ones, each within ``kappa sigma`` of the
        truth, so it is not lost to position noise (velocity noise grows with the lookahead
        and is not covered: module doc)."""
        return super().backup_slack(state) + 2.0 * self.kappa(state.dim) * self.sigma

    def tightened(self, state: SafetyState) -> SafetyState:
        """The state with every real obstacle's clearance radius inflated (``margins``)."""
        if bool((state.obstacle_radius < 0).any()):
            validate_values(state)  # raises, naming the field (inflation would hide it)
        return replace(state, obstacle_radius=state.obstacle_radius + self.margins(state))

    def filter_action(
        self, observation: Tensor | None, nominal_action: Tensor, safety_state: SafetyState
    ) -> SafetyFilterResult:
        if self.sigma == 0.0 and self.sigma_velocity == 0.0:
            return super().filter_action(observation, nominal_action, safety_state)
        validate_structure(nominal_action, safety_state)
        state = self.tightened(safety_state)
        result = super().filter_action(observation, nominal_action, state)
        return self._static_backup(nominal_action, state, result)

    def _static_backup(self, nominal_action: Tensor, st: SafetyState,
                       result: SafetyFilterResult) -> SafetyFilterResult:
        """Braking where the parent's answer leaves an inflated static barrier negative at the
        next state (module doc: case (b) must hold unless the action brakes); with moving
        obstacles only where the parent's gate accepts braking (its first-step check and a
        continuation against the moving obstacles, the static ones left out)."""
        brake = braking_action(st.velocity, st.accel_limit, st.dt)
        need = (result.barriers["h_soft"] < 0) & (result.action != brake).any(1)
        if not bool(need.any()):
            return result
        moving = moving_slots(st)
        rows = need.nonzero().squeeze(1)
        n, d = st.position.shape
        moving_hard = torch.full((rows.numel(),), torch.inf, dtype=st.position.dtype,
                                 device=st.position.device)
        gated = moving[rows].any(1)
        if bool(gated.any()):  # the parent's own gate judges braking, static obstacles off
            envs = rows[gated]
            sub = take_rows(st, envs)
            sub = replace(sub, obstacle_mask=sub.obstacle_mask & moving[envs])
            check = self.filter_state(brake[envs], sub, remember=False)
            ok = ~check.fallback & (check.action == brake[envs]).all(1)
            moving_hard[gated] = check.barriers["h_hard"]
            keep = torch.ones_like(gated)
            keep[gated] = ok
            rows, moving_hard = rows[keep], moving_hard[keep]
            if rows.numel() == 0:
                return result
        action = result.action.clone()
        action[rows] = brake[rows]
        fallback = result.fallback.clone()
        fallback[rows] = True
        h_hard, h_soft = result.barriers["h_hard"].clone(), result.barriers["h_soft"].clone()
        view = static_view(st, moving)
        hard, h_soft[rows] = next_barriers(
            st.position[rows], st.velocity[rows], brake[rows], view.obstacle_position[rows],
            view.obstacle_velocity[rows], view.obstacle_radius[rows], view.obstacle_mask[rows],
            st.arena_low.expand(n, d)[rows], st.arena_high.expand(n, d)[rows],
            st.accel_limit, st.dt,
            None if view.obstacle_planar is None else view.obstacle_planar[rows])
        h_hard[rows] = torch.minimum(hard, moving_hard)
        nominal = nominal_action.to(st.position.dtype)
        intervened = (action != nominal).any(1) | ~torch.isfinite(nominal).all(1)
        return SafetyFilterResult(action=action, nominal_action=nominal_action,
                                  intervened=intervened, fallback=fallback,
                                  barriers={"h_hard": h_hard, "h_soft": h_soft})
