"""Collection across processes: kill-and-resume, threads against Dask, and the CLI's edges."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from collect_support import shard_hashes, tiny_spec
from typer.testing import CliRunner

from flows.cli import app
from ledger import Ledger, LedgerError

pytestmark = pytest.mark.usefixtures("prefect_harness")
REPO = Path(__file__).resolve().parents[2]


def _recorded_shards(runs: Path) -> int:
    ledger = Ledger.in_runs_dir(runs)
    if not ledger.path.exists():
        return 0
    try:
        table = ledger.query("SELECT count(*) AS n FROM artifacts WHERE kind = 'shard'",
                             lock_timeout=0.5)
    except LedgerError:  # the writer holds it right now
        return -1
    return int(table.column("n")[0].as_py())


@pytest.fixture(scope="module")
def reference_hashes(prefect_harness: None, tmp_path_factory: pytest.TempPathFactory
                     ) -> dict[str, str]:
    """The shard hashes of one uninterrupted collection of the tiny spec on threads (the
    default workers): what every other way of collecting it must write, whatever its workers
    or runner."""
    from flows.collect import collect_flow

    tmp = tmp_path_factory.mktemp("reference")
    collect_flow(str(tiny_spec(tmp)), runs_dir=str(tmp / "runs"))
    hashes = shard_hashes(tmp / "runs")
    assert len(hashes) == 5
    return hashes


@pytest.mark.slow
def test_killed_campaign_resumes_to_the_same_shards(tmp_path: Path,
                                                    reference_hashes: dict[str, str]) -> None:
    from flows.collect import collect_flow

    spec = tiny_spec(tmp_path)

    runs = tmp_path / "runs"
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect-home")}
    env.pop("PREFECT_API_URL", None)  # its own ephemeral API, as a user's process would have
    proc = subprocess.Popen(
        [sys.executable, "-m", "flows.cli", "run", "collect", "--campaign", str(spec),
         "--runs-dir", str(runs), "--workers", "1"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        start_new_session=True,
    )
    deadline = time.monotonic() + 240
    try:
        while _recorded_shards(runs) < 2:
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "the campaign never recorded two shards"
            time.sleep(0.1)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    recorded_before = _recorded_shards(runs)
    assert 2 <= recorded_before < 5, "the kill should land mid-campaign"
    assert Ledger.in_runs_dir(runs).verify().ok  # nothing half-written

    summary = collect_flow(str(spec), runs_dir=str(runs))
    assert summary["reused_shards"] == recorded_before
    assert shard_hashes(runs) == reference_hashes
    assert summary["audit_passed"]  # no episode duplicated or lost
    ledger = Ledger.in_runs_dir(runs)
    assert ledger.verify().ok
    statuses = ledger.query("SELECT status FROM runs ORDER BY started_at").to_pylist()
    assert [s["status"] for s in statuses] == ["running", "completed"]  # the killed run


@pytest.mark.slow
def test_dask_and_threads_write_identical_shards(tmp_path: Path,
                                                reference_hashes: dict[str, str]) -> None:
    from flows.collect import collect_flow
    from flows.runners import make_task_runner

    spec = tiny_spec(tmp_path)
    dask = tmp_path / "dask"
    summary = collect_flow.with_options(task_runner=make_task_runner("dask", 2))(
        str(spec), runs_dir=str(dask))
    assert shard_hashes(dask) == reference_hashes
    pids = {shard["pid"] for shard in summary["shards"]}
    assert os.getpid() not in pids  # really collected in the Dask worker processes


@pytest.mark.slow
def test_existing_dask_cluster_by_address(tmp_path: Path,
                                          reference_hashes: dict[str, str]) -> None:
    from distributed import LocalCluster

    from flows.collect import collect_flow
    from flows.runners import make_task_runner

    spec = tiny_spec(tmp_path)
    dask = tmp_path / "dask"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        runner = make_task_runner("dask", dask_address=cluster.scheduler_address)
        collect_flow.with_options(task_runner=runner)(str(spec), runs_dir=str(dask))
    assert shard_hashes(dask) == reference_hashes


def _worker_setup() -> tuple[str | None, str]:
    import os as os_
    import signal as signal_

    handler = signal_.getsignal(signal_.SIGINT)
    return os_.environ.get("PREFECT_API_URL"), getattr(handler, "__qualname__", str(handler))


def test_local_dask_workers_use_the_runs_api_and_leave_ctrl_c_to_it() -> None:
    """The local cluster's workers report to the run's own Prefect API (without its address
    each started an ephemeral server of its own: seconds each, and an "Aborted!" on Ctrl-C)
    and end quietly on SIGINT (no KeyboardInterrupt traceback per worker)."""
    from prefect.settings import PREFECT_API_URL

    from flows.runners import make_task_runner

    with make_task_runner("dask", 2) as runner:
        answers = runner.client.run(_worker_setup)
    assert len(answers) == 2
    for url, handler in answers.values():
        assert url == str(PREFECT_API_URL.value()).rstrip("/")
        assert handler == "_leave"


runner = CliRunner()


def test_cli_collect_prints_yields_and_where_things_are(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    result = runner.invoke(app, ["run", "collect", "--campaign", str(tiny_spec(tmp_path)),
                                 "--runs-dir", str(runs)])
    assert result.exit_code == 0, result.stderr
    for text in ("Yields", "ledger:", "intact", "shards:", "reports:"):
        assert text in result.stdout


def test_cli_bad_input_fails_before_any_work(tmp_path: Path) -> None:
    spec = tiny_spec(tmp_path)
    data = yaml.safe_load(spec.read_text())
    data["curriculum"]["attempts"]["open"] = 0.5
    unbalanced = tmp_path / "unbalanced.yaml"
    unbalanced.write_text(yaml.safe_dump(data))
    invalid = tmp_path / "invalid.yaml"
    invalid.write_text("name: tiny\nseed: -3\n")
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    cases = [
        (["--campaign", str(unbalanced), "--runs-dir", str(tmp_path / "r1")], "must sum to 1"),
        (["--campaign", str(invalid), "--runs-dir", str(tmp_path / "r2")], "seed"),
        (["--campaign", str(tmp_path / "absent.yaml"), "--runs-dir", str(tmp_path / "r3")],
         "no such campaign spec file"),
        (["--campaign", str(spec), "--runs-dir", str(a_file)], "is not a directory"),
        (["--campaign", str(spec), "--runs-dir", str(a_file / "sub")], "not writable"),
        (["--campaign", str(spec), "--runs-dir", str(tmp_path / "r4"), "--task-runner", "spark"],
         "task runner must be"),
    ]
    for args, message in cases:
        result = runner.invoke(app, ["run", "collect", *args])
        assert result.exit_code == 2, (args, result.stderr)
        assert message in result.stderr, (args, result.stderr)
        assert "Traceback" not in result.stderr
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()
