"""``parallelcbf run collect|train|pipeline|substitution``: run a campaign's flow with progress
bars.

Runs on Prefect's embedded (ephemeral) mode by default; with ``PREFECT_API_URL`` set the same
command shows up in the server's dashboard. Ctrl-C (SIGINT) or SIGTERM stops a run within
10 s: recorded as ``interrupted``, no child process left, exit 130 / 143, and rerunning the
same command resumes it (``flows.interrupts``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from flows.errors import EXIT_HALTED, cli_errors, debugging, err_console
from flows.interrupts import SignalGuard

if TYPE_CHECKING:
    from tasks.train import StageResult

run_app = typer.Typer(
    help="Run a campaign's flows: collect (and audit), train (and evaluate), or both. "
    "Ctrl-C or SIGTERM stops a run within 10 s, recorded as interrupted (exit 130 for "
    "SIGINT, 143 for SIGTERM); rerun the same command to resume from the recorded shards.",
    no_args_is_help=True,
)

Campaign = Annotated[Path, typer.Option("--campaign", help="Campaign spec (YAML).")]
RunsDir = Annotated[Path, typer.Option("--runs-dir", help="Ledger, shards, reports, forensics.")]
Runner = Annotated[
    str, typer.Option("--task-runner", help="Where shards run: 'threads' or 'dask'.")
]
Workers = Annotated[
    int | None, typer.Option("--workers", help="Shards in flight at once (default: the cores).")
]
DaskAddress = Annotated[
    str | None,
    typer.Option("--dask-address", help="Scheduler of an existing Dask cluster (tcp://host:port)."),
]


def _quiet_prefect_defaults() -> None:
    """Offline-friendly defaults unless the user set them: no analytics, and Prefect's own
    console logging off (the progress bars say what is happening, a halt is reported in one
    line, and every run's logs are still in Prefect's database and dashboard); ``--debug``
    keeps them."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    # without a server, runs start an ephemeral API: give a loaded small machine time for it
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    if not debugging():  # --debug keeps Prefect's console logs too
        # the console handler only: a lower logger level would keep the logs from the API too
        os.environ.setdefault("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", "CRITICAL")


class RunProgressBars:
    """Rich progress bars: episodes collected per bucket, and units of work per training
    stage (epochs, DAgger shards, iterations)."""

    def __init__(self, progress: Progress) -> None:
        self.progress = progress
        self.bars: dict[str, Any] = {}
        self.live: dict[str, int] = {}
        self.finished: dict[str, int] = {}

    def plan(self, plans: Sequence[Any], reused: Sequence[Mapping[str, Any]]) -> None:
        totals: dict[str, int] = {}
        for p in plans:
            totals[p.bucket] = totals.get(p.bucket, 0) + p.attempts
        for bucket, total in totals.items():
            self.bars[bucket] = self.progress.add_task(f"collect {bucket}", total=total)
            self.live[bucket] = 0
            self.finished[bucket] = 0
        for meta in reused:
            self.finished[meta["bucket"]] += int(meta["attempted"])
            self.live[meta["bucket"]] += int(meta["attempted"])
            self._show(meta["bucket"])

    def episodes(self, bucket: str, n: int) -> None:
        if bucket in self.bars:
            self.live[bucket] += n
            self._show(bucket)

    def shard_done(self, meta: Mapping[str, Any]) -> None:
        self.finished[meta["bucket"]] += int(meta["attempted"])
        self._show(meta["bucket"])

    def training(self, stage: str, done: int, total: int) -> None:
        key = f"train {stage}"
        if key not in self.bars:
            self.bars[key] = self.progress.add_task(key, total=total)
        self.progress.update(self.bars[key], completed=done, total=total)

    def _show(self, bucket: str) -> None:
        done = max(self.live[bucket], self.finished[bucket])
        self.progress.update(self.bars[bucket], completed=done)


def _yield_table(rows: Sequence[Mapping[str, Any]], tolerance_pp: float) -> Table:
    table = Table(title=f"Yields (band ±{tolerance_pp:g} pp)")
    columns = ("bucket", "attempts", "accepted", "observed", "predicted", "delta pp",
               "delta/sigma", "paper")
    for col in columns:
        table.add_column(col, justify="right")
    for r in rows:
        style = "green" if abs(r["delta_pp"]) <= tolerance_pp else "red"
        table.add_row(
            r["bucket"], f"{r['attempts']:,}", f"{r['accepted']:,}",
            f"[{style}]{r['observed_yield']:.2%}[/{style}]", f"{r['predicted_yield']:.2%}",
            f"{r['delta_pp']:+.2f}", f"{r['delta_sigma']:+.2f}", f"{r['paper_yield']:.2%}",
        )
    return table


def _stage0_table(rows: Sequence[Mapping[str, Any]]) -> Table:
    table = Table(title="Stage-0 evaluation (deterministic policy, filter in the loop)")
    for col in ("scene", "gated", "episodes", "success", "collision", "out of arena",
                "timeout", "success rate", "paper"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(r["scene"], "yes" if r["gated"] else "reported", str(r["episodes"]),
                      str(r["success"]), str(r["collision"]), str(r["out_of_arena"]),
                      str(r["timeout"]), f"{r['success_rate']:.1%}",
                      "0.0%" if r["scene"] in ("open", "single") else "-")
    return table


def _substitution_table(rows: Sequence[Mapping[str, Any]]) -> Table:
    table = Table(title="Backbone substitution (one dataset, one BC schedule; the paper: GRU "
                  "0.0595, Transformer 0.00603)")
    for col in ("backbone", "params", "epochs", "best val loss", "final train loss",
                "BC samples/s", "BC s", "Stage-0 success", "collisions", "out of arena"):
        table.add_column(col, justify="right")

    def number(value: Any, spec: str) -> str:
        return "-" if value is None else format(value, spec)

    for r in rows:
        table.add_row(r["backbone"], number(r["params"], ","), str(r["epochs"]),
                      number(r["best_val_loss"], ".4g"), number(r["final_train_loss"], ".4g"),
                      number(r["samples_per_s"], ",.0f"), number(r["bc_seconds"], ".1f"),
                      number(r["stage0_success_rate"], ".1%"), number(r["stage0_collisions"], "d"),
                      number(r["stage0_out_of_arena"], "d"))
    return table


def _stages_table(stages: Mapping[str, StageResult]) -> Table:
    table = Table(title="Training stages (every gate passed)")
    table.add_column("stage")
    table.add_column("gate metrics")
    for name, result in stages.items():
        shown = ", ".join(f"{k.split('/', 1)[1]}={v:.4g}" for k, v in result.metrics.items()
                          if isinstance(v, (int, float)))
        table.add_row(name, shown)
    return table


def _run(flow_name: str, campaign: Path, runs_dir: Path, runner: str, workers: int | None,
         dask_address: str | None) -> None:
    """Run the flow; SIGINT / SIGTERM stop it within 10 s, recorded as interrupted, exit 130 /
    143 (``flows.interrupts``)."""
    with SignalGuard() as guard:
        _run_flow(guard, flow_name, campaign, runs_dir, runner, workers, dask_address)


def _run_flow(guard: SignalGuard, flow_name: str, campaign: Path, runs_dir: Path, runner: str,
              workers: int | None, dask_address: str | None) -> None:
    _quiet_prefect_defaults()
    from flows.runners import make_task_runner
    from ledger import Ledger
    from parallelcbf_core.ops.prereg import PreRegistration, SpecMismatchError
    from tasks import progress as progress_hooks
    from tasks.gate import GateHalted
    from tasks.runs import check_runs_dir
    from tasks.train import InputIntegrityError

    with cli_errors():
        spec = PreRegistration.from_yaml(campaign)  # bad input fails here, before any work
        if flow_name == "substitution":
            from flows.substitution import substitution_spec

            substitution_spec(str(campaign))
        check_runs_dir(runs_dir)
        task_runner = make_task_runner(runner, workers, dask_address)
    console = Console()
    console.width = max(console.width, 110)  # the yield table needs ~100 columns
    started = time.perf_counter()
    columns = (TextColumn("{task.description:<18}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn())
    collected: Mapping[str, Any] | None = None
    trained: Mapping[str, Any] | None = None
    substituted: Mapping[str, Any] | None = None
    with cli_errors(), Progress(*columns, console=console, transient=False) as bars, \
            progress_hooks.listening(RunProgressBars(bars)):
        guard.before_exit(bars.stop)
        try:
            if flow_name == "collect":
                from flows.collect import collect_flow

                collected = collect_flow.with_options(task_runner=task_runner)(
                    str(campaign), runs_dir=str(runs_dir)
                )
            elif flow_name == "train":
                from flows.train import train_flow

                trained = train_flow(str(campaign), runs_dir=str(runs_dir))
            elif flow_name == "substitution":
                from flows.substitution import substitution_flow

                substituted = substitution_flow(
                    str(campaign), runs_dir=str(runs_dir), task_runner=runner,
                    workers=workers, dask_address=dask_address,
                )
                collected = substituted["collect"]
            else:
                from flows.pipeline import pipeline_flow

                both = pipeline_flow(
                    str(campaign), runs_dir=str(runs_dir), task_runner=runner,
                    workers=workers, dask_address=dask_address,
                )
                collected, trained = both["collect"], both["train"]
        except GateHalted as halted:
            bars.stop()
            err_console.print(f"[red]halted[/red]: {halted}")
            err_console.print(f"forensics and verdicts are in the ledger: {runs_dir}")
            raise typer.Exit(EXIT_HALTED) from None
        except (InputIntegrityError, SpecMismatchError) as refused:
            bars.stop()
            err_console.print(f"[red]refused[/red]: {refused}")
            raise typer.Exit(EXIT_HALTED) from None
    elapsed = time.perf_counter() - started
    summary: Mapping[str, Any] = substituted or collected or trained or {}
    if collected is not None:
        console.print(_yield_table(collected["yields"], spec.predicted_yield.tolerance_pp))
    if trained is not None:
        console.print(_stages_table(trained["stages"]))
        console.print(_stage0_table(trained["stages"]["stage0"].rows))
    if substituted is not None:
        console.print(_substitution_table(substituted["backbones"]))
    report = Ledger.in_runs_dir(runs_dir).verify()
    state = "[green]intact[/green]" if report.ok else "[red]MISMATCH[/red]"
    lines = [f"{flow_name} {summary['campaign']} done in {elapsed:.1f} s (run {summary['run_id']})",
             f"  ledger:  {summary['ledger']} ({report.entries} entries, {state}, "
             f"{report.files_checked} files re-hashed)"]
    if collected is not None:
        lines.append(f"  shards:  {collected['shards_dir']} "
                     f"({collected['reused_shards']} reused)")
    if trained is not None:
        lines.append(f"  policy:  {trained['final_policy']}")
    if substituted is not None:
        lines += [f"  dataset: {substituted['dataset_sha256']}",
                  f"  report:  {substituted['report']} (and .json, plot "
                  f"{Path(substituted['plot']).name})"]
    lines += [f"  reports: {summary['report_dir']}", f"  spec:    {summary['prereg_sha256']}"]
    console.print("\n".join(lines))
    if not report.ok:
        for mismatch in report.mismatches:
            err_console.print(f"  {mismatch}")
        raise typer.Exit(EXIT_HALTED)


@run_app.command("collect")
def run_collect(
    campaign: Campaign,
    runs_dir: RunsDir = Path("runs"),
    task_runner: Runner = "threads",
    workers: Workers = None,
    dask_address: DaskAddress = None,
) -> None:
    """Collect the campaign's shards, record them, audit them and gate on the spec."""
    _run("collect", campaign, runs_dir, task_runner, workers, dask_address)


@run_app.command("train")
def run_train(campaign: Campaign, runs_dir: RunsDir = Path("runs")) -> None:
    """Train on the campaign's collected, audited shards: BC, DAgger, critic warmup, PPO and
    Stage-0, each behind its gate."""
    _run("train", campaign, runs_dir, "threads", None, None)


@run_app.command("pipeline")
def run_pipeline(
    campaign: Campaign,
    runs_dir: RunsDir = Path("runs"),
    task_runner: Runner = "threads",
    workers: Workers = None,
    dask_address: DaskAddress = None,
) -> None:
    """Run the whole pipeline: collection, the audit gate, then training and Stage-0."""
    _run("pipeline", campaign, runs_dir, task_runner, workers, dask_address)


@run_app.command("substitution")
def run_substitution(
    campaign: Campaign,
    runs_dir: RunsDir = Path("runs"),
    task_runner: Runner = "threads",
    workers: Workers = None,
    dask_address: DaskAddress = None,
) -> None:
    """The backbone substitution (the paper's Table 3): one collection and its audit gate, then
    BC with every backbone of the spec's substitution on that one dataset, and each one's
    Stage-0; writes substitution.md / .json and the loss plot (docs/substitution.md)."""
    _run("substitution", campaign, runs_dir, task_runner, workers, dask_address)
