"""Filter throughput on the states a rollout actually visits, beside the stress benchmark.

``bench_filter.py`` times the filter on a stress distribution (half the states within 1 mm of
an obstacle, speeds up to the arena's limit, random nominal actions). Here the states come from
``Toy2DAvoidanceVecEnv`` itself: each scene runs ``BURN_IN`` filtered steps of the goal-seeking
PD law, then one filter call on the reached states with that law's next nominal action is timed,
for the filter's C kernel, its eager and compiled torch path and the per-env OSQP loop (at
N <= 4096, as the baseline). Written to ``benchmarks/results/rollout_filter.json``.

Run: ``python benchmarks/bench_rollout_filter.py [--quick]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import format_table, set_threads, si, time_call, write_result

from parallelcbf_core.algorithms.nominal import goal_seeking_pd
from parallelcbf_core.envs import Toy2DAvoidanceVecEnv
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper

BURN_IN = 60
SEED = 0
SCENES = ("single", "multi")
NS_FULL = (4096, 65536, 262144)
NS_QUICK = (4096,)
OSQP_MAX_N = 4096


def rollout_workload(n: int, scene: str) -> tuple[Any, torch.Tensor]:
    """States after ``BURN_IN`` filtered goal-seeking steps, and the next nominal action."""
    env = Toy2DAvoidanceVecEnv(n, scene=scene, seed=SEED)
    wrapped: Any = SafetyWrapper(env, DualBarrierCBF())
    obs, _ = wrapped.reset(seed=SEED)
    for _ in range(BURN_IN):
        obs, *_ = wrapped.step(goal_seeking_pd(obs[:, 4:6], env.safety_state()))
    state = env.safety_state()
    return state, goal_seeking_pd(obs[:, 4:6], state)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 4096 only")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    set_threads(args.threads)
    started = time.perf_counter()
    cases: list[dict[str, Any]] = []
    for scene in SCENES:
        for n in NS_QUICK if args.quick else NS_FULL:
            state, nominal = rollout_workload(n, scene)
            variants = {
                "native": DualBarrierCBF(native=True),
                "torch_eager": DualBarrierCBF(native=False),
                "torch_compiled": DualBarrierCBF(native=False, compile=True),
            }
            if n <= OSQP_MAX_N:
                variants["osqp"] = DualBarrierCBF(backend="osqp")
            for variant, flt in variants.items():
                result = flt.filter_action(None, nominal, state)
                timing = time_call(
                    lambda f=flt, u=nominal, s=state: f.filter_action(None, u, s), warmup=1
                )
                cases.append(
                    {
                        "scene": scene,
                        "n": n,
                        "variant": variant,
                        "threads": args.threads,
                        "actions_per_s": n / timing.median_s,
                        "us_per_call": timing.median_s * 1e6,
                        "intervention_fraction": float(result.intervened.float().mean()),
                        "fallback_fraction": float(result.fallback.float().mean()),
                        "timing": timing.as_dict(),
                    }
                )
                print(
                    f"[rollout] {scene:6s} N={n:<7d} {variant:15s} "
                    f"{si(cases[-1]['actions_per_s'], ' act/s')}  "
                    f"interv={cases[-1]['intervention_fraction']:.3f}",
                    flush=True,
                )
    for case in cases:
        osqp = [c for c in cases if c["scene"] == case["scene"] and c["variant"] == "osqp"]
        if osqp and case["variant"] != "osqp":
            # The OSQP loop's throughput is flat in N: compare with its largest measured N.
            basis = max(osqp, key=lambda c: c["n"])
            case["ratio_vs_osqp"] = case["actions_per_s"] / basis["actions_per_s"]
            case["osqp_ratio_basis_n"] = basis["n"]
    rows = [
        [
            c["scene"],
            str(c["n"]),
            c["variant"],
            si(c["actions_per_s"]),
            f"{c['intervention_fraction']:.3f}",
            f"{c.get('ratio_vs_osqp', float('nan')):.1f}",
        ]
        for c in cases
    ]
    print(format_table(["scene", "N", "variant", "actions/s", "interv", "x OSQP"], rows))
    payload = {
        "description": __doc__.splitlines()[0],
        "quick": args.quick,
        "burn_in_steps": BURN_IN,
        "cases": cases,
        "wall_time_s": time.perf_counter() - started,
    }
    write_result("rollout_filter", payload)
    return payload


if __name__ == "__main__":
    main()
