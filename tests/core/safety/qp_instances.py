"""Random QP instances shared by the QP tests (the torch solver's and the C kernel's)."""

from __future__ import annotations

import torch


def feasible_instances(
    n: int, k: int, d: int, gen: torch.Generator, dtype: torch.dtype, min_slack: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random half-spaces that all contain a random point of the box (so feasible). With
    ``min_slack = 0`` half of them pass exactly through that point: degenerate vertices."""
    G = torch.randn(n, k, d, generator=gen, dtype=dtype)
    G = G * torch.rand(n, k, 1, generator=gen, dtype=dtype).mul(5).exp()  # mixed row scales
    inside = (torch.rand(n, d, generator=gen, dtype=dtype) * 2 - 1) * 0.9
    slack = torch.rand(n, k, generator=gen, dtype=dtype) * torch.where(
        torch.rand(n, k, generator=gen) < 0.5, 0.0, 1.0
    ).to(dtype)
    b = torch.einsum("nkd,nd->nk", G, inside) - slack - min_slack * G.norm(dim=-1)
    u0 = (torch.rand(n, d, generator=gen, dtype=dtype) * 2 - 1) * 2.5  # often outside the box
    return u0, G, b


def nearly_parallel_vertex(
    angle_deg: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One 2-D QP whose optimum, the origin, is the vertex of two rows ``angle_deg`` apart,
    with u0 placed so that the first row's projection violates the second by less than 1e-6
    (a float32 instance's feasibility tolerance): a solver that skips rows violated by less
    than its tolerance stops 5.7e-5 from the vertex. Returns ``u0, G, b`` (float32) and the
    optimum (float64)."""
    theta = torch.tensor(angle_deg, dtype=torch.float64).deg2rad()
    G = torch.tensor([[[1.0, 0.0], [float(theta.cos()), float(theta.sin())]]])
    b = torch.zeros(1, 2)
    u0 = torch.tensor([[-1.0, -0.5e-6 / float(theta.sin())]])
    return u0, G, b, torch.zeros(1, 2, dtype=torch.float64)
