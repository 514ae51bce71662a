"""The filter on moving obstacles, beside the static figures, in one run.

Three parts, each timed interleaved so that every variant sees the same phases of a shared
machine:

* ``dynamic``: ``DualBarrierCBF()`` (the backup gate) on the states of the Toy2D ``dynamic``
  scene (6 obstacle slots, 1-3 of them moving; states reached after 40 filtered steps of
  random nominals), with uniform random and adversarial (full strength at the nearest
  obstacle) nominals, beside the earlier filter on the same input
  (``moving_obstacles="relative"``: no guarantee for moving obstacles) and the 3-D UAV's
  ``dynamic`` states at N = 4096.
* ``static``: the filter on static states (``random_certified_states``: one obstacle, and the
  full set of 8) beside the C kernel of ``BASELINE_REV`` (the commit before the gate, built
  from git into a temporary directory and called as that commit's ``filter_action`` did):
  the static paths must be no slower than they were.
* targets: >= 2 M actions/s at N = 65,536 on 2 threads on ``dynamic`` states (random
  nominals); the static paths at >= 0.95 x the baseline's throughput (run-to-run noise on
  this machine is +-5 %, so "no slower" is checked within it).

Run: ``python benchmarks/bench_moving.py [--quick]``; writes ``benchmarks/results/moving.json``.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (
    BENCH_DIR,
    code_version,
    format_table,
    load1,
    set_threads,
    si,
    thread_counts,
    time_interleaved,
    write_result,
)

from parallelcbf_core.algorithms.nominal import random_actions, toward_nearest_obstacle
from parallelcbf_core.envs import Toy2DAvoidanceVecEnv
from parallelcbf_core.evaluation import POLICIES
from parallelcbf_core.safety import DualBarrierCBF, SafetyWrapper
from parallelcbf_core.safety.qp import FEAS_TOL
from parallelcbf_core.safety.sampling import random_certified_states
from parallelcbf_core.safety.validation import validate_structure
from parallelcbf_core.types import SafetyFilterResult, SafetyState

RESULT_NAME = "moving"
#: The commit before the backup gate: its static kernel is the baseline.
BASELINE_REV = "70c115a"
DYNAMIC_NS = (4096, 65536)
STATIC_NS = (4096, 65536, 1048576)
WARMUP_STEPS = 40
SEED = 0
TARGET_DYNAMIC = 2e6
STATIC_TOLERANCE = 0.95
STATIC_SETS = {"one_obstacle": 1, "full": 8}


def dynamic_states(n: int, dim: int = 2) -> SafetyState:
    """The states ``n`` dynamic episodes reach after ``WARMUP_STEPS`` filtered random steps."""
    if dim == 2:
        env: Any = Toy2DAvoidanceVecEnv(n, scene="dynamic", seed=SEED)
    else:
        from parallelcbf_core.envs.mujoco_uav import MuJoCoUAVVecEnv

        env = MuJoCoUAVVecEnv(n, scene="dynamic", seed=SEED)
    wrapped = SafetyWrapper(env, DualBarrierCBF())
    gen = torch.Generator().manual_seed(SEED + 1)
    obs, _ = wrapped.reset(seed=SEED)
    for _ in range(WARMUP_STEPS):
        obs, *_ = wrapped.step(POLICIES["random"](obs, env.safety_state(), gen))
    state: SafetyState = env.safety_state()
    fields = {name: getattr(state, name) for name in state.__dataclass_fields__}
    return SafetyState(**{k: v.clone() if isinstance(v, torch.Tensor) else v
                          for k, v in fields.items()})


def nominals(state: SafetyState) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(SEED + 2)
    return {"random": random_actions(state, gen), "adversarial": toward_nearest_obstacle(state)}


class BaselineKernel:
    """``BASELINE_REV``'s filter on CPU float32, as its ``DualBarrierCBF.filter_action`` ran
    it: ``validate_structure``, then that commit's own kernel loader (``native/__init__.py``,
    loaded from git under another module name, with its C source beside it: its argument
    handling, thread split and compiled kernel), then its result. The loader builds into its
    own cache entry (keyed by its source)."""

    def __init__(self, rev: str):
        self._dir = tempfile.TemporaryDirectory(prefix="parallelcbf-baseline-")
        package = Path(self._dir.name) / "baseline_native"
        package.mkdir()
        for name in ("__init__.py", "dual_barrier.c"):
            blob = subprocess.run(
                ["git", "show", f"{rev}:parallelcbf_core/safety/native/{name}"],
                cwd=BENCH_DIR, capture_output=True, check=True).stdout
            (package / name).write_bytes(blob)
        spec = importlib.util.spec_from_file_location(
            "parallelcbf_baseline_native", package / "__init__.py")
        assert spec is not None and spec.loader is not None
        self.native = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(self.native)
        if not self.native.available():
            raise RuntimeError(f"the baseline kernel: {self.native.unavailable_reason()}")

    def filter_action(self, observation: object, nominal: torch.Tensor,
                      st: SafetyState) -> SafetyFilterResult:
        validate_structure(nominal, st)
        if not (st.position.device.type == "cpu" and st.position.dtype == torch.float32
                and self.native.supports(st.obstacle_position.shape[1], st.position.shape[1])
                and self.native.available()):  # that commit's _runs_native
            raise ValueError("the baseline runs CPU float32 batches only")
        u = nominal.detach().to(device="cpu", dtype=torch.float32)
        out = self.native.dual_barrier_filter(
            st.position, st.velocity, st.obstacle_position, st.obstacle_velocity,
            st.obstacle_radius, st.obstacle_mask, st.arena_low, st.arena_high, u,
            st.accel_limit, st.dt, 0.25, 2, FEAS_TOL[torch.float32])
        return SafetyFilterResult(action=out.action, nominal_action=nominal,
                                  intervened=out.intervened, fallback=out.fallback,
                                  barriers={"h_hard": out.h_hard, "h_soft": out.h_soft})


def timed(calls: dict[str, Callable[[], object]], n: int) -> dict[str, dict[str, Any]]:
    timings = time_interleaved(calls, warmup=1, rounds=5, per_round=3)
    return {name: {"actions_per_s": n / t.median_s, "us_per_call": t.median_s * 1e6,
                   "timing": t.as_dict()} for name, t in timings.items()}


def measure_dynamic(n: int, threads: int, dim: int = 2) -> list[dict[str, Any]]:
    state = dynamic_states(n, dim)
    moving = int((state.obstacle_mask & (state.obstacle_velocity != 0).any(-1)).any(1).sum())
    gate, relative = DualBarrierCBF(), DualBarrierCBF(moving_obstacles="relative")
    records = []
    for kind, u in nominals(state).items():
        out = gate.filter_action(None, u, state)
        calls = {"gate": functools.partial(gate.filter_action, None, u, state),
                 "relative": functools.partial(relative.filter_action, None, u, state)}
        for variant, figures in timed(calls, n).items():
            records.append({
                "part": "dynamic", "dim": dim, "n": n, "threads": threads, "nominal": kind,
                "variant": variant, **figures,
                "envs_with_moving_obstacles": moving,
                "intervention_fraction": float(out.intervened.float().mean()),
                "fallback_fraction": float(out.fallback.float().mean()),
                "load_average_1min": load1(),
            })
    return records


def measure_static(n: int, threads: int, baseline: BaselineKernel) -> list[dict[str, Any]]:
    records = []
    for name, m in STATIC_SETS.items():
        gen = torch.Generator().manual_seed(SEED + 1000 * m + n)
        chunks = [random_certified_states(min(16384, n - lo), m, generator=gen)
                  for lo in range(0, n, 16384)]
        state = replace(chunks[0], **{f: torch.cat([getattr(c, f) for c in chunks]) for f in (
            "position", "velocity", "obstacle_position", "obstacle_velocity",
            "obstacle_radius", "obstacle_mask")})
        u = random_actions(state, gen)
        ours = DualBarrierCBF()
        same = torch.equal(ours.filter_action(None, u, state).action,
                           baseline.filter_action(None, u, state).action)
        calls = {"current": functools.partial(ours.filter_action, None, u, state),
                 "baseline": functools.partial(baseline.filter_action, None, u, state)}
        figures = timed(calls, n)
        for variant, fig in figures.items():
            records.append({"part": "static", "set": name, "num_obstacles": m, "n": n,
                            "threads": threads, "variant": variant, **fig,
                            "same_actions_as_baseline": same, "load_average_1min": load1()})
        records[-2]["ratio_vs_baseline"] = (figures["current"]["actions_per_s"]
                                            / figures["baseline"]["actions_per_s"])
    return records


def check_targets(cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    checked: list[dict[str, Any]] = []
    hits = [c for c in cases if c["part"] == "dynamic" and c["dim"] == 2 and c["n"] == 65536
            and c["threads"] == 2 and c["variant"] == "gate" and c["nominal"] == "random"]
    value = hits[0]["actions_per_s"] if hits else None
    checked.append({"name": "dynamic_throughput_at_65536_2_threads",
                    "description": ">= 2 M actions/s at N = 65,536 on 2 threads, dynamic states",
                    "threshold": TARGET_DYNAMIC, "value": value,
                    "passed": None if value is None else value >= TARGET_DYNAMIC,
                    "status": _status(value, TARGET_DYNAMIC)})
    ratios = [c["ratio_vs_baseline"] for c in cases if "ratio_vs_baseline" in c]
    worst = min(ratios) if ratios else None
    checked.append({"name": "static_no_slower",
                    "description": f"static paths >= {STATIC_TOLERANCE} x the baseline "
                                   f"({BASELINE_REV}) at every N and thread count",
                    "threshold": STATIC_TOLERANCE, "value": worst,
                    "passed": None if worst is None else worst >= STATIC_TOLERANCE,
                    "status": _status(worst, STATIC_TOLERANCE)})
    return checked


def _status(value: float | None, threshold: float) -> str:
    """The target's status as the other benchmarks write it."""
    if value is None:
        return "not measured"
    return "pass" if value >= threshold else "fail"


def print_cases(cases: list[dict[str, Any]]) -> None:
    rows = []
    for c in cases:
        what = (f"dynamic {c['dim']}-D {c['nominal']}" if c["part"] == "dynamic"
                else f"static {c['set']}")
        ratio = c.get("ratio_vs_baseline")
        rows.append([what, str(c["n"]), str(c["threads"]), c["variant"], si(c["actions_per_s"]),
                     f"{c['us_per_call']:.0f}", "" if ratio is None else f"{ratio:.3f}"])
    print(format_table(["case", "N", "thr", "variant", "actions/s", "us/call", "x baseline"],
                       rows))


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 4096 only, one thread count")
    parser.add_argument("--no-write", action="store_true", help="do not write the JSON")
    args = parser.parse_args(argv)
    code_version()
    started = time.perf_counter()
    baseline = BaselineKernel(BASELINE_REV)
    cases: list[dict[str, Any]] = []
    for threads in thread_counts(args.quick):
        set_threads(threads)
        for n in DYNAMIC_NS[:1] if args.quick else DYNAMIC_NS:
            cases += measure_dynamic(n, threads)
            print(f"[moving {time.perf_counter() - started:6.1f}s] dynamic N={n} "
                  f"thr={threads}", flush=True)
        if not args.quick:
            cases += measure_dynamic(4096, threads, dim=3)
        for n in STATIC_NS[:1] if args.quick else STATIC_NS:
            cases += measure_static(n, threads, baseline)
            print(f"[moving {time.perf_counter() - started:6.1f}s] static N={n} "
                  f"thr={threads}", flush=True)
    payload = {
        "description": __doc__.split("\n\n")[0],
        "quick": bool(args.quick),
        "config": {"dynamic_ns": list(DYNAMIC_NS), "static_ns": list(STATIC_NS),
                   "warmup_steps": WARMUP_STEPS, "seed": SEED, "baseline_rev": BASELINE_REV,
                   "timing": "interleaved: 1 warm-up call each, 5 rounds of 3 calls, median"},
        "cases": cases,
        "targets": check_targets(cases),
        "wall_time_s": time.perf_counter() - started,
    }
    print_cases(cases)
    for t in payload["targets"]:
        state = {True: "PASS", False: "FAIL", None: "NOT MEASURED"}[t["passed"]]
        print(f"  {state:12s} {t['description']}: {t['value']}")
    if not args.no_write:
        print(f"wrote {write_result(RESULT_NAME, payload)}")
    return payload


if __name__ == "__main__":
    main()
