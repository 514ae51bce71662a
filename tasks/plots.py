"""Run plots as PNG files: yields, barriers, trajectories, BC and PPO curves, and a backbone
substitution's BC curves.

Plain functions (no Prefect): each renders with matplotlib's Agg backend into memory, writes
the PNG atomically and returns its path. ``record_plots`` records them as ``plot`` artifacts.
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import pyarrow.parquet as pq
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from ledger import Ledger
from parallelcbf_core.data.integrity import atomic_write_bytes, sha256_file
from parallelcbf_core.data.schema import META_SCENE

PathLike = str | os.PathLike[str]


def _save(fig: Figure, path: PathLike) -> Path:
    buffer = io.BytesIO()
    try:
        fig.tight_layout()
        fig.savefig(buffer, format="png", dpi=100)
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())
    return Path(path)


def _scene(path: PathLike) -> str:
    """A shard's scene: its schema metadata, else its hive directory ``scene=<bucket>``."""
    metadata = pq.read_schema(path).metadata or {}
    if META_SCENE in metadata:
        return str(metadata[META_SCENE].decode())
    parent = Path(path).parent.name
    return parent.split("=", 1)[1] if parent.startswith("scene=") else parent


def plot_yields(rows: Sequence[Mapping[str, Any]], path: PathLike,
                tolerance_pp: float | None = None) -> Path:
    """Observed against predicted yield per bucket, the tolerance band around the prediction
    (rows from ``tasks.yields.yield_table``)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    buckets = [str(r["bucket"]) for r in rows]
    xs = range(len(rows))
    predicted = [100 * float(r["predicted_yield"]) for r in rows]
    observed = [100 * float(r["observed_yield"]) for r in rows]
    if tolerance_pp is not None:
        for x, p in zip(xs, predicted, strict=True):
            ax.fill_between([x - 0.4, x + 0.4], p - tolerance_pp, p + tolerance_pp,
                            color="tab:blue", alpha=0.15, linewidth=0)
    ax.bar([x - 0.2 for x in xs], predicted, width=0.4, label="predicted", color="tab:blue")
    ax.bar([x + 0.2 for x in xs], [0.0 if math.isnan(o) else o for o in observed], width=0.4,
           label="observed", color="tab:orange")
    ax.set_xticks(list(xs), buckets)
    ax.set_ylabel("yield (%)")
    band = f" (band ±{tolerance_pp:g} pp)" if tolerance_pp is not None else ""
    ax.set_title("Yield per bucket" + band)
    ax.legend()
    return _save(fig, path)


def plot_barriers(shard_paths: Iterable[PathLike], path: PathLike) -> Path:
    """Histogram of ``h_hard`` over the shards and the intervention rate per scene."""
    values: list[float] = []
    steps: dict[str, int] = {}
    interventions: dict[str, int] = {}
    for shard in shard_paths:
        table = pq.read_table(shard, columns=["h_hard", "intervened"])
        scene = _scene(shard)
        values.extend(v for v in table.column("h_hard").to_pylist() if v is not None)
        flags = table.column("intervened").to_pylist()
        steps[scene] = steps.get(scene, 0) + len(flags)
        interventions[scene] = interventions.get(scene, 0) + sum(bool(f) for f in flags)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    finite = [v for v in values if math.isfinite(v)]
    left.hist(finite, bins=50, color="tab:green")
    left.axvline(0.0, color="red", linestyle="--", label="h_hard = 0 (contact)")
    left.set_xlabel("h_hard")
    left.set_ylabel("steps")
    left.set_title(f"Hard barrier over {len(finite):,} steps")
    left.legend()
    scenes = sorted(steps)
    rates = [100 * interventions[s] / steps[s] if steps[s] else 0.0 for s in scenes]
    right.bar(scenes, rates, color="tab:purple")
    right.set_ylabel("steps the filter intervened (%)")
    right.set_title("Intervention rate per scene")
    return _save(fig, path)


def _series(history: Sequence[Mapping[str, Any]], key: str) -> tuple[list[int], list[float]]:
    xs, ys = [], []
    for i, row in enumerate(history):
        if key in row:
            xs.append(int(row.get("epoch", i + 1)) if "epoch" in row else i + 1)
            ys.append(float(row[key]))
    return xs, ys


def plot_bc(history: Sequence[Mapping[str, Any]], path: PathLike) -> Path:
    """BC train and validation loss per epoch."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (("bc/train_loss", "train"), ("bc/val_loss", "validation")):
        xs, ys = _series(history, key)
        ax.plot(xs, ys, marker="o", label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_title("Behaviour cloning")
    ax.legend()
    return _save(fig, path)


def plot_substitution(
    histories: Mapping[str, Sequence[Mapping[str, Any]]], path: PathLike,
    paper: Mapping[str, Mapping[int, tuple[float | None, float | None]]] | None = None,
) -> Path:
    """A backbone substitution's BC curves: train and validation loss per epoch, one line per
    backbone (``{backbone: BC history}``), on a log scale (the paper's Table 3 spans two orders
    of magnitude); ``paper`` (``{backbone: {epoch: (train, val)}}``) adds the paper's figures
    as crosses in the same backbone's colour."""
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    panels = (("bc/train_loss", "train", 0), ("bc/val_loss", "validation", 1))
    for ax, (key, title, column) in zip(axes, panels, strict=True):
        for n, (backbone, history) in enumerate(histories.items()):
            xs, ys = _series(history, key)
            finite = [(x, y) for x, y in zip(xs, ys, strict=True) if math.isfinite(y) and y > 0]
            if finite:
                ax.plot(*zip(*finite, strict=True), marker="o", markersize=3,
                        color=f"C{n % 10}", label=backbone)
            figures = [(epoch, pair[column]) for epoch, pair in
                       sorted((paper or {}).get(backbone, {}).items())
                       if pair[column] is not None]
            if figures:
                ax.plot(*zip(*figures, strict=True), linestyle="none", marker="x",
                        markersize=7, color=f"C{n % 10}", label=f"{backbone} (paper)")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_title(f"BC {title} loss")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    axes[0].set_ylabel("loss (masked MSE, log scale)")
    fig.suptitle("Backbone substitution: one dataset, one BC schedule")
    return _save(fig, path)


def plot_ppo(history: Sequence[Mapping[str, Any]], path: PathLike) -> Path:
    """PPO return, success rate and KL (to the anchor, and the approximate KL) per iteration."""
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    panels = (
        (axes[0], (("ppo/return", "return"),), "return"),
        (axes[1], (("ppo/success_rate", "success rate"),), "success rate"),
        (axes[2], (("ppo/kl_to_anchor", "KL to anchor"), ("ppo/approx_kl", "approx KL")), "KL"),
    )
    for ax, keys, title in panels:
        for key, label in keys:
            xs = [i + 1 for i, row in enumerate(history) if key in row]
            ys = [float(row[key]) for row in history if key in row]
            ax.plot(xs, ys, marker="o", label=label)
        ax.set_xlabel("iteration")
        ax.set_title(title)
        if len(keys) > 1:
            ax.legend()
    fig.suptitle("KL-anchored PPO")
    return _save(fig, path)


def _obstacle_columns(dim: int, slot_size: int, names: Sequence[str]) -> list[list[str]]:
    """Per obstacle slot present in the shard: its offset (D), clearance radius, mask and, for
    the UAV, the pillar flag, as observation column names."""
    slots = []
    for k in range(64):
        base = 3 * dim + slot_size * k
        fields = [*range(base, base + dim), base + 2 * dim, base + 2 * dim + 1]
        if slot_size > 2 * dim + 2:
            fields.append(base + 2 * dim + 2)
        columns = [f"obs_{i}" for i in fields]
        if not all(c in names for c in columns):
            break
        slots.append(columns)
    return slots


def _read_episodes(shard: PathLike, dim: int, slot_size: int,
                   wanted: int) -> list[dict[str, Any]]:
    """The first ``wanted`` episodes of a shard: positions, intervention flags, and the
    obstacle slots of their first step."""
    schema = pq.read_schema(shard)
    slots = _obstacle_columns(dim, slot_size, schema.names)
    position = [f"obs_{i}" for i in range(dim)]
    obstacle = [c for slot in slots for c in slot]
    table = pq.read_table(shard, columns=["episode_id", "t", *position, "intervened",
                                          *obstacle]).to_pydict()
    episodes: dict[int, dict[str, Any]] = {}
    for i, episode in enumerate(table["episode_id"]):
        if episode not in episodes:
            if len(episodes) >= wanted:
                continue
            episodes[episode] = {"t": [], "xyz": [], "hit": [], "first": [], "t0": None}
        rec = episodes[episode]
        if rec["t0"] is None or table["t"][i] < rec["t0"]:
            rec["t0"] = table["t"][i]
            rec["first"] = [[table[c][i] for c in slot] for slot in slots]
        rec["xyz"].append([table[c][i] for c in position])
        rec["hit"].append(bool(table["intervened"][i]))
    return list(episodes.values())


def plot_trajectories(shard_paths: Iterable[PathLike], path: PathLike, per_scene: int = 4,
                      environment: str = "toy2d") -> Path:
    """The first ``per_scene`` episodes of each scene: path, obstacles (from the first step's
    obstacle slots, drawn at their clearance radius) and the steps where the filter
    intervened; a 3-D view for the UAV (pillars as vertical cylinders, spheres)."""
    from parallelcbf_core.envs.factory import environment as environment_info

    info = environment_info(environment)
    by_scene: dict[str, list[dict[str, Any]]] = {}
    for shard in shard_paths:
        episodes = by_scene.setdefault(_scene(shard), [])
        if len(episodes) < per_scene:
            episodes.extend(_read_episodes(shard, info.dim, info.slot_size,
                                           per_scene - len(episodes)))
    scenes = sorted(by_scene)
    columns = max(len(scenes), 1)
    fig = plt.figure(figsize=(4.2 * columns, 4.2))
    for index, scene in enumerate(scenes):
        if info.dim == 3:
            ax = fig.add_subplot(1, columns, index + 1, projection="3d")
        else:
            ax = fig.add_subplot(1, columns, index + 1)
        labelled = False
        for n, ep in enumerate(by_scene[scene]):
            color = f"C{n % 10}"
            coords = list(zip(*ep["xyz"], strict=True))
            if not coords:
                continue
            ax.plot(*coords, color=color, linewidth=1)
            hits = [p for p, h in zip(ep["xyz"], ep["hit"], strict=True) if h]
            if hits:
                ax.scatter(*zip(*hits, strict=True), color="red", s=8, zorder=3,
                           label=None if labelled else "intervened")
                labelled = True
            start = ep["xyz"][0]
            ax.plot(*[[c] for c in start], marker="o", color=color)
            for slot in ep["first"]:
                offset, radius, mask = slot[:info.dim], slot[info.dim], slot[info.dim + 1]
                if not (mask and mask > 0.5 and radius and radius > 0):
                    continue
                centre = [s0 + d for s0, d in zip(start, offset, strict=True)]
                if info.dim == 2:
                    ax.add_patch(Circle((centre[0], centre[1]), radius, color=color,
                                        alpha=0.15))
                else:
                    _draw_obstacle_3d(ax, centre, radius, pillar=bool(slot[-1] > 0.5)
                                      if len(slot) > info.dim + 2 else False, color=color)
        if info.dim == 2:
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{scene}: {len(by_scene[scene])} episodes")
        if labelled:
            ax.legend(loc="upper right", fontsize=7)
    fig.suptitle("Sample trajectories (red: filter intervened)")
    return _save(fig, path)


def _draw_obstacle_3d(ax: Any, centre: Sequence[float], radius: float, pillar: bool,
                      color: str) -> None:
    """A translucent vertical cylinder over the arena's height (a pillar) or a sphere."""
    import numpy as np

    theta = np.linspace(0.0, 2.0 * np.pi, 24)
    if pillar:
        z = np.array([0.0, 3.0])
        t, zz = np.meshgrid(theta, z)
        ax.plot_surface(centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t), zz,
                        color=color, alpha=0.15, linewidth=0)
    else:
        phi = np.linspace(0.0, np.pi, 12)
        t, p = np.meshgrid(theta, phi)
        ax.plot_surface(centre[0] + radius * np.cos(t) * np.sin(p),
                        centre[1] + radius * np.sin(t) * np.sin(p),
                        centre[2] + radius * np.cos(p), color=color, alpha=0.15, linewidth=0)


def record_plots(runs_dir: PathLike, run_id: str, stage: str, paths: Iterable[PathLike],
                 parents: Iterable[str]) -> list[str]:
    """Record each PNG as a ``plot`` artifact (hashed from the file) in one writer block;
    returns their sha256s."""
    parent_list = list(parents)
    ledger = Ledger.in_runs_dir(runs_dir)
    with ledger.writer() as writer:
        return [
            writer.record_artifact(p, "plot", sha256=sha256_file(p), run_id=run_id, stage=stage,
                                   parents=parent_list, metadata={"name": Path(p).stem})
            for p in paths
        ]


def publish_plots(runs_dir: PathLike, paths: Sequence[PathLike], description: str) -> None:
    """A ``plots`` markdown artifact with each PNG embedded (a data URI: the dashboard shows the
    plots themselves, no file server needed), captioned with its path and SHA-256 (no-op
    outside a run)."""
    import base64
    import hashlib

    from tasks.artifacts import publish_markdown

    ledger = Ledger.in_runs_dir(runs_dir)
    parts = ["# Plots\n"]
    for path in paths:
        data = Path(path).read_bytes()
        stored = ledger.stored_path(path)
        parts.append(f"![{Path(path).stem}](data:image/png;base64,"
                     f"{base64.b64encode(data).decode('ascii')})\n\n"
                     f"`{stored}` (sha256 `{hashlib.sha256(data).hexdigest()}`)\n")
    publish_markdown("plots", "\n".join(parts), description)
