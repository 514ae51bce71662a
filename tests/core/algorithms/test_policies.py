"""Policies: shapes, step == sequence, episode isolation, the box, save/load, paper sizes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from parallelcbf_core.algorithms import load
from parallelcbf_core.algorithms.policies import (
    BACKBONES,
    PolicyAlgorithm,
    PolicyConfig,
    PolicyNetwork,
    PolicyState,
    concat_states,
    gaussian,
    select_state,
)

OBS, ACT, CONTEXT = 6, 2, 4
SMALL: dict[str, Any] = {
    "obs_dim": OBS,
    "action_dim": ACT,
    "hidden_sizes": (16, 16),
    "hidden_size": 12,
    "num_layers": 2,
    "d_model": 16,
    "num_heads": 2,
    "context": CONTEXT,
}


def small_network(backbone: str, seed: int = 0) -> PolicyNetwork:
    torch.manual_seed(seed)
    return PolicyNetwork(PolicyConfig(backbone=backbone, **SMALL))


def random_batch(batch: int, steps: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Observations and episode starts with several resets mid-sequence (and one at t = 0)."""
    generator = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, steps, OBS, generator=generator)
    starts = torch.rand(batch, steps, generator=generator) < 0.15
    starts[0, 0] = True
    starts[min(1, batch - 1), steps // 2] = True
    return obs, starts


def run_steps(
    network: PolicyNetwork,
    obs: torch.Tensor,
    starts: torch.Tensor,
    state: PolicyState | None = None,
) -> tuple[torch.Tensor, torch.Tensor, PolicyState]:
    means, values = [], []
    for t in range(obs.shape[1]):
        out = network.step(obs[:, t], starts[:, t], state)
        means.append(out.mean)
        values.append(out.value)
        state = out.state
    assert state is not None
    return torch.stack(means, 1), torch.stack(values, 1), state


def assert_states_close(a: PolicyState, b: PolicyState) -> None:
    for name, x, y in zip(PolicyState._fields, a, b, strict=True):
        assert x.shape == y.shape, name
        torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5, msg=name)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_shapes(backbone: str) -> None:
    network = small_network(backbone)
    obs, starts = random_batch(3, 7)
    out = network.forward_sequence(obs, starts)
    assert out.mean.shape == (3, 7, ACT) and out.value.shape == (3, 7)
    assert out.log_std.shape == (ACT,)
    assert out.mean.dtype == out.value.dtype == torch.float32
    assert out.state.batch_size == 3
    one = network.step(obs[:, 0], starts[:, 0], None)
    assert one.mean.shape == (3, ACT) and one.value.shape == (3,)
    initial = network.initial_state(3)
    assert all(field.shape[0] == 3 for field in initial)
    if backbone == "gru":
        assert initial.actor_hidden.shape == (3, 2, 12)
    if backbone == "transformer":
        # the key/value cache: (B, layers, keys and values, heads, context - 1 tokens, d / H)
        assert initial.actor_hidden.shape == (3, 2, 2, 2, CONTEXT - 1, 8)
        assert initial.critic_hidden.shape == initial.actor_hidden.shape
        assert initial.window.shape == (3, 0, OBS)
        assert out.state.valid.max() <= CONTEXT - 1
    if backbone == "ssm":  # per layer: the scan state (16 x 32) and the conv window (3 x 32)
        assert initial.actor_hidden.shape == initial.critic_hidden.shape == (3, 2, 32 * 19)
        assert out.state.actor_hidden.shape == (3, 2, 32 * 19)
        assert initial.window.shape == (3, 0, OBS)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_step_by_step_equals_sequence(backbone: str) -> None:
    """Resets mid-sequence, T = 13 > context = 4, and the state carried between chunks."""
    network = small_network(backbone)
    obs, starts = random_batch(5, 13)
    with torch.no_grad():
        full = network.forward_sequence(obs, starts)
        mean, value, state = run_steps(network, obs, starts)
        torch.testing.assert_close(mean, full.mean, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(value, full.value, atol=1e-5, rtol=1e-5)
        assert_states_close(state, full.state)

        # actor_step (predict's path: no value) leaves the same state, critic's included
        actor_state = None
        for t in range(obs.shape[1]):
            actor_mean, actor_state = network.actor_step(obs[:, t], starts[:, t], actor_state)
            torch.testing.assert_close(actor_mean, full.mean[:, t], atol=1e-5, rtol=1e-5)
        assert actor_state is not None
        assert_states_close(actor_state, full.state)

        first = network.forward_sequence(obs[:, :6], starts[:, :6])
        # the actor alone (BC's and the anchor's path) computes the same means
        actor_only = network.actor_sequence(obs, starts)
        torch.testing.assert_close(actor_only, full.mean, atol=1e-5, rtol=1e-5)
        actor_only = network.actor_sequence(obs[:, 6:], starts[:, 6:], first.state)
        torch.testing.assert_close(actor_only, full.mean[:, 6:], atol=1e-5, rtol=1e-5)

        second = network.forward_sequence(obs[:, 6:], starts[:, 6:], first.state)
        torch.testing.assert_close(second.mean, full.mean[:, 6:], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(second.value, full.value[:, 6:], atol=1e-5, rtol=1e-5)
    # the training path (autograd on) computes the same outputs as the no-grad rollout path
    graded = network.forward_sequence(obs, starts)
    torch.testing.assert_close(graded.mean.detach(), full.mean, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(graded.value.detach(), full.value, atol=1e-5, rtol=1e-5)
    graded = network.forward_sequence(obs[:, 6:], starts[:, 6:], first.state)  # state carried in
    torch.testing.assert_close(graded.mean.detach(), full.mean[:, 6:], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(graded.value.detach(), full.value[:, 6:], atol=1e-5, rtol=1e-5)
    assert_states_close(graded.state.detach(), full.state)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_resets_isolate_episodes(backbone: str) -> None:
    network = small_network(backbone)
    obs, starts = random_batch(3, 10)
    starts[:, 1:] = False
    starts[0, 6] = True  # env 0: a new episode from t = 6
    changed = obs.clone()
    changed[0, :6] += 5.0 * torch.randn(6, OBS)  # env 0's previous episode only
    with torch.no_grad():
        base = network.forward_sequence(obs, starts)
        other = network.forward_sequence(changed, starts)
        torch.testing.assert_close(other.mean[0, 6:], base.mean[0, 6:], atol=1e-6, rtol=0)
        torch.testing.assert_close(other.value[0, 6:], base.value[0, 6:], atol=1e-6, rtol=0)
        # other envs never see env 0's observations
        torch.testing.assert_close(other.mean[1:], base.mean[1:], atol=1e-6, rtol=0)
        # the same holds step by step with the state carried over the boundary
        stepped, _, _ = run_steps(network, changed, starts)
        torch.testing.assert_close(stepped[0, 6:], base.mean[0, 6:], atol=1e-5, rtol=1e-5)
        # and a reset at t = 0 discards whatever state came before
        dirty = network.forward_sequence(obs[:, :6], torch.zeros(3, 6, dtype=torch.bool)).state
        fresh = network.forward_sequence(obs[:, 6:], starts[:, 6:] | True)
        carried = network.forward_sequence(obs[:, 6:], starts[:, 6:] | True, dirty)
        torch.testing.assert_close(carried.mean, fresh.mean, atol=1e-6, rtol=0)


@pytest.mark.parametrize("backbone", ["gru", "transformer", "ssm"])
def test_memory_reaches_back_within_the_episode(backbone: str) -> None:
    """Without a reset, earlier observations do matter (the state is really used); for the
    Transformer only the last ``num_layers * (context - 1) + 1`` of them (its banded layers)."""
    network = small_network(backbone)
    steps = 12
    reach = SMALL["num_layers"] * (CONTEXT - 1) + 1
    obs, starts = random_batch(1, steps)
    starts[:] = False
    with torch.no_grad():
        base = network.forward_sequence(obs, starts).mean[0, -1]
        recent = obs.clone()
        recent[0, steps - reach] += 3.0  # the oldest step the Transformer still reaches
        assert not torch.allclose(network.forward_sequence(recent, starts).mean[0, -1], base)
        old = obs.clone()
        old[0, : steps - reach] += 3.0  # all older than that
        moved = network.forward_sequence(old, starts).mean[0, -1]
    if backbone == "transformer":
        torch.testing.assert_close(moved, base, atol=1e-6, rtol=0)
    else:
        assert not torch.allclose(moved, base)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_select_and_concat_states_follow_the_envs(backbone: str) -> None:
    network = small_network(backbone)
    obs, starts = random_batch(4, 9)
    with torch.no_grad():
        state = network.forward_sequence(obs[:, :5], starts[:, :5]).state
        full = network.forward_sequence(obs[:, 5:], starts[:, 5:], state)
        keep = torch.tensor([True, False, True, False])
        part = network.forward_sequence(obs[keep, 5:], starts[keep, 5:], select_state(state, keep))
        torch.testing.assert_close(part.mean, full.mean[keep], atol=1e-5, rtol=1e-5)
        joined = concat_states([select_state(state, slice(0, 1)), select_state(state, slice(1, 4))])
        assert_states_close(joined, state)
    with pytest.raises(TypeError, match="int"):
        select_state(state, 0)  # type: ignore[arg-type]


@pytest.mark.parametrize("backbone", BACKBONES)
def test_gradients_are_finite_and_actor_critic_are_separate(backbone: str) -> None:
    network = small_network(backbone)
    obs, starts = random_batch(3, 9)
    actor, critic = network.actor_parameters(), network.critic_parameters()
    assert {id(p) for p in actor}.isdisjoint(id(p) for p in critic)
    assert len(actor) + len(critic) == len(list(network.parameters()))
    out = network.forward_sequence(obs, starts)
    torch.autograd.backward(out.value.square().mean())
    assert all(p.grad is None for p in actor)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in critic)
    network.zero_grad(set_to_none=True)
    out = network.forward_sequence(obs, starts)
    dist = gaussian(out.mean, out.log_std)  # negative log-likelihood of a zero action:
    torch.autograd.backward((dist.mean.square() / dist.variance / 2 + out.log_std).sum(-1).mean())
    assert all(p.grad is None for p in critic)
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in actor)


def test_gaussian_head() -> None:
    network = small_network("mlp")
    torch.testing.assert_close(network.log_std.detach(), torch.full((ACT,), -1.0))
    mean = torch.zeros(5, ACT)
    dist = PolicyAlgorithm.distribution(mean, network.log_std.detach())
    torch.testing.assert_close(dist.stddev, torch.full((5, ACT), torch.e**-1.0))
    assert dist.mean.shape == (5, ACT) and torch.equal(dist.mean, mean)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_predict_box_determinism_and_sampling(backbone: str) -> None:
    torch.manual_seed(0)
    policy = PolicyAlgorithm(backbone=backbone, init_log_std=1.0, **SMALL)
    obs = 50.0 * torch.randn(64, OBS)  # far outside the data: the tanh mean saturates
    starts = torch.ones(64, dtype=torch.bool)
    first, first_state = policy.predict(obs, episode_start=starts, deterministic=True)
    again, _ = policy.predict(obs, episode_start=starts, deterministic=True)
    assert torch.equal(first, again) and first.shape == (64, ACT)
    assert first_state.batch_size == 64

    torch.manual_seed(3)
    sample, _ = policy.predict(obs, episode_start=starts)
    torch.manual_seed(3)
    resample, _ = policy.predict(obs, episode_start=starts)
    assert torch.equal(sample, resample) and not torch.equal(sample, first)
    limit = policy.settings.accel_limit
    assert sample.abs().max() <= limit and first.abs().max() <= limit
    assert (sample.abs() == limit).any()  # std e^1 with a box of 1: clamping happens

    # threading the state through predict equals stepping the network
    obs_seq, starts_seq = random_batch(2, 7)
    state: PolicyState | None = None
    actions = []
    for t in range(7):
        action, state = policy.predict(
            obs_seq[:, t], state, episode_start=starts_seq[:, t], deterministic=True
        )
        actions.append(action)
    with torch.no_grad():
        expected = policy.network.forward_sequence(obs_seq, starts_seq).mean
    torch.testing.assert_close(torch.stack(actions, 1), expected, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_save_load_round_trip(backbone: str, tmp_path: Path) -> None:
    torch.manual_seed(0)
    policy = PolicyAlgorithm(backbone=backbone, **SMALL)
    with torch.no_grad():
        policy.network.log_std.fill_(-0.3)  # a trained, non-initial value
    digest = policy.save(tmp_path / "policy.pt")
    assert len(digest) == 64
    saved = torch.load(tmp_path / "policy.pt", weights_only=True)
    assert saved["config"]["hidden_sizes"] == [16, 16]  # plain data

    torch.manual_seed(123)  # a different init, overwritten by the saved weights
    loaded = load(tmp_path / "policy.pt")
    assert isinstance(loaded, PolicyAlgorithm)
    assert loaded.settings == policy.settings
    assert PolicyAlgorithm.load(tmp_path / "policy.pt").settings == policy.settings
    obs, starts = random_batch(3, 8)
    with torch.no_grad():
        a = policy.network.forward_sequence(obs, starts)
        b = loaded.network.forward_sequence(obs, starts)
    assert torch.equal(a.mean, b.mean) and torch.equal(a.value, b.value)
    assert torch.equal(a.log_std, b.log_std)


def test_config_accepts_lists() -> None:
    config = PolicyConfig(obs_dim=4, action_dim=2, hidden_sizes=[8, 8])  # type: ignore[arg-type]
    assert config.hidden_sizes == (8, 8)
    policy = PolicyAlgorithm.from_config({"obs_dim": 4, "action_dim": 2, "hidden_sizes": [8]})
    assert policy.settings.hidden_sizes == (8,)
    assert policy.config()["hidden_sizes"] == [8]


@pytest.mark.parametrize(("d_model", "layers", "d_state"), [(16, 2, 4), (64, 2, 16), (40, 3, 7)])
def test_the_ssm_parameter_estimate_is_its_weight_count(d_model: int, layers: int,
                                                        d_state: int) -> None:
    """``limits.parameter_estimate`` (what a spec is bounded by) counts every weight of the SSM
    backbone but its input layer's bias and its final LayerNorm."""
    config = PolicyConfig(obs_dim=OBS, action_dim=ACT, backbone="ssm", d_model=d_model,
                          num_layers=layers, d_state=d_state)
    network = PolicyNetwork(config)
    backbone = sum(p.numel() for p in network.actor_backbone.parameters())
    head = ACT * d_model  # mean_head weight
    assert config.parameter_estimate() == backbone + head - d_model - 2 * d_model


def test_paper_parameter_counts() -> None:
    """GRU hidden 128 on obs 42 ~ 65 k; Transformer 256 wide, 4 layers, 8 heads, ~ 3.17 M
    (an age bias of 8 heads x 64 per layer in place of the former 64 x 256 position table)."""
    gru = PolicyNetwork(PolicyConfig(obs_dim=42, action_dim=2, backbone="gru", hidden_size=128))
    transformer = PolicyNetwork(
        PolicyConfig(
            obs_dim=42,
            action_dim=2,
            backbone="transformer",
            d_model=256,
            num_layers=4,
            num_heads=8,
            context=64,
        )
    )
    assert gru.num_actor_parameters() == 66_308
    assert transformer.num_actor_parameters() == 3_173_124
    assert abs(gru.num_actor_parameters() / 65_000 - 1) < 0.05
    assert abs(transformer.num_actor_parameters() / 3_170_000 - 1) < 0.05
    # the critic is a backbone of the same size with a scalar head
    assert gru.num_critic_parameters() == gru.num_actor_parameters() - 2 * 128 - 2 - 2 + 128 + 1


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"backbone": "lstm"}, r"PolicyConfig.backbone: Input should be 'mlp', 'gru', "
                               r"'transformer' or 'ssm'"),
        ({"backbone": "ssm", "d_state": 0}, "PolicyConfig.d_state: Input should be greater"),
        ({"backbone": "ssm", "d_state": 2**11}, "PolicyConfig.d_state: Input should be less"),
        ({"backbone": "transformer", "d_model": 30, "num_heads": 4}, "divisible by num_heads"),
        ({"hidden_size": 0}, "PolicyConfig.hidden_size: Input should be greater than 0"),
        ({"context": -1}, "PolicyConfig.context: Input should be greater than 0"),
        ({"obs_dim": 0}, "PolicyConfig.obs_dim: Input should be greater than 0"),
        ({"hidden_sizes": (16, 0)}, "hidden_sizes must all be positive"),
        ({"accel_limit": 0.0}, "PolicyConfig.accel_limit: Input should be greater than 0"),
        ({"num_layers": True}, "PolicyConfig.num_layers: Input should be a valid integer"),
    ],
)
def test_bad_config_is_named(fields: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match) as err:
        PolicyAlgorithm(**{**SMALL, **fields})
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_bad_inputs_are_named(backbone: str) -> None:
    policy = PolicyAlgorithm(backbone=backbone, **SMALL)
    network = policy.network
    with pytest.raises(ValueError, match=rf"\(N, {OBS}\), got \(3, 5\)"):
        policy.predict(torch.zeros(3, 5))
    with pytest.raises(ValueError, match=rf"\(B, {OBS}\), got \(3, 1, {OBS}\)"):
        network.step(torch.zeros(3, 1, OBS), torch.zeros(3, dtype=torch.bool), None)
    with pytest.raises(ValueError, match=r"episode_start must be \(B,\) = \(3,\), got \(4,\)"):
        network.step(torch.zeros(3, OBS), torch.zeros(4, dtype=torch.bool), None)
    with pytest.raises(ValueError, match=rf"\(B, T, {OBS}\) with T >= 1, got \(2, {OBS}\)"):
        network.forward_sequence(torch.zeros(2, OBS), torch.zeros(2, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"episode_start must be \(B, T\) = \(2, 3\)"):
        network.forward_sequence(torch.zeros(2, 3, OBS), torch.zeros(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="state is for 5 envs, obs for 2"):
        network.forward_sequence(
            torch.zeros(2, 3, OBS), torch.zeros(2, 3, dtype=torch.bool), network.initial_state(5)
        )


def test_a_config_too_large_is_refused_before_anything_is_allocated() -> None:
    """hidden_sizes [1e9] asked for 168 GB: the weight count is bounded before any layer is
    built (the same bound as the campaign spec's)."""
    from parallelcbf_core.limits import MAX_PARAMETERS

    with pytest.raises(ValueError, match=r"hidden_sizes: at most 64 layers of at most 65536"):
        PolicyConfig(obs_dim=4, action_dim=2, hidden_sizes=(10**9,))
    with pytest.raises(ValueError, match=r"weights \(parameters\) is more than 1e\+08"):
        PolicyConfig(obs_dim=4, action_dim=2, hidden_sizes=(60000, 60000))
    with pytest.raises(ValueError, match="weights"):
        PolicyConfig(obs_dim=4, action_dim=2, backbone="gru", hidden_size=2**14, num_layers=8)
    with pytest.raises(ValueError, match=r"a ssm policy of about 4\.21e\+08 weights"):
        PolicyConfig(obs_dim=4, action_dim=2, backbone="ssm", d_model=2**12, num_layers=4)
    with pytest.raises(ValueError, match="weights"):  # the state size counts (A_log, x_proj)
        PolicyConfig(obs_dim=4, action_dim=2, backbone="ssm", d_model=2**13, d_state=2**10)
    assert PolicyConfig(obs_dim=42, action_dim=2).hidden_sizes == (128, 128)
    assert MAX_PARAMETERS == 10**8


def _saved(tmp_path: Path, payload: object) -> Path:
    path = tmp_path / "policy.pt"
    torch.save(payload, path)
    return path


@pytest.mark.parametrize(
    ("write", "message"),
    [
        (lambda p: p.write_bytes(b""), "not a readable saved algorithm"),
        (lambda p: p.write_bytes(b"not a torch archive at all"), "not a readable saved algorithm"),
        (lambda p: p.mkdir(), "is a directory"),
    ],
)
def test_unreadable_files_fail_in_one_line(tmp_path: Path, write: Any, message: str) -> None:
    path = tmp_path / "policy.pt"
    write(path)
    with pytest.raises(ValueError, match=message) as info:
        load(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_a_truncated_file_fails_in_one_line(tmp_path: Path) -> None:
    policy = PolicyAlgorithm(**SMALL)
    policy.save(tmp_path / "whole.pt")
    data = (tmp_path / "whole.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="empty, truncated or corrupt") as info:
        load(tmp_path / "cut.pt")
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        ({"algorithm": "policy", "config": {"obs_dim": 4, "action_dim": 2,
                                            "hidden_sizes": [10**9]}, "state_dict": {}},
         "invalid policy config: .*hidden_sizes: at most"),
        ({"algorithm": "policy", "config": {"obs_dim": 4, "action_dim": 2,
                                            "hidden_sizes": [60000, 60000]}, "state_dict": {}},
         "invalid policy config: .*weights"),
        ({"algorithm": "policy", "config": {"obs_dim": 4, "action_dim": 2, "colour": 1},
          "state_dict": {}}, "invalid policy config"),
        ({"algorithm": "policy", "config": [1, 2], "state_dict": {}}, "needs a config"),
        ({"algorithm": ["policy"], "config": {}, "state_dict": {}}, "unknown algorithm"),
    ],
)
def test_bad_saved_configs_are_named(tmp_path: Path, payload: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load(_saved(tmp_path, payload))
