"""The ``parallelcbf`` command line (the demo for now)."""

from __future__ import annotations

from typer.testing import CliRunner

from flows.cli import app


def test_demo_prints_a_safety_table() -> None:
    result = CliRunner().invoke(app, ["demo", "--num-envs", "32", "--steps", "20"])
    assert result.exit_code == 0, result.output
    for word in ("open", "single", "multi", "dynamic", "adversarial", "goal_seeking"):
        assert word in result.output
    assert "filtered env-steps" in result.output


def test_help_explains_options() -> None:
    result = CliRunner().invoke(app, ["demo", "--help"])
    assert result.exit_code == 0
    assert "--num-envs" in result.output and "--steps" in result.output
