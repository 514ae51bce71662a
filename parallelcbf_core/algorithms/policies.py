"""Learned policies (Layer 3): an MLP, GRU, causal-Transformer or selective state-space
(Mamba-style) actor-critic.

``PolicyNetwork`` holds two networks that share nothing but their input:

* the actor, ``backbone -> Gaussian head``: ``mean = accel_limit * tanh(Linear(features))`` and a
  state-independent learned ``log_std`` of shape (action_dim,);
* the critic, a separate backbone of the same kind and sizes ``-> Linear -> scalar value``, so
  fitting the value never moves the policy.

Two ways to run it, with equal results on the same history:

* ``forward_sequence(obs (B, T, obs_dim), episode_start (B, T), state)`` for training on
  sequences (BC, PPO), and
* ``step(obs (B, obs_dim), episode_start (B,), state)`` for rollouts;
* ``actor_sequence`` / ``actor_step``: the actor's means without the value, for losses and
  rollouts that need no critic (BC, the KL anchor, ``predict``).

``episode_start`` is True where a new episode begins; the recurrent state (GRU, SSM) or the
attention history (Transformer) is reset there, never carried across episodes.

Backbones:

* ``mlp``: Linear + Tanh layers over the current observation only.
* ``gru``: ``torch.nn.GRU`` over the sequence; the hidden state is zeroed where an episode starts.
* ``transformer``: a causal pre-norm Transformer (LN -> multi-head attention -> residual,
  LN -> ReLU MLP of 4 d_model -> residual; a final LN) in which each step attends to the
  steps of its own episode at most ``context - 1`` steps older than itself, itself included:
  a banded (sliding-window, as in Longformer or Mistral), episode-blocked causal mask.
  Positions enter as a learned bias per head and per age (0 .. context - 1) on the attention
  logits, never in the keys or values, so a token's keys and values do not depend on who
  reads them: ``forward_sequence`` is one pass over [carried-in cache + new tokens], and
  ``step`` costs one token per layer, reading the cache of each layer's keys and values of the
  last ``context - 1`` steps (``PolicyState.actor_hidden`` / ``critic_hidden``).

  With one layer a step's features depend on exactly its last ``context`` steps, as in the
  former model (which ran the whole encoder over each step's own window). With L layers the
  band compounds: a step reaches ``L * (context - 1) + 1`` steps back within its episode, and
  never across an episode start. (The former per-window multi-layer semantics cannot be
  computed in one pass or cached.) Checkpoints of that former layout are refused on load.
* ``ssm``: a Mamba-style selective state-space model (``algorithms.ssm``: Gu & Dao 2023, the
  equations are in its docstring): ``num_layers`` pre-norm residual layers of width ``d_model``,
  state size ``d_state``. Sequences run a chunked parallel scan, ``step`` the recurrence (O(1) in
  history); both are equal to float tolerance. The scan state and the causal conv's window are
  zeroed where an episode starts, also inside a training sequence; they are the state in
  ``actor_hidden`` / ``critic_hidden`` (B, num_layers, ``ssm.state_width``).

``PolicyState`` is a NamedTuple of batch-first tensors; ``select_state`` slices it by env index
and ``concat_states`` joins states along the batch.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Annotated, Any, Literal, NamedTuple, Self

import torch
from pydantic import BeforeValidator, Field, ValidationError, model_validator
from torch import Tensor, nn

from parallelcbf_core.algorithms.base import Algorithm
from parallelcbf_core.algorithms.ssm import SSMBackbone
from parallelcbf_core.limits import (
    MAX_LAYERS,
    MAX_PARAMETERS,
    MAX_STATE,
    MAX_STEPS,
    MAX_WIDTH,
    parameter_estimate,
)
from parallelcbf_core.settings import Settings, settings_error

BACKBONES = ("mlp", "gru", "transformer", "ssm")


def _widths(value: Any) -> Any:
    """YAML, JSON and saved configs give a list where the tuple of widths belongs."""
    return tuple(value) if isinstance(value, list) else value


class NetworkSettings(Settings):
    """The policy network's settings: a campaign spec's ``policy`` section (swapping the
    backbone is a spec change only) and, with the env's sizes, ``PolicyConfig``."""

    backbone: Literal["mlp", "gru", "transformer", "ssm"] = Field(
        default="mlp", description="one of BACKBONES")
    hidden_sizes: Annotated[tuple[int, ...], BeforeValidator(_widths)] = Field(
        default=(128, 128), description="widths of the MLP trunk (Linear + Tanh each); "
                                        "empty: a linear policy")
    hidden_size: int = Field(default=128, gt=0, le=MAX_WIDTH, description="GRU hidden size")
    num_layers: int = Field(default=1, gt=0, le=MAX_LAYERS,
                            description="GRU layers / Transformer layers / SSM layers")
    d_model: int = Field(default=64, gt=0, le=MAX_WIDTH,
                         description="Transformer width (the feed-forward width is 4 d_model); "
                                     "SSM width (its inner width is 2 d_model)")
    d_state: int = Field(default=16, gt=0, le=MAX_STATE,
                         description="SSM state size per channel (the paper's N)")
    num_heads: int = Field(default=4, gt=0, le=MAX_WIDTH,
                           description="Transformer attention heads (must divide d_model)")
    context: int = Field(default=16, gt=0, le=MAX_STEPS,
                         description="Transformer attention band: each layer reads a "
                                     "step and its context - 1 predecessors in the episode; "
                                     "the GRU's and the SSM's BPTT window; ignored by "
                                     "the MLP")
    init_log_std: float = Field(default=-1.0, description="initial log std of the Gaussian")

    def _io_width(self) -> int:
        return 0

    @model_validator(mode="after")
    def _check_sizes(self) -> Self:
        if any(h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must all be positive, got {list(self.hidden_sizes)}")
        if len(self.hidden_sizes) > MAX_LAYERS or max(self.hidden_sizes, default=0) > MAX_WIDTH:
            raise ValueError(f"hidden_sizes: at most {MAX_LAYERS} layers of at most "
                             f"{MAX_WIDTH} units")
        if self.backbone == "transformer" and self.d_model % self.num_heads:
            raise ValueError(
                f"d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})")
        weights = self.parameter_estimate()
        if weights > MAX_PARAMETERS:
            raise ValueError(f"a {self.backbone} policy of about {weights:.3g} weights "
                             f"(parameters) is more than {MAX_PARAMETERS:.0e}: shrink its "
                             "widths or layers")
        return self

    def parameter_estimate(self) -> int:
        """The weight count of the backbone's layers (``limits.parameter_estimate``): what the
        settings ask memory for, bounded before anything is allocated."""
        return parameter_estimate(self.backbone, self.hidden_sizes, self.hidden_size,
                                  self.num_layers, self.d_model, self._io_width(),
                                  self.num_heads, self.context, self.d_state)


class PolicyConfig(NetworkSettings):
    """Sizes of a policy network: ``NetworkSettings`` and the env's (plain data: the saved
    file's config)."""

    obs_dim: int = Field(gt=0, le=MAX_WIDTH, description="observation size (42 for Toy2D)")
    action_dim: int = Field(gt=0, le=MAX_WIDTH,
                            description="action size (2 for Toy2D, 3 for the UAV)")
    accel_limit: float = Field(default=1.0, gt=0,
                               description="actuator box |a_i| <= accel_limit; the mean is "
                                           "accel_limit * tanh(.)")

    def _io_width(self) -> int:
        return self.obs_dim + self.action_dim

    def to_dict(self) -> dict[str, Any]:
        """Plain data (lists, not tuples) for ``Algorithm.config``."""
        return self.model_dump(mode="json")


class PolicyState(NamedTuple):
    """Recurrent state of actor and critic; every field is batch first (B, ...).

    Unused fields have size zero after the batch dimension, so every backbone's state slices
    the same way (``select_state``, ``concat_states``, ``detach``, ``to`` work field-wise).
    ``actor_hidden`` / ``critic_hidden`` hold each network's own state, whatever its kind.
    """

    #: actor state. GRU: hidden state (B, num_layers, hidden_size). SSM: scan states and conv
    #: windows (B, num_layers, ssm.state_width). Transformer: key/value
    #: cache (B, num_layers, 2 (keys, values), num_heads, context - 1, d_model / num_heads),
    #: oldest token first. MLP: (B, 0)
    actor_hidden: Tensor
    #: critic state, as ``actor_hidden``
    critic_hidden: Tensor
    #: (B, 0, obs_dim) for every backbone (the former Transformer's observation window)
    window: Tensor
    #: Transformer: how many trailing cache entries belong to the current episode (B,) int64
    #: in [0, context - 1]; zeros for other backbones
    valid: Tensor

    @property
    def batch_size(self) -> int:
        return int(self.valid.shape[0])

    def detach(self) -> PolicyState:
        """The same state cut from the autograd graph (e.g. between BPTT chunks)."""
        return PolicyState(*(field.detach() for field in self))

    def to(self, device: torch.device | str) -> PolicyState:
        return PolicyState(*(field.to(device) for field in self))


def select_state(state: PolicyState, index: Tensor | slice) -> PolicyState:
    """The state of the envs picked by ``index`` (a bool mask (B,), long indices or a slice)."""
    if isinstance(index, int):
        raise TypeError("select_state takes a bool mask, index tensor or slice, not an int")
    return PolicyState(*(field[index] for field in state))


def concat_states(states: list[PolicyState]) -> PolicyState:
    """Join states along the batch dimension (the inverse of splitting with ``select_state``)."""
    if not states:
        raise ValueError("concat_states needs at least one state")
    return PolicyState(*(torch.cat(fields, dim=0) for fields in zip(*states, strict=True)))


class SequenceOutput(NamedTuple):
    """What ``forward_sequence`` (shapes shown) and ``step`` (without the T axis) return."""

    #: actor mean inside the box (B, T, action_dim)
    mean: Tensor
    #: the learned log standard deviation (action_dim,)
    log_std: Tensor
    #: critic value (B, T)
    value: Tensor
    #: the state after the last step
    state: PolicyState


def gaussian(mean: Tensor, log_std: Tensor) -> torch.distributions.Normal:
    """The policy's action distribution: independent Normals, ``std = exp(log_std)``."""
    return torch.distributions.Normal(mean, log_std.exp().expand_as(mean))


def _layer_init(layer: nn.Linear, gain: float) -> nn.Linear:
    """CleanRL's init: orthogonal weights, zero bias."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class _MLPBackbone(nn.Module):
    """Linear + Tanh layers over the current observation."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = config.obs_dim
        for size in config.hidden_sizes:
            layers += [_layer_init(nn.Linear(width, size), math.sqrt(2.0)), nn.Tanh()]
            width = size
        self.trunk = nn.Sequential(*layers)
        self.features = width

    def forward(self, obs: Tensor) -> Tensor:
        out: Tensor = self.trunk(obs)
        return out


class _GRUBackbone(nn.Module):
    """``nn.GRU`` whose hidden state is zeroed for exactly the envs and steps where an episode
    starts: the sequence is cut at every step where any env starts, and each segment runs as
    one batched GRU call."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.gru = nn.GRU(
            config.obs_dim, config.hidden_size, num_layers=config.num_layers, batch_first=True
        )
        self.features = config.hidden_size

    def forward(self, obs: Tensor, starts: Tensor, hidden: Tensor) -> tuple[Tensor, Tensor]:
        """obs (B, T, D), starts (B, T) bool, hidden (B, layers, H) -> (B, T, H), (B, layers, H)."""
        steps = obs.shape[1]
        h = hidden.transpose(0, 1).contiguous()  # nn.GRU wants (layers, B, H)
        reset_steps = starts.any(dim=0).nonzero().flatten().tolist()
        bounds = sorted({0, steps, *reset_steps})
        outputs = []
        for begin, end in itertools.pairwise(bounds):
            keep = (~starts[:, begin]).to(h.dtype)
            h = h * keep[None, :, None]
            out, h = self.gru(obs[:, begin:end], h)
            outputs.append(out)
        return torch.cat(outputs, dim=1), h.transpose(0, 1)


#: queries per block of the banded attention: a block of Q queries reads Q + context - 1 keys,
#: so the scores of a long sequence take O(T * (Q + context)) memory, not O(T^2)
_QUERY_BLOCK = 64


def _attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> Tensor:
    """softmax(q k^T / sqrt(dh) + mask) v over (B, H, T, dh) queries and (B, H, K, dh) keys and
    values. Without autograd torch's fused kernel; with it the plain product, softmax and
    product (torch falls back to a slower generic path when the mask needs a gradient)."""
    if not torch.is_grad_enabled():
        return nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    batch, heads, steps, dh = q.shape
    length = k.shape[2]
    scores = torch.baddbmm(
        mask.reshape(batch * heads, steps, length),
        q.reshape(batch * heads, steps, dh),
        k.reshape(batch * heads, length, dh).transpose(1, 2),
        alpha=dh**-0.5,
    )
    weights = torch.softmax(scores, dim=-1).view(batch, heads, steps, length)
    return weights @ v


class _TransformerBlock(nn.Module):
    """One pre-norm layer: ``x + MHA(LN(x))``, then ``x + FF(LN(x))`` (ReLU, 4 d_model wide).

    The attention adds a learned bias per head and per age (query step minus key step,
    0 .. context - 1) to the logits; nothing positional enters the keys or values, so a
    token's key and value never depend on who queries them and can be cached."""

    def __init__(self, d_model: int, num_heads: int, context: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(d_model)
        self.qkv = nn.Linear(d_model, 3 * d_model)  # queries, keys, values; heads in order
        nn.init.xavier_uniform_(self.qkv.weight)
        nn.init.zeros_(self.qkv.bias)
        self.out = nn.Linear(d_model, d_model)
        nn.init.zeros_(self.out.bias)
        self.norm2 = nn.LayerNorm(d_model)
        self.ff1 = nn.Linear(d_model, 4 * d_model)
        self.ff2 = nn.Linear(4 * d_model, d_model)
        #: (heads, context): the logit bias of a key ``age`` steps older than its query
        self.age_bias = nn.Parameter(torch.empty(num_heads, context))
        nn.init.normal_(self.age_bias, std=0.02)

    def forward(
        self, x: Tensor, cache: Tensor | None, allowed: Tensor, age: Tensor,
        into: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """x (B, T, d); cache (B, 2, H, S, d / H): keys and values of the S carried-in tokens,
        or None; allowed (B, T, S + T) bool and age (T, S + T) long over [cache, new tokens]
        -> (new x, keys and values (B, H, S + T, d / H) each). Without autograd, ``into``
        (B, 2, H, S + T, d / H), its first S tokens already the cache, may take the place of
        ``cache``: the new keys and values are written into it in place."""
        batch, steps, d_model = x.shape
        heads = self.num_heads
        dh = d_model // heads
        qkv = self.qkv(self.norm1(x)).view(batch, steps, 3, heads, dh).permute(2, 0, 3, 1, 4)
        if into is not None:
            into[:, :, :, into.shape[3] - steps :] = qkv[1:].transpose(0, 1)
            q, k, v = qkv[0], into[:, 0], into[:, 1]
        else:  # one copy into head-major (3, B, H, T, dh): q, k, v are contiguous views of it
            q, k, v = qkv.contiguous().unbind(0)
            if cache is not None:
                k = torch.cat([cache[:, 0], k], dim=2)
                v = torch.cat([cache[:, 1], v], dim=2)
        length = k.shape[2]
        carried = length - steps
        window = self.age_bias.shape[1]
        bias = self.age_bias[:, age.clamp(0, window - 1)]  # (H, T, S + T)
        block = max(_QUERY_BLOCK, window)
        outputs = []
        for begin in range(0, steps, block):
            end = min(begin + block, steps)
            # the keys a query in [begin, end) may reach: ages 0 .. window - 1
            lo, hi = max(0, begin + carried - (window - 1)), end + carried
            mask = torch.where(allowed[:, None, begin:end, lo:hi], bias[:, begin:end, lo:hi],
                               float("-inf"))  # every query may read itself: no empty row
            outputs.append(_attention(q[:, :, begin:end], k[:, :, lo:hi], v[:, :, lo:hi], mask))
        attended = outputs[0] if len(outputs) == 1 else torch.cat(outputs, dim=2)
        x = x + self.out(attended.transpose(1, 2).reshape(batch, steps, d_model))
        x = x + self.ff2(torch.relu_(self.ff1(self.norm2(x))))
        return x, k, v


class _TransformerBackbone(nn.Module):
    """Causal pre-norm Transformer, banded to the last ``context`` steps of each step's own
    episode, with a key/value cache per layer (see the module docstring)."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.context = config.context
        self.num_heads = config.num_heads
        self.input = nn.Linear(config.obs_dim, config.d_model)
        self.layers = nn.ModuleList(
            _TransformerBlock(config.d_model, config.num_heads, config.context)
            for _ in range(config.num_layers)
        )
        self.norm = nn.LayerNorm(config.d_model)
        self.features = config.d_model

    def forward(self, obs: Tensor, band: _Band, cache: Tensor) -> tuple[Tensor, Tensor]:
        """obs (B, T, D); ``band`` (``_band``) says which keys each step may read; cache
        (B, layers, 2, H, context - 1, d / H): each layer's keys and values of the last
        ``context - 1`` tokens, oldest first -> features (B, T, d_model) and the cache after
        ``obs[:, -1]``."""
        slots = self.context - 1
        steps = obs.shape[1]
        x = self.input(obs)
        if band.use_cache and not torch.is_grad_enabled():
            # rollouts: one buffer [cache, new tokens] of every layer, written in place; the
            # new cache is a view of it (a step copies the cache once, not three times)
            shape = list(cache.shape)
            shape[4] += steps
            buffer = cache.new_empty(shape)
            buffer[:, :, :, :, :slots] = cache
            for index, layer in enumerate(self.layers):
                x, _, _ = layer(x, None, band.allowed, band.age, into=buffer[:, index])
            new_cache = buffer[:, :, :, :, steps:]
            if steps > 1:  # keep only the last `slots` tokens alive
                new_cache = new_cache.contiguous()
        else:
            kept: list[Tensor] = []  # each layer's keys, values of the last `slots` tokens
            for index, layer in enumerate(self.layers):
                past = cache[:, index] if band.use_cache else None
                x, keys, values = layer(x, past, band.allowed, band.age)
                short = slots - keys.shape[2]
                for part in (keys, values):  # fewer tokens than slots: invalid zeros in front
                    kept.append(nn.functional.pad(part, (0, 0, short, 0)) if short > 0
                                else part[:, :, part.shape[2] - slots :])
            new_cache = torch.stack(kept, dim=1).view(cache.shape)  # one copy for all layers
        features: Tensor = self.norm(x)
        return features, new_cache


class _Band(NamedTuple):
    """Which keys each new token may read, shared by the actor and the critic."""

    #: whether the carried-in cache holds any entry of a current episode (else it is skipped)
    use_cache: bool
    #: (B, T, S + T) bool over [cache (S = context - 1 entries, or none), new tokens]: the key
    #: is of the query's episode and 0 <= age < context
    allowed: Tensor
    #: (T, S + T) long: query step minus key step
    age: Tensor
    #: (B,) the cached entries of the current episode after the last token, <= context - 1
    valid: Tensor


def _band(starts: Tensor, valid: Tensor, context: int) -> _Band:
    """starts (B, T) bool; valid (B,): how many trailing cache entries belong to the episode
    going on before ``starts[:, 0]``."""
    steps = starts.shape[1]
    slots = context - 1
    device = starts.device
    t = torch.arange(steps, device=device)
    episode = starts.long().cumsum(dim=1)  # episode 0 continues the carried-in one
    use_cache = slots > 0 and bool((valid > 0).any())
    if use_cache:  # the carried-in entries: the trailing `valid` are episode 0, the rest none
        slot = torch.arange(slots, device=device)
        carried = torch.where(slot >= slots - valid[:, None], 0, -1)
        key_episode = torch.cat([carried, episode], dim=1)
    else:
        key_episode = episode
    length = key_episode.shape[1]
    age = t[:, None] + (length - steps) - torch.arange(length, device=device)
    allowed = (key_episode[:, None, :] == episode[:, :, None]) & ((age >= 0) & (age < context))
    last_start = torch.where(starts, t, -1).max(dim=1).values  # -1: no start in this piece
    count = torch.where(last_start >= 0, steps - last_start, valid + steps)
    return _Band(use_cache, allowed, age, count.clamp(max=slots))


Backbone = _MLPBackbone | _GRUBackbone | _TransformerBackbone | SSMBackbone


def _make_backbone(config: PolicyConfig) -> Backbone:
    if config.backbone == "mlp":
        return _MLPBackbone(config)
    if config.backbone == "gru":
        return _GRUBackbone(config)
    if config.backbone == "ssm":
        return SSMBackbone(config.obs_dim, config.d_model, config.num_layers, config.d_state)
    return _TransformerBackbone(config)


class PolicyNetwork(nn.Module):
    """Actor: backbone -> Gaussian head, ``mean = accel_limit * tanh(linear)``, learned
    state-independent ``log_std`` (action_dim,). Critic: a separate backbone of the same kind
    and sizes -> scalar value (so fitting the value never moves the policy)."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.actor_backbone = _make_backbone(config)
        self.critic_backbone = _make_backbone(config)
        features = self.actor_backbone.features
        self.mean_head = _layer_init(nn.Linear(features, config.action_dim), 0.01)
        self.log_std = nn.Parameter(torch.full((config.action_dim,), config.init_log_std))
        self.value_head = _layer_init(nn.Linear(features, 1), 1.0)

    @property
    def device(self) -> torch.device:
        return self.log_std.device

    def load_state_dict(
        self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False
    ) -> Any:
        """``nn.Module.load_state_dict``; with ``strict``, weights that do not fit this network
        (other names or shapes, e.g. a checkpoint of the former per-window Transformer) are
        refused first with one ``ValueError`` line naming what differs."""
        if strict:
            _check_layout(self.state_dict(), state_dict, self.config.backbone)
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def actor_parameters(self) -> list[nn.Parameter]:
        return [*self.actor_backbone.parameters(), *self.mean_head.parameters(), self.log_std]

    def critic_parameters(self) -> list[nn.Parameter]:
        return [*self.critic_backbone.parameters(), *self.value_head.parameters()]

    def num_actor_parameters(self) -> int:
        return sum(p.numel() for p in self.actor_parameters())

    def num_critic_parameters(self) -> int:
        return sum(p.numel() for p in self.critic_parameters())

    def initial_state(self, batch: int) -> PolicyState:
        """The state before any observation: zero GRU hidden states, an empty key/value cache
        (``valid`` 0), in the network's dtype and on its device."""
        c, device, dtype = self.config, self.device, self.log_std.dtype
        hidden: tuple[int, ...] = (batch, 0)
        if c.backbone == "gru":
            hidden = (batch, c.num_layers, c.hidden_size)
        elif c.backbone == "transformer":
            hidden = (batch, c.num_layers, 2, c.num_heads, c.context - 1,
                      c.d_model // c.num_heads)
        elif isinstance(self.actor_backbone, SSMBackbone):
            hidden = (batch, *self.actor_backbone.state_shape)
        return PolicyState(
            actor_hidden=torch.zeros(hidden, device=device, dtype=dtype),
            critic_hidden=torch.zeros(hidden, device=device, dtype=dtype),
            window=torch.zeros(batch, 0, c.obs_dim, device=device, dtype=dtype),
            valid=torch.zeros(batch, dtype=torch.long, device=device),
        )

    def forward_sequence(
        self, obs: Tensor, episode_start: Tensor, state: PolicyState | None = None
    ) -> SequenceOutput:
        """obs (B, T, obs_dim), episode_start (B, T) bool; ``state`` is the state before
        ``obs[:, 0]`` (None = ``initial_state``) -> mean (B, T, A), log_std (A,), value (B, T),
        and the state after ``obs[:, -1]``."""
        self._check_sequence(obs, episode_start)
        mean, value, new_state = self._run(obs, episode_start, state, critic="value")
        assert value is not None and new_state is not None
        return SequenceOutput(mean, self.log_std, value, new_state)

    def actor_sequence(
        self, obs: Tensor, episode_start: Tensor, state: PolicyState | None = None
    ) -> Tensor:
        """``forward_sequence``'s mean (B, T, A) alone, for losses of the actor only (BC, the
        KL anchor): the critic does not run, so no state comes back (its critic part would
        not have moved on)."""
        self._check_sequence(obs, episode_start)
        mean, _, _ = self._run(obs, episode_start, state, critic="skip")
        return mean

    def step(self, obs: Tensor, episode_start: Tensor, state: PolicyState | None) -> SequenceOutput:
        """One step: obs (B, obs_dim), episode_start (B,) -> mean (B, A), log_std (A,),
        value (B,), the new state. Equal to ``forward_sequence`` over the same history."""
        self._check_step(obs, episode_start)
        out = self.forward_sequence(obs.unsqueeze(1), episode_start.unsqueeze(1), state)
        return SequenceOutput(out.mean[:, 0], out.log_std, out.value[:, 0], out.state)

    def actor_step(
        self, obs: Tensor, episode_start: Tensor, state: PolicyState | None
    ) -> tuple[Tensor, PolicyState]:
        """``step`` without the value: (mean (B, A), new state). The critic is skipped where
        nothing of it is part of the state (MLP: half the cost of ``step``); the critic's state
        of the GRU and the SSM and the Transformer's key/value cache are kept up to date."""
        self._check_step(obs, episode_start)
        mean, _, new_state = self._run(
            obs.unsqueeze(1), episode_start.unsqueeze(1), state, critic="state"
        )
        assert new_state is not None
        return mean[:, 0], new_state

    def _check_sequence(self, obs: Tensor, episode_start: Tensor) -> None:
        n = self.config.obs_dim
        if obs.ndim != 3 or obs.shape[2] != n or obs.shape[1] < 1:
            raise ValueError(f"obs must be (B, T, {n}) with T >= 1, got {tuple(obs.shape)}")
        if tuple(episode_start.shape) != tuple(obs.shape[:2]):
            raise ValueError(
                f"episode_start must be (B, T) = {tuple(obs.shape[:2])}, "
                f"got {tuple(episode_start.shape)}"
            )

    def _check_step(self, obs: Tensor, episode_start: Tensor) -> None:
        n = self.config.obs_dim
        if obs.ndim != 2 or obs.shape[1] != n:
            raise ValueError(f"obs must be (B, {n}), got {tuple(obs.shape)}")
        if tuple(episode_start.shape) != (obs.shape[0],):
            raise ValueError(
                f"episode_start must be (B,) = ({obs.shape[0]},), got {tuple(episode_start.shape)}"
            )

    def _run(
        self, obs: Tensor, episode_start: Tensor, state: PolicyState | None,
        critic: Literal["value", "state", "skip"],
    ) -> tuple[Tensor, Tensor | None, PolicyState | None]:
        """The forward pass over (B, T, obs_dim) -> mean, value, state. ``critic``: "value"
        runs it with its head; "state" only where its state is part of the state (no value);
        "skip" never (no value, no state)."""
        c = self.config
        batch = obs.shape[0]
        if state is None:
            state = self.initial_state(batch)
        elif state.batch_size != batch:
            raise ValueError(f"state is for {state.batch_size} envs, obs for {batch}")
        obs = obs.to(device=self.device, dtype=self.log_std.dtype)
        starts = episode_start.to(self.device).bool()

        actor = self.actor_backbone
        net = self.critic_backbone
        critic_features: Tensor | None = None
        new_state: PolicyState | None = None
        if isinstance(actor, _MLPBackbone) and isinstance(net, _MLPBackbone):
            actor_features = actor(obs)
            if critic == "value":
                critic_features = net(obs)
            new_state = state
        elif isinstance(actor, _GRUBackbone) and isinstance(net, _GRUBackbone):
            actor_features, actor_hidden = actor(obs, starts, state.actor_hidden)
            if critic != "skip":  # the critic's hidden state is part of the state
                critic_features, critic_hidden = net(obs, starts, state.critic_hidden)
                new_state = state._replace(actor_hidden=actor_hidden,
                                           critic_hidden=critic_hidden)
        elif isinstance(actor, SSMBackbone) and isinstance(net, SSMBackbone):
            actor_features, actor_hidden = actor(obs, starts, state.actor_hidden.to(obs))
            if critic != "skip":  # as the GRU: the critic's state is part of the state
                critic_features, critic_hidden = net(obs, starts, state.critic_hidden.to(obs))
                new_state = state._replace(actor_hidden=actor_hidden,
                                           critic_hidden=critic_hidden)
        elif isinstance(actor, _TransformerBackbone) and isinstance(net, _TransformerBackbone):
            band = _band(starts, state.valid.to(self.device), c.context)
            actor_features, actor_cache = actor(obs, band, state.actor_hidden)
            if critic != "skip":  # the critic's key/value cache is part of the state
                critic_features, critic_cache = net(obs, band, state.critic_hidden)
                new_state = state._replace(actor_hidden=actor_cache, critic_hidden=critic_cache,
                                           valid=band.valid)
        else:  # pragma: no cover - the constructor builds both from the same config
            raise TypeError("actor and critic backbones differ")

        mean = c.accel_limit * torch.tanh(self.mean_head(actor_features))
        value = None
        if critic == "value" and critic_features is not None:
            value = self.value_head(critic_features).squeeze(-1)
        return mean, value, new_state


def _check_layout(own: Mapping[str, Tensor], saved: Mapping[str, Any], backbone: str) -> None:
    """One line naming the missing, unexpected and misshapen weights of ``saved``, if any."""
    if backbone == "transformer" and any(
        key.startswith(("actor_backbone.encoder.", "critic_backbone.encoder."))
        or key.endswith("backbone.position.weight") for key in saved
    ):
        raise ValueError(
            "the saved weights are of the per-window Transformer layout (nn.TransformerEncoder "
            "run over every step's window, positions as input embeddings), which the banded, "
            "key/value-cached Transformer replaced (#23); they cannot be converted: retrain "
            "the policy")

    def some(names: list[str]) -> str:
        more = f" (+{len(names) - 3} more)" if len(names) > 3 else ""
        return ", ".join(names[:3]) + more

    problems = []
    missing = [k for k in own if k not in saved]
    unexpected = [k for k in saved if k not in own]
    misshapen = [
        f"{k} has shape {tuple(saved[k].shape)}, not {tuple(v.shape)}"
        for k, v in own.items()
        if isinstance(saved.get(k), Tensor) and saved[k].shape != v.shape
    ]
    if missing:
        problems.append(f"missing {some(missing)}")
    if unexpected:
        problems.append(f"unexpected {some(unexpected)}")
    if misshapen:
        problems.append(some(misshapen))
    if problems:
        raise ValueError(f"the saved weights do not fit this {backbone} policy: "
                         + "; ".join(problems))


class PolicyAlgorithm(Algorithm):
    """A ``PolicyNetwork`` behind the ``Algorithm`` interface (predict, save, load)."""

    algorithm_name = "policy"

    def __init__(self, **config_fields: Any) -> None:
        try:
            self.settings = PolicyConfig(**config_fields)
        except ValidationError as err:
            raise settings_error(err, PolicyConfig) from None
        self.network = PolicyNetwork(self.settings)

    @staticmethod
    def distribution(mean: Tensor, log_std: Tensor) -> torch.distributions.Normal:
        return gaussian(mean, log_std)

    def config(self) -> dict[str, Any]:
        return self.settings.to_dict()

    def state_dict(self) -> dict[str, Any]:
        return dict(self.network.state_dict())

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.network.load_state_dict(state)

    def to(self, device: torch.device | str) -> Self:
        """Move the network to ``device`` (``load`` always returns it on the CPU)."""
        self.network.to(device)
        return self

    def predict(
        self,
        observation: Tensor,
        state: PolicyState | None = None,
        episode_start: Tensor | None = None,
        deterministic: bool = False,
    ) -> tuple[Tensor, PolicyState]:
        """(N, obs_dim) -> (N, A) actions in the box (the mean if ``deterministic``, else a
        sample drawn with torch's global RNG) and the next state. ``episode_start`` (N,) bool
        resets those envs' state; None = no resets (a None ``state`` is the initial state)."""
        n = self.settings.obs_dim
        if observation.ndim != 2 or observation.shape[1] != n:
            raise ValueError(f"observation must be (N, {n}), got {tuple(observation.shape)}")
        if episode_start is None:
            episode_start = torch.zeros(
                observation.shape[0], dtype=torch.bool, device=observation.device
            )
        with torch.no_grad():
            mean, next_state = self.network.actor_step(observation, episode_start, state)
            action = mean
            if not deterministic:
                action = mean + self.network.log_std.exp() * torch.randn_like(mean)
            limit = self.settings.accel_limit
            return action.clamp(-limit, limit).to(observation.device), next_state
