"""The selective state-space scan: the chunked training scan against a naive loop over the
recurrence (outputs, final state and every gradient), and the backbone's conv and state at
episode starts inside a sequence."""

from __future__ import annotations

import pytest
import torch
from budget import examples
from hypothesis import given, settings
from hypothesis import strategies as st

from parallelcbf_core.algorithms import ssm
from parallelcbf_core.algorithms.policies import PolicyConfig, PolicyNetwork
from parallelcbf_core.algorithms.ssm import CONV_WIDTH, selective_scan


def naive_scan(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
               C: torch.Tensor, starts: torch.Tensor,
               h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's recurrence, one step at a time, written out independently of the module:
    h_t = exp(Δ_t A) h_{t-1} + Δ_t B_t u_t (h zeroed at a start), y_t = C_t · h_t."""
    ys = []
    for t in range(u.shape[1]):
        h = h * (~starts[:, t]).to(h.dtype)[:, None, None]
        decay = torch.exp(delta[:, t, None, :] * A[None])  # (batch, N, D)
        h = decay * h + (delta[:, t] * u[:, t])[:, None, :] * B[:, t, :, None]
        ys.append((C[:, t, :, None] * h).sum(1))
    return torch.stack(ys, 1), h


def random_inputs(batch: int, steps: int, width: int, state: int, seed: int,
                  dtype: torch.dtype = torch.float32, delta_scale: float = 2.0,
                  start_rate: float = 0.2) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(batch, steps, width, generator=g, dtype=dtype)
    # Δ from tiny to large (a decay exp(Δ A) down to e^-40): wide dynamic range
    delta = delta_scale * torch.rand(batch, steps, width, generator=g, dtype=dtype) ** 3
    A = -torch.exp(torch.randn(state, width, generator=g, dtype=dtype))
    B = torch.randn(batch, steps, state, generator=g, dtype=dtype)
    C = torch.randn(batch, steps, state, generator=g, dtype=dtype)
    starts = torch.rand(batch, steps, generator=g) < start_rate
    h0 = torch.randn(batch, state, width, generator=g, dtype=dtype)
    return u, delta, A, B, C, starts, h0


@settings(max_examples=examples(40), deadline=None)
@given(batch=st.integers(1, 5), steps=st.integers(1, 37), chunk=st.integers(1, 12),
       seed=st.integers(0, 2**31 - 1), delta_scale=st.sampled_from([0.05, 2.0, 20.0]),
       start_rate=st.sampled_from([0.0, 0.15, 0.6]))
def test_the_chunked_scan_equals_the_naive_recurrence(batch: int, steps: int, chunk: int,
                                                      seed: int, delta_scale: float,
                                                      start_rate: float) -> None:
    """Random Δ (decays from ~1 to ~0), starts anywhere (at chunk edges and inside chunks),
    T from 1 to well past the chunk length, any batch: the same outputs and final state."""
    u, delta, A, B, C, starts, h0 = random_inputs(batch, steps, 6, 5, seed,
                                                  delta_scale=delta_scale,
                                                  start_rate=start_rate)
    y, h = selective_scan(u, delta, A, B, C, starts, h0, chunk)
    y_ref, h_ref = naive_scan(u, delta, A, B, C, starts, h0)
    torch.testing.assert_close(y, y_ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(h, h_ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("steps", "chunk"), [(1, 8), (5, 2), (8, 8), (13, 4), (19, 8), (9, 3)])
def test_the_scans_gradient_equals_the_naive_recurrences(steps: int, chunk: int,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The hand-written backward pass against autograd through the naive loop (float64), for
    every input, with gradients flowing into both outputs; small tiles, so several row blocks."""
    monkeypatch.setattr(ssm, "TILE_ELEMENTS", 2 * chunk * 4 * 3)  # two rows per tile
    inputs = random_inputs(5, steps, 3, 4, seed=steps, dtype=torch.float64)
    u, delta, A, B, C, starts, h0 = inputs
    leaves = [t.clone().requires_grad_() for t in (u, delta, A, B, C, h0)]
    y, h = selective_scan(*leaves[:5], starts, leaves[5], chunk)
    ref_leaves = [t.clone().requires_grad_() for t in (u, delta, A, B, C, h0)]
    y_ref, h_ref = naive_scan(*ref_leaves[:5], starts, ref_leaves[5])
    torch.testing.assert_close(y, y_ref)
    g = torch.Generator().manual_seed(0)
    wy = torch.randn(y.shape, generator=g, dtype=torch.float64)
    wh = torch.randn(h.shape, generator=g, dtype=torch.float64)
    ((y * wy).sum() + (h * wh).sum()).backward()
    ((y_ref * wy).sum() + (h_ref * wh).sum()).backward()
    for name, mine, ref in zip(("u", "delta", "A", "B", "C", "h0"), leaves, ref_leaves,
                               strict=True):
        assert mine.grad is not None and ref.grad is not None
        torch.testing.assert_close(mine.grad, ref.grad, msg=name)


def test_the_scan_is_stable_for_long_sequences_and_extreme_steps() -> None:
    """T = 2,000 with steps Δ up to 1e3 (decays of exp(-1e3), underflowing to zero) and
    down to 1e-6: finite, and equal to the recurrence."""
    u, delta, A, B, C, starts, h0 = random_inputs(2, 2000, 4, 3, seed=7, start_rate=0.01)
    delta = torch.where(torch.rand(delta.shape) < 0.5, delta * 500.0, delta * 1e-6)
    y, h = selective_scan(u, delta, A, B, C, starts, h0)
    y_ref, h_ref = naive_scan(u, delta, A, B, C, starts, h0)
    assert torch.isfinite(y).all() and torch.isfinite(h).all()
    torch.testing.assert_close(y, y_ref, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(h, h_ref, atol=1e-4, rtol=1e-4)


def test_a_bad_chunk_is_refused() -> None:
    u, delta, A, B, C, starts, h0 = random_inputs(1, 3, 2, 2, seed=0)
    with pytest.raises(ValueError, match="chunk must be positive"):
        selective_scan(u, delta, A, B, C, starts, h0, chunk=0)


def small_ssm(seed: int = 0) -> PolicyNetwork:
    torch.manual_seed(seed)
    return PolicyNetwork(PolicyConfig(obs_dim=5, action_dim=2, backbone="ssm", d_model=8,
                                      num_layers=2, d_state=4))


def test_the_conv_and_the_state_start_afresh_inside_a_sequence() -> None:
    """A start at t = 9 inside a 20-step training sequence: the steps from 9 on equal a fresh
    run of the same observations, for every chunk length (the start at a chunk's first step,
    inside one, or in the first CONV_WIDTH - 1 steps of one); and the conv really reads back
    CONV_WIDTH - 1 steps (a change there moves the output) when no start intervenes."""
    network = small_ssm()
    obs = torch.randn(3, 20, 5)
    starts = torch.zeros(3, 20, dtype=torch.bool)
    starts[:, 9] = True
    with torch.no_grad():
        fresh = network.forward_sequence(obs[:, 9:], starts[:, 9:]).mean  # from the initial state
        for chunk in (1, 2, 3, 4, 8, 9, 16, 32):
            for backbone in (network.actor_backbone, network.critic_backbone):
                assert isinstance(backbone, ssm.SSMBackbone)
                backbone.chunk = chunk
            out = network.forward_sequence(obs, starts).mean
            torch.testing.assert_close(out[:, 9:], fresh, atol=1e-6, rtol=0)
        nudged = obs.clone()
        nudged[:, 10 - CONV_WIDTH + 1] += 1.0  # within the conv's reach of step 10
        moved = network.forward_sequence(nudged, torch.zeros_like(starts)).mean
        base = network.forward_sequence(obs, torch.zeros_like(starts)).mean
    assert not torch.allclose(moved[:, 10], base[:, 10])
