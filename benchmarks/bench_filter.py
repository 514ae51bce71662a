"""Safety-filter throughput: batched torch DualBarrierCBF vs per-env OSQP.

For each constraint set (one obstacle, or the full set of 8 obstacles; the 4 arena walls are
always present), each batch size N and each torch thread count, one filter call on N certified
states (``random_certified_states``, about half of them at the safety boundary) with uniform
random nominal actions is timed. Reported: actions/s (N / seconds per call), microseconds per
call, the intervention and fallback fractions, and the ratio against the per-env OSQP loop.

Run: ``python benchmarks/bench_filter.py [--quick]``; writes ``benchmarks/results/filter.json``.
"""

from __future__ import annotations

import argparse
import functools
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import (
    code_version,
    format_table,
    load1,
    set_threads,
    si,
    thread_counts,
    time_call,
    time_interleaved,
    write_result,
)

from parallelcbf_core.algorithms.nominal import random_actions
from parallelcbf_core.safety.dual_barrier import DualBarrierCBF
from parallelcbf_core.safety.sampling import random_certified_states
from parallelcbf_core.types import SafetyFilterResult, SafetyState

RESULT_NAME = "filter"
NS_FULL: tuple[int, ...] = (1, 256, 4096, 65536, 1048576)
NS_QUICK: tuple[int, ...] = (1, 256, 4096)
#: The per-env OSQP loop is timed only up to here; its throughput is flat in N beyond.
OSQP_NS: tuple[int, ...] = (1, 256, 4096)
OSQP_BASIS_N = 4096
CONSTRAINT_SETS: dict[str, int] = {"one_obstacle": 1, "full": 8}
NUM_WALLS = 4  # 2 per axis in 2-D, always present
VARIANTS: tuple[str, ...] = ("native", "torch_eager", "torch_compiled", "osqp")
#: The torch backend's implementations: the C kernel (its CPU float32 default) and the
#: batched torch ops, eager and compiled.
TORCH_VARIANTS: tuple[str, ...] = ("native", "torch_eager", "torch_compiled")
#: ``random_certified_states`` is called in chunks of at most this many envs (one seeded
#: generator throughout): the same distribution, and it keeps the sampler's temporaries small.
GEN_CHUNK = 16384
SEED = 0
#: The per-env fields of ``SafetyState`` (the arena bounds and constants are shared).
BATCH_FIELDS: tuple[str, ...] = (
    "position",
    "velocity",
    "obstacle_position",
    "obstacle_velocity",
    "obstacle_radius",
    "obstacle_mask",
)
#: The outcome split (``outcome_split``) is measured for this set at the largest N run.
SPLIT_SET = "one_obstacle"
SPLIT_TARGET = "one_obstacle_throughput_at_1M"

TARGETS: tuple[dict[str, Any], ...] = (
    {
        "name": "one_obstacle_throughput_at_1M",
        "constraint_set": "one_obstacle",
        "n": 1048576,
        "metric": "actions_per_s",
        "op": ">=",
        "threshold": 30e6,
        "description": "one obstacle: >= 30 M actions/s at N = 1,048,576",
    },
    {
        "name": "one_obstacle_latency_at_1",
        "constraint_set": "one_obstacle",
        "n": 1,
        "metric": "us_per_call",
        "op": "<=",
        "threshold": 100.0,
        "description": "one obstacle: <= 100 us per call at N = 1",
    },
    {
        "name": "full_throughput_at_65536",
        "constraint_set": "full",
        "n": 65536,
        "metric": "actions_per_s",
        "op": ">=",
        "threshold": 3e6,
        "description": "full set: >= 3 M env-filters/s at N = 65,536",
    },
    {
        "name": "full_speedup_vs_osqp_at_65536",
        "constraint_set": "full",
        "n": 65536,
        "metric": "ratio_vs_osqp",
        "op": ">=",
        "threshold": 300.0,
        "description": "full set: >= 300x the per-env OSQP loop at N = 65,536",
    },
)


@dataclass(frozen=True)
class Workload:
    """One (constraint set, N) input: certified states and uniform random nominal actions."""

    constraint_set: str
    num_obstacles: int
    n: int
    state: SafetyState
    nominal: torch.Tensor
    generation_s: float


def certified_states(n: int, m: int, generator: torch.Generator) -> SafetyState:
    """``random_certified_states(n, m)`` drawn in chunks of ``GEN_CHUNK`` and concatenated."""
    if n <= GEN_CHUNK:
        return random_certified_states(n, m, generator=generator, dtype=torch.float32)
    parts = [
        random_certified_states(
            min(GEN_CHUNK, n - start), m, generator=generator, dtype=torch.float32
        )
        for start in range(0, n, GEN_CHUNK)
    ]
    first = parts[0]
    batched = {name: torch.cat([getattr(p, name) for p in parts]) for name in BATCH_FIELDS}
    return SafetyState(
        **batched,
        arena_low=first.arena_low,
        arena_high=first.arena_high,
        accel_limit=first.accel_limit,
        dt=first.dt,
    )


def tiled(
    state: SafetyState, nominal: torch.Tensor, envs: torch.Tensor, n: int
) -> tuple[SafetyState, torch.Tensor]:
    """The envs ``envs`` (indices) repeated in order up to ``n`` envs, as fresh contiguous
    copies: a batch of N that holds only those envs' states and nominal actions."""
    take = envs[torch.arange(n) % envs.numel()]
    batched = {name: getattr(state, name)[take] for name in BATCH_FIELDS}
    return (
        SafetyState(
            **batched,
            arena_low=state.arena_low,
            arena_high=state.arena_high,
            accel_limit=state.accel_limit,
            dt=state.dt,
        ),
        nominal[take],
    )


def make_workload(constraint_set: str, n: int) -> Workload:
    m = CONSTRAINT_SETS[constraint_set]
    generator = torch.Generator().manual_seed(SEED + 1000 * m + n)
    start = time.perf_counter()
    state = certified_states(n, m, generator)
    nominal = random_actions(state, generator)
    return Workload(constraint_set, m, n, state, nominal, time.perf_counter() - start)


def make_filter(variant: str) -> DualBarrierCBF:
    if variant == "native":  # the default on CPU float32: the C kernel, per env
        return DualBarrierCBF(backend="torch", native=True)
    if variant == "torch_eager":
        return DualBarrierCBF(backend="torch", native=False)
    if variant == "torch_compiled":  # the full-batch pass fused by torch.compile
        return DualBarrierCBF(backend="torch", native=False, compile=True)
    if variant == "osqp":
        return DualBarrierCBF(backend="osqp")
    raise ValueError(f"unknown variant {variant!r}")


def measure(
    workload: Workload, variant: str, flt: DualBarrierCBF, threads: int
) -> tuple[dict[str, Any], SafetyFilterResult]:
    """Time ``flt`` on ``workload``; returns the case record and the last filter result."""
    state, nominal = workload.state, workload.nominal
    last: list[Any] = []

    def call() -> None:
        last[:] = [flt.filter_action(None, nominal, state)]

    timing = time_call(call, warmup=1, min_time_s=0.5, max_repeats=50)
    result = last[0]
    n = workload.n
    record: dict[str, Any] = {
        "constraint_set": workload.constraint_set,
        "num_obstacles": workload.num_obstacles,
        "num_walls": NUM_WALLS,
        "n": n,
        "threads": threads,
        "variant": variant,
        "seconds_per_call": timing.median_s,
        "us_per_call": timing.median_s * 1e6,
        "actions_per_s": n / timing.median_s,
        "intervention_fraction": float(result.intervened.float().mean()),
        "fallback_fraction": float(result.fallback.float().mean()),
        "timing": timing.as_dict(),
        "load_average_1min": load1(),
    }
    return record, result


def outcome_split(workload: Workload, threads: int) -> dict[str, Any] | None:
    """Where the kernel's time goes: the envs it executes unchanged (accepted by the nominal
    check, done across SIMD lanes) and the envs it corrects (QP, exact check, maybe more
    passes or braking), each tiled to a batch of N, timed interleaved with the whole batch.

    With ``f`` the corrected fraction, the whole batch takes ``(1 - f) / unchanged + f /
    corrected`` seconds per env (``mix_predicted``); ``corrected_needed_for_target`` is the
    corrected-env throughput at which the whole batch would reach the 30 M target (None
    where the unchanged envs alone are too slow for it). None when the batch has no env of
    one of the two kinds (at N = 1, say): there is nothing to split.
    """
    flt = make_filter("native")
    state, nominal, n = workload.state, workload.nominal, workload.n
    corrected = flt.filter_action(None, nominal, state).intervened
    fraction = float(corrected.float().mean())
    if not 0.0 < fraction < 1.0:
        return None
    batches = {
        "all": (state, nominal),
        "unchanged": tiled(state, nominal, (~corrected).nonzero().squeeze(1), n),
        "corrected": tiled(state, nominal, corrected.nonzero().squeeze(1), n),
    }
    calls = {
        name: functools.partial(flt.filter_action, None, batch_nominal, batch_state)
        for name, (batch_state, batch_nominal) in batches.items()
    }
    timings = time_interleaved(calls, warmup=1, rounds=5, per_round=3)
    rate = {name: n / timing.median_s for name, timing in timings.items()}
    target = next(t["threshold"] for t in TARGETS if t["name"] == SPLIT_TARGET)
    budget = 1.0 / target - (1.0 - fraction) / rate["unchanged"]
    return {
        "constraint_set": workload.constraint_set,
        "n": n,
        "threads": threads,
        "corrected_fraction": fraction,
        "actions_per_s": rate,
        "intervention_fraction": {
            name: float(flt.filter_action(None, u, s).intervened.float().mean())
            for name, (s, u) in batches.items()
        },
        "mix_predicted_actions_per_s": 1.0
        / ((1.0 - fraction) / rate["unchanged"] + fraction / rate["corrected"]),
        "target_actions_per_s": target,
        "corrected_needed_for_target": fraction / budget if budget > 0 else None,
        "timing": {name: timing.as_dict() for name, timing in timings.items()},
    }


def agreement_with_osqp(ours: SafetyFilterResult, osqp: SafetyFilterResult) -> dict[str, Any]:
    """How far the torch filter's actions are from the OSQP backend's on the same input."""
    both_qp = ~ours.fallback & ~osqp.fallback
    diff = (ours.action - osqp.action).abs().amax(-1)
    return {
        "max_abs_action_diff_vs_osqp": float(diff.max()),
        "max_abs_action_diff_vs_osqp_no_fallback": (
            float(diff[both_qp].max()) if bool(both_qp.any()) else 0.0
        ),
        "fallback_disagreements_vs_osqp": int((ours.fallback != osqp.fallback).sum()),
    }


def add_osqp_ratios(cases: list[dict[str, Any]]) -> None:
    """``ratio_vs_osqp`` = torch actions/s over OSQP actions/s (same set and thread count):
    OSQP at the same N where it was timed, else OSQP at ``OSQP_BASIS_N``."""
    osqp = {
        (c["constraint_set"], c["threads"], c["n"]): c["actions_per_s"]
        for c in cases
        if c["variant"] == "osqp"
    }
    for c in cases:
        if c["variant"] == "osqp":
            continue
        key = (c["constraint_set"], c["threads"])
        if (*key, c["n"]) in osqp:
            base, basis = osqp[(*key, c["n"])], "osqp measured at the same N"
        elif (*key, OSQP_BASIS_N) in osqp and c["n"] > OSQP_BASIS_N:
            base = osqp[(*key, OSQP_BASIS_N)]
            basis = (
                f"osqp throughput measured at N={OSQP_BASIS_N} (per-env loop: its throughput "
                f"is flat in N, so it is not timed beyond N={OSQP_BASIS_N})"
            )
        else:
            c["osqp_actions_per_s"] = c["ratio_vs_osqp"] = c["osqp_ratio_basis"] = None
            continue
        c["osqp_actions_per_s"] = base
        c["ratio_vs_osqp"] = c["actions_per_s"] / base
        c["osqp_ratio_basis"] = basis


def check_targets(cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each target against the best torch case (any thread count) at its N."""
    checked = []
    for target in TARGETS:
        metric, op = target["metric"], target["op"]
        candidates = [
            c
            for c in cases
            if c["variant"] in TORCH_VARIANTS
            and c["constraint_set"] == target["constraint_set"]
            and c["n"] == target["n"]
            and c.get(metric) is not None
        ]
        entry = dict(target)
        if not candidates:
            entry.update(status="not_measured", passed=None, value=None)
        else:
            pick = min if op == "<=" else max
            best = pick(candidates, key=lambda c: c[metric])
            value = best[metric]
            passed = value <= target["threshold"] if op == "<=" else value >= target["threshold"]
            entry.update(
                status="pass" if passed else "fail",
                passed=passed,
                value=value,
                best_variant=best["variant"],
                best_threads=best["threads"],
                all_values={f"{c['variant']}@{c['threads']}t": c[metric] for c in candidates},
            )
        checked.append(entry)
    return checked


def print_cases(cases: list[dict[str, Any]]) -> None:
    headers = ["set", "N", "thr", "variant", "actions/s", "us/call", "x osqp", "interv", "fallback"]
    rows = []
    order = {v: i for i, v in enumerate(VARIANTS)}
    for c in sorted(
        cases,
        key=lambda c: (
            c["constraint_set"] != "one_obstacle",
            c["n"],
            c["threads"],
            order[c["variant"]],
        ),
    ):
        ratio = c.get("ratio_vs_osqp")
        basis = c.get("osqp_ratio_basis") or ""
        mark = "*" if basis.startswith("osqp throughput measured at N=") else ""
        rows.append(
            [
                c["constraint_set"],
                str(c["n"]),
                str(c["threads"]),
                c["variant"],
                si(c["actions_per_s"]),
                f"{c['us_per_call']:.1f}",
                "-" if ratio is None else f"{ratio:.1f}{mark}",
                f"{c['intervention_fraction']:.3f}",
                f"{c['fallback_fraction']:.4f}",
            ]
        )
    print(format_table(headers, rows))
    print(f"(* ratio against the OSQP throughput measured at N={OSQP_BASIS_N})")


def print_targets(targets: list[dict[str, Any]]) -> None:
    for t in targets:
        value = t["value"]
        shown = (
            "-"
            if value is None
            else (f"{value:.1f}" if t["metric"] != "actions_per_s" else si(value))
        )
        where = f" [{t['best_variant']}, {t['best_threads']} thr]" if value is not None else ""
        print(f"  {t['status'].upper():12s} {t['description']}: {shown}{where}")


def print_splits(splits: list[dict[str, Any]]) -> None:
    print(f"\nOutcome split ({SPLIT_SET}, N={splits[0]['n']}, the C kernel):")
    headers = ["thr", "corrected", "all", "unchanged", "corrected", "mix", "needed for 30 M"]
    rows = []
    for s in splits:
        rate, needed = s["actions_per_s"], s["corrected_needed_for_target"]
        rows.append(
            [
                str(s["threads"]),
                f"{s['corrected_fraction']:.3f}",
                si(rate["all"]),
                si(rate["unchanged"]),
                si(rate["corrected"]),
                si(s["mix_predicted_actions_per_s"]),
                "unreachable" if needed is None else si(needed),
            ]
        )
    print(format_table(headers, rows))
    print(
        "(actions/s; 'needed': the corrected envs' throughput at which the whole batch "
        "would reach the target)"
    )


def build_payload(
    args: argparse.Namespace,
    ns: tuple[int, ...],
    thread_list: tuple[int, ...],
    workloads: dict[tuple[str, int], Workload],
    cases: list[dict[str, Any]],
    splits: list[dict[str, Any]],
    started: float,
    complete: bool,
) -> dict[str, Any]:
    """The JSON document; ``complete=False`` for the partial results written along the way."""
    add_osqp_ratios(cases)
    targets = check_targets(cases)
    payload: dict[str, Any] = {
        "description": (
            "DualBarrierCBF.filter_action throughput on random certified states "
            "(random_certified_states, ~half at the safety boundary) with uniform random "
            "nominal actions (random_actions), float32, CPU."
        ),
        "quick": bool(args.quick),
        "complete": complete,
        "config": {
            "ns": list(ns),
            "threads": list(thread_list),
            "variants": list(args.variants),
            "constraint_sets": {
                s: {"obstacles": CONSTRAINT_SETS[s], "walls": NUM_WALLS} for s in args.sets
            },
            "osqp_ns": list(OSQP_NS),
            "osqp_ratio_basis_n": OSQP_BASIS_N,
            "dtype": "float32",
            "filter": {"gamma": 0.25, "refinements": 2},
            "seed": SEED,
            "state_generation": (
                f"random_certified_states in chunks of {GEN_CHUNK} envs from one seeded "
                "generator, once per (set, N), reused across variants and thread counts"
            ),
            "timing": (
                "1 warm-up call per case, then the median of >= 1 timed calls "
                "totalling >= 0.5 s (at most 50)"
            ),
            "osqp_note": (
                "OSQP is warm-started per env slot; repeated calls on the same "
                "input favour the baseline"
            ),
        },
        "osqp_ratio_basis": (
            f"ratio_vs_osqp uses OSQP at the same N for N in {list(OSQP_NS)}; for larger N "
            f"it uses the OSQP throughput measured at N={OSQP_BASIS_N} (the per-env loop's "
            "throughput is flat in N)"
        ),
        "state_generation_s": {f"{s}@{n}": w.generation_s for (s, n), w in workloads.items()},
        "cases": cases,
        "targets": targets,
        "targets_note": (
            "each target is checked against the best torch case (any thread count) at its N; "
            "all cases are recorded"
        ),
        "outcome_split": splits,
        "outcome_split_note": (
            f"{SPLIT_SET} at the largest N, the C kernel: the envs it executes unchanged and "
            "the envs it corrects, each tiled to a batch of N, timed interleaved with the "
            "whole batch (5 rounds of 3 calls each)"
        ),
        "wall_time_s": time.perf_counter() - started,
    }
    return payload


def log(started: float, message: str) -> None:
    print(f"[filter {time.perf_counter() - started:6.1f}s] {message}", flush=True)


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
    parser.add_argument(
        "--sets", nargs="+", choices=list(CONSTRAINT_SETS), default=list(CONSTRAINT_SETS)
    )
    parser.add_argument("--no-write", action="store_true", help="do not write the JSON")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    code_version()  # pin down the code measured before anything else can change it
    ns = tuple(args.ns) if args.ns else (NS_QUICK if args.quick else NS_FULL)
    thread_list = tuple(args.threads) if args.threads else thread_counts(args.quick)
    started = time.perf_counter()
    workloads: dict[tuple[str, int], Workload] = {}
    cases: list[dict[str, Any]] = []

    for threads in thread_list:
        set_threads(threads)
        filters = {v: make_filter(v) for v in args.variants}
        for constraint_set in args.sets:
            for n in ns:
                key = (constraint_set, n)
                if key not in workloads:
                    workloads[key] = make_workload(constraint_set, n)
                    log(
                        started,
                        f"states {constraint_set} N={n}: {workloads[key].generation_s:.2f} s",
                    )
                work = workloads[key]
                results: dict[str, SafetyFilterResult] = {}
                records: dict[str, dict[str, Any]] = {}
                for variant in args.variants:
                    if variant == "osqp" and n not in OSQP_NS:
                        continue
                    record, results[variant] = measure(work, variant, filters[variant], threads)
                    records[variant] = record
                    cases.append(record)
                    log(
                        started,
                        f"{constraint_set:12s} N={n:<8d} thr={threads} {variant:15s} "
                        f"{si(record['actions_per_s'], ' act/s'):>12s} "
                        f"{record['us_per_call']:12.1f} us/call "
                        f"interv={record['intervention_fraction']:.3f} "
                        f"fallback={record['fallback_fraction']:.4f} "
                        f"load={record['load_average_1min']}",
                    )
                if "osqp" in results:
                    for variant in TORCH_VARIANTS:
                        if variant in results:
                            records[variant].update(
                                agreement_with_osqp(results[variant], results["osqp"])
                            )
                if not args.no_write:  # partial results, in case the run is cut short
                    write_result(
                        RESULT_NAME,
                        build_payload(
                            args, ns, thread_list, workloads, cases, [], started, complete=False
                        ),
                    )

    splits: list[dict[str, Any]] = []
    split_key = (SPLIT_SET, max(ns))
    if "native" in args.variants and split_key in workloads:
        for threads in thread_list:
            set_threads(threads)
            split = outcome_split(workloads[split_key], threads)
            if split is None:
                log(started, f"outcome split skipped: N={max(ns)} has no env of one kind")
                break
            splits.append(split)
            log(started, f"outcome split {SPLIT_SET} N={max(ns)} thr={threads} measured")

    payload = build_payload(args, ns, thread_list, workloads, cases, splits, started, complete=True)
    print()
    print_cases(cases)
    print("\nTargets:")
    print_targets(payload["targets"])
    if splits:
        print_splits(splits)
    if not args.no_write:
        path = write_result(RESULT_NAME, payload)
        log(started, f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
