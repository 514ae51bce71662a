"""Run plots as PNG files: yields, barriers, trajectories, BC and PPO curves.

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

#: obstacle slots in the Toy2D observation: slot k starts at column 6 + 6 k
_OBSTACLE_BASE, _OBSTACLE_STRIDE = 6, 6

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


def plot_trajectories(shard_paths: Iterable[PathLike], path: PathLike, per_scene: int = 4) -> Path:
    """The first ``per_scene`` episodes of each scene: path, obstacles (from the first step's
    obstacle slots) and the steps where the filter intervened."""
    by_scene: dict[str, list[dict[str, list[Any]]]] = {}
    for shard in shard_paths:
        scene = _scene(shard)
        episodes = by_scene.setdefault(scene, [])
        if len(episodes) >= per_scene:
            continue
        schema = pq.read_schema(shard)
        slots = [k for k in range(64)
                 if f"obs_{_OBSTACLE_BASE + _OBSTACLE_STRIDE * k + 5}" in schema.names]
        obstacle_cols = [f"obs_{_OBSTACLE_BASE + _OBSTACLE_STRIDE * k + j}"
                         for k in slots for j in (0, 1, 4, 5)]
        columns = ["episode_id", "t", "obs_0", "obs_1", "intervened", *obstacle_cols]
        table = pq.read_table(shard, columns=columns).to_pydict()
        order: dict[int, dict[str, list[Any]]] = {}
        for i, episode in enumerate(table["episode_id"]):
            if episode not in order:
                if len(episodes) + len(order) >= per_scene:
                    continue
                order[episode] = {"t": [], "x": [], "y": [], "hit": [], "first": []}
            rec = order[episode]
            if not rec["t"] or table["t"][i] < rec["t"][0]:
                rec["first"] = [table[c][i] for c in obstacle_cols]
            rec["t"].append(table["t"][i])
            rec["x"].append(table["obs_0"][i])
            rec["y"].append(table["obs_1"][i])
            rec["hit"].append(bool(table["intervened"][i]))
        episodes.extend(order.values())
    scenes = sorted(by_scene)
    fig, axes = plt.subplots(1, max(len(scenes), 1), figsize=(4 * max(len(scenes), 1), 4),
                             squeeze=False)
    for ax, scene in zip(axes[0], scenes, strict=False):
        labelled = False
        for n, ep in enumerate(by_scene[scene]):
            color = f"C{n % 10}"
            ax.plot(ep["x"], ep["y"], color=color, linewidth=1)
            hx = [x for x, h in zip(ep["x"], ep["hit"], strict=True) if h]
            hy = [y for y, h in zip(ep["y"], ep["hit"], strict=True) if h]
            if hx:
                ax.scatter(hx, hy, color="red", s=8, zorder=3,
                           label=None if labelled else "intervened")
                labelled = True
            if not ep["x"]:
                continue
            x0, y0 = ep["x"][0], ep["y"][0]
            ax.plot([x0], [y0], marker="o", color=color)
            first = ep["first"]
            for k in range(0, len(first), 4):
                dx, dy, radius, mask = first[k:k + 4]
                if mask and mask > 0.5 and radius and radius > 0:
                    ax.add_patch(Circle((x0 + dx, y0 + dy), radius, color=color,
                                            alpha=0.15))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{scene}: {len(by_scene[scene])} episodes")
        if labelled:
            ax.legend(loc="upper right", fontsize=7)
    fig.suptitle("Sample trajectories (red: filter intervened)")
    return _save(fig, path)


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
