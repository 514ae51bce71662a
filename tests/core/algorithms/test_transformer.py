"""The Transformer backbone held to a slow, obviously correct reference.

The fast path runs one banded, episode-blocked causal pass per sequence and a key/value cache
per layer for rollouts. The reference below loops over every layer, env, query step and head,
and lists by hand the keys each query may read: steps of its own episode (no episode start
after the key, up to and including the query) at most ``context - 1`` steps older, each with
the learned bias of its age. With one layer this is exactly the former per-window model (a
window's last output depends on nothing but the window); ``per_window_reference`` checks that
too, and that with two layers the banded model reaches further back than one window.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from budget import examples
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import Tensor

from parallelcbf_core.algorithms import load
from parallelcbf_core.algorithms.policies import (
    PolicyAlgorithm,
    PolicyConfig,
    PolicyNetwork,
    PolicyState,
    _TransformerBackbone,
)

OBS, ACT = 5, 2


def network(layers: int, context: int, seed: int = 0, heads: int = 2,
            d_model: int = 8) -> PolicyNetwork:
    torch.manual_seed(seed)
    net = PolicyNetwork(PolicyConfig(obs_dim=OBS, action_dim=ACT, backbone="transformer",
                                     d_model=d_model, num_heads=heads, num_layers=layers,
                                     context=context))
    with torch.no_grad():  # a trained-looking age bias, not the near-zero init
        for backbone in (net.actor_backbone, net.critic_backbone):
            assert isinstance(backbone, _TransformerBackbone)
            for layer in backbone.layers:
                layer.age_bias.normal_(0.0, 1.0)
    return net.eval()


def reference_features(backbone: _TransformerBackbone, obs: Tensor, starts: Tensor) -> Tensor:
    """(B, T, D), (B, T) -> (B, T, d_model), with a loop over layers, envs, steps and heads."""
    context = backbone.context
    x = backbone.input(obs)
    batch, steps, d_model = x.shape
    for layer in backbone.layers:
        heads = layer.num_heads
        dh = d_model // heads
        h = F.layer_norm(x, (d_model,), layer.norm1.weight, layer.norm1.bias)
        wq, wk, wv = layer.qkv.weight.split(d_model)
        bq, bk, bv = layer.qkv.bias.split(d_model)
        q, k, v = h @ wq.T + bq, h @ wk.T + bk, h @ wv.T + bv
        attended = torch.zeros_like(x)
        for b in range(batch):
            for t in range(steps):
                keys = [j for j in range(max(0, t - context + 1), t + 1)
                        if not bool(starts[b, j + 1 : t + 1].any())]
                for head in range(heads):
                    part = slice(head * dh, (head + 1) * dh)
                    logits = torch.stack([
                        q[b, t, part] @ k[b, j, part] / math.sqrt(dh) + layer.age_bias[head, t - j]
                        for j in keys])
                    weights = torch.softmax(logits, dim=0)
                    attended[b, t, part] = sum(w * v[b, j, part]
                                               for w, j in zip(weights, keys, strict=True))
        x = x + F.linear(attended, layer.out.weight, layer.out.bias)
        h = F.layer_norm(x, (d_model,), layer.norm2.weight, layer.norm2.bias)
        x = x + F.linear(torch.relu(F.linear(h, layer.ff1.weight, layer.ff1.bias)),
                         layer.ff2.weight, layer.ff2.bias)
    return F.layer_norm(x, (d_model,), backbone.norm.weight, backbone.norm.bias)


def per_window_reference(backbone: _TransformerBackbone, obs: Tensor, starts: Tensor) -> Tensor:
    """The former model: each step's features are the last output of the network run over that
    step's own window (the last ``context`` steps of its episode) as a sequence of its own."""
    batch, steps, _ = obs.shape
    out = torch.zeros(batch, steps, backbone.features, dtype=obs.dtype)
    for b in range(batch):
        for t in range(steps):
            first = max(0, t - backbone.context + 1)
            earlier = [j for j in range(first, t + 1) if bool(starts[b, j])]
            first = max([first, *earlier])
            window = obs[b : b + 1, first : t + 1]
            fresh = torch.zeros(1, t + 1 - first, dtype=torch.bool)
            out[b, t] = reference_features(backbone, window, fresh)[0, -1]
    return out


def reference_outputs(net: PolicyNetwork, obs: Tensor, starts: Tensor) -> tuple[Tensor, Tensor]:
    """The network's mean and value over the reference backbones' features."""
    actor, critic = net.actor_backbone, net.critic_backbone
    assert isinstance(actor, _TransformerBackbone) and isinstance(critic, _TransformerBackbone)
    features = reference_features(actor, obs, starts)
    mean = net.config.accel_limit * torch.tanh(net.mean_head(features))
    value = net.value_head(reference_features(critic, obs, starts)).squeeze(-1)
    return mean, value


def random_sequence(batch: int, steps: int, p_start: float, seed: int,
                    dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    generator = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, steps, OBS, generator=generator, dtype=dtype)
    starts = torch.rand(batch, steps, generator=generator) < p_start
    return obs, starts


def close(a: Tensor, b: Tensor, dtype: torch.dtype = torch.float32) -> None:
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(a, b, atol=tol, rtol=tol)


def chunked(net: PolicyNetwork, obs: Tensor, starts: Tensor,
            cuts: list[int]) -> tuple[Tensor, Tensor, PolicyState]:
    """forward_sequence over the pieces between ``cuts``, the state carried from each to the
    next (a piece of length 1 runs through ``step``)."""
    means, values, state = [], [], None
    bounds = [0, *sorted(set(cuts)), obs.shape[1]]
    for begin, end in itertools.pairwise(bounds):
        if end <= begin:
            continue
        if end - begin == 1:
            out = net.step(obs[:, begin], starts[:, begin], state)
            means.append(out.mean[:, None])
            values.append(out.value[:, None])
        else:
            out = net.forward_sequence(obs[:, begin:end], starts[:, begin:end], state)
            means.append(out.mean)
            values.append(out.value)
        state = out.state
    assert state is not None
    return torch.cat(means, 1), torch.cat(values, 1), state


@settings(max_examples=examples(25), deadline=None)
@given(
    layers=st.integers(1, 3),
    context=st.integers(1, 5),
    batch=st.integers(1, 4),
    steps=st.integers(1, 12),
    p_start=st.sampled_from([0.0, 0.1, 0.3, 1.0]),
    cuts=st.lists(st.integers(1, 11), max_size=3),
    seed=st.integers(0, 2**16),
)
def test_banded_pass_equals_the_reference(layers: int, context: int, batch: int, steps: int,
                                          p_start: float, cuts: list[int], seed: int) -> None:
    """One pass == the per-query reference; so do pieces with the state carried in (through the
    key/value cache) and single steps; any T around the context, episode starts anywhere."""
    net = network(layers, context, seed=seed % 7)
    obs, starts = random_sequence(batch, steps, p_start, seed)
    with torch.no_grad():
        ref_mean, ref_value = reference_outputs(net, obs, starts)
        full = net.forward_sequence(obs, starts)
        close(full.mean, ref_mean)
        close(full.value, ref_value)
        mean, value, state = chunked(net, obs, starts, [c for c in cuts if c < steps])
        close(mean, ref_mean)
        close(value, ref_value)
        for name, a, b in zip(PolicyState._fields, state, full.state, strict=True):
            assert a.shape == b.shape, name
            close(a.double(), b.double())
        # the final state continues the sequence as if it had gone on in one pass
        more, more_starts = random_sequence(batch, 3, p_start, seed + 1)
        whole_obs = torch.cat([obs, more], 1)
        whole_starts = torch.cat([starts, more_starts], 1)
        went_on = net.forward_sequence(more, more_starts, state)
        whole_mean, whole_value = reference_outputs(net, whole_obs, whole_starts)
        close(went_on.mean, whole_mean[:, steps:])
        close(went_on.value, whole_value[:, steps:])


def test_float64_matches_the_reference_to_rounding() -> None:
    net = network(2, 4).double()
    obs, starts = random_sequence(3, 11, 0.2, 5, dtype=torch.float64)
    with torch.no_grad():
        ref_mean, ref_value = reference_outputs(net, obs, starts)
        mean, value, _ = chunked(net, obs, starts, [3, 4, 8])
    assert mean.dtype == torch.float64
    close(mean, ref_mean, torch.float64)
    close(value, ref_value, torch.float64)


def test_one_layer_is_the_former_per_window_model_and_two_layers_reach_further() -> None:
    obs, starts = random_sequence(2, 12, 0.1, 3)
    starts[1, 7] = True
    with torch.no_grad():
        one = network(1, 4)
        backbone = one.actor_backbone
        assert isinstance(backbone, _TransformerBackbone)
        close(reference_features(backbone, obs, starts),
              per_window_reference(backbone, obs, starts))
        two = network(2, 4)
        deep = two.actor_backbone
        assert isinstance(deep, _TransformerBackbone)
        banded = reference_features(deep, obs, starts)
        windowed = per_window_reference(deep, obs, starts)
    # the first `context` steps of an episode see the same tokens either way; later ones differ
    close(banded[0, :4], windowed[0, :4])
    assert not torch.allclose(banded[0, 4:], windowed[0, 4:], atol=1e-4)


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_the_receptive_field_is_layers_times_context_minus_one_plus_one(layers: int) -> None:
    """Within an episode, step t depends on steps t - L (C - 1) .. t and on nothing older."""
    context, steps = 3, 12
    net = network(layers, context)
    obs, starts = random_sequence(1, steps, 0.0, 4)
    reach = layers * (context - 1) + 1
    with torch.no_grad():
        base = net.forward_sequence(obs, starts).mean[0, -1]
        inside = obs.clone()
        inside[0, steps - reach] += 3.0
        assert not torch.allclose(net.forward_sequence(inside, starts).mean[0, -1], base)
        outside = obs.clone()
        outside[0, : steps - reach] += 3.0
        close(net.forward_sequence(outside, starts).mean[0, -1], base)


@settings(max_examples=examples(20), deadline=None)
@given(layers=st.integers(1, 3), start=st.integers(1, 10), seed=st.integers(0, 2**16))
def test_nothing_crosses_an_episode_start(layers: int, start: int, seed: int) -> None:
    """Changing anything before an episode start (and the carried-in state) changes nothing
    from the start on; other envs never see it."""
    net = network(layers, 4, seed=seed % 5)
    obs, starts = random_sequence(3, 12, 0.1, seed)
    starts[0, start] = True
    changed = obs.clone()
    changed[0, :start] = 10.0 * torch.randn(start, OBS)
    with torch.no_grad():
        warm = net.forward_sequence(*random_sequence(3, 6, 0.0, seed + 1)).state
        base = net.forward_sequence(obs, starts)
        other = net.forward_sequence(changed, starts, warm)
    close(other.mean[0, start:], base.mean[0, start:])
    close(other.value[0, start:], base.value[0, start:])
    assert not torch.allclose(other.mean[0, :start], base.mean[0, :start])


def test_memory_is_bounded_for_long_sequences() -> None:
    """T far above the query block: blocks of queries read only the keys they may reach, and
    agree with the step-by-step cache."""
    net = network(2, 3)
    obs, starts = random_sequence(2, 150, 0.02, 9)
    with torch.no_grad():
        full = net.forward_sequence(obs, starts)
        mean, value, state = chunked(net, obs, starts, [1, 2, 70, 71, 149])
    close(mean, full.mean)
    close(value, full.value)
    assert state.actor_hidden.shape == (2, 2, 2, 2, 2, 4)  # B, L, k/v, H, C - 1, d / H


def test_a_checkpoint_of_the_per_window_layout_fails_in_one_line(tmp_path: Path) -> None:
    """Files saved before the banded layout (nn.TransformerEncoder, a position embedding) are
    refused with one line saying so, not a state_dict traceback."""
    policy = PolicyAlgorithm(obs_dim=OBS, action_dim=ACT, backbone="transformer", d_model=8,
                             num_heads=2, num_layers=1, context=4)
    old = {k: v for k, v in policy.state_dict().items() if ".layers." not in k}
    for net in ("actor_backbone", "critic_backbone"):  # the former names
        old[f"{net}.position.weight"] = torch.zeros(4, 8)
        old[f"{net}.encoder.layers.0.self_attn.in_proj_weight"] = torch.zeros(24, 8)
        old[f"{net}.encoder.layers.0.linear1.weight"] = torch.zeros(32, 8)
    path = tmp_path / "old.pt"
    torch.save({"algorithm": "policy", "config": policy.config(), "state_dict": old}, path)
    with pytest.raises(ValueError, match="per-window Transformer layout") as info:
        load(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)

    # any other mismatch is named in one line too
    bad = dict(policy.state_dict())
    bad["actor_backbone.input.weight"] = torch.zeros(3, 3)
    bad.pop("value_head.bias")
    torch.save({"algorithm": "policy", "config": policy.config(), "state_dict": bad}, path)
    with pytest.raises(ValueError, match=r"missing value_head\.bias.*actor_backbone\.input\."
                                         r"weight has shape \(3, 3\), not \(8, 5\)") as info:
        load(path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "sizes",
    [
        {"d_model": 256, "num_heads": 8, "num_layers": 4, "context": 64},
        {"d_model": 8, "num_heads": 8, "num_layers": 3, "context": 500},
        {"d_model": 16, "num_heads": 1, "num_layers": 1, "context": 1},
    ],
)
def test_the_parameter_estimate_bounds_the_real_count(sizes: dict[str, int]) -> None:
    config = PolicyConfig(obs_dim=42, action_dim=3, backbone="transformer", **sizes)
    net = PolicyNetwork(config)
    real = max(net.num_actor_parameters(), net.num_critic_parameters())
    estimate = config.parameter_estimate()
    assert real <= estimate <= 1.05 * real
