"""The ``parallelcbf`` command line."""

from __future__ import annotations

import time

import typer
from rich.console import Console
from rich.table import Table

from parallelcbf_core.envs.scenes import SCENES
from parallelcbf_core.evaluation import POLICIES, filtered_rollout

app = typer.Typer(
    help="ParallelCBF: provably safe batched CBF filters and an audited pipeline.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console()
console.width = max(console.width, 110)  # the safety tables need ~100 columns


@app.callback()
def main() -> None:
    """ParallelCBF command line."""


@app.command()
def demo(
    num_envs: int = typer.Option(512, help="Parallel environments per (scene, policy) rollout."),
    steps: int = typer.Option(250, help="Batched steps per rollout (200 = one episode length)."),
    seed: int = typer.Option(0, help="Seed of every rollout."),
) -> None:
    """Filtered rollouts of naive nominal policies in every scene: collisions, exits,
    interventions and fallbacks of the DualBarrierCBF safety filter."""
    table = Table(title=f"DualBarrierCBF in the loop: {num_envs} envs x {steps} steps each")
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
            s = filtered_rollout(scene, policy, num_envs, steps, seed=seed)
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
