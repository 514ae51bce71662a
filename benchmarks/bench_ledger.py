"""Ledger throughput: batched recording against one entry per writer block, chain
verification, and file re-hashing against plain hashlib.

* Recording: 10,000 artifacts (tiny files, sha256 and size handed in, as a task that already
  hashed its file would) recorded in writer blocks of 10,000 and of 1,000 entries, against the
  baselines of one entry per writer block (each block opens DuckDB, commits and advances the
  head file) and of single-row INSERTs on one open DuckDB connection.
* Chain: ``verify(rehash_files=False)`` over 100,000 entries (entries/s).
* Files: ``verify()`` re-hashing 16 x 64 MiB of random bytes (1 GiB; ``--quick``: 4 x 16 MiB),
  as a speed ratio against ``hashlib.file_digest`` over the same files, sequentially, in the
  same run. The files are in the page cache for both.

Run: ``python benchmarks/bench_ledger.py [--quick]``; writes ``benchmarks/results/ledger.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import duckdb
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import code_version, format_table, load1, si, time_call, write_result

from ledger import Ledger
from ledger.schema import TABLE_DDL
from ledger.verify import default_workers
from parallelcbf_core.data.integrity import sha256_bytes

RESULT_NAME = "ledger"
ARTIFACTS = 10_000
BATCH_SIZES: tuple[int, ...] = (10_000, 1_000)
SINGLE_BLOCKS = {False: 100, True: 20}  # one-entry writer blocks (~0.1 s each)
SINGLE_INSERTS = 300
CHAIN_ENTRIES = {False: 100_000, True: 20_000}
FILES = {False: (16, 64 << 20), True: (4, 16 << 20)}  # count, bytes each
SEED = 0

TARGETS: tuple[dict[str, Any], ...] = (
    {
        "name": "batched_recording_rows_per_s",
        "metric": "record_rows_per_s",
        "op": ">=",
        "threshold": 10_000.0,
        "description": "record artifacts in batches of 10,000: >= 10 k rows/s",
    },
    {
        "name": "batched_vs_single_block",
        "metric": "batched_vs_single_block",
        "op": ">=",
        "threshold": 100.0,
        "description": "batches of 10,000 >= 100x one-entry writer blocks",
    },
    {
        "name": "chain_verify_100k_s",
        "metric": "chain_verify_100k_s",
        "op": "<=",
        "threshold": 10.0,
        "description": "verify the chain of 100,000 entries in <= 10 s",
    },
    {
        "name": "rehash_vs_hashlib",
        "metric": "rehash_vs_hashlib",
        "op": ">=",
        "threshold": 0.8,
        "description": "verify re-hashes files at >= 0.8x plain hashlib.sha256",
    },
)


def log(started: float, message: str) -> None:
    print(f"[ledger {time.perf_counter() - started:6.1f}s] {message}", flush=True)


def make_files(directory: Path, count: int, size: int) -> list[Path]:
    rng = np.random.default_rng(SEED)
    paths = []
    for k in range(count):
        path = directory / f"shard-{k:05d}.parquet"
        path.write_bytes(rng.bytes(size))
        paths.append(path)
    return paths


def record(ledger: Ledger, files: list[Path], shas: list[str], batch: int) -> float:
    """Seconds to record ``files`` in writer blocks of ``batch`` entries."""
    start = time.perf_counter()
    for lo in range(0, len(files), batch):
        with ledger.writer() as w:
            for path, sha in zip(files[lo : lo + batch], shas[lo : lo + batch], strict=True):
                w.record_artifact(path, "shard", sha256=sha, bytes=64, rows=1, run_id="bench")
    return time.perf_counter() - start


def single_inserts(path: Path, n: int) -> float:
    """Seconds for ``n`` single-row INSERTs of ledger-shaped rows on one open connection."""
    con = duckdb.connect(str(path))
    con.execute(TABLE_DDL)
    start = time.perf_counter()
    for seq in range(1, n + 1):
        con.execute(
            "INSERT INTO ledger_entries VALUES (?, 'artifact', ?, ?, ?, ?)",
            [seq, "2025-01-01T00:00:00+00:00", '{"k":1}', "0" * 64, "1" * 64],
        )
    elapsed = time.perf_counter() - start
    con.close()
    return elapsed


def bench_recording(work: Path, quick: bool, started: float) -> dict[str, Any]:
    small = work / "small"
    small.mkdir()
    files = make_files(small, ARTIFACTS, 64)
    shas = [sha256_bytes(p.read_bytes()) for p in files]
    cases: list[dict[str, Any]] = []
    for batch in BATCH_SIZES:
        seconds = record(Ledger(work / f"batched-{batch}" / "ledger.duckdb"), files, shas, batch)
        cases.append(
            {
                "variant": f"batches_of_{batch}",
                "rows": ARTIFACTS,
                "seconds": seconds,
                "rows_per_s": ARTIFACTS / seconds,
                "load_average_1min": load1(),
            }
        )
        log(started, f"record {ARTIFACTS} artifacts in blocks of {batch}: {seconds:.2f} s")
    n = SINGLE_BLOCKS[quick]
    seconds = record(Ledger(work / "single" / "ledger.duckdb"), files[:n], shas[:n], 1)
    cases.append(
        {
            "variant": "one_entry_per_writer_block",
            "rows": n,
            "seconds": seconds,
            "rows_per_s": n / seconds,
            "load_average_1min": load1(),
        }
    )
    log(started, f"record {n} artifacts one writer block each: {seconds:.2f} s")
    seconds = single_inserts(work / "inserts.duckdb", SINGLE_INSERTS)
    cases.append(
        {
            "variant": "single_row_insert",
            "rows": SINGLE_INSERTS,
            "seconds": seconds,
            "rows_per_s": SINGLE_INSERTS / seconds,
            "load_average_1min": load1(),
        }
    )
    log(started, f"{SINGLE_INSERTS} single-row INSERTs: {seconds:.2f} s")
    by_variant = {c["variant"]: c["rows_per_s"] for c in cases}
    best = by_variant[f"batches_of_{BATCH_SIZES[0]}"]
    return {
        "cases": cases,
        "record_rows_per_s": best,
        "batched_vs_single_block": best / by_variant["one_entry_per_writer_block"],
        "batched_vs_single_insert": best / by_variant["single_row_insert"],
    }


def bench_chain(work: Path, quick: bool, started: float) -> dict[str, Any]:
    n = CHAIN_ENTRIES[quick]
    ledger = Ledger(work / "chain" / "ledger.duckdb")
    start = time.perf_counter()
    ledger.append_many(("note", {"k": k, "text": "x" * 40}) for k in range(n))
    append_s = time.perf_counter() - start
    timing = time_call(lambda: ledger.verify(rehash_files=False), warmup=1, min_repeats=3)
    report = ledger.verify(rehash_files=False)
    assert report.ok and report.entries == n, report.mismatches
    log(started, f"chain of {n}: append {append_s:.2f} s, verify {timing.median_s:.2f} s")
    return {
        "entries": n,
        "append_one_batch_s": append_s,
        "verify_timing": timing.as_dict(),
        "entries_per_s": n / timing.median_s,
        "chain_verify_100k_s": timing.median_s * 100_000 / n,
        "load_average_1min": load1(),
    }


def plain_hashlib(files: list[Path]) -> None:
    for path in files:
        with open(path, "rb") as handle:
            hashlib.file_digest(handle, "sha256")


def bench_rehash(work: Path, quick: bool, started: float) -> dict[str, Any]:
    count, size = FILES[quick]
    big = work / "big"
    big.mkdir()
    files = make_files(big, count, size)
    ledger = Ledger(big / "ledger.duckdb")
    with ledger.writer() as w:
        for path in files:
            w.record_artifact(path, "shard")
    log(started, f"wrote and recorded {count} x {size >> 20} MiB")

    def verify() -> None:
        report = ledger.verify()
        assert report.ok and report.files_checked == count, report.mismatches

    rounds: list[dict[str, Any]] = []
    for _ in range(2):  # alternate, so drift in machine load hits both alike
        baseline = time_call(lambda: plain_hashlib(files), warmup=1, min_repeats=2, max_repeats=2)
        ours = time_call(verify, warmup=1, min_repeats=2, max_repeats=2)
        rounds.append({"hashlib": baseline.as_dict(), "verify": ours.as_dict()})
    hashlib_s = min(r["hashlib"]["median_s"] for r in rounds)
    verify_s = min(r["verify"]["median_s"] for r in rounds)
    total = count * size
    log(
        started,
        f"{si(total, 'B')}: hashlib {si(total / hashlib_s, 'B/s')}, "
        f"verify {si(total / verify_s, 'B/s')} ({hashlib_s / verify_s:.2f}x)",
    )
    return {
        "files": count,
        "bytes_per_file": size,
        "bytes_total": total,
        "hash_workers": default_workers(),
        "rounds": rounds,
        "hashlib_bytes_per_s": total / hashlib_s,
        "verify_bytes_per_s": total / verify_s,
        "rehash_vs_hashlib": hashlib_s / verify_s,
        "load_average_1min": load1(),
    }


def check_targets(values: dict[str, float]) -> list[dict[str, Any]]:
    checked = []
    for target in TARGETS:
        value = values[target["metric"]]
        passed = (
            value >= target["threshold"] if target["op"] == ">=" else (value <= target["threshold"])
        )
        checked.append(
            {**target, "value": value, "passed": passed, "status": "pass" if passed else "fail"}
        )
    return checked


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="fewer baseline rows and chain entries, 64 MiB of files",
    )
    parser.add_argument("--no-write", action="store_true", help="do not write the JSON")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    code_version()  # pin down the code measured before anything else can change it
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-ledger-") as tmp:
        work = Path(tmp)
        recording = bench_recording(work, args.quick, started)
        chain = bench_chain(work, args.quick, started)
        rehash = bench_rehash(work, args.quick, started)
    values = {
        "record_rows_per_s": recording["record_rows_per_s"],
        "batched_vs_single_block": recording["batched_vs_single_block"],
        "chain_verify_100k_s": chain["chain_verify_100k_s"],
        "rehash_vs_hashlib": rehash["rehash_vs_hashlib"],
    }
    payload: dict[str, Any] = {
        "description": __doc__.split("\n\n")[0],
        "quick": bool(args.quick),
        "complete": True,
        "config": {
            "artifacts": ARTIFACTS,
            "batch_sizes": list(BATCH_SIZES),
            "single_blocks": SINGLE_BLOCKS[args.quick],
            "single_inserts": SINGLE_INSERTS,
            "chain_entries": CHAIN_ENTRIES[args.quick],
            "files": {"count": FILES[args.quick][0], "bytes_each": FILES[args.quick][1]},
            "hashlib_baseline": "hashlib.file_digest(f, 'sha256') over the files, sequentially",
            "seed": SEED,
        },
        "recording": recording,
        "chain": chain,
        "rehash": rehash,
        "targets": check_targets(values),
        "targets_note": (
            "chain_verify_100k_s is scaled linearly from the chain measured (20,000 entries "
            "with --quick)"
        ),
        "wall_time_s": time.perf_counter() - started,
    }
    print()
    print(
        format_table(
            ["variant", "rows", "seconds", "rows/s"],
            [
                [c["variant"], str(c["rows"]), f"{c['seconds']:.2f}", si(c["rows_per_s"])]
                for c in recording["cases"]
            ],
        )
    )
    print("\nTargets:")
    for t in payload["targets"]:
        print(f"  {t['status'].upper():12s} {t['description']}: {t['value']:.3g}")
    if not args.no_write:
        path = write_result(RESULT_NAME, payload)
        log(started, f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
