"""The paper campaign end to end: collection + shards + ledger + audit + gate, wall time.

Runs ``collect_flow`` on ``campaigns/paper.yaml`` (50,000 attempts; ``--quick``: the smoke
campaign) into a temporary runs directory on Prefect's ephemeral mode, with the thread runner
(one torch thread per shard task, as many tasks as cores). Reported: wall time, filtered
env-steps/s, recorded transitions/s and episodes/s, per-bucket yields against the pre-registered
and the paper's, and the ledger's verification.

Baseline, in the same run: the same teacher and filter driven the way the public package
drives its env, one environment at a time (``Toy2DAvoidanceEnv`` + ``SafetyWrapper``, a Python
loop over episodes) for ``BASELINE_STEPS`` steps; the ratio is the pipeline's recorded
transitions/s over the loop's. The public package itself logged 2,052 transitions/s (stored
for reference, not compared: other hardware).

Run: ``python benchmarks/bench_campaign.py [--quick]``; writes ``benchmarks/results/campaign.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

import torch
from common import code_version, format_table, load1, si, write_result

from parallelcbf_core.algorithms import ScriptedTeacher
from parallelcbf_core.envs import Toy2DAvoidanceEnv
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper

RESULT_NAME = "campaign"
REPO = Path(__file__).resolve().parents[1]
BASELINE_STEPS = 3000
PUBLIC_PACKAGE_TRANSITIONS_PER_S = 2052.0
TARGET_WALL_S = 60.0


def baseline_loop(steps: int) -> float:
    """Transitions/s of one env at a time (the public package's way), teacher + filter."""
    torch.set_num_threads(1)
    env = SafetyWrapper(Toy2DAvoidanceEnv(scene="multi", seed=0), DualBarrierCBF())
    teacher = ScriptedTeacher()
    obs, _ = env.reset(seed=0)
    started = time.perf_counter()
    for _ in range(steps):
        action = teacher.act(torch.as_tensor(obs).unsqueeze(0))[0].numpy()
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - started)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the smoke campaign instead")
    parser.add_argument("--workers", type=int, default=None, help="shard tasks in flight")
    args = parser.parse_args(argv)
    campaign = REPO / "campaigns" / ("smoke.yaml" if args.quick else "paper.yaml")

    from prefect.testing.utilities import prefect_test_harness

    from flows.collect import collect_flow
    from flows.runners import make_task_runner
    from ledger import Ledger

    baseline = baseline_loop(BASELINE_STEPS)
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp, \
            prefect_test_harness(server_startup_timeout=120):
        runs = Path(tmp) / "runs"
        runner = make_task_runner("threads", args.workers)
        started = time.perf_counter()
        summary = collect_flow.with_options(task_runner=runner)(str(campaign),
                                                                runs_dir=str(runs))
        wall = time.perf_counter() - started
        report = Ledger.in_runs_dir(runs).verify()
        shard_bytes = sum(int(s["bytes"]) for s in summary["shards"])
    shards = summary["shards"]
    env_steps = sum(int(s["env_steps"]) for s in shards)
    rows = sum(int(s["rows"]) for s in shards)
    episodes = sum(int(s["attempted"]) for s in shards)
    collect_s = max(float(s["seconds"]) for s in shards)
    values = {
        "wall_s": wall,
        "env_steps_per_s": env_steps / wall,
        "transitions_per_s": rows / wall,
        "episodes_per_s": episodes / wall,
        "vs_single_env_loop": (rows / wall) / baseline,
    }
    targets = [
        {
            "name": "paper_campaign_wall_s",
            "description": "paper campaign (50,000 attempts) end to end <= 60 s on 2 cores",
            "metric": "wall_s",
            "op": "<=",
            "threshold": TARGET_WALL_S,
            "value": wall,
            "passed": None if args.quick else wall <= TARGET_WALL_S,
            "status": "not measured (--quick)" if args.quick
            else ("pass" if wall <= TARGET_WALL_S else "fail"),
        }
    ]
    payload = {
        "campaign": str(campaign.relative_to(REPO)),
        "quick": args.quick,
        "threads": torch.get_num_threads(),
        "load1": load1(),
        "code_version": code_version(),
        **values,
        "env_steps": env_steps,
        "rows": rows,
        "episodes": episodes,
        "shards": len(shards),
        "shard_bytes": shard_bytes,
        "slowest_shard_s": collect_s,
        "ledger_ok": report.ok,
        "ledger_entries": report.entries,
        "audit_passed": summary["audit_passed"],
        "yields": summary["yields"],
        "baseline": {
            "single_env_loop_transitions_per_s": baseline,
            "public_package_transitions_per_s_reference": PUBLIC_PACKAGE_TRANSITIONS_PER_S,
        },
        "targets": targets,
    }
    path = write_result(RESULT_NAME, payload)
    print(format_table(
        ["bucket", "attempts", "observed", "predicted", "paper"],
        [[r["bucket"], f"{r['attempts']:,}", f"{r['observed_yield']:.2%}",
          f"{r['predicted_yield']:.2%}", f"{r['paper_yield']:.2%}"] for r in summary["yields"]],
    ))
    print(f"{campaign.name}: {wall:.1f} s wall, {si(values['env_steps_per_s'])} env-steps/s, "
          f"{si(values['transitions_per_s'])} transitions/s ({values['vs_single_env_loop']:.0f}x "
          f"the single-env loop's {si(baseline)}), {si(values['episodes_per_s'])} episodes/s; "
          f"ledger {'intact' if report.ok else 'MISMATCH'}; wrote {path}")
    return payload


if __name__ == "__main__":
    main()
