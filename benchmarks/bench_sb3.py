"""Stable-Baselines3 PPO through ``SB3VecEnv`` (one batched, filtered step of all envs)
against SB3's ``DummyVecEnv`` over single filtered envs (a Python loop of one-env steps), in
one process on one thread, side by side.

Both train the same PPO (``MlpPolicy``, n_steps 32, batch 2048, 4 epochs) on Toy2D ``single``
with ``DualBarrierCBF`` in the loop; the figure is SB3's own: env steps over the wall time of
``learn`` (collection and training together), after one untimed warm-up iteration each.

Run: ``python benchmarks/bench_sb3.py [--quick]``; writes ``benchmarks/results/sb3.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import code_version, format_table, load1, set_threads, si, write_result

RESULT_NAME = "sb3"
NUM_ENVS = {False: (64, 256), True: (64,)}
N_STEPS = 32
ITERATIONS = {"adapter": 4, "dummy": 1}
TARGETS: tuple[dict[str, Any], ...] = (
    {
        "name": "adapter_vs_dummy_256",
        "metric": "adapter_vs_dummy_256",
        "op": ">=",
        "threshold": 10.0,
        "description": "SB3 PPO env-steps/s through SB3VecEnv >= 10x DummyVecEnv at 256 envs",
    },
)


def ppo_steps_per_s(env: Any, num_envs: int, iterations: int) -> float:
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", env, n_steps=N_STEPS, batch_size=2048, n_epochs=4, seed=0,
                verbose=0, device="cpu")
    model.learn(num_envs * N_STEPS)  # warm-up: first calls, buffers, the kernel's load
    steps = num_envs * N_STEPS * iterations
    started = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - started)


def measure(num_envs: int) -> dict[str, Any]:
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    from parallelcbf_core.adapters.sb3 import SB3VecEnv
    from parallelcbf_core.envs import Toy2DAvoidanceEnv, Toy2DAvoidanceVecEnv
    from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper

    batched = VecMonitor(SB3VecEnv(SafetyWrapper(
        Toy2DAvoidanceVecEnv(num_envs, scene="single", seed=0), DualBarrierCBF())))
    looped = VecMonitor(DummyVecEnv([
        lambda i=i: SafetyWrapper(Toy2DAvoidanceEnv(scene="single", seed=i), DualBarrierCBF())
        for i in range(num_envs)
    ]))
    adapter = ppo_steps_per_s(batched, num_envs, ITERATIONS["adapter"])
    dummy = ppo_steps_per_s(looped, num_envs, ITERATIONS["dummy"])
    return {"num_envs": num_envs, "adapter_steps_per_s": adapter,
            "dummy_steps_per_s": dummy, "adapter_vs_dummy": adapter / dummy,
            "load_average_1min": load1()}


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="64 envs only")
    parser.add_argument("--no-write", action="store_true", help="do not write the JSON")
    args = parser.parse_args(argv)
    code_version()
    started = time.perf_counter()
    set_threads(1)
    cases = [measure(n) for n in NUM_ENVS[args.quick]]
    by_n = {c["num_envs"]: c for c in cases}
    targets = []
    for target in TARGETS:
        value = by_n[256]["adapter_vs_dummy"] if 256 in by_n else None
        status = "not measured" if value is None else (
            "pass" if value >= target["threshold"] else "fail")
        targets.append({**target, "value": value, "passed": status == "pass",
                        "status": status})
    payload: dict[str, Any] = {
        "description": __doc__.split("\n\n")[0],
        "quick": bool(args.quick),
        "config": {"scene": "single", "filter": "DualBarrierCBF", "n_steps": N_STEPS,
                   "batch_size": 2048, "n_epochs": 4, "threads": 1,
                   "timed_iterations": ITERATIONS},
        "cases": cases,
        "targets": targets,
        "wall_time_s": time.perf_counter() - started,
    }
    print(format_table(
        ["envs", "SB3VecEnv steps/s", "DummyVecEnv steps/s", "ratio"],
        [[str(c["num_envs"]), si(c["adapter_steps_per_s"]), si(c["dummy_steps_per_s"]),
          f"{c['adapter_vs_dummy']:.1f}x"] for c in cases]))
    for t in targets:
        shown = "-" if t["value"] is None else f"{t['value']:.3g}"
        print(f"  {t['status'].upper():12s} {t['description']}: {shown}")
    if not args.no_write:
        print(f"wrote {write_result(RESULT_NAME, payload)}")
    return payload


if __name__ == "__main__":
    main()
