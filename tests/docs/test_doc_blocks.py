"""Every code block in README.md and docs/*.md runs in a test, so none goes stale.

* ``python`` blocks are executed as they are.
* ``sql`` blocks run statement by statement through ``Ledger.query`` on a ledger the test writes
  (every view the queries name, every column they read).
* ``bash`` blocks, line by line: the ``parallelcbf prereg|ledger|report`` commands run for real
  in a scratch directory holding that ledger (the placeholders ``SHA``, ``RUN_ID``, ``old.yaml``
  and ``new.yaml`` stand for a recorded artifact, a recorded run, an old-layout spec and a new
  file); commands that run for minutes or serve forever are checked against what they would
  run, without running it: ``parallelcbf run ...`` is parsed by the CLI itself (an unknown
  command or option, a bad value or a missing argument fails), ``make T`` by ``make -n T``,
  ``python examples/X.py --flag ...`` by the script's ``--help``, and ``prefect deployment run
  NAME`` by the deployments file. A block line matching none of these fails the test: add a
  rule for it.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import typer
import yaml
from typer.testing import CliRunner

from flows.cli import app
from ledger import Ledger

REPO = Path(__file__).resolve().parents[2]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(?P<lang>[a-z]*)\n(?P<body>.*?)^```$", re.MULTILINE | re.DOTALL)
#: parallelcbf commands that finish in seconds: run for real
RUN_FOR_REAL = ("prereg", "ledger", "report")


@dataclass(frozen=True)
class Block:
    doc: str
    line: int
    lang: str
    body: str

    def __str__(self) -> str:
        return f"{self.doc}:{self.line}"


def blocks(lang: str) -> list[Block]:
    found = []
    for doc in DOCS:
        text = doc.read_text(encoding="utf-8")
        for match in FENCE.finditer(text):
            if match["lang"] == lang:
                line = text.count("\n", 0, match.start()) + 1
                found.append(Block(str(doc.relative_to(REPO)), line, lang, match["body"]))
    return found


def test_every_block_is_of_a_kind_this_test_runs() -> None:
    kinds = {m["lang"] for doc in DOCS for m in FENCE.finditer(doc.read_text(encoding="utf-8"))}
    assert kinds <= {"python", "sql", "bash", ""}, kinds  # "": a plain listing, not code
    assert blocks("python") and blocks("sql") and blocks("bash")


@pytest.mark.parametrize("block", blocks("python"), ids=str)
def test_python_block_runs(block: Block, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    exec(compile(block.body, str(block), "exec"), {"__name__": "__doc_block__"})


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A scratch directory with ``campaigns/`` and a ``runs/`` ledger holding a committed spec,
    a run with its sections, a checkpoint with lineage, a yield row and a gate verdict."""
    from parallelcbf_core.ops.prereg import PreRegistration
    from parallelcbf_core.settings import plain

    root = tmp_path_factory.mktemp("docs")
    (root / "campaigns").symlink_to(REPO / "campaigns")
    shutil.copy(REPO / "tests" / "core" / "ops" / "data" / "smoke-before-21.yaml",
                root / "old.yaml")
    spec = PreRegistration.from_yaml(REPO / "campaigns" / "smoke.yaml")
    runs = root / "runs"
    prereg = runs / "prereg" / "smoke.json"
    prereg.parent.mkdir(parents=True)
    sha = spec.commit_to_artifact(prereg)
    checkpoint = runs / "checkpoints" / "ppo.pt"
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(b"weights")
    with Ledger.in_runs_dir(runs).writer() as w:
        w.record_artifact(prereg, "prereg", sha256=sha, stage="prereg")
        w.record_run_started("run-1", "train", spec.name, sha, {}, None,
                             environment=plain(spec.environment), safety=plain(spec.safety))
        w.record_artifact(checkpoint, "checkpoint", run_id="run-1", stage="ppo", parents=[sha])
        w.append("yield", {"run_id": "run-1", "prereg_sha256": sha, "bucket": "single",
                           "attempts": 10, "accepted": 9, "observed_yield": 0.9,
                           "predicted_yield": 0.9, "delta_pp": 0.0, "delta_sigma": 0.0})
        w.record_gate("run-1", "ppo", "success_rate", 0.5, 0.9, False, op=">=",
                      message="below the threshold")
        w.record_run_finished("run-1", "halted")
    return {"root": root, "runs": runs, "sha": sha}


def statements(sql: str) -> list[str]:
    body = "\n".join(line for line in sql.splitlines() if not line.lstrip().startswith("--"))
    return [s.strip() for s in body.split(";") if s.strip()]


@pytest.mark.parametrize("block", blocks("sql"), ids=str)
def test_sql_block_runs_on_the_ledger(block: Block, scratch: dict[str, Any]) -> None:
    ledger = Ledger.in_runs_dir(scratch["runs"])
    for statement in statements(block.body):
        ledger.query(statement)  # raises naming the view or column that does not exist


def commands(body: str) -> list[list[str]]:
    """The block's command lines as argv lists: comments dropped, ``\\`` continuations joined,
    leading ``VAR=value`` assignments stripped."""
    joined = re.sub(r"\\\n\s*", " ", body)
    found = []
    for line in joined.splitlines():
        argv = shlex.split(line, comments=True)
        while argv and re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", argv[0]):
            argv = argv[1:]
        if argv:
            found.append(argv)
    return found


def parse_cli(argv: list[str]) -> None:
    """Parse a ``parallelcbf`` command line as the CLI would, without running it."""
    command: Any = typer.main.get_command(app)
    ctx = command.make_context("parallelcbf", list(argv))
    while hasattr(command, "resolve_command"):
        name, command, rest = command.resolve_command(ctx, [*ctx._protected_args, *ctx.args])
        ctx = command.make_context(name, rest, parent=ctx)


def placeholders(argv: list[str], scratch: dict[str, Any]) -> list[str]:
    values = {"SHA": scratch["sha"], "RUN_ID": "run-1", "SPEC": "campaigns/smoke.yaml",
              "old.yaml": "old.yaml", "new.yaml": "new.yaml"}
    return [values.get(arg, arg) for arg in argv]


def check_command(argv: list[str], scratch: dict[str, Any], monkeypatch: pytest.MonkeyPatch
                  ) -> None:
    program = Path(argv[0]).name
    if program == "parallelcbf":
        args = placeholders(argv[1:], scratch)
        parse_cli(args)
        if args[0] in RUN_FOR_REAL:
            monkeypatch.chdir(scratch["root"])
            result = CliRunner().invoke(app, args)
            assert result.exit_code == 0, (argv, result.stdout, result.stderr)
    elif program == "make":
        done = subprocess.run(["make", "-n", *argv[1:]], cwd=REPO, capture_output=True,
                              text=True, timeout=60)
        assert done.returncode == 0, (argv, done.stderr)
    elif program == "python" and argv[1].startswith("examples/"):
        script = REPO / argv[1]
        usage = subprocess.run([sys.executable, str(script), "--help"], cwd=REPO,
                               capture_output=True, text=True, timeout=120)
        assert usage.returncode == 0, usage.stderr
        for flag in (a.split("=")[0] for a in argv[2:] if a.startswith("--")):
            assert f"{flag} " in usage.stdout or f"{flag}=" in usage.stdout, (flag, script)
    elif program == "prefect" and argv[1:3] == ["deployment", "run"]:
        declared = yaml.safe_load((REPO / "deployments" / "prefect.yaml").read_text())
        # a deployment is named <flow>/<deployment>: the flow of `pipeline_flow` is pipeline
        names = {f"{d['entrypoint'].rsplit(':', 1)[1].removesuffix('_flow')}/{d['name']}"
                 for d in declared["deployments"]}
        assert argv[3] in names, (argv[3], names)
    else:
        raise AssertionError(f"no rule checks the documented command {shlex.join(argv)}")


@pytest.mark.parametrize("block", blocks("bash"), ids=str)
@pytest.mark.usefixtures("prefect_harness")  # `ledger verify --prefect` reads its artifacts
def test_bash_block_runs_or_parses(block: Block, scratch: dict[str, Any],
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    for argv in commands(block.body):
        check_command(argv, scratch, monkeypatch)


def test_a_stale_command_is_caught(scratch: dict[str, Any],
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The checks can fail: a renamed option, an unknown make target, an unknown command."""
    for stale in (["parallelcbf", "run", "collect", "--campagn", "x.yaml"],
                  ["make", "no-such-target"], ["parallelcbf", "ledger", "frobnicate"],
                  ["python", "examples/sb3_ppo.py", "--no-such-flag", "1"], ["rm", "-rf", "x"]):
        try:
            check_command(stale, scratch, monkeypatch)
        except Exception:  # an AssertionError, or the CLI's own usage error
            continue
        raise AssertionError(f"the stale command {stale} passed")
