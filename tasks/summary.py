"""The dashboard's per-run summary: one markdown artifact built from the ledger alone.

It holds what a user opens a run for: the spec hash, the yield table, the audit report, each
gate's verdict (metric, value, threshold), the Stage-0 breakdown, the plots and the ledger head.
A halted run leads with the gate that halted it and why. Published under a stable key per flow
(``collect-summary``, ``train-summary``) so the dashboard shows its history across runs.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
from collections.abc import Mapping, Sequence
from typing import Any

from ledger import Ledger
from ledger.witness import Witnessed
from parallelcbf_core.data.integrity import sha256_file
from parallelcbf_core.ops.audit import AuditReport
from tasks.artifacts import publish_markdown
from tasks.report import RunRecord, load_run


def _cell(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "pass" if value else "**halt**"
    if isinstance(value, float):
        return "NaN" if math.isnan(value) else f"{value:.6g}"
    return str(value).replace("|", "\\|").replace("\n", " ")


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A markdown table of ``rows`` under ``columns`` (a missing value shows as —, a bool as
    pass / **halt**, a float in 6 significant digits); ``_none recorded_`` for no rows."""
    if not rows:
        return "_none recorded_\n"
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _audit(ledger: Ledger, record: RunRecord) -> str:
    """The run's audit report, or for a training run that of the collection it trains on;
    shown only if its file still hashes to the ledger's record."""
    run_ids = [record.run["run_id"], *([record.yields_from] if record.yields_from else [])]
    rows = ledger.query(
        "SELECT run_id, path, sha256 FROM artifacts WHERE kind = 'audit_report' "
        "AND run_id IN (SELECT unnest(?)) ORDER BY seq DESC LIMIT 1", [run_ids]).to_pylist()
    if not rows:
        return "_no audit report recorded_\n"
    row = rows[0]
    file = ledger.resolve_path(row["path"])
    if not file.is_file() or sha256_file(file) != row["sha256"]:
        return f"**The audit report `{row['path']}` no longer verifies against the ledger.**\n"
    source = "" if row["run_id"] == record.run["run_id"] else \
        f"From collection run `{row['run_id']}`.\n\n"
    # nested under this summary's "Dataset audit" heading
    return source + _nest(AuditReport.read(file).to_markdown(), 2)


def _nest(markdown: str, levels: int) -> str:
    """``markdown`` with every heading ``levels`` deeper, to sit under another heading."""
    return "\n".join("#" * levels + line if line.startswith("#") else line
                      for line in markdown.splitlines()) + "\n"


def summary_markdown(ledger: Ledger, run_id: str) -> str:
    """The run's summary as markdown (raises ``ReportError`` for an unknown run)."""
    return _render(ledger, load_run(ledger, run_id))


def _section(recorded: Any, tag: str) -> str:
    """A spec section the run recorded (the runs view's ``safety`` or ``environment``), in one
    line: ``tag``'s value, then every other setting."""
    if isinstance(recorded, str):
        try:
            recorded = json.loads(recorded)
        except ValueError:
            recorded = None
    if not isinstance(recorded, Mapping) or tag not in recorded:
        return "— (not recorded)"
    settings = ", ".join(f"{k}={v}" for k, v in sorted(recorded.items()) if k != tag)
    return f"`{recorded[tag]}` ({settings})"


def _render(ledger: Ledger, record: RunRecord) -> str:
    run = record.run
    run_id = str(run["run_id"])
    parts = [f"# {run['flow']} run of `{run['campaign']}`: {record.status}\n"]
    for g in record.halting_gates:
        parts.append(
            f"> **Halted by gate `{record.halted_by or '?'}`** ({g['stage']} criterion): "
            f"`{g['metric']}` = {_cell(g['value'])}, "
            f"needs {g['op']} {_cell(g['threshold'])} ({_cell(g['message'])})\n"
        )
    parts += [
        f"- run: `{run_id}`",
        f"- spec (pre-registration) SHA-256: `{run['prereg_sha256']}`",
        f"- safety filter: {_section(run.get('safety'), 'filter')}",
        f"- environment: {_section(run.get('environment'), 'name')}",
        f"- started {run['started_at']}, finished {run.get('finished_at') or '—'}",
        f"- code version: `{run.get('code_version') or '—'}`\n",
        "## Yields\n",
        f"From collection run `{record.yields_from}`.\n" if record.yields_from else "",
        markdown_table(record.yields, ["bucket", "attempts", "accepted", "observed_yield",
                                       "predicted_yield", "delta_pp", "delta_sigma"]),
        "## Dataset audit\n",
        _audit(ledger, record),
        "## Gates\n",
        markdown_table(record.gates, ["stage", "metric", "value", "op", "threshold",
                                      "passed", "message"]),
        "## Stage-0 evaluation\n",
        markdown_table(record.evaluations, ["stage", "scene", "episodes", "success",
                                            "collision", "out_of_arena", "timeout"]),
        "## Plots\n",
    ]
    plots = [a for a in record.artifacts if a["kind"] == "plot"]
    parts.append("The images are in this run's `plots` artifact.\n\n"
                 + "\n".join(f"- `{a['path']}` (`{a['sha256'][:16]}…`)" for a in plots) + "\n"
                 if plots else "_none recorded_\n")
    head = ledger.head()
    parts += ["## Ledger head\n",
              f"`{ledger.path}`: seq {head[0]}, entry hash `{head[1]}`\n" if head
              else "_empty ledger_\n",
              f"Report: `parallelcbf report {run_id} --runs-dir <runs_dir>`\n"]
    return "\n".join(parts)


def publish_run_summary(ledger: Ledger, run_id: str) -> str:
    """Publish the run's summary as the ``<flow>-summary`` artifact; returns the markdown."""
    record = load_run(ledger, run_id)
    markdown, flow = _render(ledger, record), record.run["flow"]
    publish_markdown(f"{flow}-summary", markdown, f"Summary of {flow} run {run_id}")
    return markdown


def publish_pipeline_summary(ledger: Ledger, pipeline_run_id: str) -> str:
    """Publish ``pipeline-summary``: the summaries of the pipeline's subflow runs (found by
    the parent run id they record), in order; returns the markdown."""
    runs = ledger.query(
        "SELECT run_id FROM runs WHERE parameters->>'$.parent_run_id' = ? ORDER BY started_at",
        [pipeline_run_id]).to_pylist() if ledger.path.exists() else []
    records = [load_run(ledger, r["run_id"]) for r in runs]
    status = next((r.status for r in records if r.status != "completed"),
                  "completed" if records else "not started")
    parts = [f"# Pipeline run `{pipeline_run_id}`: {status}\n",
             *[_nest(_render(ledger, r), 1) for r in records]]
    markdown = "\n---\n\n".join(parts)
    publish_markdown("pipeline-summary", markdown, f"Summary of pipeline run {pipeline_run_id}")
    return markdown


_HEAD_PATH = re.compile(r"^`(?P<path>[^`]+)`$", re.MULTILINE)
_HEAD_ROW = re.compile(
    r"^\| (?P<seq>[0-9]+) \| `(?P<entry_hash>[0-9a-f]{64})` \| `(?P<genesis>[0-9a-f]{64})` \|$",
    re.MULTILINE,
)
HEAD_KEY = "ledger-head"


def head_markdown(path: str, seq: int, entry_hash: str, genesis: str) -> str:
    """The ``ledger-head`` artifact: the ledger's path, its head, and its first entry's hash
    (which ledger at that path it is); ``parse_head_markdown`` reads it back."""
    return (
        f"# Ledger head\n\n`{path}`\n\n| seq | entry_hash | first entry |\n|---:|---|---|\n"
        f"| {seq} | `{entry_hash}` | `{genesis}` |\n"
    )


def parse_head_markdown(markdown: str) -> tuple[str, int, str, str] | None:
    """(path, seq, entry_hash, genesis) of a ``ledger-head`` artifact; None for one published
    before it named the first entry (it cannot say which ledger it witnessed)."""
    path, row = _HEAD_PATH.search(markdown), _HEAD_ROW.search(markdown)
    if path is None or row is None:
        return None
    return path["path"], int(row["seq"]), row["entry_hash"], row["genesis"]


def publish_ledger_head(ledger: Ledger) -> None:
    """The chain head as a Prefect artifact too: a witness outside the database, its head
    file and the runs directory, so a rewritten ledger contradicts the dashboard's history
    (``parallelcbf ledger verify --prefect``)."""
    head, genesis = ledger.head(), ledger.genesis()
    if head is not None and genesis is not None:
        seq, entry_hash = head
        publish_markdown(HEAD_KEY, head_markdown(str(ledger.path), seq, entry_hash, genesis),
                         f"Ledger head after this run: seq {seq}")


def published_heads(page: int = 200) -> list[Witnessed]:
    """Every ``ledger-head`` artifact the Prefect API holds (the server at
    ``PREFECT_API_URL``, else this profile's local database), as witnesses."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    found: list[Witnessed] = []
    wanted = ArtifactFilter(key=ArtifactFilterKey(any_=[HEAD_KEY]))
    with get_client(sync_client=True) as client:
        offset = 0
        while True:
            batch = client.read_artifacts(artifact_filter=wanted, limit=page, offset=offset)
            for artifact in batch:
                parsed = parse_head_markdown(str(artifact.data or ""))
                if parsed is None:
                    continue
                path, seq, entry_hash, genesis = parsed
                created = artifact.created.astimezone(dt.UTC).isoformat(
                    timespec="microseconds") if artifact.created else None
                found.append(Witnessed(
                    f"the Prefect artifacts {HEAD_KEY}", seq, entry_hash, genesis, path,
                    created, f"flow run {artifact.flow_run_id}"))
            if len(batch) < page:
                return found
            offset += page
