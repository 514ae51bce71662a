"""The ``parallelcbf`` command line."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from flows.errors import EXIT_HALTED, cli_errors, err_console, set_debug
from flows.ledger_cli import ledger_app
from flows.report_cli import report
from flows.run_cli import run_app

# The commands import the library (and with it torch, ~2 s) where they need it: `--help`,
# `ledger` and `report` start in well under a second.

app = typer.Typer(
    help="ParallelCBF: provably safe batched CBF filters and an audited pipeline.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()
console.width = max(console.width, 120)  # the safety tables need ~115 columns


prereg_app = typer.Typer(
    help="Pre-registration: commit a campaign spec before any data exists, verify it later.",
    no_args_is_help=True,
)
app.add_typer(prereg_app, name="prereg")
app.add_typer(ledger_app, name="ledger")
app.add_typer(run_app, name="run")
app.command("report")(report)

RUNS_DIR_OPTION = typer.Option(
    Path("runs"), "--runs-dir", help="Directory holding the ledger, shards, checkpoints, reports."
)

DEMO_CAMPAIGN_OPTION = typer.Option(
    Path("campaigns/smoke.yaml"), "--campaign",
    help="Campaign spec whose safety section names the filter and its settings.",
)


@app.callback()
def main(
    debug: Annotated[bool, typer.Option(
        "--debug", help="Show the full traceback of an error instead of one line.")] = False,
) -> None:
    """ParallelCBF command line. Exit codes: 0 done, 1 a check failed (a gate halted, a hash
    differs), 2 bad input, 130 / 143 a run stopped by Ctrl-C (SIGINT) / SIGTERM (recorded as
    interrupted; rerun to resume). Errors are one line; --debug shows the traceback."""
    set_debug(debug)


@prereg_app.command("commit")
def prereg_commit(
    spec: Annotated[Path, typer.Argument(help="Campaign spec (YAML), e.g. campaigns/smoke.yaml.")],
    runs_dir: Path = RUNS_DIR_OPTION,
) -> None:
    """Validate SPEC, write its canonical JSON under RUNS_DIR/prereg/, record it in the ledger
    and print its SHA-256 (the hash every later stage is checked against)."""
    from tasks.prereg import commit_spec

    with cli_errors():
        committed = commit_spec(spec, runs_dir)
    err_console.print(f"committed {committed.spec.name!r} to {committed.path}")
    print(committed.sha256)


@prereg_app.command("verify")
def prereg_verify(
    spec: Annotated[Path, typer.Argument(help="Campaign spec (YAML) or its committed JSON.")],
    sha256: Annotated[str, typer.Argument(help="The SHA-256 printed by `prereg commit`.")],
    runs_dir: Path = RUNS_DIR_OPTION,
) -> None:
    """Check that SPEC's content still hashes to SHA256: exit 0 if it does, 1 if the spec was
    edited after commit (naming every changed field when RUNS_DIR holds the committed
    artifact), 2 if it cannot be read or is invalid."""
    from parallelcbf_core.ops.prereg import PreRegistration, SpecMismatchError

    with cli_errors():
        try:
            spec_model = PreRegistration.verify(spec, sha256)
        except SpecMismatchError as mismatch:
            message = str(mismatch)
            committed = sorted((runs_dir / "prereg").glob(f"*-{sha256.strip().lower()}.json"))
            if committed:
                try:
                    PreRegistration.verify_against(spec, committed[0])
                except SpecMismatchError as named:
                    message = str(named)
            err_console.print(f"[red]mismatch[/red]: {message}")
            raise typer.Exit(EXIT_HALTED) from None
    print(f"ok: {spec} ({spec_model.name!r}) matches {sha256.strip().lower()}")


@prereg_app.command("migrate")
def prereg_migrate(
    spec: Annotated[Path, typer.Argument(help="Campaign spec (YAML) in the layout before #21.")],
    output: Annotated[Path | None, typer.Option(
        "--output", "-o", help="Where to write the migrated spec (default: print it).")] = None,
) -> None:
    """Rewrite SPEC from the layout before one-configuration (#21) in the current one, every
    value unchanged: stage settings to `stages`, thresholds and `audit` to `gates`, the
    environment's name to `environment.name`. Comments are not carried over."""
    import yaml

    from parallelcbf_core.ops.prereg import PreRegistration, SpecError, migrate_layout, old_layout

    with cli_errors():
        try:
            data = yaml.safe_load(spec.read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError) as err:
            raise SpecError(f"{spec}: cannot read the campaign spec: {err}") from None
        if not isinstance(data, dict):
            raise SpecError(f"{spec}: expected a mapping at the top level")
        if not old_layout(data):
            err_console.print(f"{spec} is already in the current layout")
        text = yaml.safe_dump(migrate_layout(data), sort_keys=False, width=96)
        PreRegistration.from_mapping(yaml.safe_load(text), source=str(spec))  # it validates
        if output is None:
            print(text, end="")
        else:
            output.write_text(text, encoding="utf-8")
            err_console.print(f"wrote {output}")


@app.command()
def demo(
    num_envs: int = typer.Option(512, help="Parallel environments per (scene, policy) rollout."),
    steps: int = typer.Option(250, help="Batched steps per rollout (200 = one episode length)."),
    seed: int = typer.Option(0, help="Seed of every rollout."),
    campaign: Path = DEMO_CAMPAIGN_OPTION,
) -> None:
    """Filtered rollouts of naive nominal policies in every scene: collisions, exits,
    interventions and fallbacks of the campaign's safety filter (its spec's safety section)."""
    from parallelcbf_core.envs.scenes import SCENES
    from parallelcbf_core.evaluation import POLICIES, filtered_rollout
    from parallelcbf_core.ops.prereg import PreRegistration
    from parallelcbf_core.ops.safety_spec import build_filter, filter_settings

    with cli_errors():
        section = PreRegistration.from_yaml(campaign).safety
    settings = ", ".join(f"{k}={v}" for k, v in filter_settings(section).model_dump().items())
    table = Table(title=f"{section.filter} in the loop: {num_envs} envs x {steps} steps each",
                  caption=f"{campaign}: {settings}")
    for column in (
        "scene",
        "policy",
        "episodes",
        "success",
        "collision",
        "out of arena",
        "intervened",
        "fallback",
        "min h_hard",
    ):
        table.add_column(column, justify="right")
    start = time.perf_counter()
    total_steps = 0
    for scene in SCENES:
        for policy in POLICIES:
            s = filtered_rollout(scene, policy, num_envs, steps, seed=seed,
                                 safety_filter=build_filter(section))
            total_steps += s.env_steps
            bad = "red" if s.collision or s.out_of_arena else "green"
            table.add_row(
                scene,
                policy,
                str(s.episodes),
                str(s.success),
                f"[{bad}]{s.collision}[/{bad}]",
                f"[{bad}]{s.out_of_arena}[/{bad}]",
                f"{s.interventions / s.env_steps:.1%}",
                f"{s.fallbacks / s.env_steps:.1%}",
                f"{s.min_h_hard:.4f}",
            )
    console.print(table)
    elapsed = time.perf_counter() - start
    console.print(
        f"{total_steps:,} filtered env-steps in {elapsed:.1f} s. Static scenes (open, single, "
        "multi) are safe by construction; dynamic obstacles carry no braking guarantee."
    )


if __name__ == "__main__":
    app()
