"""Shared test configuration: Hypothesis profiles (CI runs more examples, ``make test-fast``
fewer) and the ``integration`` mark of every test under tests/flows, tests/examples and
tests/docs (they start Prefect, subprocesses or whole training runs; ``make test-fast`` leaves
them out)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from budget import FAST
from hypothesis import HealthCheck, settings

settings.register_profile(
    "dev", deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "ci", deadline=None, max_examples=200, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "fast", deadline=None, max_examples=15, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("ci" if os.environ.get("CI") else "fast" if FAST else "dev")


def _torch_threads() -> int:
    """Torch's intra-op threads in each test process: at most 2, and no more than this
    process's share of the cores. ``make test`` runs one pytest-xdist worker per core, so each
    worker gets 1: two threads per worker on a machine whose every core already runs a worker
    wait on each other at every parallel op (on 2 cores, a ``torch.sqrt`` of 6,144 floats took
    8 ms instead of 12 us). The tests of the kernels' thread split set their own counts."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT") or 1)
    return max(1, min(2, (os.cpu_count() or 1) // workers))


torch.set_num_threads(_torch_threads())


# Prefect: offline, quiet, and one ephemeral API for the whole test run (starting one costs
# 10-20 s). Set before anything imports prefect.
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
# subprocesses that start their own ephemeral API (the kill-and-resume test) on a loaded 2-core
# machine can take longer than Prefect's default 20 s
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
# every ledger commit appends its head to the witness file (ledger.witness): in tests one file
# per session, never the user's own
os.environ["PARALLELCBF_WITNESS"] = str(
    Path(tempfile.mkdtemp(prefix="parallelcbf-witness-")) / "witness.jsonl"
)


@pytest.fixture(scope="session")
def prefect_harness() -> Iterator[None]:
    """One Prefect test harness (a temporary database and API) shared by every flow test."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


#: test directories whose tests drive the product from outside (flows on Prefect, the examples,
#: the docs' commands): ``make test`` runs them, ``make test-fast`` does not
INTEGRATION_DIRS = ("flows", "examples", "docs")


#: the test files that take longest in ``make test`` (seconds on 2 cores, roughly: only the
#: order matters). They run first, so that pytest-xdist's workers end on short files instead
#: of one worker finishing a long file while the other waits. ``make test`` hands out whole
#: files (``--dist loadfile``): a module-scoped fixture (a collection, a trained teacher, a
#: scratch ledger) is set up once, not once on each worker that gets some of its tests.
SLOWEST_FILES = {
    "core/safety/test_native.py": 110,  # one test of 70-85 s (a kernel build without AVX2)
    "flows/test_train_flow.py": 85,
    "flows/test_collect_resume.py": 80,
    "core/safety/test_mujoco_sweeps.py": 75,
    "flows/test_dashboard_browser.py": 60,  # one test
    "flows/test_interrupts.py": 60,
    "flows/test_collect_flow.py": 40,
    "core/safety/test_sweeps.py": 35,
    "core/safety/test_filter.py": 30,
    "flows/test_substitution_flow.py": 27,
    "ledger/test_ledger_limits.py": 27,
    "docs/test_doc_blocks.py": 27,
    "core/safety/test_chance.py": 25,
    "core/ops/test_checkpoint.py": 25,
    "flows/test_mujoco_campaign.py": 20,  # one test
    "examples/test_examples.py": 20,
    "flows/test_ledger_cli.py": 18,
    "flows/test_report.py": 16,
    "core/safety/test_backup.py": 16,
}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    root = Path(__file__).parent
    weight = {}
    for item in items:
        parts = item.path.relative_to(root).parts
        if parts and parts[0] in INTEGRATION_DIRS:
            item.add_marker(pytest.mark.integration)
        weight[item.nodeid] = SLOWEST_FILES.get("/".join(parts), 0)
    items.sort(key=lambda item: -weight[item.nodeid])  # stable: the rest keep their order
