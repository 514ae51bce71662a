"""The C kernel (``safety.native``) against the batched torch path and OSQP.

The kernel runs the torch path's algorithm per env; these tests hold it to the same decisions
(certified nominal, QP answer, fallback), the same next-state barriers, the same QP optimum as
OSQP, and to the fallback behaviour when it cannot be built. The safety invariant itself is
property-tested on both paths in ``test_invariant.py``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from budget import examples
from forking import assert_a_forked_child_answers_alike
from hypothesis import example, given, settings
from hypothesis import strategies as st
from qp_instances import feasible_instances, nearly_parallel_vertex

from parallelcbf_core.algorithms import random_actions, toward_nearest_obstacle
from parallelcbf_core.dynamics import double_integrator_step
from parallelcbf_core.safety import DualBarrierCBF, barrier_minima, native
from parallelcbf_core.safety.osqp_backend import OSQPBatchSolver
from parallelcbf_core.safety.qp import solve_box_qp
from parallelcbf_core.safety.sampling import random_certified_states
from parallelcbf_core.types import SafetyState

DISABLED = os.environ.get("PARALLELCBF_NATIVE") == "0"
needs_kernel = pytest.mark.skipif(DISABLED, reason="PARALLELCBF_NATIVE=0")


@contextmanager
def torch_threads(count: int) -> Iterator[None]:
    saved = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(saved)


def test_kernel_builds_and_loads() -> None:
    """Fails where the kernel cannot be built (no C compiler): the speed figures rely on it."""
    if DISABLED:
        assert not native.available()
        assert native.unavailable_reason() == "disabled by PARALLELCBF_NATIVE=0"
        return
    assert native.available(), native.unavailable_reason()
    assert native.unavailable_reason() is None


def _with_masked_slots(state: SafetyState, gen: torch.Generator) -> SafetyState:
    """Mask out about a third of the obstacle slots (and put junk where they are)."""
    mask = torch.rand(state.obstacle_mask.shape, generator=gen) > 0.33
    far = torch.where(mask.unsqueeze(-1), state.obstacle_position, state.position.unsqueeze(1))
    return replace(state, obstacle_mask=mask, obstacle_position=far)


def _with_trailing_slots_masked(state: SafetyState, gen: torch.Generator) -> SafetyState:
    """Keep each env's first k slots (junk in the rest), k at most a bound drawn per run of
    16 envs: the kernel leaves out the slots masked in every env of a 16-env block."""
    n, m = state.obstacle_mask.shape
    bound = torch.randint(0, m + 1, (n // 16 + 1,), generator=gen).repeat_interleave(16)[:n]
    kept = (torch.rand(n, generator=gen) * (bound + 1)).long()
    mask = torch.arange(m) < kept.unsqueeze(1)
    far = torch.where(mask.unsqueeze(-1), state.obstacle_position, state.position.unsqueeze(1))
    return replace(state, obstacle_mask=mask, obstacle_position=far)


@needs_kernel
@settings(max_examples=examples(12), deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.sampled_from([1, 7, 300, 5000]),
    m=st.sampled_from([0, 1, 3, 8]),
    dim=st.sampled_from([2, 3]),
    masked=st.sampled_from(["none", "scattered", "trailing"]),
    nominal=st.sampled_from(["random", "obstacle", "huge"]),
)
# found by a fresh clone's run: one env of 4,247 solved sits on h_soft = 4e-4, where the two
# paths' refinements end 8.6e-4 apart, both verified, at the same distance from the nominal
@example(seed=5045, n=5000, m=1, dim=3, masked="none", nominal="huge")
def test_kernel_makes_the_torch_paths_decisions(
    seed: int, n: int, m: int, dim: int, masked: str, nominal: str
) -> None:
    gen = torch.Generator().manual_seed(seed)
    state = random_certified_states(n, m, dim=dim, generator=gen)
    if masked == "scattered" and m:
        state = _with_masked_slots(state, gen)
    if masked == "trailing" and m:
        state = _with_trailing_slots_masked(state, gen)
    u = random_actions(state, gen) if nominal == "random" else toward_nearest_obstacle(state)
    if nominal == "huge":
        u = u * 1e3
    u[::11] = float("nan")
    fast = DualBarrierCBF(native=True).filter_action(None, u, state)
    slow = DualBarrierCBF(native=False).filter_action(None, u, state)

    same = (fast.fallback == slow.fallback) & (fast.intervened == slow.intervened)
    # A QP answer within rounding of the verification threshold may go either way.
    assert float(same.float().mean()) >= 0.999
    assert bool(fast.fallback[::11].all())
    certified = same & ~slow.intervened  # the nominal itself, bit for bit
    assert torch.equal(fast.action[certified], u[certified])
    braking = same & slow.fallback
    assert torch.equal(fast.action[braking], slow.action[braking])
    solved = same & slow.intervened & ~slow.fallback
    if bool(solved.any()):
        # Both answers are verified; they differ by the rounding of the linearisation, except
        # that on a barrier's boundary a refinement may end elsewhere on the same optimum:
        # almost every answer agrees to 5e-4, and every one is as close to the nominal.
        gap = (fast.action - slow.action)[solved].abs().amax(-1)
        assert float((gap <= 5e-4).float().mean()) >= 0.999
        assert float(gap.max()) <= 1e-2
        finite = solved & torch.isfinite(u).all(-1)
        dist_fast = (fast.action - u)[finite].norm(dim=-1)
        dist_slow = (slow.action - u)[finite].norm(dim=-1)
        assert torch.allclose(dist_fast, dist_slow, rtol=1e-6, atol=5e-4)
    for key in ("h_hard", "h_soft"):  # equal up to torch's sqrt (MKL's, within 1 ulp)
        assert torch.allclose(fast.barriers[key][certified | braking],
                              slow.barriers[key][certified | braking], atol=1e-6, rtol=0)


def _with_a_second_slot(state: SafetyState, in_use: bool) -> SafetyState:
    """The same scenes with one more obstacle slot, far outside the arena: masked in every env,
    or in use (so far that none of its rows can bind: the same answers)."""
    n, d = state.position.shape
    return replace(
        state,
        obstacle_position=torch.cat([state.obstacle_position, torch.full((n, 1, d), 50.0)], 1),
        obstacle_velocity=torch.cat([state.obstacle_velocity, torch.ones(n, 1, d)], 1),
        obstacle_radius=torch.cat([state.obstacle_radius, torch.full((n, 1), 0.3)], 1),
        obstacle_mask=torch.cat([state.obstacle_mask, torch.full((n, 1), in_use)], 1),
    )


@needs_kernel
@settings(max_examples=examples(12), deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.sampled_from([1, 15, 16, 17, 300, 5000]),
    nominal=st.sampled_from(["random", "obstacle", "huge"]),
    arena=st.sampled_from(["shared", "per_env"]),
    masked=st.booleans(),
    moving=st.booleans(),
)
def test_one_obstacle_lanes_answer_as_the_per_env_correction(
    seed: int, n: int, nominal: str, arena: str, masked: bool, moving: bool
) -> None:
    """In the plane, the blocks of 16 envs where at most the first obstacle slot is in use
    correct their envs 16 at a time across lanes (one obstacle, screened by a copy of its own
    from contiguous loads, or a scene padded to more slots); a block with a second slot in use
    corrects each env on its own. All three must give the same answers bit for bit, whatever
    stage of the lanes an env ends in."""
    gen = torch.Generator().manual_seed(seed)
    state = random_certified_states(n, 1, dim=2, generator=gen)
    if arena == "per_env":
        state = replace(state, arena_low=state.arena_low.expand(n, 2).clone(),
                        arena_high=state.arena_high.expand(n, 2).clone())
    if masked:
        state = _with_masked_slots(state, gen)
    if moving:
        speed = torch.randn(state.obstacle_velocity.shape, generator=gen)
        state = replace(state, obstacle_velocity=speed)
    u = random_actions(state, gen) if nominal == "random" else toward_nearest_obstacle(state)
    if nominal == "huge":
        u = u * 1e3
    u[::11] = float("nan")
    cbf = DualBarrierCBF(native=True)
    one = cbf.filter_action(None, u, state)
    padded = cbf.filter_action(None, u, _with_a_second_slot(state, in_use=False))
    per_env = cbf.filter_action(None, u, _with_a_second_slot(state, in_use=True))
    assert bool(one.intervened.any())  # some envs do go through the lanes' correction
    for lanes in (one, padded):
        assert torch.equal(lanes.action, per_env.action)
        assert torch.equal(lanes.intervened, per_env.intervened)
        assert torch.equal(lanes.fallback, per_env.fallback)
        for key in ("h_hard", "h_soft"):
            assert torch.equal(lanes.barriers[key], per_env.barriers[key])


@needs_kernel
def test_kernel_report_is_the_next_state() -> None:
    """What the kernel reports as the next state's barriers is what the env will see."""
    gen = torch.Generator().manual_seed(3)
    state = random_certified_states(4096, 8, generator=gen)
    u = toward_nearest_obstacle(state)
    out = DualBarrierCBF(native=True).filter_action(None, u, state)
    p, v = double_integrator_step(state.position, state.velocity, out.action, state.dt)
    after = barrier_minima(replace(state, position=p, velocity=v))
    assert torch.allclose(out.barriers["h_soft"], after["h_soft"], atol=1e-6, rtol=0)
    assert torch.allclose(out.barriers["h_hard"], after["h_hard"], atol=1e-6, rtol=0)
    assert float(after["h_soft"].min()) >= -1e-5
    assert bool(out.intervened.any()) and bool((~out.intervened).any())


@needs_kernel
def test_threads_split_the_batch_without_changing_it() -> None:
    gen = torch.Generator().manual_seed(5)
    state = random_certified_states(3 * native.PARALLEL_MIN_ENVS, 4, generator=gen)
    u = random_actions(state, gen)
    cbf = DualBarrierCBF(native=True)
    with torch_threads(1):
        one = cbf.filter_action(None, u, state)
    with torch_threads(3):
        three = cbf.filter_action(None, u, state)
    assert torch.equal(one.action, three.action)
    assert torch.equal(one.fallback, three.fallback)
    assert torch.equal(one.barriers["h_soft"], three.barriers["h_soft"])


@needs_kernel
@settings(max_examples=examples(25), deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 64),
    k=st.integers(1, 24),
    d=st.sampled_from([2, 3]),
)
def test_kernel_qp_matches_osqp_and_the_torch_qp(seed: int, n: int, k: int, d: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    # Float32 data, as the filter's linearisation gives: a 1e-3 slack keeps it feasible after
    # rounding (min_slack = 0 puts vertices exactly on the rows, which float32 cannot hold).
    u0, G64, b64 = feasible_instances(n, k, d, gen, torch.float64, min_slack=1e-3)
    G, b = G64.float(), b64.float()
    u_n, ok_n = native.solve_box_qp(u0, G, b, 1.0)
    u_o, ok_o = OSQPBatchSolver().solve(u0, G.double(), b.double(), 1.0)
    u_t, ok_t = solve_box_qp(u0, G.double(), b.double(), 1.0)
    assert bool(ok_n.all()) and bool(ok_t.all())
    # OSQP's ADMM may run out of iterations, even on one row in 2-D (seed 57463, n = k = 1:
    # 50,000 iterations): one such instance of a few is allowed
    assert int(ok_o.sum()) >= 0.8 * n - 1
    # The kernel works to a feasibility tolerance (1e-6 on normalised rows); the float64 torch
    # solve and OSQP's polished answers are exact. In 2-D it projects onto rows violated by
    # less than that too, so it finds the exact vertex even where two rows are nearly parallel
    # (skipping them moved it by up to 1e-6 / sin(angle): 4.7e-4 at worst in 192,000 random
    # QPs; Hypothesis found one). In 3-D, vertices of three float32 planes differ by up to
    # 7.3e-6 (the worst of 192,000). Beyond distance, the kernel's answer is held to what it
    # guarantees, which a wrong answer cannot meet: feasible within its tolerance, and no
    # costlier than the exact optimum (nor than OSQP's, where OSQP solved).
    assert float((u_n - u_t).abs().max()) <= (1e-9 if d == 2 else 1e-4)
    norm = G.double().norm(dim=-1)
    slack = ((G.double() @ u_n.unsqueeze(-1)).squeeze(-1) - b.double()) / norm
    assert float(slack.min()) >= -1e-6 - 1e-12
    assert float(u_n.abs().max()) <= 1.0 + 1e-6
    cost_n, cost_t, cost_o = (((u - u0) ** 2).sum(-1) for u in (u_n, u_t, u_o))
    assert bool((cost_n <= cost_t * (1 + 1e-9) + 1e-12).all())
    assert bool((cost_n <= cost_o * (1 + 1e-6) + 1e-9)[ok_o].all())


@needs_kernel
def test_kernel_qp_finds_the_vertex_of_nearly_parallel_rows() -> None:
    u0, G, b, optimum = nearly_parallel_vertex()
    u, ok = native.solve_box_qp(u0.double(), G, b, 1.0)
    assert bool(ok.all())
    assert float((u - optimum).abs().max()) <= 1e-9


@needs_kernel
def test_kernel_qp_agrees_on_infeasibility() -> None:
    gen = torch.Generator().manual_seed(0)
    n, d = 200, 2
    direction = torch.randn(n, d, generator=gen, dtype=torch.float64)
    # g.u >= 2 |g|_1 is beyond the box for every g: infeasible; half the batch gets a loose row.
    b = 2.0 * direction.abs().sum(-1)
    loose = torch.arange(n) % 2 == 0
    b = torch.where(loose, -b, b)
    G, rhs = direction.unsqueeze(1).float(), b.unsqueeze(1).float()
    u0 = torch.zeros(n, d, dtype=torch.float64)
    _, ok_n = native.solve_box_qp(u0, G, rhs, 1.0)
    _, ok_o = OSQPBatchSolver().solve(u0, G.double(), rhs.double(), 1.0)
    assert torch.equal(ok_n, loose)
    assert torch.equal(ok_o, loose)


def test_without_the_kernel_the_torch_path_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setattr(native, "_reason", "no C compiler ('cc' not found)")
    assert not native.available()
    with pytest.raises(RuntimeError, match="no C compiler"):
        DualBarrierCBF(native=True)
    state = random_certified_states(64, 2, generator=torch.Generator().manual_seed(0))
    result = DualBarrierCBF().filter_action(None, toward_nearest_obstacle(state), state)
    assert bool(result.intervened.any())


def test_native_needs_the_torch_backend() -> None:
    with pytest.raises(ValueError, match="backend='torch'"):
        DualBarrierCBF(backend="osqp", native=True)


@pytest.mark.slow
@needs_kernel
def test_a_new_machine_without_avx2_or_openmp_builds_once_and_answers_the_same(
    tmp_path: Path,
) -> None:
    """A new machine whose CPU has no AVX2 and whose compiler has no OpenMP (one build for the
    three cases: each costs about 30 s of compiling):

    * the kernel compiles into the fresh cache directory, once and atomically, although two
      processes start at once (the second waits on the build lock and loads the first one's
      library), and a third process finds it built;
    * without -mavx2 (obstacle slots gathered into lanes one by one, not with AVX2 gathers) it
      answers as this machine's build, bit for bit, with slots masked in some envs and in whole
      16-env blocks;
    * without OpenMP a 2-thread call (Python threads then) answers exactly as a 1-thread call;
    * ``PARALLELCBF_NATIVE=0`` turns it off and says so.
    """
    gen = torch.Generator().manual_seed(8)
    parts = [random_certified_states(1000, 6, generator=gen) for _ in range(3)]
    parts[1] = _with_masked_slots(parts[1], gen)
    parts[2] = _with_trailing_slots_masked(parts[2], gen)
    names = ("position", "velocity", "obstacle_position", "obstacle_velocity",
             "obstacle_radius", "obstacle_mask")
    state = replace(parts[0], **{k: torch.cat([getattr(p, k) for p in parts]) for k in names})
    u = torch.cat([random_actions(state, gen)[:1500], toward_nearest_obstacle(state)[1500:]])
    big = random_certified_states(3 * native.PARALLEL_MIN_ENVS, 3, generator=gen)
    torch.save({"state": state, "u": u, "big": big, "big_u": random_actions(big, gen)},
               tmp_path / "input.pt")
    script = f"""
import sys
import torch
from parallelcbf_core.safety import DualBarrierCBF, native
native._cpu_flags = lambda: ()
native.OPENMP_FLAGS = ("-fno-such-option",)
assert native.available(), native.unavailable_reason()
assert native.library().dual_barrier_openmp() == 0
case = torch.load({str(tmp_path / "input.pt")!r}, weights_only=False)
out = DualBarrierCBF(native=True).filter_action(None, case["u"], case["state"])
answers = []
for threads in (1, 2):
    torch.set_num_threads(threads)
    answers.append(DualBarrierCBF(native=True).filter_action(None, case["big_u"], case["big"]))
assert torch.equal(answers[0].action, answers[1].action)
assert torch.equal(answers[0].intervened, answers[1].intervened)
torch.save((out.action, out.intervened, out.fallback, out.barriers),
           {str(tmp_path)!r} + f"/out-{{sys.argv[1]}}.pt")
"""
    cache, log = tmp_path / "cache", tmp_path / "compiles.log"
    compiler = tmp_path / "cc"  # the system compiler, counting the builds that succeed
    compiler.write_text(f'#!/bin/sh\n{shutil.which("cc")} "$@" && echo built >> {log}\n')
    compiler.chmod(0o755)
    env = {**os.environ, "PARALLELCBF_CACHE_DIR": str(cache), "CC": str(compiler)}
    both = [subprocess.Popen([sys.executable, "-c", script, str(i)], env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for i in range(2)]
    for proc in both:
        _, err = proc.communicate()
        assert proc.returncode == 0, err
    third = subprocess.run([sys.executable, "-c", script, "2"], env=env, capture_output=True,
                           text=True, check=False)
    assert third.returncode == 0, third.stderr
    assert log.read_text().splitlines() == ["built"]  # one compile for three processes
    built = [path for path in cache.iterdir() if path.suffix != ".lock"]
    assert len(built) == 1 and built[0].suffix == ".so", built

    ours = DualBarrierCBF(native=True).filter_action(None, u, state)
    assert bool(ours.intervened.any()) and bool((~ours.intervened).any())
    for i in range(3):
        action, intervened, fallback, barriers = torch.load(tmp_path / f"out-{i}.pt")
        assert torch.equal(action, ours.action)
        assert torch.equal(intervened, ours.intervened) and torch.equal(fallback, ours.fallback)
        for key in ("h_hard", "h_soft"):
            assert torch.equal(barriers[key], ours.barriers[key])

    off = subprocess.run(
        [sys.executable, "-c", "from parallelcbf_core.safety import native; "
         "print(native.unavailable_reason())"],
        env={**env, "PARALLELCBF_NATIVE": "0"}, capture_output=True, text=True, check=False,
    )
    assert off.stdout.strip() == "disabled by PARALLELCBF_NATIVE=0"



@needs_kernel
@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_a_forked_child_filters_in_parallel_too() -> None:
    """The parent's threads (its OpenMP team or its thread pool) do not survive a fork; the
    child splits the batch across a pool of its own."""
    gen = torch.Generator().manual_seed(2)
    state = random_certified_states(2 * native.PARALLEL_MIN_ENVS, 2, generator=gen)
    u = random_actions(state, gen)
    assert_a_forked_child_answers_alike(DualBarrierCBF(native=True), u, state)


@needs_kernel
@pytest.mark.parametrize("env", [0, 37, 99])
@pytest.mark.parametrize(
    ("field", "index", "value"),
    [
        ("position", (1,), float("nan")),
        ("velocity", (0,), float("inf")),
        ("obstacle_position", (2, 0), float("nan")),  # a masked slot counts too
        ("obstacle_velocity", (1, 1), float("-inf")),
        ("obstacle_radius", (0,), -0.5),
    ],
)
def test_one_bad_value_in_a_large_batch_raises_naming_the_field(
    env: int, field: str, index: tuple[int, ...], value: float
) -> None:
    """The kernel checks whole blocks of envs at once; one bad value in one env of one block
    must still be found and named."""
    gen = torch.Generator().manual_seed(6)
    state = random_certified_states(100, 3, generator=gen)
    mask = state.obstacle_mask.clone()
    mask[:, 2] = False
    bad = getattr(state, field).clone()
    bad[(env, *index)] = value
    state = replace(state, obstacle_mask=mask, **{field: bad})
    with pytest.raises(ValueError, match=rf"safety_state\.{field}"):
        DualBarrierCBF(native=True).filter_action(None, random_actions(state, gen), state)


@needs_kernel
def test_answers_held_are_never_overwritten() -> None:
    """The kernel's answers are recycled from call to call only once nothing holds them:
    answers kept (tensors, views, arrays) keep their values, and an answer no one kept is
    reused (the same tensor, its version counter bumped)."""
    f = DualBarrierCBF(native=True)
    gen = torch.Generator().manual_seed(3)
    state = random_certified_states(64, 3, dim=2, generator=gen)
    kept: list[tuple[torch.Tensor, torch.Tensor]] = []
    for k in range(12):
        result = f.filter_action(None, toward_nearest_obstacle(state) * (k % 3), state)
        if k % 4 == 0:
            kept.append((result.action, result.action.clone()))
            kept.append((result.barriers["h_hard"][5:9], result.barriers["h_hard"][5:9].clone()))
            array = result.intervened.numpy()
            kept.append((torch.from_numpy(array), torch.from_numpy(array.copy())))
        if k % 4 == 1:  # the buffer whose rows the barriers are
            buffer = result.barriers["h_soft"]._base
            assert buffer is not None
            kept.append((buffer, buffer.clone()))
        if k % 4 == 2:  # one row of the pair
            kept.append((result.fallback, result.fallback.clone()))
    for tensor, copy in kept:
        assert torch.equal(tensor, copy)
    for _ in range(3):  # held by no one: a tensor made before, overwritten (version bumped)
        again = f.filter_action(None, torch.zeros(64, 2), state)
    assert again.action._version > 0
    assert again.barriers["h_hard"]._version > 0 and again.intervened._version > 0
    assert torch.equal(again.action, DualBarrierCBF(native=True).filter_action(
        None, torch.zeros(64, 2), state).action)
