"""Toy2D vector and single environments: API, scenes, termination, autoreset, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import VectorEnv

from parallelcbf_core.envs import SCENES, SafeEnv, Toy2DAvoidanceEnv, Toy2DAvoidanceVecEnv, scenes
from parallelcbf_core.envs.scenes import SceneConfig, sample_layouts
from parallelcbf_core.envs.toy2d import observe
from parallelcbf_core.safety import barrier_minima
from parallelcbf_core.safety.backup import certify
from parallelcbf_core.types import TerminationReason


@pytest.mark.parametrize("num_envs", [1, 2, 4, 1024])
def test_shapes(num_envs: int) -> None:
    env = Toy2DAvoidanceVecEnv(num_envs, scene="multi", seed=0)
    assert isinstance(env, VectorEnv)
    obs, info = env.reset(seed=0)
    assert obs.shape == (num_envs, 42) and obs.dtype == torch.float32
    assert env.observation_space.shape == (num_envs, 42)
    assert env.action_space.shape == (num_envs, 2)
    obs, reward, terminated, truncated, info = env.step(torch.zeros(num_envs, 2))
    assert obs.shape == (num_envs, 42)
    for t in (reward, terminated, truncated, info["termination_reason"]):
        assert t.shape == (num_envs,)
    st = env.safety_state()
    assert st.position.shape == (num_envs, 2) and st.obstacle_position.shape == (num_envs, 6, 2)
    assert st.obstacle_radius.shape == (num_envs, 6) and st.obstacle_mask.dtype == torch.bool
    assert torch.equal(st.arena_low, torch.tensor([-3.0, -3.0]))
    assert torch.equal(st.arena_high, torch.tensor([3.0, 3.0]))
    assert st.accel_limit == 1.0 and st.dt == 0.05


def _trajectory(seed: int, scene: str = "dynamic", steps: int = 250) -> list[torch.Tensor]:
    env = Toy2DAvoidanceVecEnv(64, scene=scene, seed=123)
    obs, _ = env.reset(seed=seed)
    gen = torch.Generator().manual_seed(7)
    out = [obs]
    for _ in range(steps):  # past one episode length: autoreset draws are covered too
        obs, reward, *_ = env.step(torch.rand(64, 2, generator=gen) * 2 - 1)
        out += [obs, reward]
    return out


def test_reset_seed_is_deterministic_bit_for_bit() -> None:
    a, b = _trajectory(5), _trajectory(5)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    c = _trajectory(6)
    assert not torch.equal(a[0], c[0])


def test_constructor_seed_is_deterministic() -> None:
    e1 = Toy2DAvoidanceVecEnv(16, scene="multi", seed=3)
    e2 = Toy2DAvoidanceVecEnv(16, scene="multi", seed=3)
    assert torch.equal(e1.world.observation(), e2.world.observation())


@pytest.mark.parametrize("scene", [s for s in SCENES if s != "dynamic_fast"])
def test_every_spawn_is_certified(scene: str) -> None:
    """Static scenes: every braking barrier h_soft >= 0; with moving obstacles: the backup
    certificate for the whole episode (``dynamic_fast`` lies outside the class on purpose)."""
    env = Toy2DAvoidanceVecEnv(4096, scene=scene, seed=11)
    env.reset(seed=11)
    st = env.safety_state()
    assert bool(certify(st).all())
    assert st.horizon is not None and bool((st.horizon == env.max_episode_steps).all())
    assert bool((st.velocity == 0).all())
    inside = (st.position > st.arena_low) & (st.position < st.arena_high)
    assert bool(inside.all())
    if scene != "dynamic":
        assert bool((barrier_minima(st)["h_soft"] >= 0).all())


def test_fast_dynamic_spawns_are_not_all_certified() -> None:
    """``dynamic_fast`` is the scene outside the class: some of its spawns admit no backup."""
    env = Toy2DAvoidanceVecEnv(4096, scene="dynamic_fast", seed=11)
    certified = certify(env.safety_state())
    assert 0.0 < float((~certified).float().mean()) < 0.2


def test_scene_obstacle_counts() -> None:
    counts = {}
    for scene in SCENES:
        env = Toy2DAvoidanceVecEnv(2048, scene=scene, seed=0)
        st = env.safety_state()
        counts[scene] = st.obstacle_mask.sum(1)
        moving = (st.obstacle_velocity.abs().sum(-1) > 0) & st.obstacle_mask
        if scene in ("dynamic", "dynamic_fast"):
            assert bool((moving.sum(1) >= 1).all()) and bool((moving.sum(1) <= 3).all())
            static = st.obstacle_mask & ~moving
            assert bool((static.sum(1) <= 2).all())
        else:
            assert not bool(moving.any())
    assert bool((counts["open"] == 0).all())
    assert bool((counts["single"] == 1).all())
    assert bool((counts["multi"] >= 3).all()) and bool((counts["multi"] <= 6).all())
    assert counts["multi"].float().std() > 0  # the count really varies


def test_single_obstacle_is_near_the_start_goal_line() -> None:
    env = Toy2DAvoidanceVecEnv(1024, scene="single", seed=0)
    w = env.world
    line = w.goal - w.position
    rel = w.obstacle_position[:, 0] - w.position
    along = (rel * line).sum(-1) / (line * line).sum(-1)
    lateral = (rel - along.unsqueeze(-1) * line).norm(dim=-1)
    assert bool(((along > 0.39) & (along < 0.61)).all())
    assert bool((lateral <= 0.26).all())
    assert bool(((w.goal - w.position).norm(dim=-1) >= 2.0).all())


def test_curriculum_weights() -> None:
    env = Toy2DAvoidanceVecEnv(20000, scene={"open": 0.2, "multi": 0.8}, seed=0)
    ids = env.world.scene_id
    frac_multi = float((ids == SCENES.index("multi")).float().mean())
    assert abs(frac_multi - 0.8) < 0.02
    assert not bool((ids == SCENES.index("single")).any())


def test_an_envs_layout_does_not_depend_on_the_other_envs_scenes() -> None:
    """Each env's layout is the one it gets in a batch of its own scene: the random stream
    does not depend on the scene mix, and placing obstacles only in the envs that use them
    (the sampler's shortcut) places them as placing all would."""
    mixed = torch.arange(512) % len(SCENES)
    layouts = {
        name: sample_layouts(ids, SceneConfig(), torch.Generator().manual_seed(4), torch.float32)
        for name, ids in [("mixed", mixed)] + [(s, torch.full((512,), i))
                                                for i, s in enumerate(SCENES)]
    }
    for i, scene in enumerate(SCENES):
        rows = mixed == i
        for field in ("start", "goal", "obstacle_position", "obstacle_velocity",
                      "obstacle_radius", "obstacle_mask"):
            got = getattr(layouts["mixed"], field)[rows]
            assert torch.equal(got, getattr(layouts[scene], field)[rows]), (scene, field)
    counts = layouts["dynamic"].obstacle_mask.sum(-1)
    assert int(counts.min()) >= 1 and int(counts.max()) <= 5


@pytest.mark.parametrize("cramped", [False, True])
def test_checking_the_first_candidates_first_places_as_checking_all(
    cramped: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The sampler checks each slot's first few candidates, and the rest only where none of
    them fits: the same layouts as checking every candidate. In a cramped arena many slots
    need the rest, and some fit none (masked off)."""
    config = (SceneConfig(arena_half_width=1.2, spawn_half_width=0.9, min_goal_distance=0.5)
              if cramped else SceneConfig())
    ids = torch.arange(800) % len(SCENES)

    def layouts(config: SceneConfig) -> dict[str, torch.Tensor]:
        got = sample_layouts(ids, config, torch.Generator().manual_seed(9), torch.float32)
        return {f: getattr(got, f) for f in ("start", "goal", "obstacle_position",
                                              "obstacle_velocity", "obstacle_radius",
                                              "obstacle_mask")}

    first_few = layouts(config)
    monkeypatch.setattr(scenes, "_HEAD", scenes._CANDIDATES)
    every = layouts(config)
    for field, value in every.items():
        assert torch.equal(first_few[field], value), field
    if cramped:  # the same draws place fewer obstacles: some slots fit no candidate at all
        multi = ids == SCENES.index("multi")
        placed = int(every["obstacle_mask"][multi].sum())
        assert placed < int(layouts(SceneConfig())["obstacle_mask"][multi].sum())


def _place(env: Toy2DAvoidanceVecEnv, position: list[float], velocity: list[float]) -> None:
    env.world.position[0] = torch.tensor(position)
    env.world.velocity[0] = torch.tensor(velocity)


def test_termination_reasons_are_separate() -> None:
    env = Toy2DAvoidanceVecEnv(1, scene="single", seed=0)
    env.reset(seed=0)
    w = env.world
    # Collision: start inside the obstacle's clearance radius.
    _place(env, w.obstacle_position[0, 0].tolist(), [0.0, 0.0])
    *_, info = env.step(torch.zeros(1, 2))
    assert int(info["termination_reason"][0]) == TerminationReason.COLLISION
    # Out of arena, far from any obstacle.
    w.obstacle_mask[0] = False
    _place(env, [2.999, 0.0], [1.0, 0.0])
    _, reward, terminated, truncated, info = env.step(torch.ones(1, 2))
    assert int(info["termination_reason"][0]) == TerminationReason.OUT_OF_ARENA
    assert bool(terminated[0]) and not bool(truncated[0])
    assert "final_obs" in info and bool(info["_final_obs"][0])
    # Success at the goal.
    w.obstacle_mask[0] = False
    _place(env, w.goal[0].tolist(), [0.0, 0.0])
    _, reward, terminated, _, info = env.step(torch.zeros(1, 2))
    assert int(info["termination_reason"][0]) == TerminationReason.SUCCESS
    assert float(reward[0]) > 0.9


def test_timeout_truncates_and_autoresets() -> None:
    env = Toy2DAvoidanceVecEnv(8, scene="open", seed=0)
    env.reset(seed=0)
    reasons = []
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(torch.zeros(8, 2))
        reasons.append(info["termination_reason"])
    assert bool((reasons[-1] == TerminationReason.TIMEOUT).all())
    assert bool(truncated.all()) and not bool(terminated.any())
    assert bool((torch.stack(reasons[:-1]) == TerminationReason.RUNNING).all())
    assert bool((env.world.t == 0).all())  # reset in the same step
    assert env.safety_metrics()["timeout"] == 8


def test_autoreset_only_resets_finished_envs() -> None:
    env = Toy2DAvoidanceVecEnv(2, scene="open", seed=0)
    env.reset(seed=0)
    env.world.position[0] = env.world.goal[0]
    before = env.world.position[1].clone()
    _, _, terminated, _, info = env.step(torch.zeros(2, 2))
    assert terminated.tolist() == [True, False]
    assert torch.allclose(info["final_obs"][0, 4:6], torch.zeros(2), atol=1e-6)
    assert torch.equal(env.world.position[1], before)  # at rest, zero action: unchanged
    assert int(env.world.t[0]) == 0 and int(env.world.t[1]) == 1


def test_autoreset_observation_is_the_new_episodes() -> None:
    """After an autoreset the returned observation is the whole batch's current one (the
    respawned rows observed again), and ``final_obs`` the batch's before the respawn."""
    env = Toy2DAvoidanceVecEnv(6, scene="multi", seed=3)
    env.reset(seed=3)
    before = env.world.observation()
    env.world.position[[1, 4]] = env.world.goal[[1, 4]]
    obs, _, terminated, _, info = env.step(torch.zeros(6, 2))
    assert terminated.tolist() == [False, True, False, False, True, False]
    assert torch.equal(obs, env.world.observation())
    assert torch.equal(env.world.observation(torch.tensor([4, 1])), obs[[4, 1]])
    assert not torch.equal(obs[[1, 4]], info["final_obs"][[1, 4]])
    # the running envs' rows are the same in both, one step on from the reset
    running = [0, 2, 3, 5]
    assert torch.equal(obs[running], info["final_obs"][running])
    assert torch.equal(obs[running][:, :2], before[running][:, :2])  # at rest, zero action


def test_dynamic_obstacles_move_and_bounce() -> None:
    env = Toy2DAvoidanceVecEnv(256, scene="dynamic", seed=0)
    env.reset(seed=0)
    start = env.world.obstacle_position.clone()
    for _ in range(150):
        env.step(torch.zeros(256, 2))
    moving = env.world.obstacle_velocity.abs().sum(-1) > 0
    moved = (env.world.obstacle_position - start).norm(dim=-1) > 0
    assert bool(moved[moving].all())
    # Moving obstacles bounce off the walls: they stay inside by their radius (+ one step).
    r = env.world.obstacle_radius.unsqueeze(-1)
    inside = env.world.obstacle_position.abs() <= 3.0 - r + 0.05
    assert bool(inside[moving].all())


def test_bad_input_is_rejected_with_a_clear_error() -> None:
    with pytest.raises(ValueError, match="scene"):
        Toy2DAvoidanceVecEnv(4, scene="forest")
    with pytest.raises(ValueError, match="unknown scenes"):
        Toy2DAvoidanceVecEnv(4, scene={"open": 1.0, "lava": 1.0})
    with pytest.raises(ValueError, match="weights"):
        Toy2DAvoidanceVecEnv(4, scene={"open": -1.0})
    with pytest.raises(ValueError, match="num_envs"):
        Toy2DAvoidanceVecEnv(0)
    env = Toy2DAvoidanceVecEnv(4, seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(torch.zeros(3, 2))


def test_non_finite_action_does_not_poison_the_batch() -> None:
    env = Toy2DAvoidanceVecEnv(3, scene="open", seed=0)
    env.reset(seed=0)
    action = torch.tensor([[float("nan"), 0.0], [float("inf"), 1.0], [0.5, 0.5]])
    obs, reward, *_ = env.step(action)
    assert bool(torch.isfinite(obs).all()) and bool(torch.isfinite(reward).all())


def test_single_env_passes_gymnasium_env_checker() -> None:
    env = Toy2DAvoidanceEnv(scene="multi", seed=0)
    assert isinstance(env, SafeEnv)
    check_env(env, skip_render_check=True)


def test_single_env_api() -> None:
    env = Toy2DAvoidanceEnv(scene="single", seed=0)
    obs, info = env.reset(seed=4)
    assert obs.shape == (42,) and obs.dtype == np.float32 and info["scene"] == "single"
    assert env.safety_state().position.shape == (1, 2)
    for _ in range(300):
        obs, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        if terminated or truncated:
            break
    assert truncated and info["termination_reason"] is TerminationReason.TIMEOUT
    assert isinstance(reward, float)
    assert env.hard_constraint_violations().collision.shape == (1,)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_runs_on_cuda() -> None:
    env = Toy2DAvoidanceVecEnv(256, scene="multi", seed=0, device="cuda")
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(torch.zeros(256, 2, device="cuda"))
    assert obs.device.type == "cuda"


@pytest.mark.slow
def test_compiled_observation_is_the_eager_one_bit_for_bit() -> None:
    """Compiled, ``observe`` builds the observation by column: the eager values exactly, with
    masked slots, moving obstacles and every scene mixed in."""
    num_envs = 300
    env = Toy2DAvoidanceVecEnv(num_envs, scene={s: 1.0 for s in SCENES}, seed=5)
    env.reset(seed=5)
    gen = torch.Generator().manual_seed(1)
    for _ in range(30):
        env.step(torch.rand(num_envs, 2, generator=gen) * 2 - 1)
    w = env.world
    state = (w.position, w.velocity, w.goal, w.obstacle_position, w.obstacle_velocity,
             w.obstacle_radius, w.obstacle_mask, w.config.robot_radius)
    assert bool(w.obstacle_mask.any()) and not bool(w.obstacle_mask.all())
    eager = observe(*state)
    assert eager.shape == (num_envs, 42)
    assert torch.equal(torch.compile(observe, dynamic=False)(*state), eager)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["multi", "dynamic"])
def test_compiled_world_steps_like_the_eager_one(scene: str) -> None:
    """``compile=True`` fuses the same arithmetic: same trajectories through autoresets."""
    eager = Toy2DAvoidanceVecEnv(256, scene=scene, seed=3)
    fused = Toy2DAvoidanceVecEnv(256, scene=scene, seed=3, compile=True)
    assert fused.world.compiled and not eager.world.compiled
    obs_e, _ = eager.reset(seed=3)
    obs_f, _ = fused.reset(seed=3)
    gen = torch.Generator().manual_seed(0)
    ended = 0
    for _ in range(220):  # past the 200-step timeout: every env respawns at least once
        u = torch.rand(256, 2, generator=gen) * 2 - 1
        obs_e, rew_e, term_e, trunc_e, info_e = eager.step(u)
        obs_f, rew_f, *_, info_f = fused.step(u)
        assert torch.equal(info_e["termination_reason"], info_f["termination_reason"])
        assert torch.allclose(obs_e, obs_f, atol=1e-6, rtol=0)
        assert torch.allclose(rew_e, rew_f, atol=1e-6, rtol=0)
        ended += int((term_e | trunc_e).sum())
    assert ended >= 256
    assert eager.safety_metrics() == fused.safety_metrics()


def test_safety_state_follows_edits_to_the_obstacles() -> None:
    """The clearance radii are kept between steps, but never stale: respawns and in-place
    edits of the radii or the mask show in the next safety_state()."""
    env = Toy2DAvoidanceVecEnv(4, scene="multi", seed=1)
    env.reset(seed=1)
    world = env.world
    first = env.safety_state().obstacle_radius.clone()
    env.step(torch.zeros(4, 2))
    assert torch.equal(env.safety_state().obstacle_radius, first)
    world.obstacle_radius[0] += 1.0
    world.obstacle_mask[1] = False
    now = env.safety_state().obstacle_radius
    assert torch.allclose(now[0], torch.where(world.obstacle_mask[0], first[0] + 1.0, 0.0))
    assert bool((now[1] == 0).all())
    world.respawn(torch.tensor([2]))
    expected = torch.where(world.obstacle_mask[2], world.obstacle_radius[2] + 0.1, 0.0)
    assert torch.allclose(env.safety_state().obstacle_radius[2], expected)


# --- perception_noise: noisy obstacle states in the observation and safety_state() -----------


def _noisy_run(noise: float, seed: int = 5, steps: int = 230, num_envs: int = 64,
               scene: str = "dynamic") -> tuple[Toy2DAvoidanceVecEnv, list[torch.Tensor]]:
    """``steps`` random-action steps (past the timeout: autoresets included); the true state,
    the perceived one and the step's outputs, every step."""
    env = Toy2DAvoidanceVecEnv(num_envs, scene=scene, seed=123, perception_noise=noise)
    obs, _ = env.reset(seed=seed)
    gen = torch.Generator().manual_seed(7)
    out = [obs]
    world = env.world
    for _ in range(steps):
        obs, reward, _, _, info = env.step(torch.rand(num_envs, 2, generator=gen) * 2 - 1)
        st = env.safety_state()
        out += [x.clone() for x in (obs, reward, info["termination_reason"], world.position,
                                    world.velocity, world.obstacle_position,
                                    world.obstacle_velocity, st.obstacle_position,
                                    st.obstacle_velocity)]
    return env, out


def test_perception_noise_is_reproducible_bit_for_bit() -> None:
    _, a = _noisy_run(0.02)
    _, b = _noisy_run(0.02)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    _, c = _noisy_run(0.02, seed=6)
    assert not torch.equal(a[-1], c[-1])
    # reset(seed=...) re-seeds the noise stream too: the same draws after a reset
    env = Toy2DAvoidanceVecEnv(8, scene="multi", seed=1, perception_noise=0.02)
    env.reset(seed=9)
    first = env.safety_state().obstacle_position.clone()
    env.step(torch.zeros(8, 2))
    env.reset(seed=9)
    assert torch.equal(env.safety_state().obstacle_position, first)


def test_perception_noise_leaves_the_physics_untouched() -> None:
    """Same seed and actions: the true states, rewards and termination codes are those of the
    noiseless env, bit for bit (the noise has a generator of its own)."""
    _, clean = _noisy_run(0.0)
    _, noisy = _noisy_run(0.05)
    fields = 9  # per step: obs, reward, reason, 4 true fields, 2 perceived
    assert len(clean) == len(noisy)
    for step in range(1, len(clean), fields):
        for k in range(1, 7):  # reward, reason and the true state
            assert torch.equal(clean[step + k], noisy[step + k])
        assert not torch.equal(clean[step + 7], noisy[step + 7])  # perceived positions differ
        assert torch.equal(clean[step + 7], clean[step + 5])  # noise 0: perceived is true


def test_perception_noise_statistics_and_what_stays_exact() -> None:
    sigma, sigma_v = 0.03, 0.07
    env = Toy2DAvoidanceVecEnv(4096, scene="dynamic", seed=2, perception_noise=sigma,
                               perception_noise_velocity=sigma_v)
    env.reset(seed=2)
    env.step(torch.zeros(4096, 2))
    st, true = env.safety_state(), env.world.true_safety_state()
    mask = true.obstacle_mask
    moving = mask & (true.obstacle_velocity != 0).any(-1)
    err = st.obstacle_position - true.obstacle_position
    assert abs(float(err[mask].std()) - sigma) < 0.05 * sigma
    assert abs(float(err[mask].mean())) < 0.05 * sigma
    verr = st.obstacle_velocity - true.obstacle_velocity
    assert abs(float(verr[moving].std()) - sigma_v) < 0.05 * sigma_v
    assert bool((st.obstacle_velocity[mask & ~moving] == 0).all())  # static: exactly 0
    assert bool((st.obstacle_position[~mask] == 0).all())  # padding untouched
    assert bool((st.obstacle_velocity[~mask] == 0).all())
    for name in ("position", "velocity", "obstacle_radius", "obstacle_mask", "horizon"):
        assert torch.equal(getattr(st, name), getattr(true, name))
    # the observation carries the same perceived obstacles as safety_state()
    obs = env.world.observation()
    slots = obs[:, 6:].reshape(4096, 6, 6)
    rel = (st.obstacle_position - st.position.unsqueeze(1)) * mask.unsqueeze(-1)
    assert torch.equal(slots[..., 0:2], rel)
    assert torch.equal(slots[..., 2:4], st.obstacle_velocity)
    # a fresh draw every step, a fresh draw for a respawned env
    before = st.obstacle_position.clone()
    env.step(torch.zeros(4096, 2))
    assert not torch.equal(env.safety_state().obstacle_position[mask], before[mask])
    world = env.world
    kept = world.perception.position.clone()
    world.respawn(torch.tensor([0]))
    now = env.safety_state().obstacle_position
    assert torch.equal(now[1:], kept[1:])
    m0 = world.obstacle_mask[0]
    assert not torch.equal(now[0][m0], world.obstacle_position[0][m0])


def test_noise_zero_reports_the_true_tensors() -> None:
    """The default draws nothing: safety_state() holds the world's own tensors."""
    env = Toy2DAvoidanceVecEnv(4, scene="multi", seed=0)
    assert not env.world.perception.active and env.world.perception.generator is None
    env.step(torch.zeros(4, 2))
    assert env.safety_state().obstacle_position is env.world.obstacle_position
    assert env.safety_state().obstacle_velocity is env.world.obstacle_velocity


def test_perception_noise_velocity_alone() -> None:
    env = Toy2DAvoidanceVecEnv(256, scene="dynamic", seed=0, perception_noise=0.0,
                               perception_noise_velocity=0.1)
    env.step(torch.zeros(256, 2))
    st, true = env.safety_state(), env.world.true_safety_state()
    assert torch.equal(st.obstacle_position, true.obstacle_position)
    moving = true.obstacle_mask & (true.obstacle_velocity != 0).any(-1)
    assert bool((st.obstacle_velocity != true.obstacle_velocity).any(-1)[moving].all())


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "0.1", True])
def test_perception_noise_arguments_are_validated(bad: object) -> None:
    with pytest.raises(ValueError, match=r"^perception_noise must"):
        Toy2DAvoidanceVecEnv(4, perception_noise=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^perception_noise_velocity must"):
        Toy2DAvoidanceVecEnv(4, perception_noise=0.1,
                             perception_noise_velocity=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^perception_noise must"):
        Toy2DAvoidanceEnv(perception_noise=bad)  # type: ignore[arg-type]


def test_single_env_with_perception_noise() -> None:
    env = Toy2DAvoidanceEnv(scene="single", seed=0, perception_noise=0.02)
    obs, _ = env.reset(seed=3)
    st, true = env.safety_state(), env.world.true_safety_state()
    assert not torch.equal(st.obstacle_position[0, 0], true.obstacle_position[0, 0])
    rel = (st.obstacle_position[0, 0] - st.position[0]).numpy()
    assert np.array_equal(obs[6:8], rel)
    again = Toy2DAvoidanceEnv(scene="single", seed=0, perception_noise=0.02)
    obs2, _ = again.reset(seed=3)
    assert np.array_equal(obs, obs2)
