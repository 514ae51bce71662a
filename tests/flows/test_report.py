"""Run plots (PNG, recorded in the ledger) and the self-contained HTML report of a run."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from collect_support import latest_artifact, training_spec
from typer.testing import CliRunner

from ledger import Ledger
from parallelcbf_core.data.schema import META_SCENE

pytestmark = pytest.mark.usefixtures("prefect_harness")

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
IMG = '<img src="data:image/png;base64,'


def tiny_training_spec(path: Path) -> Path:
    return training_spec(path, name="tiny-report")


def _synthetic_shard(path: Path, scene: str, episodes: int = 2, steps: int = 5) -> Path:
    """A shard with just the columns the plots read (positions, one obstacle slot)."""
    n = episodes * steps
    columns: dict[str, Any] = {
        "episode_id": pa.array([e for e in range(episodes) for _ in range(steps)], pa.int64()),
        "t": pa.array([t for _ in range(episodes) for t in range(steps)], pa.int32()),
        "intervened": pa.array([i % 3 == 0 for i in range(n)]),
        "h_hard": pa.array([0.1 * i for i in range(n)], pa.float32()),
    }
    for i in range(12):
        columns[f"obs_{i}"] = pa.array([0.5 * (i % 4) for _ in range(n)], pa.float32())
    columns["obs_11"] = pa.array([1.0] * n, pa.float32())  # slot 0 is a real obstacle
    table = pa.table(columns).replace_schema_metadata({META_SCENE: scene.encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)
    return path


def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG_MAGIC


def test_plot_functions_write_pngs(tmp_path: Path) -> None:
    from tasks.plots import plot_barriers, plot_bc, plot_ppo, plot_trajectories, plot_yields

    shards = [_synthetic_shard(tmp_path / f"scene={s}" / "shard-0.parquet", s)
              for s in ("open", "single")]
    rows = [{"bucket": "open", "observed_yield": 0.95, "predicted_yield": 0.97},
            {"bucket": "multi", "observed_yield": math.nan, "predicted_yield": 0.45}]
    bc = [{"epoch": e, "bc/train_loss": 1.0 / e, "bc/val_loss": 1.2 / e} for e in (1, 2, 3)]
    ppo = [{"ppo/return": float(i), "ppo/success_rate": 0.1 * i, "ppo/kl_to_anchor": 0.01,
            "ppo/approx_kl": 0.002} for i in range(3)]
    written = [
        plot_yields(rows, tmp_path / "p" / "yields.png", tolerance_pp=5.0),
        plot_barriers(shards, tmp_path / "p" / "barriers.png"),
        plot_bc(bc, tmp_path / "p" / "bc.png"),
        plot_ppo(ppo, tmp_path / "p" / "ppo.png"),
        plot_trajectories(shards, tmp_path / "p" / "trajectories.png", per_scene=1),
        plot_bc([], tmp_path / "p" / "empty.png"),  # an empty history still renders
    ]
    assert all(_is_png(p) for p in written), written
    assert not list((tmp_path / "p").glob(".*.tmp"))  # atomic: no temporary left behind


def test_uav_trajectories_render_in_3d(tmp_path: Path) -> None:
    from parallelcbf_core.algorithms import ScriptedTeacher
    from parallelcbf_core.data.collection import collect_episodes
    from parallelcbf_core.data.shards import write_shard
    from parallelcbf_core.envs.factory import environment
    from tasks.plots import plot_trajectories

    uav = environment("mujoco_uav")
    result = collect_episodes("single", 3, seed=3, make_env=uav.make,
                              teacher=ScriptedTeacher.for_environment("mujoco_uav"))
    shard = write_shard(result.table, tmp_path / "scene=single" / "s.parquet", scene="single")
    path = plot_trajectories([shard.path], tmp_path / "uav.png", environment="mujoco_uav")
    assert _is_png(path)
    with pytest.raises(ValueError, match="environment must be one of"):
        plot_trajectories([shard.path], tmp_path / "bad.png", environment="nope")


def test_record_plots_records_each_png_in_one_block(tmp_path: Path) -> None:
    from tasks.plots import plot_bc, record_plots

    paths = [plot_bc([{"epoch": 1, "bc/train_loss": 1.0, "bc/val_loss": 1.0}],
                     tmp_path / f"{name}.png") for name in ("a", "b")]
    ledger = Ledger.in_runs_dir(tmp_path)
    (tmp_path / "bc.pt").write_bytes(b"weights")
    with ledger.writer() as w:
        parent = w.record_artifact(tmp_path / "bc.pt", "checkpoint", stage="bc")
    shas = record_plots(tmp_path, "run-1", "bc", paths, [parent])
    rows = ledger.query("SELECT sha256, stage, run_id, seq FROM artifacts WHERE kind = 'plot' "
                        "ORDER BY seq").to_pylist()
    assert [r["sha256"] for r in rows] == shas
    assert {(r["stage"], r["run_id"]) for r in rows} == {("bc", "run-1")}
    assert ledger.verify().ok
    parents = ledger.query("SELECT DISTINCT parent_sha256 FROM lineage").column(0).to_pylist()
    assert parents == [parent]


def test_report_refuses_unknown_run(tmp_path: Path) -> None:
    from flows.cli import app
    from tasks.plots import plot_bc, record_plots

    record_plots(tmp_path, "run-1", "bc", [plot_bc([], tmp_path / "a.png")], [])
    result = CliRunner().invoke(app, ["report", "nope", "--runs-dir", str(tmp_path)])
    assert result.exit_code == 2, result.output
    assert "no run 'nope'" in result.output


@pytest.mark.slow
def test_collect_and_train_then_report(tmp_path: Path) -> None:
    from flows.cli import app
    from flows.collect import collect_flow
    from flows.train import train_flow

    spec = tiny_training_spec(tmp_path / "spec.yaml")
    runs = tmp_path / "runs"
    collected = collect_flow(str(spec), runs_dir=str(runs))
    trained = train_flow(str(spec), runs_dir=str(runs))
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok

    plots = ledger.query("SELECT run_id, stage, path, sha256 FROM artifacts "
                         "WHERE kind = 'plot' ORDER BY seq").to_pylist()
    assert [(p["run_id"], p["stage"]) for p in plots] == [
        (collected["run_id"], "collect")] * 3 + [
        (trained["run_id"], "bc"), (trained["run_id"], "ppo")]
    assert all(_is_png(ledger.resolve_path(p["path"])) for p in plots)
    # lineage: collection plots from the shards, training plots from that stage's policy
    policy = {r["stage"]: r["sha256"] for r in ledger.query(
        "SELECT stage, sha256 FROM artifacts WHERE kind = 'checkpoint'").to_pylist()}
    edges = {(r["child_sha256"], r["parent_sha256"])
             for r in ledger.query("SELECT * FROM lineage").to_pylist()}
    assert (plots[3]["sha256"], policy["bc"]) in edges
    assert (plots[4]["sha256"], policy["ppo"]) in edges
    shards = ledger.query("SELECT sha256 FROM artifacts WHERE kind = 'shard' "
                          "AND stage = 'collect'").column(0).to_pylist()
    assert all((plots[0]["sha256"], s) in edges for s in shards)

    # the dashboard: each flow's summary and progress, built from the same ledger
    train_summary = latest_artifact("train-summary")
    assert str(train_summary.flow_run_id) == trained["run_id"]
    assert train_summary.data.startswith("# train run of `tiny-report`: completed")
    assert "| stage0 | open | 8 |" in train_summary.data
    assert f"From collection run `{collected['run_id']}`" in train_summary.data
    assert "| bc | bc/val_loss |" in train_summary.data
    assert latest_artifact("train-progress").data == 100.0
    assert "| audit | audit/failed_checks | 0 |" in latest_artifact("collect-summary").data

    runner = CliRunner()
    for run_id, expected in ((collected["run_id"], 3), (trained["run_id"], 2)):
        result = runner.invoke(app, ["report", run_id, "--runs-dir", str(runs)])
        assert result.exit_code == 0, result.output
        path = Path(result.output.strip().splitlines()[-1])
        assert path == runs / "reports" / run_id / "report.html"
        html = path.read_text()
        assert "<h2>Gates</h2>" in html and "<th>threshold</th>" in html
        assert html.count(IMG) == expected
        assert "http://" not in html and "https://" not in html  # self-contained
    train_html = (runs / "reports" / trained["run_id"] / "report.html").read_text()
    assert "stage0" in train_html and "<h2>Evaluations</h2>" in train_html
    # the settings the run executed with, from the committed spec
    assert "<th>environment</th>" in train_html and "<th>safety</th>" in train_html
    assert "&quot;gamma&quot;: 0.25" in train_html and "&quot;name&quot;: &quot;toy2d&quot;" in \
        train_html
    collect_html = (runs / "reports" / collected["run_id"] / "report.html").read_text()
    assert "<td>audit_report</td>" in collect_html  # each report lists its own run's artifacts
    assert "<td>audit_report</td>" not in train_html

    tampered = ledger.resolve_path(plots[3]["path"])
    tampered.write_bytes(tampered.read_bytes() + b"\0")
    result = runner.invoke(app, ["report", trained["run_id"], "--runs-dir", str(runs)])
    assert result.exit_code == 2, result.output
    assert str(tampered) in result.output.replace("\n", "")
    assert "does not verify" in result.output


def test_report_highlights_the_halting_gate_and_escapes_text(tmp_path: Path) -> None:
    from tasks.report import write_report

    ledger = Ledger.in_runs_dir(tmp_path)
    dump = tmp_path / "dump.json"
    dump.write_text("{}")
    with ledger.writer() as w:
        w.record_run_started("run-9", "train", "<camp>", "a" * 64, {}, None)
        w.record_artifact(dump, "forensics", run_id="run-9", stage="bc")
        w.record_gate("run-9", "bc", "bc/val_loss", 0.5, 1.0, True, op="<=")
        w.record_gate("run-9", "bc", "bc/train_val_ratio", math.inf, 3.0, False, op="<=",
                      message="<script>alert(1)</script>")
        w.record_run_finished("run-9", "halted")
    html = write_report(tmp_path, "run-9").read_text()
    assert html.count('<tr class="halt">') == 1
    assert ("Halted by gate bc (bc criterion): <code>bc/train_val_ratio</code> = inf, "
            "needs &lt;= 3 "
            "(&lt;script&gt;alert(1)&lt;/script&gt;)") in html
    assert "<script>" not in html and "&lt;script&gt;" in html and "&lt;camp&gt;" in html
    assert "a" * 64 in html and "<p><em>none recorded</em></p>" in html
