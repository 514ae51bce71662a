"""MuJoCo quadrotor env throughput: the batched env, and behind SafetyWrapper + filter, against a
Python loop over one ``MjData`` per drone.

For each batch size N, in the ``multi`` scene (static pillars, so the loop needs no mocap
motion), three variants step N drones by one env step (0.05 s = 5 MuJoCo substeps, the tracking
controller before each):

* ``loop``: the baseline. For each drone in turn, its own ``MjModel``/``MjData`` (copied out of
  the batch, with that drone's obstacle sizes), the same ``TrackingController`` in numpy on that
  one drone, ``mujoco.mj_step`` per substep, its contact counts read after each, and the final
  state's collision pass (``mj_fwdPosition`` + ``mj_sensorPos``), as the env does. Its cost is
  linear in N, so it is timed on ``min(N, LOOP_DRONES)`` drones and reported per drone.
* ``env_only``: ``MuJoCoUAVVecEnv.step`` (``mujoco.batch`` on all the process's CPUs, the
  controller vectorised over N, termination and observations in torch).
* ``wrapper_filter``: ``SafetyWrapper(env, DualBarrierCBF()).step``.

Nominal actions are uniform random (a pre-drawn pool, cycled). Every case first runs
``BURN_IN_STEPS`` untimed steps through the wrapper from ``reset(seed)``, so drones are moving.
Reported: env-steps/s and the ratio of each batched variant to the loop at the same N.

Run: ``python benchmarks/bench_mujoco_env.py [--quick]``; writes
``benchmarks/results/mujoco_env.json``.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (
    available_cpus,
    code_version,
    format_table,
    load1,
    set_threads,
    si,
    time_call,
    write_result,
)

from parallelcbf_core.algorithms.nominal import random_actions
from parallelcbf_core.dynamics import double_integrator_step
from parallelcbf_core.envs.mujoco_uav import DT, MuJoCoUAVVecEnv
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.safety.wrapper import SafetyWrapper

RESULT_NAME = "mujoco_env"
NS_FULL: tuple[int, ...] = (1, 64, 1024, 4096)
NS_QUICK: tuple[int, ...] = (1, 64)
VARIANTS: tuple[str, ...] = ("loop", "env_only", "wrapper_filter")
SCENE = "multi"
SEED = 0
ACTION_POOL = 8
BURN_IN_STEPS = 10
WARMUP_STEPS = 1
#: timed steps per case: at least this much wall time, at most MAX_STEPS steps
MIN_TIME_S = 2.0
MAX_STEPS = 100
#: the loop baseline is timed on at most this many drones (its cost per drone is constant)
LOOP_DRONES = 64


def burned_in(n: int) -> tuple[MuJoCoUAVVecEnv, Any, list[torch.Tensor]]:
    """A fresh env of N drones after the burn-in, its wrapper and the action pool."""
    env = MuJoCoUAVVecEnv(n, scene=SCENE, seed=SEED)
    wrapper: Any = SafetyWrapper(env, DualBarrierCBF())
    wrapper.reset(seed=SEED)
    generator = torch.Generator().manual_seed(SEED + n)
    pool = [random_actions(env.safety_state(), generator) for _ in range(ACTION_POOL)]
    for k in range(BURN_IN_STEPS):
        wrapper.step(pool[k % ACTION_POOL])
    return env, wrapper, pool


def loop_stepper(env: MuJoCoUAVVecEnv, drones: int) -> Callable[[torch.Tensor], None]:
    """The baseline: one env step of the first ``drones`` drones, one ``MjData`` at a time."""
    world = env.world
    models = [world.batch.get_model(i) for i in range(drones)]
    datas = [world.batch.get_data(i) for i in range(drones)]
    floor, walls = world._floor_sensor, world._arena_sensor
    controller = world.controller
    p_ref = world.p_ref[:drones].clone()
    v_ref = world.v_ref[:drones].clone()
    h = float(world.model.opt.timestep)
    contacts = np.zeros((drones, 3), dtype=np.int64)

    def step(action: torch.Tensor) -> None:
        nonlocal p_ref, v_ref
        a = action[:drones].clamp(-1.0, 1.0)
        a64, p64, v64 = a.double().numpy(), p_ref.double().numpy(), v_ref.double().numpy()
        for i in range(drones):
            model, data = models[i], datas[i]
            ai, p0, v0 = a64[i : i + 1], p64[i : i + 1], v64[i : i + 1]
            for j in range(world.substeps):
                t = j * h
                data.ctrl[:] = controller(
                    data.qpos[None],
                    data.qvel[None],
                    p0 + v0 * t + (0.5 * t * t) * ai,
                    v0 + ai * t,
                    ai,
                )[0]
                mujoco.mj_step(model, data)
                contacts[i] += _hits(data, floor, walls)
            mujoco.mj_fwdPosition(model, data)
            mujoco.mj_sensorPos(model, data)
            contacts[i] += _hits(data, floor, walls)
        p_ref, v_ref = double_integrator_step(p_ref, v_ref, a, DT)

    return step


def _hits(data: mujoco.MjData, floor: int, walls: int) -> np.ndarray:
    f, w = data.sensordata[floor], data.sensordata[walls]
    return np.array([data.ncon - f - w > 0, f > 0, w > 0], dtype=np.int64)


def measure(variant: str, n: int) -> dict[str, Any]:
    env, wrapper, pool = burned_in(n)
    offset = BURN_IN_STEPS % ACTION_POOL
    actions = itertools.cycle(pool[offset:] + pool[:offset])
    drones = min(n, LOOP_DRONES) if variant == "loop" else n
    step: Callable[[torch.Tensor], Any]
    if variant == "loop":
        step = loop_stepper(env, drones)
    else:
        step = env.step if variant == "env_only" else wrapper.step
    before = env.safety_metrics()
    timing = time_call(
        lambda: step(next(actions)),
        warmup=WARMUP_STEPS,
        min_time_s=MIN_TIME_S,
        max_repeats=MAX_STEPS,
        min_repeats=3,
    )
    after = env.safety_metrics()
    return {
        "n": n,
        "variant": variant,
        "drones_timed": drones,
        "mujoco_threads": env.world.batch.nthread if variant != "loop" else 1,
        "seconds_per_step": timing.median_s,
        "env_steps_per_s": drones / timing.median_s,
        "us_per_env_step": timing.median_s / drones * 1e6,
        "obstacle_contacts": after["obstacle_contacts"] - before["obstacle_contacts"],
        "timing": timing.as_dict(),
        "load_average_1min": load1(),
    }


def add_ratios(cases: list[dict[str, Any]]) -> None:
    loop = {c["n"]: c["env_steps_per_s"] for c in cases if c["variant"] == "loop"}
    for c in cases:
        if c["variant"] != "loop" and c["n"] in loop:
            c["ratio_vs_loop"] = c["env_steps_per_s"] / loop[c["n"]]


def print_cases(cases: list[dict[str, Any]]) -> None:
    headers = ["N", "variant", "drones", "steps/s", "us/env-step", "x loop"]
    rows = [
        [
            str(c["n"]),
            c["variant"],
            str(c["drones_timed"]),
            si(c["env_steps_per_s"]),
            f"{c['us_per_env_step']:.1f}",
            "-" if "ratio_vs_loop" not in c else f"{c['ratio_vs_loop']:.1f}",
        ]
        for c in cases
    ]
    print(format_table(headers, rows))


def build_payload(
    args: argparse.Namespace, ns: tuple[int, ...], cases: list[dict[str, Any]], started: float
) -> dict[str, Any]:
    return {
        "description": (
            "MuJoCoUAVVecEnv.step throughput (mujoco.batch), alone and behind SafetyWrapper "
            "with DualBarrierCBF, against a Python loop of mj_step over one MjData per drone "
            "with the same numpy controller; uniform random nominal actions, CPU."
        ),
        "quick": bool(args.quick),
        "config": {
            "ns": list(ns),
            "scene": SCENE,
            "seed": SEED,
            "torch_threads": torch.get_num_threads(),
            "mujoco_threads": available_cpus(),
            "substeps_per_env_step": 5,
            "burn_in": f"{BURN_IN_STEPS} untimed filtered steps after reset(seed), per case",
            "timing": (
                f"{WARMUP_STEPS} warm-up step, then the median of single steps timed until "
                f"{MIN_TIME_S} s (3 to {MAX_STEPS} steps)"
            ),
            "loop_baseline": (
                f"timed on min(N, {LOOP_DRONES}) drones; its cost per drone does not depend on "
                "N, so env_steps_per_s is per drone timed"
            ),
        },
        "cases": cases,
        "targets": [],
        "wall_time_s": time.perf_counter() - started,
    }


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"only N in {NS_QUICK}")
    parser.add_argument("--ns", type=int, nargs="+", help="override the batch sizes")
    parser.add_argument("--no-write", action="store_true", help="do not write the JSON")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    code_version()  # pin down the code measured before anything else can change it
    set_threads(1)
    ns = tuple(args.ns) if args.ns else (NS_QUICK if args.quick else NS_FULL)
    started = time.perf_counter()
    cases: list[dict[str, Any]] = []
    for n in ns:
        for variant in VARIANTS:
            record = measure(variant, n)
            cases.append(record)
            print(
                f"[mujoco_env {time.perf_counter() - started:6.1f}s] N={n:<5d} {variant:15s}"
                f" {si(record['env_steps_per_s'], ' steps/s'):>14s}"
                f" load={record['load_average_1min']}",
                flush=True,
            )
    add_ratios(cases)
    payload = build_payload(args, ns, cases, started)
    print()
    print_cases(cases)
    if not args.no_write:
        path = write_result(RESULT_NAME, payload)
        print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
