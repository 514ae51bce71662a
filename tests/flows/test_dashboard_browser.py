"""The dashboard in a real browser: a local Prefect server, the smoke collection run against it
from the command line (one run that completes, one that a gate halts), and headless Chromium
(Debian's ``chromium``, driven by Playwright) checking what a user would look for, in both of
Prefect 3.9's UIs: V1 (at ``/``, which says it "will be removed in Prefect 3.10") and V2 (at
``/v2``, the default from 3.10). Screenshots go to ``test-artifacts/dashboard/``.

``.ci/run`` installs chromium and sets ``PARALLELCBF_REQUIRE_BROWSER=1``, so there a missing
browser fails the test instead of skipping it.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from collect_support import CAMPAIGNS, tiny_spec

from ledger import Ledger

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = Path("/usr/bin/chromium")
SCREENSHOTS = REPO / "test-artifacts" / "dashboard"
BIN = Path(sys.executable).parent

pytestmark = pytest.mark.slow


def _browser_or_skip() -> None:
    missing = []
    if not CHROMIUM.exists():
        missing.append(f"{CHROMIUM} (apt-get install chromium)")
    try:
        import playwright  # noqa: F401
    except ImportError:
        missing.append("the playwright package (pip install -e '.[dev]')")
    if missing:
        message = "the browser test needs " + " and ".join(missing)
        if os.environ.get("PARALLELCBF_REQUIRE_BROWSER"):
            pytest.fail(message)
        pytest.skip(message)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_healthy(url: str, server: subprocess.Popen[bytes], timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"the Prefect server exited with {server.returncode}")
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as response:
                if response.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.5)
    raise TimeoutError(f"the Prefect server at {url} was not healthy within {timeout:.0f} s")


@pytest.fixture()
def server_env(tmp_path: Path) -> Iterator[dict[str, str]]:
    """A local Prefect server (SQLite in tmp_path) on a free loopback port, and the env that
    points the CLI and the dashboard at it."""
    _browser_or_skip()
    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(tmp_path / "prefect-home"), PREFECT_API_URL=api,
               PREFECT_UI_API_URL=api, PREFECT_SERVER_ANALYTICS_ENABLED="false",
               DO_NOT_TRACK="1")
    log = (tmp_path / "server.log").open("wb")
    server = subprocess.Popen(
        [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
        env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )
    try:
        _wait_healthy(api, server)
        yield env
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()


def _collect(env: dict[str, str], campaign: Path, runs: Path) -> tuple[int, str]:
    done = subprocess.run(
        [str(BIN / "parallelcbf"), "run", "collect", "--campaign", str(campaign),
         "--runs-dir", str(runs)],
        env=env, cwd=REPO, capture_output=True, text=True, timeout=600,
    )
    rows = Ledger.in_runs_dir(runs).query(
        "SELECT run_id FROM runs ORDER BY started_at DESC LIMIT 1").to_pylist()
    assert rows, done.stdout + done.stderr
    return done.returncode, str(rows[0]["run_id"])


#: the UIs a Prefect 3.9 server serves: name -> path prefix
UIS = {"v1": "", "v2": "/v2"}


def _open_run(page: Any, base: str, run_id: str) -> None:
    page.goto(f"{base}/runs/flow-run/{run_id}")
    page.get_by_text("collect", exact=True).first.wait_for(timeout=60_000)
    skip = page.get_by_text("Skip", exact=True)  # the community sign-up modal, first visit
    if skip.count():
        skip.first.click()


def _open_artifact(page: Any, ui: str, key: str) -> None:
    if ui == "v1":
        page.locator("li#artifacts").click()
    else:  # V2: the run page's tabs are ARIA tabs
        page.get_by_role("tab", name="Artifacts").click()
    page.get_by_text(key, exact=True).first.click()


def _body_with(page: Any, *needles: str) -> str:
    """The page's text once it holds every needle, read in the same moment as the check: a UI
    may render the page before the markdown is in, or render it again as its route settles."""
    handle = page.wait_for_function(
        "needles => { const text = document.body.innerText;"
        " return needles.every(n => text.includes(n)) ? text : null; }",
        arg=list(needles), timeout=60_000)
    return str(handle.json_value())


def _open_summary(page: Any, ui: str, heading: str) -> str:
    _open_artifact(page, ui, "collect-summary")
    return _body_with(page, heading, "Ledger head")


def _run_state_and_summary(page: Any, base: str, ui: str, run_id: str, state: str,
                           name: str, heading: str) -> str:
    """Open the run, wait for its state, open its summary; screenshots of both."""
    _open_run(page, base, run_id)
    page.get_by_text(state, exact=True).first.wait_for(timeout=60_000)
    page.screenshot(path=str(SCREENSHOTS / f"{ui}-{name}-run.png"), full_page=True)
    text = _open_summary(page, ui, heading)
    page.screenshot(path=str(SCREENSHOTS / f"{ui}-{name}-summary.png"), full_page=True)
    return text


def test_dashboard_shows_runs_states_and_summaries(server_env: dict[str, str],
                                                   tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    runs = tmp_path / "runs"
    code, completed = _collect(server_env, CAMPAIGNS / "smoke.yaml", runs)
    assert code == 0
    halting = tiny_spec(tmp_path, name="halting",
                        predicted_yield__per_bucket={"open": 0.5, "single": 0.995,
                                                     "multi": 0.95, "dynamic": 0.99})
    code, halted = _collect(server_env, halting, runs)
    assert code == 1  # halted by a gate

    server = server_env["PREFECT_API_URL"].removesuffix("/api")
    if SCREENSHOTS.exists():
        shutil.rmtree(SCREENSHOTS)
    SCREENSHOTS.mkdir(parents=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=str(CHROMIUM),
            args=["--headless", "--no-sandbox", "--disable-gpu",
                  "--disable-background-networking"],
        )
        for ui, prefix in UIS.items():  # a context each: no UI preference carried over
            context = browser.new_context(viewport={"width": 1400, "height": 1000})
            _check_ui(context.new_page(), server + prefix, ui, completed, halted)
            context.close()
        browser.close()
    assert all((SCREENSHOTS / f"{ui}-{n}.png").stat().st_size > 10_000 for ui in UIS for n in
               ("completed-run", "completed-summary", "completed-plots", "halted-run",
                "halted-summary"))


def _check_ui(page: Any, base: str, ui: str, completed: str, halted: str) -> None:
    """What a user looks for, in one UI: both runs' states, the completed run's summary and
    plots, the halted run's summary leading with the gate that halted it."""
    text = _run_state_and_summary(page, base, ui, completed, "Completed", "completed",
                                  "collect run of smoke: completed")
    for bucket in ("open", "single", "multi", "dynamic"):
        assert f"{bucket}\t" in text  # a row of the yield table
    assert "observed_yield" in text and "Dataset audit: PASSED" in text
    assert "yield/multi" in text and "audit/failed_checks" in text  # gate verdicts
    assert "Halted by" not in text

    _open_run(page, base, completed)
    _open_artifact(page, ui, "plots")
    widths = page.wait_for_function(  # read in the same moment as the check (see _body_with)
        "() => { const shown = Array.from(document.images)"
        ".filter(i => i.src.startsWith('data:image/png') && i.complete)"
        ".map(i => [i.alt, i.naturalWidth]); return shown.length >= 3 ? shown : null; }",
        timeout=60_000).json_value()
    assert sorted(alt for alt, _ in widths) == ["barriers", "trajectories", "yields"]
    assert all(width > 100 for _, width in widths)  # decoded, not broken images
    page.screenshot(path=str(SCREENSHOTS / f"{ui}-completed-plots.png"), full_page=True)

    text = _run_state_and_summary(page, base, ui, halted, "Failed", "halted",
                                  "collect run of halting: halted")
    assert "Halted by gate audit (collection criterion): yield/open = 1, needs <= 0.6" in text
