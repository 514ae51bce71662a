"""A backbone substitution's own work: the dataset artifact and the report (the paper's Table 3).

Plain functions (no Prefect), used by ``flows.substitution``. The stages themselves are the
pipeline's (``tasks.train.bc_stage_fn`` with ``stage="bc-<backbone>"`` and the backbone's
network, ``tasks.train.stage0_stage_fn`` with ``stage="stage0-<backbone>"``); this module
records the one dataset they all train on and turns their ``StageResult`` s into the report:

* ``record_dataset``: the collection's shards as one ``dataset`` artifact whose file lists the
  shards' SHA-256s in plan order, so its own SHA-256 is the dataset hash the collect flow, the
  gates and forensics name (``flows.collect._dataset_digest``), with the shards as its lineage
  parents. Every BC checkpoint of the substitution has it as its lineage parent.
* ``substitution_report``: per backbone the parameter count, the BC losses per epoch, BC
  samples/s and wall time, the Stage-0 breakdown per scene and the pre-registered criteria
  (evaluated and reported, not blocking: the experiment compares backbones, and the paper's
  GRU is the one that fails ``gates.bc``), beside the paper's figures; ``report_markdown``
  renders it, ``write_report`` writes both next to the plot.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ledger import Ledger
from parallelcbf_core.algorithms.policies import NetworkSettings
from parallelcbf_core.data.integrity import atomic_write_json, atomic_write_text, sha256_file
from parallelcbf_core.ops.prereg import PreRegistration
from parallelcbf_core.settings import plain
from tasks.summary import markdown_table
from tasks.train import StageResult

#: the paper's Table 3 ("Layer 3 algorithmic substitution: training-loss trajectory on the
#: identical V23 dataset, with all of Layers 1, 2, and 4 held constant"), row for row as
#: printed: epoch, V24 GRU (65K params) train / val, V25 Transformer (3.17M params) train / val;
#: "---" where the paper has no figure, ** where it prints the figure in bold
PAPER_TABLE3_HEADER = ("Epoch", "V24 GRU (65K params) train", "V24 GRU val",
                       "V25 Transformer (3.17M params) train", "V25 Transformer val")
PAPER_TABLE3 = (
    ("1", "0.368", "---", "0.0947", "0.0556"),
    ("2", "---", "---", "0.0460", "0.0485"),
    ("3", "---", "---", "0.0383", "0.0364"),
    ("5", "---", "---", "0.0279", "0.0263"),
    ("10", "0.082", "---", "---", "---"),
    ("30 (V24 final)", "**0.0595**", "---", "---", "---"),
    ("49 (V25 best val)", "---", "---", "---", "**0.00603**"),
    ("50 (V25 final)", "---", "---", "0.00150", "0.00604"),
)
#: the paper's per-epoch figures as numbers: backbone -> epoch -> (train, val), None: not given
PAPER_LOSSES: dict[str, dict[int, tuple[float | None, float | None]]] = {
    "gru": {1: (0.368, None), 10: (0.082, None), 30: (0.0595, None)},
    "transformer": {1: (0.0947, 0.0556), 2: (0.0460, 0.0485), 3: (0.0383, 0.0364),
                    5: (0.0279, 0.0263), 49: (None, 0.00603), 50: (0.00150, 0.00604)},
}
#: the paper's networks (Section "Algorithmic Substitution"): sizes, parameter count, result
PAPER_BACKBONES: dict[str, dict[str, Any]] = {
    "gru": {"label": "V24 GRU", "sizes": "hidden 128", "params": 65_000,
            "params_text": "~65,000 (65K)", "result": "train loss plateaus at 0.0595 (epoch 30)"},
    "transformer": {"label": "V25 Transformer",
                    "sizes": "d_model 256, 4 layers, 8 heads, context 64", "params": 3_170_000,
                    "params_text": "~3.17M",
                    "result": "best val loss 0.00603 (epoch 49); final 0.00150 / 0.00604"},
}
#: the paper's Stage-0 of the substituted Transformer (its Table 4, 100 open + 100 single)
PAPER_STAGE0 = {"backbone": "transformer", "episodes": 200, "success": 0, "collision": 0,
                "out_of_arena": 200, "timeout": 0}


@dataclass(frozen=True)
class BackboneRun:
    """One backbone of a substitution: its network settings and its two stages' results
    (``seconds`` set by the flow)."""

    backbone: str
    network: NetworkSettings
    bc: StageResult
    stage0: StageResult


def dataset_path(runs_dir: str | os.PathLike[str], spec: PreRegistration,
                 prereg_sha256: str) -> Path:
    """``runs/datasets/<campaign>-<sha12>.sha256s``: the dataset file of one committed spec."""
    return Path(runs_dir) / "datasets" / f"{spec.name}-{prereg_sha256[:12]}.sha256s"


def record_dataset(runs_dir: str | os.PathLike[str], run_id: str, spec: PreRegistration,
                   prereg_sha256: str, shard_hashes: Sequence[str]) -> str:
    """Write the dataset file (the shards' SHA-256s, one a line, in plan order, no trailing
    newline: its SHA-256 is the dataset hash) and record it as a ``dataset`` artifact with the
    shards as its parents; returns its SHA-256. A dataset already recorded whose file still
    verifies is not recorded again."""
    if not shard_hashes:
        raise ValueError(f"campaign {spec.name!r} has no shards to make a dataset of")
    path = dataset_path(runs_dir, spec, prereg_sha256)
    ledger = Ledger.in_runs_dir(runs_dir)
    text = "\n".join(shard_hashes)
    expected = hashlib.sha256(text.encode()).hexdigest()
    recorded = ledger.query(
        "SELECT count(*) AS n FROM artifacts WHERE kind = 'dataset' AND sha256 = ?",
        [expected]).column("n")[0].as_py()
    if recorded and path.is_file() and sha256_file(path) == expected:
        return expected
    sha = atomic_write_text(path, text)
    with ledger.writer() as writer:
        writer.record_artifact(path, "dataset", sha256=sha, rows=len(shard_hashes),
                               run_id=run_id, stage="dataset", parents=list(shard_hashes),
                               metadata={"prereg_sha256": prereg_sha256,
                                         "campaign": spec.name, "shards": len(shard_hashes)})
    return sha


def _number(value: Any) -> float | None:
    """A JSON-safe float: None for NaN, infinity or a missing value."""
    if value is None:
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def criteria_rows(spec: PreRegistration, stage: str,
                  metrics: Mapping[str, float]) -> list[dict[str, Any]]:
    """The spec's pre-registered criteria of ``stage`` on ``metrics``, one row each (criterion,
    metric, value, op, threshold, passed, reason); a missing or NaN value fails."""
    return [{"criterion": r.criterion.name, "metric": r.criterion.metric,
             "value": _number(r.value), "op": r.criterion.op,
             "threshold": r.criterion.threshold, "passed": r.passed, "reason": r.reason}
            for r in spec.evaluate(metrics, stage).results]


def loss_rows(runs: Sequence[BackboneRun]) -> list[dict[str, Any]]:
    """One row per (backbone, epoch): train and validation loss, BC samples/s, and the paper's
    figures for that backbone and epoch where it gives them."""
    rows = []
    for run in runs:
        paper = PAPER_LOSSES.get(run.backbone, {})
        for entry in run.bc.history:
            epoch = int(entry["epoch"])
            paper_train, paper_val = paper.get(epoch, (None, None))
            rows.append({"backbone": run.backbone, "epoch": epoch,
                         "train_loss": _number(entry.get("bc/train_loss")),
                         "val_loss": _number(entry.get("bc/val_loss")),
                         "samples_per_s": _number(entry.get("bc/samples_per_s")),
                         "paper_train_loss": paper_train, "paper_val_loss": paper_val})
    return rows


def backbone_rows(spec: PreRegistration, runs: Sequence[BackboneRun]) -> list[dict[str, Any]]:
    """One row per backbone: its sizes, parameters, BC result, throughput and wall times, the
    Stage-0 totals, and the pre-registered criteria's verdicts."""
    rows = []
    for run in runs:
        rates = [float(e["bc/samples_per_s"]) for e in run.bc.history
                 if "bc/samples_per_s" in e]
        final = run.bc.history[-1] if run.bc.history else {}
        bc_criteria = criteria_rows(spec, "bc", run.bc.metrics)
        stage0_criteria = criteria_rows(spec, "stage0", run.stage0.metrics)
        paper = PAPER_BACKBONES.get(run.backbone, {})
        rows.append({
            "backbone": run.backbone,
            "sizes": _sizes(run.network),
            "params": run.bc.params,
            "paper_params": paper.get("params"),
            "epochs": len(run.bc.history),
            "best_epoch": _int(run.bc.metrics.get("bc/best_epoch")),
            "best_val_loss": _number(run.bc.metrics.get("bc/val_loss")),
            "final_train_loss": _number(final.get("bc/train_loss")),
            "final_val_loss": _number(final.get("bc/val_loss")),
            "paper_result": paper.get("result"),
            "samples_per_s": _number(sum(rates) / len(rates)) if rates else None,
            "bc_seconds": round(run.bc.seconds, 3),
            "stage0_seconds": round(run.stage0.seconds, 3),
            "halt_reason": run.bc.halt_reason,
            "bc_criteria_passed": all(r["passed"] for r in bc_criteria),
            "stage0_success_rate": _number(run.stage0.metrics.get("stage0/success_rate")),
            "stage0_collisions": _int(run.stage0.metrics.get("stage0/collisions")),
            "stage0_out_of_arena": _int(run.stage0.metrics.get("stage0/out_of_arena")),
            "stage0_criteria_passed": all(r["passed"] for r in stage0_criteria),
            "checkpoint": run.bc.policy_path,
            "checkpoint_sha256": run.bc.policy_sha256,
            "bc_criteria": bc_criteria,
            "stage0_criteria": stage0_criteria,
        })
    return rows


def _int(value: Any) -> int | None:
    number = _number(value)
    return None if number is None else int(number)


def _sizes(network: NetworkSettings) -> str:
    if network.backbone == "mlp":
        return "hidden_sizes " + "x".join(str(h) for h in network.hidden_sizes)
    if network.backbone == "gru":
        return f"hidden {network.hidden_size}, {network.num_layers} layer(s), " \
               f"window {network.context}"
    if network.backbone == "transformer":
        return f"d_model {network.d_model}, {network.num_layers} layer(s), " \
               f"{network.num_heads} heads, context {network.context}"
    if network.backbone == "ssm":
        return f"d_model {network.d_model}, {network.num_layers} layer(s), " \
               f"d_state {network.d_state}"
    return ", ".join(f"{k} {v}" for k, v in plain(network).items() if k != "backbone")


def stage0_rows(runs: Sequence[BackboneRun]) -> list[dict[str, Any]]:
    """One row per (backbone, scene): Stage-0's gated and reported scenes as it reports them
    (episodes, success, collision, out_of_arena, timeout, success_rate)."""
    keep = ("scene", "gated", "episodes", "success", "collision", "out_of_arena", "timeout",
            "success_rate")
    return [{"backbone": run.backbone, **{k: row.get(k) for k in keep}}
            for run in runs for row in run.stage0.rows]


def substitution_report(spec: PreRegistration, prereg_sha256: str, dataset_sha256: str,
                        run_id: str, runs: Sequence[BackboneRun],
                        plot: str | None = None) -> dict[str, Any]:
    """The report as plain JSON data: the run, spec and dataset hashes, the settings every
    backbone shared (``stages.bc``, the seed), one row per backbone, per (backbone, epoch) and
    per (backbone, scene), and the paper's figures."""
    return {
        "campaign": spec.name,
        "run_id": run_id,
        "prereg_sha256": prereg_sha256,
        "dataset_sha256": dataset_sha256,
        "seed": spec.seed,
        "bc_settings": plain(spec.stages.bc),
        "environment": spec.environment.name,
        "safety_filter": spec.safety.filter,
        "backbones": backbone_rows(spec, runs),
        "losses": loss_rows(runs),
        "stage0": stage0_rows(runs),
        "plot": plot,
        "paper": {"table3_header": list(PAPER_TABLE3_HEADER),
                  "table3": [list(r) for r in PAPER_TABLE3],
                  "backbones": PAPER_BACKBONES, "stage0": PAPER_STAGE0},
    }


def report_markdown(report: Mapping[str, Any]) -> str:
    """The report (``substitution_report``) as markdown: the paper's Table 3 shape."""
    backbones = report["backbones"]
    names = ", ".join(str(b["backbone"]) for b in backbones)
    bc = report["bc_settings"]
    paper_rows = [dict(zip(PAPER_TABLE3_HEADER, r, strict=True)) for r in report["paper"]["table3"]]
    paper_backbones = [{"backbone": k, **v} for k, v in report["paper"]["backbones"].items()]
    stage0_paper = report["paper"]["stage0"]
    gates = [_words({"backbone": b["backbone"], "stage": stage, **c})
             for b in backbones for stage in ("bc", "stage0") for c in b[f"{stage}_criteria"]]
    scenes = [{**row, "gated": "gated" if row["gated"] else "reported"}
              for row in report["stage0"]]
    parts = [
        f"# Backbone substitution: {report['campaign']}\n",
        f"Run `{report['run_id']}`; spec `{report['prereg_sha256']}`.\n",
        f"**One dataset** for every backbone: `{report['dataset_sha256']}` (the `dataset` "
        "artifact in the ledger, parent of every BC checkpoint below). Same environment "
        f"(`{report['environment']}`), same filter (`{report['safety_filter']}`), same BC "
        f"settings (epochs {bc['epochs']}, batch {bc['batch_size']}, Adam lr "
        f"{bc['learning_rate']:g}, weight decay {bc['weight_decay']:g}), same seed "
        f"({report['seed']}); backbones: {names}.\n",
        "## Backbones\n",
        markdown_table([_words(b) for b in backbones],
                       ["backbone", "sizes", "params", "paper_params", "epochs", "best_epoch",
                        "best_val_loss", "final_train_loss", "final_val_loss", "samples_per_s",
                        "bc_seconds", "stage0_seconds", "bc_criteria_passed",
                        "stage0_success_rate", "stage0_criteria_passed"]),
        "`params`: the actor's parameters. `samples_per_s`: BC training samples (time steps) "
        "per second, the mean over epochs; `bc_seconds` / `stage0_seconds`: wall time of the "
        "stage in this run (a resumed stage counts only what it ran now). The criteria are the "
        "spec's pre-registered `gates.bc` and `gates.stage0`, evaluated and reported for each "
        "backbone; in a substitution they do not stop the other backbones.\n",
        *[f"- {b['backbone']}: BC stopped by its monitors: {b['halt_reason']}\n"
          for b in backbones if b["halt_reason"]],
        "\n## BC loss per epoch\n",
        markdown_table(report["losses"], ["backbone", "epoch", "train_loss", "val_loss",
                                          "samples_per_s", "paper_train_loss",
                                          "paper_val_loss"]),
        "`paper_*`: the paper's Table 3 figure for that backbone and epoch, where it gives one "
        "(its dataset: 31,415 episodes, 4.1 M steps; its sizes below).\n",
        "\n## Stage-0 per backbone and scene\n",
        markdown_table(scenes, ["backbone", "scene", "gated", "episodes", "success",
                                          "collision", "out_of_arena", "timeout",
                                          "success_rate"]),
        "The paper's Stage-0 of its Transformer (Table 4, 100 open + 100 single): "
        f"{stage0_paper['success']} success, {stage0_paper['collision']} collisions, "
        f"{stage0_paper['out_of_arena']} out of arena, {stage0_paper['timeout']} timeouts of "
        f"{stage0_paper['episodes']} episodes.\n",
        "\n## Pre-registered criteria per backbone\n",
        markdown_table(gates, ["backbone", "stage", "criterion", "value", "op", "threshold",
                               "passed"]),
        "\n## The paper's Table 3, as printed\n",
        markdown_table(paper_rows, list(PAPER_TABLE3_HEADER)),
        markdown_table(paper_backbones, ["backbone", "label", "sizes", "params_text",
                                         "result"]),
    ]
    if report.get("plot"):
        parts.append(f"\n![BC loss per backbone]({Path(str(report['plot'])).name})\n")
    return "\n".join(parts)


def _words(row: Mapping[str, Any]) -> dict[str, Any]:
    """A row whose verdicts read pass / fail (reported, not a halt)."""
    return {k: ("pass" if v else "fail") if isinstance(v, bool) else v for k, v in row.items()}


def write_report(report_dir: str | os.PathLike[str],
                 report: Mapping[str, Any]) -> tuple[Path, Path]:
    """Write ``substitution.md`` and ``substitution.json`` into ``report_dir``; returns both."""
    directory = Path(report_dir)
    markdown = directory / "substitution.md"
    data = directory / "substitution.json"
    atomic_write_text(markdown, report_markdown(report))
    atomic_write_json(data, dict(report))
    return markdown, data
