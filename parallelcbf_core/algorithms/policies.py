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
* ``step(obs (B, obs_dim), episode_start (B,), state)`` for rollouts.

``episode_start`` is True where a new episode begins; the recurrent state (GRU, SSM) or the
attention history (Transformer) is reset there, never carried across episodes.

Backbones:

* ``mlp``: Linear + Tanh layers over the current observation only.
* ``gru``: ``torch.nn.GRU`` over the sequence; the hidden state is zeroed where an episode starts.
* ``transformer``: each step's features are the output at the last position of a causal
  pre-norm Transformer run over that step's window: the last ``context`` observations of its own
  episode (fewer at the start of an episode). Positions carry a learned embedding of their age
  (the current step is always position ``context - 1``), so a step's output depends on exactly
  its window, whatever came before. The step-wise state is that rolling window of raw
  observations plus how many of its entries are valid.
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
                         description="Transformer attention window; the GRU's and the SSM's "
                                     "BPTT window; "
                                     "ignored by the MLP")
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
                                  d_state=self.d_state)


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
    the same way.
    """

    #: GRU: actor hidden state (B, num_layers, hidden_size); SSM: the actor's scan states and
    #: conv windows (B, num_layers, ssm.state_width); other backbones (B, 0)
    actor_hidden: Tensor
    #: the critic's, as ``actor_hidden``
    critic_hidden: Tensor
    #: Transformer: the last ``context`` observations, oldest first (B, context, obs_dim);
    #: other backbones (B, 0, obs_dim)
    window: Tensor
    #: Transformer: how many trailing entries of ``window`` belong to the current episode (B,)
    #: int64 in [0, context]; zeros for other backbones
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


class _TransformerBackbone(nn.Module):
    """Causal pre-norm Transformer over each step's window of its own episode."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.context = config.context
        self.input = nn.Linear(config.obs_dim, config.d_model)
        self.position = nn.Embedding(config.context, config.d_model)  # by age; current = C-1
        nn.init.normal_(self.position.weight, std=0.02)
        layer = nn.TransformerEncoderLayer(
            config.d_model,
            config.num_heads,
            dim_feedforward=4 * config.d_model,
            dropout=0.0,
            batch_first=True,
            norm_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, config.num_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(config.d_model)
        self.features = config.d_model

    def forward(self, history: Tensor, counts: Tensor) -> Tensor:
        """history (B, C + T, D): the state's window then the new observations; counts (B, T):
        how many of the last steps (the current one included) each step's window holds.
        -> features (B, T, d_model)."""
        batch, length, _ = history.shape
        steps, context = counts.shape[1], self.context
        width = int(counts.max())  # no window is longer; shorter ones are padded at the end
        tokens = self.input(history)  # (B, C + T, d)
        d_model = tokens.shape[-1]

        # Left-aligned windows: slot j of step t's window holds history[C + t - n + 1 + j],
        # j < n = counts[t]. Slots j >= n are filler that the causal mask hides from slot n - 1.
        slot = torch.arange(width, device=history.device)
        now = context + torch.arange(steps, device=history.device)  # step t's history index
        first = now[None, :] - counts + 1  # (B, T)
        index = (first[..., None] + slot).clamp(max=length - 1)  # (B, T, W)
        windows = tokens.gather(1, index.reshape(batch, steps * width, 1).expand(-1, -1, d_model))
        age = (counts[..., None] - 1 - slot).clamp(min=0)  # filler slots: age 0, never read
        windows = windows + self.position(context - 1 - age).reshape(batch, steps * width, d_model)
        windows = windows.reshape(batch * steps, width, d_model)

        causal = torch.ones(width, width, dtype=torch.bool, device=history.device).triu(1)
        out: Tensor = self.encoder(windows, mask=causal, is_causal=True)
        out = out.reshape(batch, steps, width, d_model)
        last = (counts - 1)[..., None, None].expand(-1, -1, 1, d_model)
        normed: Tensor = self.norm(out.gather(2, last).squeeze(2))
        return normed


def _episode_counts(starts: Tensor, valid: Tensor, context: int) -> Tensor:
    """(B, T) steps of its own episode that each step's window holds, in [1, context].

    ``valid`` (B,) is how many such steps the state carried in before the sequence."""
    steps = starts.shape[1]
    t = torch.arange(steps, device=starts.device)
    last_start = torch.cummax(torch.where(starts, t, -1), dim=1).values
    count = torch.where(last_start >= 0, t - last_start + 1, valid[:, None] + t + 1)
    return count.clamp(max=context)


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

    def actor_parameters(self) -> list[nn.Parameter]:
        return [*self.actor_backbone.parameters(), *self.mean_head.parameters(), self.log_std]

    def critic_parameters(self) -> list[nn.Parameter]:
        return [*self.critic_backbone.parameters(), *self.value_head.parameters()]

    def num_actor_parameters(self) -> int:
        return sum(p.numel() for p in self.actor_parameters())

    def num_critic_parameters(self) -> int:
        return sum(p.numel() for p in self.critic_parameters())

    def initial_state(self, batch: int) -> PolicyState:
        """The state before any observation: zero GRU hidden states and SSM states, an empty
        attention window."""
        c, device = self.config, self.device
        hidden: tuple[int, ...] = (batch, 0)
        if c.backbone == "gru":
            hidden = (batch, c.num_layers, c.hidden_size)
        elif isinstance(self.actor_backbone, SSMBackbone):
            hidden = (batch, *self.actor_backbone.state_shape)
        window = c.context if c.backbone == "transformer" else 0
        return PolicyState(
            actor_hidden=torch.zeros(hidden, device=device),
            critic_hidden=torch.zeros(hidden, device=device),
            window=torch.zeros(batch, window, c.obs_dim, device=device),
            valid=torch.zeros(batch, dtype=torch.long, device=device),
        )

    def forward_sequence(
        self, obs: Tensor, episode_start: Tensor, state: PolicyState | None = None
    ) -> SequenceOutput:
        """obs (B, T, obs_dim), episode_start (B, T) bool; ``state`` is the state before
        ``obs[:, 0]`` (None = ``initial_state``) -> mean (B, T, A), log_std (A,), value (B, T),
        and the state after ``obs[:, -1]``."""
        self._check_sequence(obs, episode_start)
        mean, value, new_state = self._run(obs, episode_start, state, with_value=True)
        assert value is not None
        return SequenceOutput(mean, self.log_std, value, new_state)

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
        its output is not part of the state (MLP, Transformer): half the cost of ``step``
        (the GRU's and the SSM's critics carry state, so they run)."""
        self._check_step(obs, episode_start)
        mean, _, new_state = self._run(
            obs.unsqueeze(1), episode_start.unsqueeze(1), state, with_value=False
        )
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
        self, obs: Tensor, episode_start: Tensor, state: PolicyState | None, with_value: bool
    ) -> tuple[Tensor, Tensor | None, PolicyState]:
        """The forward pass over (B, T, obs_dim) -> mean, value (None if skipped), state."""
        c = self.config
        batch = obs.shape[0]
        if state is None:
            state = self.initial_state(batch)
        elif state.batch_size != batch:
            raise ValueError(f"state is for {state.batch_size} envs, obs for {batch}")
        obs = obs.to(device=self.device, dtype=torch.float32)
        starts = episode_start.to(self.device).bool()

        actor = self.actor_backbone
        critic = self.critic_backbone
        critic_features: Tensor | None = None
        if isinstance(actor, _MLPBackbone) and isinstance(critic, _MLPBackbone):
            actor_features = actor(obs)
            if with_value:
                critic_features = critic(obs)
            new_state = state
        elif isinstance(actor, _GRUBackbone) and isinstance(critic, _GRUBackbone):
            # the critic's hidden state is part of the state: it always runs
            actor_features, actor_hidden = actor(obs, starts, state.actor_hidden)
            critic_features, critic_hidden = critic(obs, starts, state.critic_hidden)
            new_state = state._replace(actor_hidden=actor_hidden, critic_hidden=critic_hidden)
        elif isinstance(actor, SSMBackbone) and isinstance(critic, SSMBackbone):
            # as the GRU: the critic's state is part of the state, so it always runs
            actor_features, actor_hidden = actor(obs, starts, state.actor_hidden.to(obs))
            critic_features, critic_hidden = critic(obs, starts, state.critic_hidden.to(obs))
            new_state = state._replace(actor_hidden=actor_hidden, critic_hidden=critic_hidden)
        elif isinstance(actor, _TransformerBackbone) and isinstance(critic, _TransformerBackbone):
            history = torch.cat([state.window.to(obs), obs], dim=1)
            counts = _episode_counts(starts, state.valid.to(self.device), c.context)
            actor_features = actor(history, counts)
            if with_value:
                critic_features = critic(history, counts)
            new_state = state._replace(window=history[:, -c.context :], valid=counts[:, -1])
        else:  # pragma: no cover - the constructor builds both from the same config
            raise TypeError("actor and critic backbones differ")

        mean = c.accel_limit * torch.tanh(self.mean_head(actor_features))
        value = None
        if with_value and critic_features is not None:
            value = self.value_head(critic_features).squeeze(-1)
        return mean, value, new_state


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
