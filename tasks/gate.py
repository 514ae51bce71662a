"""Gates: blocking checks built from the committed spec that halt the flow when they fail.

A gate evaluates a stage's metrics with the watchdogs of ``DefaultWatchdogRegistry`` (built
from the committed pre-registration, which is re-verified first, so an edited spec refuses to
gate anything), records one ``gates`` row per criterion, and publishes a markdown verdict. On a
halt it also dumps forensics, records the dump in the ledger, and raises ``GateHalted``; the
flow re-raises it, so the flow run ends Failed and nothing downstream runs (a failed task whose
exception is swallowed would leave the flow Completed).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prefect import task

from ledger import Ledger
from parallelcbf_core.ops.forensics import FailureForensics
from parallelcbf_core.ops.prereg import PreRegistration
from parallelcbf_core.ops.watchdog import DefaultWatchdogRegistry
from tasks.artifacts import publish_markdown


class GateHalted(RuntimeError):
    """A gate's criteria failed: the pipeline stops here."""


@dataclass(frozen=True)
class GateContext:
    """Where a gate records and what it is about."""

    runs_dir: str
    run_id: str
    prereg_path: str
    prereg_sha256: str
    dataset_sha256: str | None = None
    config: Mapping[str, Any] = field(default_factory=dict)


def _fmt(value: float | None) -> str:
    return "—" if value is None or (isinstance(value, float) and math.isnan(value)) \
        else f"{value:.6g}"


def gate_fn(
    name: str,
    stages: Sequence[str],
    metrics: Mapping[str, float],
    context: GateContext,
    history: Sequence[Mapping[str, float]] = (),
    details_markdown: str = "",
) -> dict[str, Any]:
    """Evaluate ``stages``' criteria on ``metrics``; raise ``GateHalted`` if any fails.

    Args:
        name: the gate's name (artifact key ``gate-<name>``).
        stages: spec stages whose criteria this gate checks (``PreRegistration.criteria``).
        metrics: the observed metrics, by the names the criteria read.
        context: run, spec and ledger.
        history: earlier metric snapshots for the forensics buffer (e.g. per-epoch metrics).
        details_markdown: extra explanation appended to the verdict (e.g. the audit report).
    """
    spec = PreRegistration.verify(context.prereg_path, context.prereg_sha256)

    rows: list[dict[str, Any]] = []
    for stage in stages:
        registry = DefaultWatchdogRegistry.from_preregistration(
            spec, stage, committed_sha256=context.prereg_sha256
        )
        registry.update(metrics, step=0)
        for dog in registry.watchdogs:
            criterion = next(c for c in spec.criteria(stage) if c.name == dog.name)
            halted = [e for e in dog.events if e.halt]
            raw = metrics.get(criterion.metric)
            try:
                value = float(raw) if raw is not None else math.nan
            except (TypeError, ValueError):
                value = math.nan
            rows.append(
                {
                    "stage": stage,
                    "criterion": criterion.name,
                    "metric": criterion.metric,
                    "op": criterion.op,
                    "value": value,
                    "threshold": criterion.threshold,
                    "passed": not halted,
                    "message": halted[0].message if halted else "holds",
                }
            )
    passed = all(r["passed"] for r in rows)
    ledger = Ledger.in_runs_dir(context.runs_dir)
    dump_path: str | None = None
    with ledger.writer() as writer:
        for r in rows:
            writer.record_gate(
                context.run_id, r["stage"], r["metric"], r["value"], r["threshold"],
                r["passed"], op=r["op"], message=r["message"],
            )
        if not passed:
            forensics = FailureForensics(
                Path(context.runs_dir) / "forensics",
                spec_sha256=context.prereg_sha256,
                dataset_sha256=context.dataset_sha256,
                config=dict(context.config),
            )
            for step, snapshot in enumerate([*history, metrics]):
                forensics.record(
                    {k: v for k, v in snapshot.items() if _is_number(v)}, step=step, stage=name
                )
            reason = "; ".join(r["message"] for r in rows if not r["passed"])
            dump = forensics.dump(
                f"gate {name} halted: {reason}", extra={"gate": name, "criteria": rows}
            )
            dump_path = str(dump.path)
            writer.record_artifact(
                dump.path, "forensics", sha256=dump.sha256, run_id=context.run_id, stage=name,
                parents=[context.prereg_sha256], metadata={"gate": name, "reason": reason},
            )
    verdict = "PASSED" if passed else "HALTED"
    table = "\n".join(
        f"| {r['stage']} | {r['criterion']} | `{r['metric']}` | {_fmt(r['value'])} "
        f"| {r['op']} {_fmt(r['threshold'])} | {'pass' if r['passed'] else '**halt**'} |"
        for r in rows
    )
    markdown = (
        f"# Gate `{name}`: {verdict}\n\n"
        f"Spec `{context.prereg_sha256}` (thresholds from the committed pre-registration only)."
        f"\n\n| stage | criterion | metric | value | threshold | verdict |\n"
        f"|---|---|---|---:|---|---|\n{table}\n"
    )
    if dump_path:
        markdown += f"\nForensics: `{dump_path}`\n"
    if details_markdown:
        markdown += "\n" + details_markdown
    publish_markdown(f"gate-{name}", markdown, f"Gate {name}: {verdict}")
    result = {"gate": name, "passed": passed, "criteria": rows, "forensics": dump_path}
    if not passed:
        failing = ", ".join(r["criterion"] for r in rows if not r["passed"])
        raise GateHalted(f"gate {name!r} halted the pipeline: {failing} failed "
                         f"({'; '.join(r['message'] for r in rows if not r['passed'])})")
    return result


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


gate = task(name="gate", task_run_name="gate-{name}")(gate_fn)
