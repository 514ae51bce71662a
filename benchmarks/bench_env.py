"""Environment step throughput: Toy2DAvoidanceVecEnv alone and behind SafetyWrapper + filter.

For each scene, batch size N and torch thread count, one ``step`` of N envs is timed, with
uniform random nominal actions (a pool of pre-drawn batches, cycled, so that drawing them is not
timed). Variants: the bare env, eager and with its per-step functions compiled
(``env_compiled``: ``Toy2DAvoidanceVecEnv(compile=True)``), and ``SafetyWrapper(env, filter)``
with the filter's C kernel (``wrapper_native``, the CPU float32 default; over the compiled env:
``wrapper_native_env_compiled``) or its batched torch path
(``DualBarrierCBF(native=False, compile=False|True)``).
The episode clocks start spread over the 200-step horizon, so that episodes end and are
respawned at every step at the rate of a long-running rollout (the autoreset is timed too).
The variants of one scene, N and thread count are timed interleaved, a few steps each in turn
(each on its own copy of the env), so that the machine's changes of speed reach them alike.
Reported: env-steps/s (N / seconds per step), the episodes ended and, for the wrapper, the
intervention and fallback fractions and the collision count over the measured steps.

Then, side by side in the same process (``public_side_by_side`` in the JSON): the safe step of
the public ``parallelcbf==0.1.1`` package (``public_package.py``: its NumPy vec env and its
``DualBarrierCBF`` called on the env's state before every step, since its ``SafetyWrapper``
cannot wrap its own vec env) against ours, ``SafetyWrapper(Toy2DAvoidanceVecEnv(N),
DualBarrierCBF())`` as constructed by default (the env's step in its C kernel), the same
with ``native=False`` (the eager torch env this default replaced), with ``compile=True``,
and with ``compile=True, native=False`` (the compiled path as it was), at N = 4096 and
65,536 on one thread, interleaved, with the time of each one's first step after
construction. Targets: the default at >= 3x the public package at both N; the compiled path
at >= 0.95x the compiled path as it was (the machine's noise is about +-5 %).

Run: ``python benchmarks/bench_env.py [--quick]``; writes ``benchmarks/results/env.json``.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (
    RESULTS_DIR,
    code_version,
    format_table,
    load1,
    set_threads,
    si,
    thread_counts,
    time_interleaved,
    write_result,
)
from public_package import SafeStep
from public_package import load as load_public

from parallelcbf_core.algorithms.nominal import random_actions
from parallelcbf_core.envs.toy2d import MAX_STEPS, Toy2DAvoidanceVecEnv
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.safety.wrapper import SafetyWrapper

RESULT_NAME = "env"
NS_FULL: tuple[int, ...] = (1024, 4096, 65536)
NS_QUICK: tuple[int, ...] = (1024, 4096)
SCENES: tuple[str, ...] = ("multi", "single")
VARIANTS: tuple[str, ...] = (
    "env_only",
    "env_compiled",
    "wrapper_native",
    "wrapper_native_env_compiled",
    "wrapper_eager",
    "wrapper_compiled",
)
WRAPPER_VARIANTS: tuple[str, ...] = (
    "wrapper_native",
    "wrapper_native_env_compiled",
    "wrapper_eager",
    "wrapper_compiled",
)
ACTION_POOL = 16
WARMUP_STEPS = 3
#: The timed steps of the variants of one (scene, N, threads) are interleaved, this many
#: rounds of TIMED_STEPS // TIMED_ROUNDS steps each: the machine's speed changes over
#: seconds, and interleaved every variant sees the same phases.
TIMED_ROUNDS = 4
#: Untimed steps (safe: through an eager SafetyWrapper) from the reset before any variant is
#: timed: robots spawn at rest, so the first steps would hardly exercise the filter.
BURN_IN_STEPS = 50
TIMED_STEPS = 24
SEED = 0

#: The side-by-side comparison with the public package (one thread, scene ``single``: the
#: default construction)
PUBLIC_NS: tuple[int, ...] = (4096, 65536)
PUBLIC_THREADS = 1
PUBLIC_VARIANTS: tuple[str, ...] = ("public", "ours_default", "ours_torch_eager",
                                    "ours_compiled", "ours_compiled_before")
PUBLIC_TARGET_RATIO = 3.0
COMPILED_TARGET_RATIO = 0.95
PUBLIC_ROUNDS = 10
PUBLIC_PER_ROUND = 4

TARGET_N = 65536
TARGET_STEPS_PER_S = 5e6
#: Published reference numbers (not measured here): a wrapper whose filter lets robots collide,
#: and the bare env, both at N = 4096.
PUBLIC_BASELINE: dict[str, Any] = {
    "n": 4096,
    "wrapper_filter_env_steps_per_s": 1.54e6,
    "wrapper_filter_note": "public baseline filter that collides",
    "env_only_env_steps_per_s": 2.75e6,
}


@dataclass(frozen=True)
class StartState:
    """A burned-in env of one (scene, N) and its action pool; every variant starts from a copy."""

    env: Toy2DAvoidanceVecEnv
    pool: list[torch.Tensor]
    burn_in_s: float


def start_state(n: int, scene: str) -> StartState:
    env = Toy2DAvoidanceVecEnv(n, scene=scene, seed=SEED)
    env.reset(seed=SEED)
    generator = torch.Generator().manual_seed(SEED + n)
    # Episode clocks spread over the horizon, as in a long-running rollout: about N / 200
    # episodes time out (and are respawned) at every step, on top of those that end otherwise.
    env.world.t = torch.randint(0, MAX_STEPS, (n,), generator=generator, dtype=env.world.t.dtype)
    pool = [random_actions(env.safety_state(), generator) for _ in range(ACTION_POOL)]
    wrapper: Any = SafetyWrapper(env, DualBarrierCBF())  # the vector-env flavour
    start = time.perf_counter()
    for k in range(BURN_IN_STEPS):
        wrapper.step(pool[k % ACTION_POOL])
    return StartState(env, pool, time.perf_counter() - start)


def make_env(variant: str, start: StartState) -> Any:
    env = copy.deepcopy(start.env)
    env.world.set_compiled(variant in ("env_compiled", "wrapper_native_env_compiled"))
    if variant in ("env_only", "env_compiled"):
        return env
    if variant in ("wrapper_native", "wrapper_native_env_compiled"):
        return SafetyWrapper(env, DualBarrierCBF(native=True))
    return SafetyWrapper(env, DualBarrierCBF(native=False, compile=variant == "wrapper_compiled"))


def measure(variants: Sequence[str], start: StartState, threads: int) -> list[dict[str, Any]]:
    """Time every variant on its own copy of ``start``, interleaved; one record each."""
    n, scene = start.env.num_envs, start.env.scene
    envs = {variant: make_env(variant, start) for variant in variants}
    before = {variant: env.safety_metrics() for variant, env in envs.items()}

    def stepper(env: Any) -> Callable[[], None]:
        # Continue the burn-in's action sequence: with a fixed step count every variant of a
        # (scene, N) follows the same trajectory, so the intervention fractions are
        # comparable (the actions and seeds are the same too).
        offset = BURN_IN_STEPS % ACTION_POOL
        actions = itertools.cycle(start.pool[offset:] + start.pool[:offset])

        def step() -> None:
            env.step(next(actions))

        return step

    timings = time_interleaved(
        {variant: stepper(env) for variant, env in envs.items()},
        warmup=WARMUP_STEPS,
        rounds=TIMED_ROUNDS,
        per_round=TIMED_STEPS // TIMED_ROUNDS,
    )
    records = []
    for variant, env in envs.items():
        timing, after, first = timings[variant], env.safety_metrics(), before[variant]
        record: dict[str, Any] = {
            "scene": scene,
            "n": n,
            "threads": threads,
            "variant": variant,
            "seconds_per_step": timing.median_s,
            "us_per_step": timing.median_s * 1e6,
            "env_steps_per_s": n / timing.median_s,
            "steps_run": WARMUP_STEPS + timing.repeats,
            "episodes_ended": after["episodes"] - first["episodes"],
            "collisions": after["collision"] - first["collision"],
            "out_of_arena": after["out_of_arena"] - first["out_of_arena"],
            "timing": timing.as_dict(),
            "load_average_1min": load1(),
        }
        if variant in WRAPPER_VARIANTS:
            filtered = after["filter_calls"] - first["filter_calls"]
            record["intervention_fraction"] = (
                after["interventions"] - first["interventions"]
            ) / max(filtered, 1.0)
            record["fallback_fraction"] = (after["fallbacks"] - first["fallbacks"]) / max(
                filtered, 1.0
            )
        records.append(record)
    return records


def _ours(variant: str, n: int) -> tuple[Any, float]:
    """Our safe step for ``variant``, burned in like ``start_state`` (clocks spread over the
    horizon, then ``BURN_IN_STEPS`` steps), and the seconds its first step took."""
    options = {"ours_default": {}, "ours_torch_eager": {"native": False},
               "ours_compiled": {"compile": True},
               "ours_compiled_before": {"compile": True, "native": False}}[variant]
    env = Toy2DAvoidanceVecEnv(n, seed=SEED, **options)
    env.reset(seed=SEED)
    generator = torch.Generator().manual_seed(SEED + n)
    env.world.t = torch.randint(0, MAX_STEPS, (n,), generator=generator, dtype=env.world.t.dtype)
    wrapper: Any = SafetyWrapper(env, DualBarrierCBF())
    start = time.perf_counter()
    wrapper.step(torch.zeros(n, 2))
    first = time.perf_counter() - start
    for _ in range(BURN_IN_STEPS):
        wrapper.step(random_actions(env.safety_state(), generator))
    return wrapper, first


def public_side_by_side(ns: Sequence[int], started: float) -> dict[str, Any]:
    """The public package's safe step and ours, interleaved, one thread (module doc)."""
    package = load_public()
    cases: list[dict[str, Any]] = []
    previous = set_threads(PUBLIC_THREADS)
    try:
        for n in ns:
            generator = torch.Generator().manual_seed(SEED + 7 * n)
            pool = [torch.rand(n, 2, generator=generator) * 2 - 1 for _ in range(ACTION_POOL)]
            steppers: dict[str, Callable[[], None]] = {}
            first: dict[str, float] = {}
            for variant in PUBLIC_VARIANTS:
                actions = itertools.cycle(pool)
                if variant == "public":
                    start = time.perf_counter()
                    public = SafeStep(n)
                    public.step(pool[0])
                    first[variant] = time.perf_counter() - start

                    def step(public: SafeStep = public, actions: Any = actions) -> None:
                        public.step(next(actions))
                else:
                    wrapper, first[variant] = _ours(variant, n)

                    def step(wrapper: Any = wrapper, actions: Any = actions) -> None:
                        wrapper.step(next(actions))
                steppers[variant] = step
            timings = time_interleaved(steppers, warmup=WARMUP_STEPS, rounds=PUBLIC_ROUNDS,
                                       per_round=PUBLIC_PER_ROUND)
            public_rate = n / timings["public"].median_s
            for variant, timing in timings.items():
                rate = n / timing.median_s
                cases.append({
                    "n": n, "threads": PUBLIC_THREADS, "variant": variant,
                    "env_steps_per_s": rate, "us_per_step": timing.median_s * 1e6,
                    "ratio_vs_public": rate / public_rate,
                    "first_step_s": first[variant], "timing": timing.as_dict(),
                    "load_average_1min": load1(),
                })
                log(started, f"public side by side N={n:<6d} {variant:20s} "
                    f"{si(rate, ' steps/s'):>14s} {rate / public_rate:5.2f}x public, "
                    f"first step {first[variant]:.3f} s")
    finally:
        set_threads(previous)
    return {
        "package": package,
        "how": (
            "public: its Toy2DAvoidanceVecEnv(num_envs=N) (NumPy, one obstacle) and its "
            "DualBarrierCBF().filter_action called on a SafetyState built from the env's "
            "arrays (torch.from_numpy, zero-copy) before every step; its SafetyWrapper cannot "
            "wrap its own vec env. ours: SafetyWrapper(Toy2DAvoidanceVecEnv(N, **options), "
            "DualBarrierCBF()), scene single, episode clocks spread over the horizon and "
            f"{BURN_IN_STEPS} steps of burn-in; uniform random nominal actions from a pool "
            f"of {ACTION_POOL} batches shared by all; {WARMUP_STEPS} warm-up steps each, then "
            f"the median of {PUBLIC_ROUNDS} interleaved rounds of {PUBLIC_PER_ROUND} steps; "
            f"{PUBLIC_THREADS} torch thread"
        ),
        "variants": {
            "public": "parallelcbf==0.1.1 safe step",
            "ours_default": "Toy2DAvoidanceVecEnv(N) as constructed by default (C kernel)",
            "ours_torch_eager": "native=False: the eager torch env (the default before)",
            "ours_compiled": "compile=True (compiled physics and observation, respawns in "
                             "the C kernel)",
            "ours_compiled_before": "compile=True, native=False: the compiled path before",
        },
        "cases": cases,
    }


def public_targets(side: dict[str, Any] | None) -> list[dict[str, Any]]:
    """The default's ratio to the public package at each N; the compiled path against the
    compiled path as it was."""
    if side is None:
        return []
    by = {(c["n"], c["variant"]): c for c in side["cases"]}
    checked = []
    for n in sorted({c["n"] for c in side["cases"]}):
        ratio = by[(n, "ours_default")]["ratio_vs_public"]
        checked.append({
            "name": f"default_safe_step_vs_public_at_{n}", "n": n, "threads": PUBLIC_THREADS,
            "metric": "ratio_vs_public", "op": ">=", "threshold": PUBLIC_TARGET_RATIO,
            "value": ratio, "passed": ratio >= PUBLIC_TARGET_RATIO,
            "status": "pass" if ratio >= PUBLIC_TARGET_RATIO else "fail",
            "description": (f"default SafetyWrapper(Toy2DAvoidanceVecEnv({n}), DualBarrierCBF())"
                            f" >= {PUBLIC_TARGET_RATIO:g}x parallelcbf 0.1.1's safe step, "
                            "1 thread"),
        })
        compiled = (by[(n, "ours_compiled")]["env_steps_per_s"]
                    / by[(n, "ours_compiled_before")]["env_steps_per_s"])
        checked.append({
            "name": f"compiled_no_slower_at_{n}", "n": n, "threads": PUBLIC_THREADS,
            "metric": "compiled / compiled_before", "op": ">=",
            "threshold": COMPILED_TARGET_RATIO, "value": compiled,
            "passed": compiled >= COMPILED_TARGET_RATIO,
            "status": "pass" if compiled >= COMPILED_TARGET_RATIO else "fail",
            "description": f"compile=True at >= {COMPILED_TARGET_RATIO:g}x the compiled path "
                           "before the kernel (compile=True, native=False)",
        })
    return checked


def check_targets(cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per scene: the best wrapper case (any thread count) at ``TARGET_N``."""
    checked = []
    for scene in sorted({c["scene"] for c in cases}, key=SCENES.index):
        candidates = [
            c
            for c in cases
            if c["scene"] == scene and c["n"] == TARGET_N and c["variant"] in WRAPPER_VARIANTS
        ]
        entry: dict[str, Any] = {
            "name": f"wrapper_filter_throughput_{scene}_at_{TARGET_N}",
            "scene": scene,
            "n": TARGET_N,
            "metric": "env_steps_per_s",
            "op": ">=",
            "threshold": TARGET_STEPS_PER_S,
            "description": f"wrapper+filter >= 5 M env-steps/s at N = {TARGET_N:,} ({scene})",
        }
        if not candidates:
            entry.update(status="not_measured", passed=None, value=None)
        else:
            best = max(candidates, key=lambda c: c["env_steps_per_s"])
            passed = best["env_steps_per_s"] >= TARGET_STEPS_PER_S
            entry.update(
                status="pass" if passed else "fail",
                passed=passed,
                value=best["env_steps_per_s"],
                best_variant=best["variant"],
                best_threads=best["threads"],
                all_values={
                    f"{c['variant']}@{c['threads']}t": c["env_steps_per_s"] for c in candidates
                },
            )
        checked.append(entry)
    return checked


def baseline_comparison(cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Measured throughput at the public baseline's N over the public numbers (reference only:
    a different machine)."""
    out = []
    for c in cases:
        if c["n"] != PUBLIC_BASELINE["n"]:
            continue
        key = (
            "env_only_env_steps_per_s"
            if c["variant"] in ("env_only", "env_compiled")
            else "wrapper_filter_env_steps_per_s"
        )
        out.append(
            {
                "scene": c["scene"],
                "threads": c["threads"],
                "variant": c["variant"],
                "env_steps_per_s": c["env_steps_per_s"],
                "public_baseline": PUBLIC_BASELINE[key],
                "ratio_vs_public": c["env_steps_per_s"] / PUBLIC_BASELINE[key],
            }
        )
    return out


def print_cases(cases: list[dict[str, Any]]) -> None:
    headers = [
        "scene",
        "N",
        "thr",
        "variant",
        "steps/s",
        "us/step",
        "interv",
        "fallback",
        "collisions",
    ]
    order = {v: i for i, v in enumerate(VARIANTS)}
    rows = []
    for c in sorted(
        cases, key=lambda c: (SCENES.index(c["scene"]), c["n"], c["threads"], order[c["variant"]])
    ):
        interv = c.get("intervention_fraction")
        fallback = c.get("fallback_fraction")
        rows.append(
            [
                c["scene"],
                str(c["n"]),
                str(c["threads"]),
                c["variant"],
                si(c["env_steps_per_s"]),
                f"{c['us_per_step']:.1f}",
                "-" if interv is None else f"{interv:.3f}",
                "-" if fallback is None else f"{fallback:.4f}",
                f"{c['collisions']:.0f}",
            ]
        )
    print(format_table(headers, rows))


def build_payload(
    args: argparse.Namespace,
    ns: tuple[int, ...],
    thread_list: tuple[int, ...],
    cases: list[dict[str, Any]],
    started: float,
    complete: bool,
    side: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON document; ``complete=False`` for the partial results written along the way."""
    payload: dict[str, Any] = {
        "description": (
            "Toy2DAvoidanceVecEnv.step throughput, alone and behind SafetyWrapper with "
            "DualBarrierCBF, uniform random nominal actions, CPU."
        ),
        "quick": bool(args.quick),
        "complete": complete,
        "config": {
            "ns": list(ns),
            "threads": list(thread_list),
            "variants": list(args.variants),
            "scenes": list(args.scenes),
            "seed": SEED,
            "action_pool": ACTION_POOL,
            "burn_in": (
                f"{BURN_IN_STEPS} untimed steps through an eager SafetyWrapper after "
                "reset(seed) with the episode clocks spread uniformly over the 200-step "
                "horizon (so about N/200 episodes end and respawn at every step, as in a "
                "long-running rollout), once per (scene, N); each case starts from a deep "
                "copy of that env and continues the same action sequence"
            ),
            "timing": (
                f"{WARMUP_STEPS} warm-up steps per case, then the median of "
                f"{TIMED_STEPS} timed steps (a fixed count, so that all variants of a "
                f"scene and N follow the same trajectory), taken in {TIMED_ROUNDS} rounds "
                f"of {TIMED_STEPS // TIMED_ROUNDS} steps per variant, the variants of a "
                "scene, N and thread count interleaved"
            ),
        },
        "public_baseline": PUBLIC_BASELINE,
        "public_baseline_comparison": baseline_comparison(cases),
        "public_side_by_side": side,
        "cases": cases,
        "targets": check_targets(cases) + public_targets(side),
        "wall_time_s": time.perf_counter() - started,
    }
    return payload


def merged_public_only(payload: dict[str, Any]) -> dict[str, Any]:
    """A ``--public-only`` run's document: the earlier ``env.json``'s per-scene cases, their
    config and targets kept (``cases_from`` names the run they came from), the side-by-side
    comparison and its targets this run's."""
    path = RESULTS_DIR / f"{RESULT_NAME}.json"
    try:
        earlier = json.loads(path.read_text())
    except (OSError, ValueError):
        return payload
    cases = earlier.get("cases") or []
    if not cases:
        return payload
    side = payload["public_side_by_side"]
    return {
        **payload,
        "config": earlier.get("config", payload["config"]),
        "quick": earlier.get("quick", payload["quick"]),
        "cases": cases,
        "cases_from": earlier.get("cases_from") or {
            "timestamp": earlier.get("timestamp"), "code": earlier.get("code")},
        "public_baseline_comparison": baseline_comparison(cases),
        "targets": check_targets(cases) + public_targets(side),
    }


def log(started: float, message: str) -> None:
    print(f"[env {time.perf_counter() - started:6.1f}s] {message}", flush=True)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"only N in {NS_QUICK} with one thread count (smoke test)",
    )
    parser.add_argument("--ns", type=int, nargs="+", help="override the batch sizes")
    parser.add_argument("--threads", type=int, nargs="+", help="override the thread counts")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES))
    parser.add_argument("--no-write", action="store_true", help="do not write the JSON")
    parser.add_argument("--public-only", action="store_true",
                        help="only the side-by-side comparison with the public package (the "
                             "earlier env.json's per-scene cases are kept)")
    parser.add_argument("--no-public", action="store_true",
                        help="skip the side-by-side comparison with the public package")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    code_version()  # pin down the code measured before anything else can change it
    ns = tuple(args.ns) if args.ns else (NS_QUICK if args.quick else NS_FULL)
    thread_list = tuple(args.threads) if args.threads else thread_counts(args.quick)
    started = time.perf_counter()
    cases: list[dict[str, Any]] = []
    starts: dict[tuple[str, int], StartState] = {}
    for threads in () if args.public_only else thread_list:
        set_threads(threads)
        for scene in args.scenes:
            for n in ns:
                if (scene, n) not in starts:
                    starts[(scene, n)] = start_state(n, scene)
                    log(
                        started,
                        f"burn-in {scene} N={n}: {BURN_IN_STEPS} steps, "
                        f"{starts[(scene, n)].burn_in_s:.2f} s",
                    )
                for record in measure(args.variants, starts[(scene, n)], threads):
                    cases.append(record)
                    variant = record["variant"]
                    extra = ""
                    if "intervention_fraction" in record:
                        extra = (
                            f" interv={record['intervention_fraction']:.3f}"
                            f" fallback={record['fallback_fraction']:.4f}"
                        )
                    log(
                        started,
                        f"{scene:6s} N={n:<6d} thr={threads} {variant:16s} "
                        f"{si(record['env_steps_per_s'], ' steps/s'):>14s} "
                        f"collisions={record['collisions']:.0f}{extra} "
                        f"load={record['load_average_1min']}",
                    )
                if not args.no_write:  # partial results, in case the run is cut short
                    write_result(
                        RESULT_NAME,
                        build_payload(args, ns, thread_list, cases, started, complete=False),
                    )
    side = None if args.no_public else public_side_by_side(
        tuple(args.ns) if args.ns and args.public_only else PUBLIC_NS, started)
    payload = build_payload(args, ns, thread_list, cases, started, complete=True, side=side)
    if args.public_only:
        payload = merged_public_only(payload)
    targets = payload["targets"]
    print()
    print_cases(cases)
    print("\nTargets:")
    for t in targets:
        shown = "-" if t["value"] is None else si(t["value"])
        where = (f" [{t['best_variant']}, {t['best_threads']} thr]"
                 if t["value"] is not None and "best_variant" in t else "")
        print(f"  {t['status'].upper():12s} {t['description']}: {shown}{where}")
    if not args.no_write:
        path = write_result(RESULT_NAME, payload)
        log(started, f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
