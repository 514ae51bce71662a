"""The per-bucket yield table (the paper's Table 2): observed against pre-registered yields."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from parallelcbf_core.ops.prereg import PreRegistration

#: the paper's published teacher yields per bucket, for comparison only (never a threshold)
PAPER_YIELDS = {"open": 0.9968, "single": 0.7356, "multi": 0.4458, "dynamic": 0.3408}


def yield_table(spec: PreRegistration, shards: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per attempted bucket: attempts, accepted, observed and predicted yield, the
    difference in percentage points and in units of the Bernoulli standard error
    ``sqrt(p (1 - p) / n)`` of the predicted yield."""
    attempts: dict[str, int] = {}
    accepted: dict[str, int] = {}
    for shard in shards:
        bucket = str(shard["bucket"])
        attempts[bucket] = attempts.get(bucket, 0) + int(shard["attempted"])
        accepted[bucket] = accepted.get(bucket, 0) + int(shard["accepted"])
    rows = []
    for bucket, planned in spec.curriculum.bucket_attempts().items():
        n = attempts.get(bucket, 0)
        k = accepted.get(bucket, 0)
        predicted = spec.predicted_yield.per_bucket[bucket]
        observed = k / n if n else math.nan
        sigma = math.sqrt(max(predicted * (1 - predicted), 1e-12) / max(n, 1))
        rows.append(
            {
                "bucket": bucket,
                "planned": planned,
                "attempts": n,
                "accepted": k,
                "observed_yield": observed,
                "predicted_yield": predicted,
                "delta_pp": (observed - predicted) * 100,
                "delta_sigma": (observed - predicted) / sigma,
                "paper_yield": PAPER_YIELDS.get(bucket, math.nan),
            }
        )
    return rows


def yield_metrics(rows: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    """``yield/<bucket>`` metrics for the collection gate."""
    return {f"yield/{r['bucket']}": float(r["observed_yield"]) for r in rows}


def yield_markdown(rows: Iterable[Mapping[str, Any]], tolerance_pp: float) -> str:
    """The yield table as markdown, the band stated, out-of-band rows marked."""
    lines = [
        f"| bucket | attempts | accepted | observed | predicted | delta (pp) | delta / sigma "
        f"| paper | in band (±{tolerance_pp:g} pp) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|:---:|",
    ]
    for r in rows:
        inside = "yes" if abs(r["delta_pp"]) <= tolerance_pp else "**NO**"
        lines.append(
            f"| {r['bucket']} | {r['attempts']:,} | {r['accepted']:,} "
            f"| {r['observed_yield']:.2%} | {r['predicted_yield']:.2%} | {r['delta_pp']:+.2f} "
            f"| {r['delta_sigma']:+.2f} | {r['paper_yield']:.2%} | {inside} |"
        )
    return "\n".join(lines) + "\n"
