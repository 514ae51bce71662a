"""Several processes at once: writers take turns on the lock, a reader or writer that cannot
get it in time fails with a message naming the holder, and nothing is ever half-written."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ledger import Ledger, LedgerLockTimeout

REPO = Path(__file__).resolve().parents[2]


def spawn(code: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for(path: Path, proc: subprocess.Popen[str], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            pytest.fail(f"child exited early: {proc.communicate()}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("child never got ready")
        time.sleep(0.02)


HAMMER = """
    import sys
    from ledger import Ledger, LedgerLockTimeout
    ledger, name = Ledger(sys.argv[1]), sys.argv[2]
    landed = 0
    for block in range(8):
        try:
            with ledger.writer(lock_timeout=float(sys.argv[3])) as w:
                for k in range(4):
                    w.append("note", {"writer": name, "block": block, "k": k})
            landed += 1
        except LedgerLockTimeout as exc:
            print("TIMEOUT", exc, file=sys.stderr)
    print(landed)
"""


@pytest.mark.slow
def test_two_processes_writing_at_once_both_land_or_time_out_cleanly(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "runs" / "ledger.duckdb")
    procs = [spawn(HAMMER, str(ledger.path), name, "30") for name in ("a", "b")]
    landed = 0
    for proc in procs:
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        for line in err.splitlines():  # a timeout is allowed, but only with the lock message
            if line.startswith("TIMEOUT"):
                assert "only one process (the flow) may write" in line
        landed += int(out.split()[-1])
    assert landed >= 1
    report = ledger.verify()
    assert report.ok, report.mismatches
    assert report.entries == 4 * landed
    blocks = ledger.query(
        "SELECT payload->>'$.writer' AS w, payload->>'$.block' AS b, count(*) AS n, "
        "max(seq) - min(seq) AS span FROM entries GROUP BY ALL"
    ).to_pylist()
    assert {(row["n"], row["span"]) for row in blocks} == {(4, 3)}  # batches never interleave


HOLDER = """
    import sys, time
    from pathlib import Path
    from ledger import Ledger
    ledger, ready, release = Ledger(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    with ledger.writer() as w:
        w.append("note", {"held": True})
        ready.touch()
        deadline = time.monotonic() + 60
        while not release.exists() and time.monotonic() < deadline:
            time.sleep(0.02)
"""


def test_a_held_writer_makes_other_processes_time_out_naming_its_pid(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "runs" / "ledger.duckdb")
    ledger.append_many([("note", {"first": True})])
    ready, release = tmp_path / "ready", tmp_path / "release"
    holder = spawn(HOLDER, str(ledger.path), str(ready), str(release))
    try:
        wait_for(ready, holder)
        started = time.monotonic()
        with pytest.raises(LedgerLockTimeout) as info, ledger.writer(lock_timeout=0.3) as w:
            w.append("note", {"second": True})
        assert time.monotonic() - started < 5
        message = str(info.value)
        assert f"pid {holder.pid}" in message and str(ledger.path) in message
        assert "only one process (the flow) may write" in message and "\n" not in message
        with pytest.raises(LedgerLockTimeout, match=f"pid {holder.pid}"):
            ledger.query("SELECT 1", lock_timeout=0.2)
    finally:
        release.touch()
        holder.communicate(timeout=60)
    assert holder.returncode == 0
    report = ledger.verify()
    assert report.ok and report.entries == 2  # the holder's batch, not the refused one


BYPASS = """
    import sys, time, duckdb
    from pathlib import Path
    con = duckdb.connect(sys.argv[1])
    Path(sys.argv[2]).touch()
    while not Path(sys.argv[3]).exists():
        time.sleep(0.02)
"""


def test_a_process_bypassing_the_lock_also_times_out_cleanly(tmp_path: Path) -> None:
    ledger = Ledger(tmp_path / "ledger.duckdb")
    ledger.append_many([("note", {})])
    ready, release = tmp_path / "ready", tmp_path / "release"
    rogue = spawn(BYPASS, str(ledger.path), str(ready), str(release))
    try:
        wait_for(ready, rogue)
        with pytest.raises(LedgerLockTimeout, match="bypasses the ledger lock"):
            ledger.verify(lock_timeout=0.3)
    finally:
        release.touch()
        rogue.communicate(timeout=60)
    assert ledger.verify().ok
