"""Dataset-audit throughput: ``DatasetAudit.run`` over a synthetic dataset the paper's size.

The dataset is generated into a temporary directory (deleted afterwards unless ``--data-dir``
keeps it): 50,000 whole episodes of 40..124 steps (mean ~82, so ~4.1 M rows), obs_dim 42,
action_dim 2, split over the four scenes by the paper's attempt fractions into 20 zstd shards
written with ``write_shard``. Observations are Gaussian noise, which does not compress: the
worst case for reading. ``--quick`` makes ~200 k rows in 4 shards.

Every run audits with the ledger hashes and the expected attempt split, so all 9 checks run.
Timed: one untimed warm-up run, then the median of ``--repeats`` runs (the files are in the page
cache by then, as they are right after collection). Reported: seconds per audit, rows/s, and
the audit's own split into read / hash / pandera / checks.

Run: ``python benchmarks/bench_audit.py [--quick]``; writes ``benchmarks/results/audit.json``.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import code_version, format_table, load1, si, write_result

from parallelcbf_core.data.schema import action_columns, nominal_columns, obs_columns
from parallelcbf_core.data.shards import shard_path, write_shard
from parallelcbf_core.ops.audit import DatasetAudit
from parallelcbf_core.ops.prereg import AuditThresholds
from parallelcbf_core.types import TerminationReason

RESULT_NAME = "audit"
OBS_DIM = 42
ACTION_DIM = 2
FRACTIONS: dict[str, float] = {"open": 0.18, "single": 0.36, "multi": 0.26, "dynamic": 0.20}
FULL = {"episodes": 50_000, "shards": {"open": 4, "single": 7, "multi": 5, "dynamic": 4}}
QUICK = {"episodes": 2_440, "shards": {"open": 1, "single": 1, "multi": 1, "dynamic": 1}}
LENGTHS = (40, 124)  # uniform, mean 82
SEED = 0
TARGET_ROWS = 4_100_000
TARGET_SECONDS = 10.0


def episode_table(rng: np.random.Generator, first_id: int, episodes: int) -> pa.Table:
    """``episodes`` whole episodes with ids from ``first_id`` (vectorised, no loop)."""
    lengths = rng.integers(LENGTHS[0], LENGTHS[1] + 1, size=episodes)
    n = int(lengths.sum())
    ends = np.cumsum(lengths)
    starts = ends - lengths
    reason = rng.choice(
        np.array(
            [TerminationReason.SUCCESS, TerminationReason.COLLISION, TerminationReason.TIMEOUT],
            dtype=np.int8,
        ),
        size=episodes,
        p=[0.8, 0.1, 0.1],
    )
    step_reason = np.zeros(n, dtype=np.int8)
    step_reason[ends - 1] = reason
    last = np.zeros(n, dtype=bool)
    last[ends - 1] = True
    timeout = step_reason == TerminationReason.TIMEOUT
    cols: dict[str, Any] = {
        "episode_id": np.repeat(np.arange(first_id, first_id + episodes, dtype=np.int64), lengths),
        "t": (np.arange(n) - np.repeat(starts, lengths)).astype(np.int32),
    }
    for name in obs_columns(OBS_DIM):
        cols[name] = rng.standard_normal(n, dtype=np.float32)
    for name in (*action_columns(ACTION_DIM), *nominal_columns(ACTION_DIM)):
        cols[name] = rng.uniform(-1.0, 1.0, n).astype(np.float32)
    cols.update(
        reward=rng.standard_normal(n, dtype=np.float32),
        terminated=last & ~timeout,
        truncated=timeout,
        termination_reason=step_reason,
        intervened=rng.random(n) < 0.2,
        fallback=rng.random(n) < 0.01,
        h_hard=rng.uniform(0.0, 5.0, n).astype(np.float32),
        h_soft=rng.uniform(0.0, 5.0, n).astype(np.float32),
        accepted=np.repeat(reason == TerminationReason.SUCCESS, lengths),
    )
    return pa.table(cols)


def generate(root: Path, config: dict[str, Any]) -> tuple[list[Path], dict[str, str]]:
    """Write the dataset under ``root``; returns the shard paths and their ledger hashes."""
    rng = np.random.default_rng(SEED)
    paths: list[Path] = []
    hashes: dict[str, str] = {}
    next_id = 0
    total = int(config["episodes"])
    for scene, fraction in FRACTIONS.items():
        count = round(fraction * total)
        shards = int(config["shards"][scene])
        for k, part in enumerate(np.array_split(np.arange(count), shards)):
            table = episode_table(rng, next_id + int(part[0]), part.size)
            info = write_shard(table, shard_path(root, scene, f"shard-{k:03d}"), scene)
            paths.append(Path(info.path))
            hashes[info.path] = info.sha256
        next_id += count
    return paths, hashes


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="~200 k rows in 4 shards")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs (median reported)")
    parser.add_argument(
        "--data-dir", type=Path, help="generate into (or reuse) this directory and keep it"
    )
    parser.add_argument("--no-write", action="store_true", help="do not write the JSON")
    return parser.parse_args(argv)


def log(started: float, message: str) -> None:
    print(f"[audit {time.perf_counter() - started:6.1f}s] {message}", flush=True)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    code_version()  # pin down the code measured before anything else can change it
    config = QUICK if args.quick else FULL
    started = time.perf_counter()
    keep = args.data_dir is not None
    root = args.data_dir if keep else Path(tempfile.mkdtemp(prefix="bench-audit-"))
    try:
        assert root is not None
        manifest = sorted(root.glob("scene=*/*.parquet")) if keep else []
        t0 = time.perf_counter()
        if manifest and len(manifest) == sum(config["shards"].values()):
            paths = manifest
            from parallelcbf_core.data.integrity import sha256_file

            hashes = {str(p): sha256_file(p) for p in paths}
            log(started, f"reusing {len(paths)} shards in {root}")
        else:
            paths, hashes = generate(root, config)
        generation_s = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in paths)
        log(started, f"dataset: {len(paths)} shards, {size / 1e6:.0f} MB in {generation_s:.1f} s")

        auditor = DatasetAudit(AuditThresholds(), expected_attempts=FRACTIONS)
        runs: list[dict[str, Any]] = []
        for i in range(1 + args.repeats):
            load = load1()
            t0, c0 = time.perf_counter(), time.process_time()
            report = auditor.run(paths, hashes)
            elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
            if not report.passed:
                raise RuntimeError(
                    f"the synthetic dataset failed its audit: {report.failed_checks}"
                )
            runs.append(
                {
                    "seconds": elapsed,
                    "cpu_s": cpu,
                    "split_s": report.timings_s,
                    "load_1min": load,
                    "warmup": i == 0,
                }
            )
            log(
                started,
                f"{'warm-up' if i == 0 else f'run {i}'}: {elapsed:.2f} s "
                f"(cpu {cpu:.2f} s) split {report.timings_s} load {load}",
            )
        timed = [r for r in runs if not r["warmup"]]
        median_s = statistics.median(r["seconds"] for r in timed)
        best_s = min(r["seconds"] for r in timed)
        cpu_s = statistics.median(r["cpu_s"] for r in timed)
        rows = report.rows
        split = {k: statistics.median(r["split_s"][k] for r in timed) for k in report.timings_s}
    finally:
        if not keep:
            shutil.rmtree(root, ignore_errors=True)

    measured = not args.quick and rows >= 0.95 * TARGET_ROWS
    target: dict[str, Any] = {
        "name": "audit_4_1M_rows",
        "description": f"DatasetAudit.run over {TARGET_ROWS / 1e6:.1f} M rows <= "
        f"{TARGET_SECONDS:g} s on 2 cores",
        "metric": "seconds",
        "op": "<=",
        "threshold": TARGET_SECONDS,
    }
    if measured:
        passed = median_s <= TARGET_SECONDS
        target.update(status="pass" if passed else "fail", passed=passed, value=median_s)
    else:
        target.update(
            status="not_measured",
            passed=None,
            value=None,
            note="--quick: the 4.1 M-row dataset was not built",
        )
    payload: dict[str, Any] = {
        "description": (
            "DatasetAudit.run (all 9 checks, ledger hashes and expected attempt split given) "
            "over a synthetic dataset: whole episodes, Gaussian-noise observations, zstd shards "
            "written by write_shard, files in the page cache."
        ),
        "quick": bool(args.quick),
        "complete": True,
        "config": {
            "episodes": config["episodes"],
            "shards_per_scene": config["shards"],
            "episode_lengths": list(LENGTHS),
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "fractions": FRACTIONS,
            "seed": SEED,
            "pyarrow_cpu_count": pa.cpu_count(),
            "timing": f"1 warm-up run, then the median of {args.repeats} runs",
        },
        "dataset": {
            "shards": len(paths),
            "rows": rows,
            "episodes": report.episodes,
            "bytes": size,
            "generation_s": generation_s,
        },
        "audit_s": median_s,
        "audit_best_s": best_s,
        "audit_cpu_s": cpu_s,
        "rows_per_s": rows / median_s,
        "mb_per_s": size / 1e6 / median_s,
        "split_s": split,
        "extrapolated_4_1M_rows_s": median_s * TARGET_ROWS / rows,
        "runs": runs,
        "targets": [target],
        "wall_time_s": time.perf_counter() - started,
    }
    print()
    print(
        format_table(
            ["rows", "shards", "MB", "audit s", "rows/s", "read", "hash", "pandera", "checks"],
            [
                [
                    si(rows),
                    str(len(paths)),
                    f"{size / 1e6:.0f}",
                    f"{median_s:.2f}",
                    si(rows / median_s),
                    *(f"{split.get(k, 0.0):.2f}" for k in ("read", "hash", "pandera", "checks")),
                ]
            ],
        )
    )
    print("\nTargets:")
    shown = "-" if target["value"] is None else f"{target['value']:.2f} s"
    print(f"  {target['status'].upper():12s} {target['description']}: {shown}")
    if not args.no_write:
        path = write_result(RESULT_NAME, payload)
        log(started, f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
