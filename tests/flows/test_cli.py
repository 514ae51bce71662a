"""The ``parallelcbf`` command line: the demo, help texts, one-line errors and ``--debug``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import typer
from collect_support import tiny_spec
from typer.testing import CliRunner

from flows.cli import app


def test_demo_prints_a_safety_table() -> None:
    result = CliRunner().invoke(app, ["demo", "--num-envs", "32", "--steps", "20"])
    assert result.exit_code == 0, result.output
    for word in ("open", "single", "multi", "dynamic", "adversarial", "goal_seeking"):
        assert word in result.output
    assert "filtered env-steps" in result.output


def test_demo_runs_the_campaigns_filter(tmp_path: Path) -> None:
    spec = tiny_spec(tmp_path, safety__gamma=0.4, safety__dodge_steps=7)
    result = CliRunner().invoke(app, ["demo", "--num-envs", "8", "--steps", "2",
                                      "--campaign", str(spec)])
    assert result.exit_code == 0, result.output
    assert "DualBarrierCBF in the loop" in result.output
    flat = " ".join(result.output.split())
    assert "gamma=0.4" in flat and "dodge_steps=7" in flat
    missing = CliRunner().invoke(app, ["demo", "--campaign", str(tmp_path / "nope.yaml")])
    assert missing.exit_code == 2 and "no such campaign spec file" in missing.output


def test_the_command_line_starts_without_torch() -> None:
    """`--help`, `ledger` and `report` answer without importing torch (~2 s of a start-up):
    the commands import the library where they need it."""
    probe = ("import sys, flows.cli; from typer.main import get_command; "
             "get_command(flows.cli.app); "
             "print(sorted(m for m in ('torch', 'prefect', 'parallelcbf_core.ops.prereg') "
             "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert out.stdout.strip() == "[]", out.stdout


def test_help_explains_options() -> None:
    result = CliRunner().invoke(app, ["demo", "--help"])
    assert result.exit_code == 0
    assert "--num-envs" in result.output and "--steps" in result.output


def _commands(command: Any, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    found = [path]
    if hasattr(command, "commands"):  # a group (typer vendors its own click)
        for name, sub in command.commands.items():
            found += _commands(sub, (*path, name))
    return found


def test_every_command_and_option_has_help() -> None:
    root = typer.main.get_command(app)
    runner = CliRunner()
    commands = _commands(root)
    assert ("run", "pipeline") in commands and ("report",) in commands
    for path in commands:
        command = root
        for name in path:
            command = command.commands[name]
        assert command.help, path
        for param in command.params:
            assert getattr(param, "help", None), (path, param.name)
        result = runner.invoke(app, [*path, "--help"])
        assert result.exit_code == 0, (path, result.output)


@pytest.mark.usefixtures("prefect_harness")
def test_errors_are_one_line_unless_debug(tmp_path: Path) -> None:
    """As a user sees it: the installed command in its own process, against a server."""
    from prefect.settings import PREFECT_API_URL

    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_LOGGING")}
    env["PREFECT_API_URL"] = str(PREFECT_API_URL.value())
    args = ["run", "train", "--campaign", str(tiny_spec(tmp_path)),
            "--runs-dir", str(tmp_path / "runs")]
    command = [str(Path(sys.executable).with_name("parallelcbf"))]

    plain = subprocess.run([*command, *args], env=env, capture_output=True, text=True,
                           timeout=300)
    assert plain.returncode == 2, plain.stderr
    lines = plain.stderr.strip().splitlines()
    assert len(lines) == 1, plain.stderr
    assert lines[0].startswith("error: campaign 'tiny'") and "no collected shards" in lines[0]

    debug = subprocess.run([*command, "--debug", *args], env=env, capture_output=True,
                           text=True, timeout=300)
    assert debug.returncode == 1, debug.stderr
    assert "Traceback (most recent call last)" in debug.stderr
    assert "ValueError: campaign 'tiny'" in debug.stderr
