"""Run every benchmark (filter, moving obstacles, chance-constrained filter, env, ledger, audit,
campaign, training, SB3 through the adapter, rollout-state filter); ``--quick`` for a smoke test.

Run: ``python benchmarks/run_all.py [--quick]`` (or ``make bench``); results land in
``benchmarks/results/{filter,moving,chance,env,mujoco_env,ledger,audit,campaign,training,sb3,
rollout_filter}.json`` (with ``--quick`` under the git-ignored ``benchmarks/results/quick/``).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_audit
import bench_campaign
import bench_chance
import bench_env
import bench_filter
import bench_ledger
import bench_moving
import bench_mujoco_env
import bench_rollout_filter
import bench_sb3
import bench_training


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small N, one thread count")
    args = parser.parse_args(argv)
    passthrough = ["--quick"] if args.quick else []
    started = time.perf_counter()
    summary: list[tuple[str, str, object]] = []
    benches = (
        ("filter", bench_filter),
        ("moving", bench_moving),
        ("chance", bench_chance),
        ("env", bench_env),
        ("mujoco_env", bench_mujoco_env),
        ("ledger", bench_ledger),
        ("audit", bench_audit),
        ("campaign", bench_campaign),
        ("training", bench_training),
        ("sb3", bench_sb3),
    )
    for name, bench in benches:
        print(f"=== {name} ===", flush=True)
        t0 = time.perf_counter()
        payload = bench.main(passthrough)
        print(f"=== {name}: {time.perf_counter() - t0:.1f} s ===\n", flush=True)
        summary.extend((name, t["description"], t["status"]) for t in payload["targets"])
    print("=== rollout_filter ===", flush=True)
    bench_rollout_filter.main(passthrough)
    print("Target summary:")
    for name, description, status in summary:
        print(f"  [{name}] {str(status).upper():12s} {description}")
    print(f"total {time.perf_counter() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
