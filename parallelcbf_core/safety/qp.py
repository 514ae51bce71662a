"""Exact batched solve of the filter's small QP, in torch (CPU or CUDA).

    minimise ½||u - u0||²  subject to  G u >= b  and  |u_i| <= a      (u in R^D, D = 2 or 3)

The feasible set P is a polytope and the solution is the Euclidean projection of u0 onto it.
Envs whose u0 is already feasible are done. The rest run in float64 (nearly parallel rows make
thin wedges that float32 cannot place), only on the envs still unsolved, with no loop over envs:

* D = 2: incremental (Seidel) projection, ``_incremental_2d``: constraints are added one at a
  time, and a violated one puts the new optimum on its line, a 1-D interval problem.
* D = 3: active-set enumeration, ``_enumerate``: projections onto each single plane, pair and
  triple of planes. Below full rank a candidate counts only if its KKT multipliers are
  non-negative (then it is the projection onto a superset of P, and if feasible the optimum);
  at full rank the nearest feasible vertex is the optimum, which also handles degenerate
  vertices where many constraints meet. Constraints that every point of the actuator box
  satisfies are dropped first.

An env with no feasible answer has an infeasible QP.
"""

from __future__ import annotations

from itertools import combinations

import torch
from torch import Tensor

#: Feasibility tolerance in action units (m/s^2), after each constraint row is normalised,
#: by input dtype: a few ulps of the data the instance was computed in.
FEAS_TOL = {torch.float32: 1e-6, torch.float64: 1e-10}
#: Candidate budget per chunk: envs x candidates x constraints stays below this many elements.
_CHUNK_ELEMENTS = 1 << 24


def solve_box_qp(u0: Tensor, G: Tensor, b: Tensor, accel_limit: float) -> tuple[Tensor, Tensor]:
    """Solve the batch of QPs exactly.

    Args:
        u0: (N, D) finite target point (the nominal action).
        G: (N, K, D) constraint normals; rows of zeros with ``b = -inf`` are ignored.
        b: (N, K) right-hand sides.
        accel_limit: the actuator box half-width ``a``.

    Returns:
        ``(u, feasible)``: (N, D) optimum (u0 where infeasible) and (N,) bool, in u0's dtype.

    The solve runs in float64 whatever the input dtype: nearly parallel constraints make thin
    wedges whose vertices float32 cannot place reliably.
    """
    out_dtype = u0.dtype
    tol = FEAS_TOL.get(out_dtype, 1e-4)
    u, feasible = _solve(u0.double(), G.double(), b.double(), accel_limit, tol)
    return u.to(out_dtype), feasible


def _solve(
    u0: Tensor, G: Tensor, b: Tensor, accel_limit: float, tol: float
) -> tuple[Tensor, Tensor]:
    _n, _, d = G.shape
    norm = torch.linalg.vector_norm(G, dim=-1)
    safe_norm = torch.where(norm > 0, norm, torch.ones_like(norm))
    g_hat = G / safe_norm.unsqueeze(-1)
    # A zero row is satisfied iff b <= 0: redundant (-inf) or impossible (+inf).
    b_hat = torch.where(norm > 0, b / safe_norm, torch.where(b <= 0, -torch.inf, torch.inf))

    u = u0.clone()
    feasible = _feasible(u0.unsqueeze(1), g_hat, b_hat, accel_limit, tol).squeeze(1)
    todo = (~feasible).nonzero().squeeze(-1)
    if todo.numel() == 0:
        return u, feasible

    g_s, b_s, active = _compact(g_hat[todo], b_hat[todo], accel_limit, d)
    if d == 2:
        u_s, solved = _incremental_2d(u0[todo], g_s, b_s, accel_limit, tol)
    else:
        u_s, solved = _enumerate(u0[todo], g_s, b_s, active, accel_limit, tol)
    u[todo] = u_s
    feasible[todo] = solved
    return u, feasible


def _incremental_2d(
    u0: Tensor, g: Tensor, b: Tensor, accel_limit: float, tol: float
) -> tuple[Tensor, Tensor]:
    """Exact 2-D projection by adding constraints one at a time (Seidel's scheme for QPs).

    The optimum over the box is ``clip(u0)``. When constraint j is violated by the optimum of
    the earlier ones, strict convexity puts the new optimum on j's boundary line: a 1-D problem,
    the projection of u0's foot onto the interval that the box and the earlier constraints leave
    on that line (empty interval: infeasible). Worst case O(K^2) work per env, in K steps.
    """
    n, k, _ = g.shape
    # Coordinates as separate (n, K) tensors: sums over a trailing dim of 2 are slow in torch.
    gx, gy = g[..., 0].contiguous(), g[..., 1].contiguous()
    ux, uy = (
        torch.clamp(u0[:, 0], -accel_limit, accel_limit),
        torch.clamp(u0[:, 1], -accel_limit, accel_limit),
    )
    feasible = torch.ones(n, dtype=torch.bool, device=u0.device)
    for j in range(k):
        # A row violated by less than tol is projected onto too where it can be: that finds
        # the exact vertex of two nearly parallel rows, which skipping it would move by up to
        # tol / sin(angle); where it cannot (rounding empties the interval: many rows through
        # one point), the point satisfies it within tol as it is.
        violation = b[:, j] - (gx[:, j] * ux + gy[:, j] * uy)
        idx = (feasible & (violation > 0)).nonzero().squeeze(-1)
        if idx.numel() == 0:
            continue
        nx, ny, offset = gx[idx, j], gy[idx, j], b[idx, j]
        fx, fy = nx * offset, ny * offset  # the foot: the line's closest point to the origin
        ax, ay = -ny, nx  # unit direction along the line
        t0 = ax * (u0[idx, 0] - fx) + ay * (u0[idx, 1] - fy)
        # slope * t >= need on the line, from the earlier constraints and the 4 box sides.
        ex, ey = gx[idx, :j], gy[idx, :j]
        a_lim = torch.full_like(fx, -accel_limit)
        slope = torch.cat(
            [ex * ax.unsqueeze(1) + ey * ay.unsqueeze(1), torch.stack([ax, ay, -ax, -ay], 1)], 1
        )
        need = torch.cat(
            [
                b[idx, :j] - (ex * fx.unsqueeze(1) + ey * fy.unsqueeze(1)),
                torch.stack([a_lim - fx, a_lim - fy, a_lim + fx, a_lim + fy], 1),
            ],
            1,
        )
        flat = slope.abs() <= 1e-12
        bound = need / torch.where(flat, torch.ones_like(slope), slope)
        inf = torch.full_like(bound, torch.inf)
        lo = torch.where(~flat & (slope > 0), bound, -inf).amax(-1)
        hi = torch.where(~flat & (slope < 0), bound, inf).amin(-1)
        # An empty interval within rounding (thin wedges) is judged by the actual violation at
        # its midpoint, in action units like every other feasibility test here.
        t = torch.where(lo <= hi, torch.minimum(torch.maximum(t0, lo), hi), 0.5 * (lo + hi))
        ok = (slope * t.unsqueeze(-1) >= need - tol).all(-1)
        ux[idx] = torch.where(ok, fx + t * ax, ux[idx])
        uy[idx] = torch.where(ok, fy + t * ay, uy[idx])
        feasible[idx] = ok | (violation[idx] <= tol)
    u = torch.stack([ux, uy], dim=-1)
    return u, feasible


def _enumerate(
    u0: Tensor, g_s: Tensor, b_s: Tensor, active: Tensor, accel_limit: float, tol: float
) -> tuple[Tensor, Tensor]:
    """Active-set enumeration (used for D = 3): singles, pairs, then triples of constraints."""
    n, _, d = g_s.shape
    eye = torch.eye(d, dtype=g_s.dtype, device=g_s.device)
    box_g = torch.cat([eye, -eye]).expand(n, 2 * d, d)
    box_b = torch.full((n, 2 * d), -accel_limit, dtype=g_s.dtype, device=g_s.device)
    g_all = torch.cat([g_s, box_g], dim=1)
    b_all = torch.cat([b_s, box_b], dim=1)
    active_all = torch.cat([active, torch.ones_like(box_b, dtype=torch.bool)], dim=1)

    c = g_all.shape[1]
    solved = torch.zeros(n, dtype=torch.bool, device=g_s.device)
    u_s = u0.clone()
    for size in range(1, d + 1):
        subsets = torch.tensor(list(combinations(range(c), size)), device=g_s.device)
        remaining = (~solved).nonzero().squeeze(-1)
        if remaining.numel() == 0 or subsets.numel() == 0:
            break
        chunk = max(1, _CHUNK_ELEMENTS // (subsets.shape[0] * c))
        for start in range(0, remaining.numel(), chunk):
            idx = remaining[start : start + chunk]
            best, found = _best_candidate(
                u0[idx], g_all[idx], b_all[idx], active_all[idx], subsets, accel_limit, tol
            )
            u_s[idx] = torch.where(found.unsqueeze(-1), best, u_s[idx])
            solved[idx] = found
    return u_s, solved


def _feasible(cand: Tensor, g_hat: Tensor, b_hat: Tensor, accel_limit: float, tol: float) -> Tensor:
    """(n, P) bool: candidates (n, P, D) inside the box and every half-space."""
    in_box = (cand.abs() <= accel_limit + tol).all(-1)
    lhs = torch.einsum("npd,nkd->npk", cand, g_hat)
    return in_box & (lhs >= b_hat.unsqueeze(1) - tol).all(-1)


def _compact(
    g_hat: Tensor, b_hat: Tensor, accel_limit: float, d: int
) -> tuple[Tensor, Tensor, Tensor]:
    """Drop rows the whole box satisfies; keep the rest first, padded to the batch's max count."""
    box_min = -accel_limit * g_hat.abs().sum(-1)
    needed = box_min < b_hat
    order = torch.argsort((~needed).to(torch.int8), dim=1, stable=True)
    kmax = int(needed.sum(-1).max().item())
    order = order[:, :kmax]
    g_c = torch.gather(g_hat, 1, order.unsqueeze(-1).expand(-1, -1, d))
    b_c = torch.gather(b_hat, 1, order)
    active = torch.gather(needed, 1, order)
    # Padding rows stay in the feasibility check harmlessly as always-true constraints.
    b_c = torch.where(active, b_c, torch.full_like(b_c, -torch.inf))
    return g_c, b_c, active


def _best_candidate(
    u0: Tensor,
    g: Tensor,
    b: Tensor,
    active: Tensor,
    subsets: Tensor,
    accel_limit: float,
    tol: float,
) -> tuple[Tensor, Tensor]:
    """Project u0 onto the boundary planes of each subset; return the nearest valid candidate."""
    n, _, d = g.shape
    _p, size = subsets.shape
    gs = g[:, subsets]  # (n, P, S, D)
    residual = b[:, subsets] - torch.einsum("npsd,nd->nps", gs, u0)  # (n, P, S)
    gram = torch.einsum("npsd,nptd->npst", gs, gs)
    lam, ok = _solve_small(gram, residual)
    ok = ok & active[:, subsets].all(-1)
    if size < d:
        # Not a vertex: only a KKT point of the subset (lambda >= 0) is the projection onto
        # the subset's intersection, hence, if feasible, onto the polytope.
        ok = ok & (lam >= -tol).all(-1)
    ok = ok & torch.isfinite(residual).all(-1)
    cand = u0.unsqueeze(1) + torch.einsum("nps,npsd->npd", lam, gs)
    ok = ok & _feasible(cand, g, b, accel_limit, tol)
    dist = ((cand - u0.unsqueeze(1)) ** 2).sum(-1)
    dist = torch.where(ok, dist, torch.full_like(dist, torch.inf))
    best = dist.argmin(-1)
    found = ok.any(-1)
    chosen = torch.gather(cand, 1, best.view(n, 1, 1).expand(n, 1, d)).squeeze(1)
    return chosen, found


def _solve_small(gram: Tensor, rhs: Tensor) -> tuple[Tensor, Tensor]:
    """Solve (..., S, S) Gram systems for S in {1, 2, 3} in closed form; flag singular ones."""
    size = gram.shape[-1]
    if size == 1:
        det = gram[..., 0, 0]
        ok = det > 1e-12
        return rhs / torch.where(ok, det, torch.ones_like(det)).unsqueeze(-1), ok
    if size == 2:
        a, bb, c = gram[..., 0, 0], gram[..., 0, 1], gram[..., 1, 1]
        det = a * c - bb * bb
        ok = det > 64 * torch.finfo(det.dtype).eps  # unit rows: det = sin^2 of their angle
        inv_det = 1.0 / torch.where(ok, det, torch.ones_like(det))
        lam0 = (c * rhs[..., 0] - bb * rhs[..., 1]) * inv_det
        lam1 = (a * rhs[..., 1] - bb * rhs[..., 0]) * inv_det
        return torch.stack([lam0, lam1], dim=-1), ok
    det = torch.linalg.det(gram)
    ok = det > 1e-6
    safe = torch.where(
        ok.unsqueeze(-1).unsqueeze(-1), gram, torch.eye(size, dtype=gram.dtype, device=gram.device)
    )
    lam = torch.linalg.solve(safe, rhs.unsqueeze(-1)).squeeze(-1)
    return lam, ok
