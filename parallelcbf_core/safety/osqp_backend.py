"""Per-env OSQP solve of the filter's QP: the correctness oracle and the benchmark baseline.

One warm-started OSQP workspace per env slot, set up once for a given constraint count and
updated in place on every call (the constraint matrix keeps a dense sparsity pattern).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
import torch
from torch import Tensor

_INF = 1e30
_SETTINGS: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-7,
    "eps_rel": 1e-7,
    "eps_prim_inf": 1e-7,
    "eps_dual_inf": 1e-7,
    "polishing": True,
    "max_iter": 50000,
    "polish_refine_iter": 10,
}


class OSQPBatchSolver:
    """Solves ``min ½||u - u0||² s.t. G u >= b, |u_i| <= a`` env by env with OSQP."""

    def __init__(self) -> None:
        self._solvers: list[Any] = []
        self._shape: tuple[int, int, float] | None = None
        #: OSQP's status string per env from the last call ("solved", "primal infeasible", ...)
        self.last_status: list[str] = []

    def solve(self, u0: Tensor, G: Tensor, b: Tensor, accel_limit: float) -> tuple[Tensor, Tensor]:
        """Same contract as :func:`parallelcbf_core.safety.qp.solve_box_qp`."""
        n, k, d = G.shape
        if self._shape != (k, d, accel_limit):
            self._solvers, self._shape = [], (k, d, accel_limit)
        u0_np = u0.detach().cpu().double().numpy()
        g_np = G.detach().cpu().double().numpy()
        b_np = b.detach().cpu().double().numpy()
        # Unit rows: the same QP, better conditioned for OSQP's tolerances.
        norm = np.linalg.norm(g_np, axis=-1)
        scale = np.where(norm > 0, norm, 1.0)
        g_np = g_np / scale[..., None]
        with np.errstate(invalid="ignore"):
            b_np = np.where(norm > 0, b_np / scale, np.where(b_np <= 0, -np.inf, np.inf))
        b_np = np.clip(b_np, -_INF, _INF)
        box = np.full(d, accel_limit)
        upper = np.concatenate([np.full(k, _INF), box])
        out = np.empty((n, d))
        ok = np.zeros(n, dtype=bool)
        self.last_status = []
        for i in range(n):
            a_dense = np.vstack([g_np[i], np.eye(d)])
            lower = np.concatenate([b_np[i], -box])
            ax = a_dense.flatten(order="F")
            if i >= len(self._solvers):
                solver = osqp.OSQP()
                pattern = sp.csc_matrix(np.ones_like(a_dense))
                pattern.data = ax.copy()
                solver.setup(sp.eye(d, format="csc"), -u0_np[i], pattern, lower, upper, **_SETTINGS)
                self._solvers.append(solver)
            else:
                solver = self._solvers[i]
                solver.update(q=-u0_np[i], l=lower, u=upper, Ax=ax)
            result = solver.solve(raise_error=False)
            self.last_status.append(str(result.info.status))
            ok[i] = result.info.status == "solved"
            out[i] = result.x if ok[i] else u0_np[i]
        return (
            torch.from_numpy(out).to(dtype=u0.dtype, device=u0.device),
            torch.from_numpy(ok).to(device=u0.device),
        )
