"""One self-contained HTML report of a run, built from the ledger alone.

``write_report`` reads the run, its spec hash, yields, gate verdicts, evaluations and
artifacts from the ledger's views, re-hashes every plot the run recorded and embeds it as a
base64 PNG: no network, no external CSS or JavaScript. A plot whose file is missing or no
longer hashes to its record is refused, so the report never shows an image the ledger does
not vouch for.
"""

from __future__ import annotations

import base64
import contextlib
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from html import escape
from pathlib import Path
from typing import Any

from ledger import Ledger
from ledger.liveness import running_runs
from parallelcbf_core.data.integrity import atomic_write_text, sha256_file

_SAFE_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")

_STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; }
th { background: #f0f0f0; }
tr.halt td { background: #fdd; font-weight: bold; }
tr.fail td { background: #fee; }
code { font-size: 0.9em; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; }
.status-halted, .status-failed { color: #b00; font-weight: bold; }
.status-completed { color: #070; font-weight: bold; }
.status-interrupted, .status-running { color: #a60; font-weight: bold; }
"""


class ReportError(ValueError):
    """The report cannot be built: an unknown run, or a plot that does not verify."""


def _text(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return "NaN" if math.isnan(value) else f"{value:.6g}"
    return str(value)


def _table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str],
           row_class: Any = None) -> str:
    if not rows:
        return "<p><em>none recorded</em></p>\n"
    head = "".join(f"<th>{escape(c)}</th>" for c in columns)
    body = []
    for row in rows:
        css = row_class(row) if row_class else None
        attr = f' class="{escape(css)}"' if css else ""
        cells = "".join(f"<td>{escape(_text(row.get(c)))}</td>" for c in columns)
        body.append(f"<tr{attr}>{cells}</tr>")
    return f"<table><tr>{head}</tr>\n" + "\n".join(body) + "\n</table>\n"


def _verified_plot(ledger: Ledger, row: Mapping[str, Any]) -> bytes:
    file = ledger.resolve_path(str(row["path"]))
    if not file.is_file():
        raise ReportError(f"plot {file} is missing (recorded sha256 {row['sha256']})")
    data = file.read_bytes()
    actual = sha256_file(file)
    if actual != row["sha256"]:
        raise ReportError(f"plot {file} does not verify: sha256 {actual} but the ledger "
                          f"records {row['sha256']}")
    return data


def _yields(ledger: Ledger, run: Mapping[str, Any]) -> tuple[list[dict[str, Any]], str | None]:
    """The run's own yield rows; for a run that recorded none (training), those of the latest
    collection of the same spec, with that collection's run id."""
    columns = ("bucket, attempts, accepted, observed_yield, predicted_yield, delta_pp, "
               "delta_sigma, run_id")
    rows = ledger.query(f"SELECT {columns} FROM yields WHERE run_id = ? ORDER BY seq",
                        [run["run_id"]]).to_pylist()
    if rows or not run.get("prereg_sha256"):
        return rows, None
    rows = ledger.query(
        f"SELECT {columns} FROM yields WHERE prereg_sha256 = ? AND run_id = ("
        "SELECT run_id FROM yields WHERE prereg_sha256 = ? ORDER BY seq DESC LIMIT 1) "
        "ORDER BY seq", [run["prereg_sha256"], run["prereg_sha256"]]).to_pylist()
    return rows, (str(rows[0]["run_id"]) if rows else None)


@dataclass(frozen=True)
class RunRecord:
    """Everything the ledger holds about one run, as plain rows (the report's and the
    dashboard summary's single source)."""

    run: dict[str, Any]
    gates: list[dict[str, Any]]
    evaluations: list[dict[str, Any]]
    artifacts: list[dict[str, Any]]
    yields: list[dict[str, Any]]
    #: the collection run the yields come from, when it is not this run
    yields_from: str | None
    #: for a run recorded ``running``: its status with its writer process's state
    #: (``running (stale: process gone)``, ...; ``ledger.liveness``)
    running_status: str | None = None

    @property
    def status(self) -> str:
        """The recorded status; for a ``running`` run, whether its process is still alive."""
        return self.running_status or str(self.run["status"])

    @property
    def halted_by(self) -> str | None:
        """The name of the gate that halted the run (its forensics dump is recorded under it)."""
        if self.status != "halted":
            return None
        gates = [a["stage"] for a in self.artifacts if a["kind"] == "forensics"]
        return str(gates[-1]) if gates else None

    @property
    def halting_gates(self) -> list[dict[str, Any]]:
        """The failed criteria of a halted run (empty otherwise)."""
        if self.status != "halted":
            return []
        return [g for g in self.gates if not g["passed"]]


def load_run(ledger: Ledger, run_id: str) -> RunRecord:
    """The run's rows from the ledger's views (raises ReportError for an unknown run)."""
    runs = ledger.query("SELECT * FROM runs WHERE run_id = ?", [run_id]).to_pylist()
    if not runs:
        raise ReportError(f"no run {run_id!r} in the ledger {ledger.path}")
    run = runs[-1]
    gates = ledger.query(
        "SELECT stage, metric, value, op, threshold, passed, message FROM gates "
        "WHERE run_id = ? ORDER BY seq", [run_id]).to_pylist()
    evaluations = ledger.query(
        "SELECT stage, scene, episodes, success, collision, out_of_arena, timeout "
        "FROM evaluations WHERE run_id = ? ORDER BY seq", [run_id]).to_pylist()
    artifacts = ledger.query(
        "SELECT kind, stage, path, bytes, rows, sha256, created_at FROM artifacts "
        "WHERE run_id = ? ORDER BY seq", [run_id]).to_pylist()
    yields, yields_from = _yields(ledger, run)
    running = running_runs(ledger, run_id) if run["status"] == "running" else []
    return RunRecord(run, gates, evaluations, artifacts, yields, yields_from,
                     running[-1].status if running else None)


def render_report(ledger: Ledger, run_id: str) -> str:
    """The report's HTML (raises ReportError for an unknown run or a plot that fails)."""
    record = load_run(ledger, run_id)
    run, status, gates = record.run, record.status, record.gates
    evaluations, artifacts = record.evaluations, record.artifacts
    plots = [a for a in artifacts if a["kind"] == "plot"]
    images = [(a, _verified_plot(ledger, a)) for a in plots]  # all verified before rendering
    yields = record.yields
    yields_note = (f"<p>From collection run <code>{escape(record.yields_from)}</code> of the "
                   "same spec.</p>\n") if record.yields_from else ""

    halted = status == "halted"

    def gate_class(row: Mapping[str, Any]) -> str | None:
        if row.get("passed"):
            return None
        return "halt" if halted else "fail"

    run_row = {**run, "status": status}
    for column in ("parameters", "environment", "safety"):  # JSON: one canonical line each
        value = run.get(column)
        if isinstance(value, str):
            with contextlib.suppress(ValueError):
                run_row[column] = json.dumps(json.loads(value), sort_keys=True)
    title = f"Run {run_id} ({run.get('flow')}, {run.get('campaign')})"
    parts = [
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">",
        f"<title>{escape(title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{escape(title)}</h1>",
        f"<p>Status: <span class=\"status-{escape(str(run['status']))}\">{escape(status)}"
        "</span></p>",
        *[f"<p class=\"status-halted\">Halted by gate {escape(record.halted_by or '?')} "
          f"({escape(str(g['stage']))} criterion): "
          f"<code>{escape(str(g['metric']))}</code> = {escape(_text(g['value']))}, needs "
          f"{escape(str(g['op']))} {escape(_text(g['threshold']))} "
          f"({escape(str(g['message']))})</p>" for g in record.halting_gates],
        f"<p>Spec (pre-registration) SHA-256: <code>{escape(_text(run['prereg_sha256']))}"
        "</code></p>",
        "<h2>Run</h2>",
        _table([run_row], ["run_id", "flow", "campaign", "status", "started_at",
                           "finished_at", "code_version", "parameters"]),
        "<h3>Settings the run executed with (from the committed spec)</h3>",
        _table([run_row], ["environment", "safety"]),
        "<h2>Yields</h2>", yields_note,
        _table(yields, ["bucket", "attempts", "accepted", "observed_yield",
                        "predicted_yield", "delta_pp", "delta_sigma"]),
        "<h2>Gates</h2>",
        _table(gates, ["stage", "metric", "value", "op", "threshold", "passed", "message"],
               gate_class),
        "<h2>Evaluations</h2>",
        _table(evaluations, ["stage", "scene", "episodes", "success", "collision",
                             "out_of_arena", "timeout"]),
        "<h2>Plots</h2>",
    ]
    if not images:
        parts.append("<p><em>none recorded</em></p>")
    for artifact, data in images:
        encoded = base64.b64encode(data).decode("ascii")
        caption = f"{artifact['stage']}: {artifact['path']} (sha256 {artifact['sha256']})"
        parts.append(f"<figure><img src=\"data:image/png;base64,{encoded}\" "
                     f"alt=\"{escape(str(artifact['path']))}\">"
                     f"<figcaption>{escape(caption)}</figcaption></figure>")
    parts += [
        "<h2>Artifacts</h2>",
        _table(artifacts, ["kind", "stage", "path", "bytes", "rows", "sha256", "created_at"]),
        f"<p>Built from the ledger <code>{escape(str(ledger.path))}</code>.</p>",
        "</body></html>\n",
    ]
    return "\n".join(parts)


def write_report(runs_dir: str | os.PathLike[str], run_id: str) -> Path:
    """Write ``runs/reports/<run_id>/report.html`` for a collect or train run; returns it."""
    if not _SAFE_RUN_ID.fullmatch(run_id):
        raise ReportError(f"not a run id: {run_id!r}")
    ledger = Ledger.in_runs_dir(runs_dir)
    html = render_report(ledger, run_id)
    path = Path(runs_dir) / "reports" / run_id / "report.html"
    atomic_write_text(path, html)
    return path
