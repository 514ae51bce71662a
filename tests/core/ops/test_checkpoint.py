"""AtomicCheckpoint: crash safety under SIGKILL, best/last/keep semantics, weights_only loading."""

from __future__ import annotations

import json
import math
import os
import pickle
import subprocess
import sys
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import parallelcbf_core.ops.checkpoint as checkpoint_module
from parallelcbf_core.data.integrity import sha256_file
from parallelcbf_core.ops.checkpoint import (
    AtomicCheckpoint,
    CheckpointError,
    CheckpointInfo,
    CheckpointNotFoundError,
)

REPO_ROOT = Path(__file__).resolve().parents[3]


def make_state(step: int, size: int = 64) -> dict[str, Any]:
    """A state whose every value is derived from ``step``, so a torn or mixed file shows."""
    return {
        "model": OrderedDict(w=torch.full((size,), float(step)), b=torch.arange(3) + step),
        "optimizer": {
            "state": {0: {"step": torch.tensor(float(step)), "exp_avg": torch.full((4,), -step)}},
            "param_groups": [{"lr": 0.1, "betas": (0.9, 0.999), "params": [0]}],
        },
        "step": step,
        "tag": f"step-{step}",
    }


def check_state(state: dict[str, Any], step: int) -> None:
    assert torch.equal(state["model"]["w"], torch.full_like(state["model"]["w"], float(step)))
    assert torch.equal(state["model"]["b"], torch.arange(3) + step)
    group = state["optimizer"]["state"][0]
    assert torch.equal(group["exp_avg"], torch.full((4,), -step))
    assert group["step"].item() == float(step)
    assert state["optimizer"]["param_groups"][0]["betas"] == (0.9, 0.999)
    assert state["step"] == step
    assert state["tag"] == f"step-{step}"


class Custom:
    """Something only full pickle can restore."""

    def __init__(self) -> None:
        self.x = 1


# ---------------------------------------------------------------------------- basic semantics


def test_save_load_round_trip_with_optimizer_state(tmp_path: Path) -> None:
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    ckpt = AtomicCheckpoint(tmp_path, keep=3)
    info = ckpt.save({"model": model.state_dict(), "optim": opt.state_dict()}, step=7, metric=0.5)

    assert isinstance(info, CheckpointInfo)
    assert info.path == tmp_path / "step-00000007.pt"
    assert info.step == 7 and info.metric == 0.5 and info.is_best
    assert info.sha256 == sha256_file(info.path) and info.bytes == info.path.stat().st_size

    state = ckpt.load()
    fresh_model = torch.nn.Linear(3, 2)
    fresh_model.load_state_dict(state["model"])
    fresh_opt = torch.optim.Adam(fresh_model.parameters(), lr=1e-3)
    fresh_opt.load_state_dict(state["optim"])
    for a, b in zip(model.parameters(), fresh_model.parameters(), strict=True):
        assert torch.equal(a, b)
    assert fresh_opt.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]

    # every file is loadable by plain torch with weights_only=True
    for name in ("step-00000007.pt", "last.pt", "best.pt"):
        payload = torch.load(tmp_path / name, weights_only=True)
        assert payload["step"] == 7 and set(payload["state_dict"]) == {"model", "optim"}


def test_last_best_and_keep(tmp_path: Path) -> None:
    ckpt = AtomicCheckpoint(tmp_path, keep=2, mode="min")
    assert ckpt.last is None and ckpt.best is None and ckpt.steps() == []
    metrics = {1: 5.0, 2: 1.0, 3: 3.0, 4: 2.0, 5: 4.0}
    infos = {s: ckpt.save(make_state(s), step=s, metric=m) for s, m in metrics.items()}

    assert [s for s, i in infos.items() if i.is_best] == [1, 2]
    assert ckpt.steps() == [4, 5]
    assert sorted(p.name for p in tmp_path.glob("step-*.pt")) == [
        "step-00000004.pt",
        "step-00000005.pt",
    ]
    last, best = ckpt.last, ckpt.best
    assert last is not None and best is not None
    assert (last.step, last.metric, last.is_best, last.path.name) == (5, 4.0, False, "last.pt")
    assert (best.step, best.metric, best.is_best, best.path.name) == (2, 1.0, True, "best.pt")
    assert best.sha256 == infos[2].sha256 == sha256_file(tmp_path / "best.pt")
    assert last.sha256 == infos[5].sha256 == sha256_file(tmp_path / "last.pt")
    # the best step file was pruned, best.pt is still a whole checkpoint
    check_state(ckpt.load("best"), 2)
    check_state(ckpt.load("last"), 5)
    check_state(ckpt.load(4), 4)
    check_state(ckpt.load(tmp_path / "step-00000004.pt"), 4)
    check_state(ckpt.load(str(tmp_path / "best.pt")), 2)
    with pytest.raises(CheckpointNotFoundError, match="step 2"):
        ckpt.load(2)


def test_mode_max(tmp_path: Path) -> None:
    ckpt = AtomicCheckpoint(tmp_path, keep=1, mode="max")
    for step, metric in enumerate([0.1, 0.9, 0.5, 0.9], start=1):
        ckpt.save(make_state(step), step=step, metric=metric)
    assert ckpt.best is not None and ckpt.best.step == 2  # ties keep the older one
    assert ckpt.steps() == [4]


def test_best_persists_across_instances(tmp_path: Path) -> None:
    first = AtomicCheckpoint(tmp_path, keep=1)
    first.save(make_state(1), step=1, metric=2.0)
    first.save(make_state(2), step=2, metric=0.5)
    first.save(make_state(3), step=3, metric=1.5)
    del first

    second = AtomicCheckpoint(tmp_path, keep=1)
    assert second.best is not None and second.last is not None
    assert (second.best.step, second.best.metric) == (2, 0.5)
    assert (second.last.step, second.last.metric) == (3, 1.5)
    assert second.steps() == [3]
    info = second.save(make_state(4), step=4, metric=1.0)  # worse than 0.5: not best
    assert not info.is_best and second.best.step == 2
    assert second.save(make_state(5), step=5, metric=0.25).is_best

    third = AtomicCheckpoint(tmp_path, keep=1)
    assert third.best is not None and third.best.step == 5
    check_state(third.load("best"), 5)


def test_nan_metric_never_best(tmp_path: Path) -> None:
    ckpt = AtomicCheckpoint(tmp_path, keep=5, mode="min")
    assert not ckpt.save(make_state(1), step=1, metric=float("nan")).is_best
    assert not ckpt.save(make_state(2), step=2, metric=None).is_best
    assert ckpt.best is None
    with pytest.raises(CheckpointNotFoundError, match="finite metric"):
        ckpt.load("best")
    assert not (tmp_path / "best.pt").exists()
    assert ckpt.save(make_state(3), step=3, metric=3.0).is_best
    assert not ckpt.save(make_state(4), step=4, metric=float("nan")).is_best
    assert ckpt.save(make_state(5), step=5, metric=torch.tensor(1.0)).is_best  # type: ignore[arg-type]
    assert ckpt.best is not None and ckpt.best.step == 5
    assert not ckpt.save(make_state(6), step=6, metric=float("-nan")).is_best

    # the index is strict JSON; NaN is spelled out and read back as NaN
    index = json.loads(
        (tmp_path / "index.json").read_text(),
        parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"),
    )
    assert [e["metric"] for e in index["checkpoints"]] == [None, 3.0, "nan", 1.0, "nan"]
    reopened = AtomicCheckpoint(tmp_path, keep=5)
    assert reopened.last is not None and reopened.last.metric is not None
    assert math.isnan(reopened.last.metric) and not reopened.last.is_best
    assert reopened.best is not None and reopened.best.step == 5


def test_resaving_the_last_step_replaces_it(tmp_path: Path) -> None:
    ckpt = AtomicCheckpoint(tmp_path, keep=2)
    ckpt.save(make_state(1), step=1, metric=1.0)
    ckpt.save(make_state(9), step=1, metric=2.0)
    check_state(ckpt.load("last"), 9)
    check_state(ckpt.load("best"), 1)  # the earlier, better save
    assert ckpt.steps() == [1]
    reopened = AtomicCheckpoint(tmp_path, keep=2)
    assert reopened.last is not None and reopened.last.metric == 2.0
    assert reopened.best is not None and reopened.best.metric == 1.0


# ---------------------------------------------------------------------------- refusals


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (Custom(), r"state\['extra'\]\['obj'\] is a .*Custom"),
        (np.zeros(3), "numpy"),
        (lambda: 1, "function"),
    ],
)
def test_pickle_only_object_refused_at_save(tmp_path: Path, value: Any, match: str) -> None:
    ckpt = AtomicCheckpoint(tmp_path)
    with pytest.raises(TypeError, match=match):
        ckpt.save({"w": torch.zeros(2), "extra": {"obj": value}}, step=1)
    assert ckpt.last is None
    assert [p.name for p in tmp_path.iterdir()] == []  # nothing written


def test_pickle_only_file_refused_at_load(tmp_path: Path) -> None:
    evil = tmp_path / "evil.pt"
    torch.save(
        {
            "format": "parallelcbf.checkpoint",
            "version": 1,
            "step": 1,
            "state_dict": {"x": Custom()},
        },
        evil,
    )
    ckpt = AtomicCheckpoint(tmp_path / "ckpt")
    with pytest.raises(CheckpointError, match="weights_only=True"):
        ckpt.load(evil)
    plain = tmp_path / "plain.pt"
    torch.save({"w": torch.zeros(1)}, plain)
    with pytest.raises(CheckpointError, match=r"not a parallelcbf\.checkpoint"):
        ckpt.load(plain)


def test_unloadable_step_file_is_ignored_not_deleted(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with open(tmp_path / "step-00000003.pt", "wb") as handle:
        pickle.dump(Custom(), handle)
    ckpt = AtomicCheckpoint(tmp_path)
    assert ckpt.steps() == [] and ckpt.last is None
    assert "ignoring" in caplog.text
    assert (tmp_path / "step-00000003.pt").exists()


def test_argument_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="keep"):
        AtomicCheckpoint(tmp_path, keep=0)
    with pytest.raises(ValueError, match="keep"):
        AtomicCheckpoint(tmp_path, keep=True)
    with pytest.raises(ValueError, match="mode"):
        AtomicCheckpoint(tmp_path, mode="avg")  # type: ignore[arg-type]
    ckpt = AtomicCheckpoint(tmp_path, keep=2)
    with pytest.raises(CheckpointNotFoundError, match="no checkpoint has been saved"):
        ckpt.load("last")
    with pytest.raises(CheckpointNotFoundError):
        ckpt.load("best")
    with pytest.raises(TypeError, match="dict"):
        ckpt.save([torch.zeros(1)], step=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="step"):
        ckpt.save({}, step=-1)
    with pytest.raises(TypeError, match="metric"):
        ckpt.save({}, step=1, metric="low")  # type: ignore[arg-type]
    ckpt.save(make_state(5), step=5)
    with pytest.raises(ValueError, match="must not decrease"):
        ckpt.save(make_state(4), step=4)
    for bad in ("lastt", True, 2.5):
        with pytest.raises(ValueError, match="unknown checkpoint"):
            ckpt.load(bad)  # type: ignore[arg-type]
    with pytest.raises(CheckpointNotFoundError, match="steps on disk: \\[5\\]"):
        ckpt.load(6)
    with pytest.raises(CheckpointNotFoundError):
        ckpt.load(tmp_path / "nope.pt")
    with pytest.raises(ValueError, match="mode='min'"):
        AtomicCheckpoint(tmp_path, mode="max")


def test_tampered_file_is_detected(tmp_path: Path) -> None:
    ckpt = AtomicCheckpoint(tmp_path, keep=2)
    ckpt.save(make_state(1), step=1, metric=1.0)
    ckpt.save(make_state(2), step=2, metric=2.0)
    other = tmp_path / "other"
    AtomicCheckpoint(other).save(make_state(1), step=1, metric=0.0)
    os.replace(other / "step-00000001.pt", tmp_path / "step-00000001.pt")  # a valid, other file
    with pytest.raises(CheckpointError, match="sha256"):
        ckpt.load(1)
    check_state(ckpt.load("best"), 1)  # best.pt still holds the original bytes
    with open(tmp_path / "best.pt", "r+b") as handle:  # bit rot in place
        handle.seek(100)
        byte = handle.read(1)
        handle.seek(100)
        handle.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(CheckpointError, match="sha256"):
        ckpt.load("best")
    check_state(ckpt.load("last"), 2)


# ---------------------------------------------------------------------------- crash recovery


def test_stray_temporaries_are_cleaned(tmp_path: Path) -> None:
    ckpt = AtomicCheckpoint(tmp_path)
    ckpt.save(make_state(1), step=1)
    (tmp_path / ".step-00000002.pt.abc.tmp").write_bytes(b"torn")
    (tmp_path / ".last.pt.def.tmp").write_bytes(b"")
    reopened = AtomicCheckpoint(tmp_path)
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))
    assert reopened.steps() == [1]


class Crash(BaseException):
    """Stands in for SIGKILL at a chosen point of a save."""


@pytest.mark.parametrize("point", ["last", "best", "index", "prune"])
def test_interrupted_save_is_completed_on_reopen(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, point: str
) -> None:
    ckpt = AtomicCheckpoint(tmp_path, keep=2)
    for step, metric in [(1, 3.0), (2, 2.0), (3, 5.0)]:
        ckpt.save(make_state(step), step=step, metric=metric)

    real_publish = AtomicCheckpoint._publish
    real_unlink = Path.unlink

    def publish(self: AtomicCheckpoint, alias: str, source: str, data: bytes | None = None) -> None:
        if point == "last" and alias == "last.pt":
            raise Crash
        real_publish(self, alias, source, data)
        if point == "best" and alias == "best.pt":
            raise Crash

    def write_json(path: Any, obj: Any) -> str:
        raise Crash

    def unlink(self: Path, missing_ok: bool = False) -> None:
        if self.name.startswith("step-"):
            raise Crash
        real_unlink(self, missing_ok=missing_ok)

    monkeypatch.setattr(AtomicCheckpoint, "_publish", publish)
    if point == "index":
        monkeypatch.setattr(checkpoint_module, "atomic_write_json", write_json)
    if point == "prune":
        monkeypatch.setattr(Path, "unlink", unlink)
    with pytest.raises(Crash):
        ckpt.save(make_state(4), step=4, metric=1.0)
    monkeypatch.undo()

    reopened = AtomicCheckpoint(tmp_path, keep=2)
    assert reopened.last is not None and reopened.best is not None
    assert reopened.last.step == 4 and reopened.best.step == 4
    check_state(reopened.load("last"), 4)
    check_state(reopened.load("best"), 4)
    assert reopened.steps()[-2:] == [3, 4]
    reopened.save(make_state(5), step=5, metric=9.0)
    assert reopened.steps() == [4, 5]
    assert sorted(p.name for p in tmp_path.glob("step-*.pt")) == [
        "step-00000004.pt",
        "step-00000005.pt",
    ]


def test_lost_index_is_rebuilt_from_files(tmp_path: Path) -> None:
    ckpt = AtomicCheckpoint(tmp_path, keep=1)
    ckpt.save(make_state(1), step=1, metric=0.5)
    ckpt.save(make_state(2), step=2, metric=0.7)
    (tmp_path / "index.json").unlink()
    reopened = AtomicCheckpoint(tmp_path, keep=1)
    assert reopened.last is not None and reopened.last.step == 2
    assert reopened.best is not None and (reopened.best.step, reopened.best.metric) == (1, 0.5)
    check_state(reopened.load("best"), 1)
    assert (tmp_path / "index.json").exists()


def test_copies_when_hard_links_are_unavailable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_link(src: Any, dst: Any) -> None:
        raise PermissionError("no hard links here")

    monkeypatch.setattr(os, "link", no_link)
    ckpt = AtomicCheckpoint(tmp_path, keep=1)
    ckpt.save(make_state(1), step=1, metric=1.0)
    ckpt.save(make_state(2), step=2, metric=2.0)
    assert not os.path.samefile(tmp_path / "last.pt", tmp_path / "step-00000002.pt")
    check_state(ckpt.load("last"), 2)
    check_state(ckpt.load("best"), 1)
    reopened = AtomicCheckpoint(tmp_path, keep=1)
    assert reopened.best is not None and reopened.best.step == 1


# ---------------------------------------------------------------------------- SIGKILL torture

#: the fork server: imports torch once, then per trial forks a child that saves checkpoints in a
#: loop (resuming whatever the directory holds), SIGKILLs it after a seeded random delay, and
#: checks every file the kill left behind before the next trial resumes the same directory.
FORK_SERVER = r"""
import json, math, os, random, signal, sys, time, traceback
import torch
torch.set_num_threads(1)  # no OpenMP pool in the parent: forked children must not deadlock
from parallelcbf_core.ops.checkpoint import AtomicCheckpoint
from parallelcbf_core.data.integrity import sha256_file

base, trials, chain, seed, keep, numel = sys.argv[1:7]
trials, chain, seed, keep, numel = int(trials), int(chain), int(seed), int(keep), int(numel)

def metric_for(step):
    return float("nan") if step % 7 == 3 else ((step * 3) % 5) - 0.01 * step

def state_for(step):
    return {
        "model": {"w": torch.full((numel,), float(step))},
        "optimizer": {"state": {0: {"exp_avg": torch.full((256,), -float(step))}},
                      "param_groups": [{"lr": 0.1, "params": [0]}]},
        "step": step,
    }

def child(directory):
    try:
        ckpt = AtomicCheckpoint(directory, keep=keep, mode="min")
        step = 0 if ckpt.last is None else ckpt.last.step
        while True:
            step += 1
            ckpt.save(state_for(step), step=step, metric=metric_for(step))
    except BaseException:
        traceback.print_exc()
        os._exit(3)

def check_file(path, expect_step=None):
    p = torch.load(path, weights_only=True, map_location="cpu")
    step = p["step"]
    assert p["format"] == "parallelcbf.checkpoint", path
    assert expect_step is None or step == expect_step, (path, step, expect_step)
    sd = p["state_dict"]
    assert sd["step"] == step, path
    w = sd["model"]["w"]
    assert w.numel() == numel and bool((w == float(step)).all()), path
    assert bool((sd["optimizer"]["state"][0]["exp_avg"] == -float(step)).all()), path
    m, want = p["metric"], metric_for(step)
    assert (math.isnan(m) and math.isnan(want)) or m == want, (path, m, want)
    return step

def check_dir(directory):
    names = os.listdir(directory)
    steps = {}
    for name in names:
        if name.startswith("step-") and name.endswith(".pt"):
            steps[int(name[5:-3])] = check_file(os.path.join(directory, name), int(name[5:-3]))
    last = best = None
    if "last.pt" in names:
        last = check_file(os.path.join(directory, "last.pt"))
        assert last in steps, (directory, last, sorted(steps))
        assert last >= max(steps) - 1, (directory, last, sorted(steps))
    else:
        assert not steps or (len(steps) == 1 and "index.json" not in names), directory
    if "best.pt" in names:
        best = check_file(os.path.join(directory, "best.pt"))
    index_path = os.path.join(directory, "index.json")
    if os.path.exists(index_path):
        with open(index_path) as f:
            index = json.load(f)
        for entry in index["checkpoints"]:
            path = os.path.join(directory, entry["file"])
            assert os.path.exists(path), (directory, entry)
            assert sha256_file(path) == entry["sha256"], (directory, entry)
            assert os.path.getsize(path) == entry["bytes"], (directory, entry)
        if index["last"] is not None:
            assert last is not None and last >= index["last"]["step"], (directory, index["last"])
    return {"tmp": sum(n.endswith(".tmp") for n in names), "steps": sorted(steps),
            "last": last, "best": best}

calib = os.path.join(base, "calibrate")
ckpt = AtomicCheckpoint(calib, keep=keep)
t0 = time.perf_counter()
for s in range(1, 6):
    ckpt.save(state_for(s), step=s, metric=metric_for(s))
per_save = (time.perf_counter() - t0) / 5
max_delay = 0.004 + 5 * per_save
rng = random.Random(seed)
for trial in range(trials):
    directory = os.path.join(base, f"run-{trial // chain:03d}")
    delay = rng.uniform(0.0, max_delay)
    pid = os.fork()
    if pid == 0:
        child(directory)
    time.sleep(delay)
    os.kill(pid, signal.SIGKILL)
    _, status = os.waitpid(pid, 0)
    killed = os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    try:
        report = check_dir(directory) if os.path.isdir(directory) else {"tmp": 0, "steps": []}
        error = None
    except Exception:
        report, error = {}, traceback.format_exc()
    print(json.dumps({"trial": trial, "dir": directory, "delay": delay, "killed": killed,
                      "status": status, "error": error, **report}), flush=True)
print(json.dumps({"done": True, "per_save": per_save, "max_delay": max_delay}), flush=True)
"""

KEEP = 2


def expected_best(last_step: int) -> int | None:
    """The step the server's metric makes best among steps 1..last (ties keep the older)."""
    best: tuple[float, int] | None = None
    for step in range(1, last_step + 1):
        metric = float("nan") if step % 7 == 3 else ((step * 3) % 5) - 0.01 * step
        if not math.isnan(metric) and (best is None or metric < best[0]):
            best = (metric, step)
    return None if best is None else best[1]


def run_kill_trials(base: Path, trials: int, chain: int, seed: int) -> None:
    numel = 1 << 19  # 2 MiB of float32 per checkpoint, so kills land mid-write
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO_ROOT), *sys.path]))
    proc = subprocess.run(
        [sys.executable, "-c", FORK_SERVER, *map(str, (base, trials, chain, seed, KEEP, numel))],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    assert lines[-1].get("done"), proc.stdout[-2000:]
    reports = lines[:-1]
    assert len(reports) == trials

    for report in reports:
        assert report["error"] is None, report["error"]
        assert report["killed"], (report, proc.stderr[-4000:])
    # the kills really did land at different moments: mid-write, and with several saves done
    torn = sum(r["tmp"] > 0 for r in reports)
    assert torn >= max(1, trials // 20), f"only {torn}/{trials} kills interrupted a write"
    assert any(len(r["steps"]) >= 1 for r in reports)

    # each directory, after its last kill: reopening completes it and it resumes cleanly
    for directory in sorted({r["dir"] for r in reports}):
        path = Path(directory)
        if not path.exists():
            continue
        ckpt = AtomicCheckpoint(path, keep=KEEP, mode="min")
        assert not [p for p in path.iterdir() if p.name.endswith(".tmp")]
        on_disk = sorted(int(p.name[5:-3]) for p in path.glob("step-*.pt"))
        assert ckpt.steps() == on_disk
        if not on_disk:
            assert ckpt.last is None
            continue
        last = ckpt.last
        assert last is not None and last.step == on_disk[-1]
        # opening never prunes; each kill mid-save adds at most one file beyond ``keep``
        assert len(on_disk) <= KEEP + chain
        for step in on_disk:
            assert ckpt.load(step)["step"] == step
        assert ckpt.load("last")["step"] == last.step
        want_best = expected_best(last.step)
        best = ckpt.best
        assert (None if best is None else best.step) == want_best, directory
        if best is not None:
            assert ckpt.load("best")["step"] == want_best
        ckpt.save({"step": last.step + 1}, step=last.step + 1)
        assert ckpt.steps() == [*on_disk, last.step + 1][-KEEP:]
        assert sorted(int(p.name[5:-3]) for p in path.glob("step-*.pt")) == ckpt.steps()


def test_sigkill_mid_save_leaves_only_whole_checkpoints_quick(tmp_path: Path) -> None:
    run_kill_trials(tmp_path, trials=24, chain=4, seed=1)


@pytest.mark.slow
def test_sigkill_mid_save_leaves_only_whole_checkpoints(tmp_path: Path) -> None:
    run_kill_trials(tmp_path, trials=240, chain=4, seed=20240607)
