"""The exact batched QP against OSQP: same optimum to 1e-5, same verdict on infeasibility."""

from __future__ import annotations

import pytest
import torch
from budget import examples
from hypothesis import given, settings
from hypothesis import strategies as st
from qp_instances import feasible_instances, nearly_parallel_vertex

from parallelcbf_core.safety.osqp_backend import OSQPBatchSolver
from parallelcbf_core.safety.qp import solve_box_qp


@settings(max_examples=examples(25), deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 64),
    k=st.integers(1, 24),
    d=st.sampled_from([2, 3]),
)
def test_torch_matches_osqp_onfeasible_instances(seed: int, n: int, k: int, d: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    u0, G, b = feasible_instances(n, k, d, gen, torch.float64)
    u_t, ok_t = solve_box_qp(u0, G, b, 1.0)
    u_o, ok_o = OSQPBatchSolver().solve(u0, G, b, 1.0)
    assert bool(ok_t.all())
    # Many constraints meet at one point here (half the slacks are 0): OSQP's ADMM sometimes
    # runs out of iterations on such degenerate vertices. Compare wherever it converged.
    assert float(ok_o.double().mean()) >= 0.8
    diff = (u_t - u_o)[ok_o].abs()
    assert diff.numel() == 0 or float(diff.max()) <= 1e-5
    # Feasible everywhere, including where OSQP gave up.
    scale = G.norm(dim=-1)
    assert bool((torch.einsum("nkd,nd->nk", G, u_t) >= b - 1e-9 * scale).all())
    assert bool((u_t.abs() <= 1.0 + 1e-9).all())


def test_float32_agrees_with_float64() -> None:
    """Float32 data (solved in float64 inside) gives the float64 optimum, up to the rounding
    of the data, wherever the instance is not degenerate to within float32 rounding."""
    gen = torch.Generator().manual_seed(3)
    u0, G, b = feasible_instances(4096, 12, 2, gen, torch.float64, min_slack=1e-3)
    u64, ok64 = solve_box_qp(u0, G, b, 1.0)
    u32, ok32 = solve_box_qp(u0.float(), G.float(), b.float(), 1.0)
    assert bool(ok64.all()) and bool(ok32.all())
    unit_g = G / G.norm(dim=-1, keepdim=True)
    unit_b = b / G.norm(dim=-1)
    assert bool((torch.einsum("nkd,nd->nk", unit_g, u32.double()) >= unit_b - 2e-5).all())
    d32, d64 = (u32.double() - u0).norm(dim=-1), (u64 - u0).norm(dim=-1)
    assert bool((d32 <= d64 + 1e-4).all())
    assert float((u32.double() - u64).abs().max()) <= 1e-3


def test_float32_finds_the_vertex_of_nearly_parallel_rows() -> None:
    """Rows violated by less than the tolerance are projected onto too (where that fits), so
    the answer is the vertex, not a point within tolerance of the rows 5.7e-5 from it."""
    u0, G, b, optimum = nearly_parallel_vertex()
    u, ok = solve_box_qp(u0, G, b, 1.0)
    assert bool(ok.all())
    assert float((u.double() - optimum).abs().max()) <= 1e-7


@settings(max_examples=examples(25), deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 32), d=st.sampled_from([2, 3]))
def test_both_agree_on_infeasibility(seed: int, n: int, d: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    u0, G, b = feasible_instances(n, 6, d, gen, torch.float64)
    # Make every other env infeasible: a pair of opposite half-spaces 0.5 apart, or one that
    # demands a point outside the box.
    broken = torch.arange(n) % 2 == 1
    g = torch.randn(n, d, generator=gen, dtype=torch.float64)
    g = g / g.norm(dim=-1, keepdim=True)
    G2 = torch.cat([G, g.unsqueeze(1), -g.unsqueeze(1)], dim=1)
    b2 = torch.cat(
        [
            b,
            torch.where(broken, 0.25, -10.0).unsqueeze(1),
            torch.where(broken, 0.25, -10.0).unsqueeze(1),
        ],
        dim=1,
    ).to(torch.float64)
    _, ok_t = solve_box_qp(u0, G2, b2, 1.0)
    oracle = OSQPBatchSolver()
    oracle.solve(u0, G2, b2, 1.0)
    assert ok_t.tolist() == (~broken).tolist()
    # OSQP's verdict where it reached one (it may run out of iterations on degenerate vertices).
    verdicts = [
        (status == "solved", i)
        for i, status in enumerate(oracle.last_status)
        if status in ("solved", "primal infeasible")
    ]
    assert len(verdicts) >= 0.8 * n
    assert all(bool(ok_t[i]) == solved for solved, i in verdicts)
    far = torch.zeros(n, 1, d, dtype=torch.float64)
    far[:, 0, 0] = 1.0
    out_of_box = torch.full((n, 1), 1.5, dtype=torch.float64)  # u_0 >= 1.5 > box
    _, ok_box_t = solve_box_qp(u0, far, out_of_box, 1.0)
    oracle.solve(u0, far, out_of_box, 1.0)
    assert not bool(ok_box_t.any())
    assert set(oracle.last_status) == {"primal infeasible"}


def test_single_constraint_closed_form() -> None:
    u0 = torch.tensor([[0.5, 0.5]], dtype=torch.float64)
    G = torch.tensor([[[1.0, 0.0]]], dtype=torch.float64)
    b = torch.tensor([[0.8]], dtype=torch.float64)
    u, ok = solve_box_qp(u0, G, b, 1.0)
    assert bool(ok[0]) and torch.allclose(u, torch.tensor([[0.8, 0.5]], dtype=torch.float64))


def test_feasible_nominal_is_returned_unchanged() -> None:
    u0 = torch.tensor([[0.1, -0.2]])
    G = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    b = torch.tensor([[-1.0, -1.0]])
    u, ok = solve_box_qp(u0, G, b, 1.0)
    assert bool(ok[0]) and torch.equal(u, u0)


def test_padding_rows_are_ignored() -> None:
    u0 = torch.tensor([[2.0, 0.0]])
    G = torch.zeros(1, 3, 2)
    b = torch.full((1, 3), -torch.inf)
    u, ok = solve_box_qp(u0, G, b, 1.0)
    assert bool(ok[0]) and torch.allclose(u, torch.tensor([[1.0, 0.0]]))


@pytest.mark.parametrize("d", [2, 3])
def test_vertex_solutions(d: int) -> None:
    """The optimum at a vertex of D active constraints (pairs in 2-D, triples in 3-D)."""
    u0 = -torch.ones(1, d, dtype=torch.float64)
    G = torch.eye(d, dtype=torch.float64).unsqueeze(0) + 0.1
    b = torch.full((1, d), 0.3, dtype=torch.float64)
    u_t, ok_t = solve_box_qp(u0, G, b, 1.0)
    u_o, _ = OSQPBatchSolver().solve(u0, G, b, 1.0)
    assert bool(ok_t[0]) and float((u_t - u_o).abs().max()) <= 1e-6
    assert torch.allclose(torch.einsum("nkd,nd->nk", G, u_t), b, atol=1e-9)
