"""A Mamba-style selective state-space backbone (S6), in plain torch.

Gu & Dao 2023, "Mamba: Linear-Time Sequence Modeling with Selective State Spaces". Per channel
``d`` of the block's inner width and state index ``n``, with a diagonal ``A = -exp(A_log)``
(real, negative) and an input-dependent ("selective") step ``Δ_t``, input matrix ``B_t`` and
output matrix ``C_t``::

    Δ_t = softplus(dt_proj(W_Δ x_t))    (B, T, d_inner)   W_Δ of rank ceil(d_model / 16)
    B_t = W_B x_t,  C_t = W_C x_t       (B, T, d_state)   shared by every channel
    Ā_t = exp(Δ_t A)                    zero-order hold of A
    B̄_t = Δ_t B_t                       the paper's simplified (Euler) discretisation of B
    h_t = Ā_t ⊙ h_{t-1} + B̄_t x_t       (B, d_state, d_inner)
    y_t = C_t · h_t + D ⊙ x_t

``A_log`` starts at the S4D-real init ``A[n, d] = -(n + 1)``, ``D`` at ones, ``dt_proj``'s bias
at softplus⁻¹ of a log-uniform draw in [``DT_MIN``, ``DT_MAX``] (the paper's reference code).
The state index comes before the channel (``A`` is (d_state, d_inner), the state
(B, d_state, d_inner)), so that sums over it run over contiguous channels.

One layer (pre-norm residual): ``x ← x + out_proj(y ⊙ SiLU(z))``, where
``(x_in, z) = in_proj(LayerNorm(x))`` (each ``d_inner = EXPAND * d_model`` wide), ``x_c =
SiLU(conv(x_in))`` with a causal depthwise conv of width ``CONV_WIDTH``, and ``y`` the scan above
over ``x_c``. The backbone is ``Linear(obs_dim, d_model)``, ``num_layers`` such layers and a final
LayerNorm.

Two forms, equal to float tolerance:

* ``selective_scan`` for training sequences: chunked. Chunks of ``chunk`` steps (and of a few
  batch rows: a tile stays in the cache) are scanned in parallel over their steps by a
  work-efficient associative scan of the pairs ``(Ā_t, B̄_t x_t)`` under
  ``(a1, b1) ∘ (a2, b2) = (a1 a2, a2 b1 + b2)`` (log2(chunk) levels of vectorised, fused
  multiply-adds); the state is carried from chunk to chunk (a loop over chunks, never over
  steps). Only decays in [0, 1] are multiplied, so nothing can overflow, whatever ``Δ`` and
  ``T``. Its gradient is written out (``_SelectiveScan``): no (B, T, d_state, d_inner) tensor is
  ever kept, the backward pass recomputes each chunk from the state entering it.
* ``selective_step`` for rollouts: the recurrence itself, one token per layer, O(1) in history.

Episodes: where ``episode_start`` is True the scan state is zeroed before the step (in the scan:
``Ā_t = 0`` there, which cuts every earlier contribution, also mid-chunk) and the conv reads no
input from before the start (its taps behind the start are masked; the conv window kept in the
state holds zeros for steps before the episode's start).

The recurrent state of one network is one (B, num_layers, ``state_width``) tensor: per layer the
scan state ``h`` (d_state, d_inner) then the conv window, the last ``CONV_WIDTH - 1`` conv inputs
(oldest first, (CONV_WIDTH - 1, d_inner)), flattened.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: d_inner = EXPAND * d_model (the paper's expansion factor)
EXPAND = 2
#: width of the causal depthwise convolution in front of the scan (the paper's d_conv)
CONV_WIDTH = 4
#: steps per chunk of the training scan (measured, BC and PPO at the smoke sizes, 1 thread:
#: 4 beat 8 and 16 by 5-15 %)
CHUNK = 4
#: about how many state elements (batch rows x steps x d_state x d_inner) one tile of the
#: training scan holds: 4 MB of float32, so that its temporaries stay in the cache and are
#: reused (a fresh (B, T, N, D) tensor costs more in page faults than in arithmetic)
TILE_ELEMENTS = 2**20
#: the range of the initial step Δ (log-uniform), as in the paper's reference code
DT_MIN, DT_MAX = 1e-3, 1e-1


def dt_rank(d_model: int) -> int:
    """Rank of the low-rank projection to Δ: ``ceil(d_model / 16)``, as in the paper."""
    return math.ceil(d_model / 16)


def state_width(d_model: int, d_state: int) -> int:
    """Per layer, the flattened size of the scan state and the conv window."""
    return EXPAND * d_model * (d_state + CONV_WIDTH - 1)


def layer_parameters(d_model: int, d_state: int) -> int:
    """The exact weight count of one ``SSMLayer`` (``limits.parameter_estimate`` sums these)."""
    d_inner, rank = EXPAND * d_model, dt_rank(d_model)
    return (2 * d_model  # LayerNorm
            + d_model * 2 * d_inner  # in_proj
            + d_inner * (CONV_WIDTH + 1)  # depthwise conv and its bias
            + d_inner * (rank + 2 * d_state)  # x_proj -> (Δ low rank, B, C)
            + (rank + 1) * d_inner  # dt_proj
            + d_state * d_inner + d_inner  # A_log, D
            + d_inner * d_model)  # out_proj


def _scan(a: Tensor, b: Tensor) -> Tensor:
    """The inclusive scan along dim 1 of ``h_t = a_t h_{t-1} + b_t`` from zero, in place: ``b``
    becomes the states, ``a`` is clobbered. Work-efficient (Ladner-Fischer): combine the pairs
    (2i, 2i + 1), scan the odd steps (half as many), then finish the even ones from their
    predecessors: about three fused passes over the tile in all, on disjoint strided views."""
    length = a.shape[1]
    if length == 1:
        return b
    b[:, 1::2].addcmul_(a[:, 1::2], b[:, 0 : length - 1 : 2])
    if length > 3:
        a[:, 1::2].mul_(a[:, 0 : length - 1 : 2])
        _scan(a[:, 1::2], b[:, 1::2])
    b[:, 2::2].addcmul_(a[:, 2::2], b[:, 1 : length - 1 : 2])  # `a` at even steps: untouched
    return b


def _scan_reverse(m: Tensor, e: Tensor) -> Tensor:
    """The adjoint scan ``G_t = e_t + m_t G_{t+1}`` along dim 1, in place: ``e`` becomes G,
    ``m`` (one step shorter than ``e``: the last step has no successor) is clobbered. The mirror
    image of ``_scan``: the pairs (t, t + 1) counted from the end."""
    length = e.shape[1]
    if length == 1:
        return e
    first = (length - 2) % 2  # the steps L - 2, L - 4, ... join their successors
    e[:, first : length - 1 : 2].addcmul_(m[:, first::2], e[:, first + 1 :: 2])
    if length > 3:
        m[:, first : length - 3 : 2].mul_(m[:, first + 1 : length - 2 : 2])
        _scan_reverse(m[:, first : length - 3 : 2], e[:, first : length - 1 : 2])
    rest = 1 - first  # the steps L - 3, L - 5, ...: from their (now final) successors
    e[:, rest : length - 2 : 2].addcmul_(m[:, rest : length - 2 : 2],
                                         e[:, rest + 1 : length - 1 : 2])
    return e


def _chunk(u: Tensor, delta: Tensor, A: Tensor, B: Tensor, starts: Tensor, h: Tensor,
           keep: bool) -> tuple[Tensor, Tensor]:
    """One tile's decays Ā (rows, L, N, D) and states h_t, given the state h before it; the
    decays are clobbered unless ``keep``."""
    a = torch.mul(delta.unsqueeze(2), A).exp_()
    where = starts.nonzero(as_tuple=True)
    if where[0].numel():
        a[where] = 0.0
    b = (delta * u).unsqueeze(2) * B.unsqueeze(3)
    b[:, 0].addcmul_(a[:, 0], h)
    return a, _scan(a.clone() if keep else a, b)


def _tiles(batch: int, steps: int, width: int, chunk: int) -> list[tuple[slice, list[slice]]]:
    """The tiles of a scan: blocks of batch rows, each cut into chunks of at most ``chunk``
    steps, a tile about ``TILE_ELEMENTS`` state elements (``width`` = d_state * d_inner)."""
    length = min(chunk, steps)
    rows = max(1, min(batch, TILE_ELEMENTS // (length * width)))
    chunks = [slice(t, min(t + length, steps)) for t in range(0, steps, length)]
    return [(slice(r, min(r + rows, batch)), chunks) for r in range(0, batch, rows)]


class _SelectiveScan(torch.autograd.Function):
    """``selective_scan`` with its gradient written out. Both passes run tile by tile, so no
    (batch, T, N, D) tensor is ever built: the forward pass keeps only the state entering each
    chunk; the backward pass recomputes a chunk's decays and states from it and runs the adjoint
    scan chunk by chunk in reverse, ``G_t = C_t dy_t + Ā_{t+1} G_{t+1}``, then
    ``d(Δ_t u_t) = Σ_n G_t B_t``, ``dB_t = Σ_d G_t Δ_t u_t``, ``dC_t = Σ_d h_t dy_t`` and
    ``d(Δ_t A) = G_t h_{t-1} Ā_t``."""

    @staticmethod
    def forward(ctx: Any, u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor,
                starts: Tensor, h0: Tensor, chunk: int) -> tuple[Tensor, Tensor]:
        batch, steps, _ = u.shape
        tiles = _tiles(batch, steps, A.numel(), chunk)
        y, last = u.new_empty(u.shape), torch.empty_like(h0)
        entering = h0.new_empty((len(tiles[0][1]), *h0.shape))
        for rows, chunks in tiles:
            h = h0[rows]
            for index, part in enumerate(chunks):
                entering[index, rows] = h
                _, states = _chunk(u[rows, part], delta[rows, part], A, B[rows, part],
                                   starts[rows, part], h, keep=False)
                y[rows, part] = torch.matmul(C[rows, part].unsqueeze(2), states).squeeze(2)
                h = states[:, -1]
            last[rows] = h
        ctx.save_for_backward(u, delta, A, B, C, starts, entering)
        ctx.chunk = chunk
        return y, last

    @staticmethod
    def backward(ctx: Any, dy: Tensor | None, dh: Tensor | None) -> tuple[Tensor | None, ...]:
        u, delta, A, B, C, starts, entering = ctx.saved_tensors
        batch, steps, _ = u.shape
        dy = torch.zeros_like(u) if dy is None else dy
        dh = torch.zeros_like(entering[0]) if dh is None else dh
        du, ddelta, dh0 = torch.empty_like(u), torch.empty_like(delta), torch.empty_like(dh)
        dB, dC, dA = torch.empty_like(B), torch.empty_like(C), torch.zeros_like(A)
        for rows, chunks in _tiles(batch, steps, A.numel(), ctx.chunk):
            carry = dh[rows]
            for index in reversed(range(len(chunks))):
                part, h_in = chunks[index], entering[index, rows]
                x, d, b_in, c, g = (t[rows, part] for t in (u, delta, B, C, dy))
                a, states = _chunk(x, d, A, b_in, starts[rows, part], h_in, keep=True)
                adjoint = c.unsqueeze(3) * g.unsqueeze(2)  # from y_t
                adjoint[:, -1] += carry  # from the next chunk, through Ā at its first step
                adjoint = _scan_reverse(a[:, 1:].clone(), adjoint)
                carry = a[:, 0] * adjoint[:, 0]
                dC[rows, part] = torch.matmul(states, g.unsqueeze(3)).squeeze(3)
                d_drive = torch.matmul(b_in.unsqueeze(2), adjoint).squeeze(2)  # d(Δ u)
                dB[rows, part] = torch.matmul(adjoint, (d * x).unsqueeze(3)).squeeze(3)
                adjoint[:, 1:] *= states[:, :-1]  # d(Δ A) = G_t h_{t-1} Ā_t (zero at starts)
                adjoint[:, 0] *= h_in
                d_log = adjoint.mul_(a)
                ddelta[rows, part] = (d_log * A).sum(2) + d_drive * x
                dA += (d_log * d.unsqueeze(2)).sum((0, 1))
                du[rows, part] = d_drive * d
            dh0[rows] = carry
        return du, ddelta, dA, dB, dC, None, dh0, None


def selective_scan(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    starts: Tensor,
    h0: Tensor,
    chunk: int = CHUNK,
) -> tuple[Tensor, Tensor]:
    """The selective scan over a sequence, chunked: ``y_t = C_t · h_t`` (no ``D`` term).

    u, delta (batch, T, D); A (N, D); B, C (batch, T, N); starts (batch, T) bool (the state is
    zeroed before the steps where it is True); h0 (batch, N, D) the state before ``u[:, 0]``.
    Returns y (batch, T, D) and the state after the last step (batch, N, D). Differentiable in
    every tensor but ``starts``; equal to ``selective_step`` applied step by step.
    """
    if chunk < 1:
        raise ValueError(f"chunk must be positive, got {chunk}")
    out: tuple[Tensor, Tensor] = _SelectiveScan.apply(  # type: ignore[no-untyped-call]
        u, delta, A, B, C, starts.bool(), h0, chunk)
    return out


def selective_step(
    u: Tensor, delta: Tensor, A: Tensor, B: Tensor, C: Tensor, start: Tensor, h: Tensor
) -> tuple[Tensor, Tensor]:
    """One step of the recurrence: u, delta (batch, D); A (N, D); B, C (batch, N); start
    (batch,) bool; h (batch, N, D) -> y (batch, D) (no ``D`` term) and the new state."""
    h = torch.where(start[:, None, None], 0.0, h)
    h = torch.exp(delta.unsqueeze(1) * A) * h + (delta * u).unsqueeze(1) * B.unsqueeze(2)
    return torch.matmul(C.unsqueeze(1), h).squeeze(1), h


def last_starts(starts: Tensor) -> Tensor:
    """(batch, T) int64: the index of the latest episode start at or before each step, or
    ``-CONV_WIDTH`` where none is in the sequence (every conv tap may read then)."""
    t = torch.arange(starts.shape[1], device=starts.device)
    return torch.cummax(torch.where(starts, t, -CONV_WIDTH), dim=1).values


class SSMLayer(nn.Module):
    """One pre-norm residual Mamba layer (the module docstring has its equations)."""

    def __init__(self, d_model: int, d_state: int) -> None:
        super().__init__()
        d_inner, rank = EXPAND * d_model, dt_rank(d_model)
        self.d_inner, self.d_state, self.rank = d_inner, d_state, rank
        self.norm = nn.LayerNorm(d_model)
        self.in_proj = nn.Linear(d_model, 2 * d_inner, bias=False)
        # the depthwise causal conv as a (d_inner, CONV_WIDTH) filter, its last tap the current
        # step; nn.Conv1d only for its default init
        conv = nn.Conv1d(d_inner, d_inner, CONV_WIDTH, groups=d_inner)
        self.conv_weight = nn.Parameter(conv.weight.detach().reshape(d_inner, CONV_WIDTH).clone())
        assert conv.bias is not None
        self.conv_bias = nn.Parameter(conv.bias.detach().clone())
        self.x_proj = nn.Linear(d_inner, rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(rank, d_inner)
        nn.init.uniform_(self.dt_proj.weight, -(rank**-0.5), rank**-0.5)
        dt = torch.exp(torch.rand(d_inner) * (math.log(DT_MAX) - math.log(DT_MIN))
                       + math.log(DT_MIN)).clamp(min=1e-4)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # softplus⁻¹(dt)
        self.A_log = nn.Parameter(  # (d_state, d_inner): A[n, d] = -(n + 1), S4D-real
            torch.log(torch.arange(1, d_state + 1, dtype=torch.float32))
            .unsqueeze(1).repeat(1, d_inner))
        self.D = nn.Parameter(torch.ones(d_inner))
        self.out_proj = nn.Linear(d_inner, d_model, bias=False)

    def _selective(self, xc: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Δ, B, C from the conv's output (any leading shape)."""
        low, B, C = self.x_proj(xc).split([self.rank, self.d_state, self.d_state], dim=-1)
        return F.softplus(self.dt_proj(low)), B, C

    def _split_state(self, state: Tensor) -> tuple[Tensor, Tensor]:
        """(batch, state_width) -> h (batch, d_state, d_inner), window (batch, K - 1, d_inner)."""
        d, n = self.d_inner, self.d_state
        return state[:, : n * d].reshape(-1, n, d), state[:, n * d :].reshape(-1, CONV_WIDTH - 1, d)

    def forward(self, x: Tensor, starts: Tensor, latest: Tensor, state: Tensor,
                chunk: int = CHUNK) -> tuple[Tensor, Tensor]:
        """The sequence form: x (batch, T, d_model), starts (batch, T) bool, latest =
        ``last_starts(starts)``, state (batch, state_width) -> x after the layer, the state
        after the last step."""
        h, window = self._split_state(state)
        steps = x.shape[1]
        x_in, z = self.in_proj(self.norm(x)).chunk(2, dim=-1)
        padded = torch.cat([window, x_in], dim=1)  # (batch, K - 1 + T, d_inner)
        t = torch.arange(steps, device=x.device)
        conv = self.conv_bias + self.conv_weight[:, -1] * x_in
        for lag in range(1, CONV_WIDTH):  # the tap on step t - lag: never before the start
            readable = ((t - lag) >= latest).unsqueeze(-1)
            tap = padded[:, CONV_WIDTH - 1 - lag : CONV_WIDTH - 1 - lag + steps]
            conv = conv + self.conv_weight[:, -1 - lag] * torch.where(readable, tap, 0.0)
        xc = F.silu(conv)
        delta, B, C = self._selective(xc)
        y, h = selective_scan(xc, delta, -torch.exp(self.A_log), B, C, starts, h, chunk)
        y = (y + xc * self.D) * F.silu(z)
        # the next window: the last K - 1 conv inputs, zero where before the latest start
        held = steps - (CONV_WIDTH - 1) + torch.arange(CONV_WIDTH - 1, device=x.device)
        kept = (held >= latest[:, -1:]).unsqueeze(-1)
        window = torch.where(kept, padded[:, -(CONV_WIDTH - 1) :], 0.0)
        return x + self.out_proj(y), torch.cat([h.flatten(1), window.flatten(1)], dim=1)

    def step(self, x: Tensor, start: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        """The recurrent form: x (batch, d_model), start (batch,) bool, state (batch,
        state_width) -> x after the layer and the new state."""
        h, window = self._split_state(state)
        x_in, z = self.in_proj(self.norm(x)).chunk(2, dim=-1)
        window = torch.where(start[:, None, None], 0.0, window)
        padded = torch.cat([window, x_in.unsqueeze(1)], dim=1)  # (batch, K, d_inner)
        xc = F.silu(self.conv_bias + (padded * self.conv_weight.T).sum(1))
        delta, B, C = self._selective(xc)
        y, h = selective_step(xc, delta, -torch.exp(self.A_log), B, C, start, h)
        y = (y + xc * self.D) * F.silu(z)
        return x + self.out_proj(y), torch.cat([h.flatten(1), padded[:, 1:].flatten(1)], dim=1)


class SSMBackbone(nn.Module):
    """``Linear(obs_dim, d_model)``, ``num_layers`` ``SSMLayer``s, a final LayerNorm.

    ``forward`` runs the chunked scan over a sequence, or the recurrent step when T = 1."""

    def __init__(self, obs_dim: int, d_model: int, num_layers: int, d_state: int,
                 chunk: int = CHUNK) -> None:
        super().__init__()
        self.input = nn.Linear(obs_dim, d_model)
        self.layers = nn.ModuleList(SSMLayer(d_model, d_state) for _ in range(num_layers))
        self._stack: list[SSMLayer] = [*self.layers]  # the same modules, typed
        self.norm = nn.LayerNorm(d_model)
        self.features = d_model
        #: one network's recurrent state per env: (num_layers, state_width)
        self.state_shape = (num_layers, state_width(d_model, d_state))
        self.chunk = chunk

    def forward(self, obs: Tensor, starts: Tensor, hidden: Tensor) -> tuple[Tensor, Tensor]:
        """obs (B, T, obs_dim), starts (B, T) bool, hidden (B, layers, state_width) ->
        features (B, T, d_model), the state after the last step."""
        x = self.input(obs)
        states = []
        if obs.shape[1] == 1:
            x = x[:, 0]
            for i, layer in enumerate(self._stack):
                x, state = layer.step(x, starts[:, 0], hidden[:, i])
                states.append(state)
            x = x.unsqueeze(1)
        else:
            latest = last_starts(starts)
            for i, layer in enumerate(self._stack):
                x, state = layer(x, starts, latest, hidden[:, i], self.chunk)
                states.append(state)
        features: Tensor = self.norm(x)
        return features, torch.stack(states, dim=1)
