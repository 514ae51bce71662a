"""Seeds: the one derivation every stage uses, and seeded use of torch's global RNG.

Every seed in a run derives from the campaign spec's ``seed`` and a path that names what it
seeds, ``derive_seed(root, *path)``: the 63-bit prefix of SHA-256 of
``"parallelcbf:<root>:<part>:<part>..."``. The paths the pipeline uses:

============================  =========================================================
path                          seeds
============================  =========================================================
``<bucket>, <shard index>``   one collection shard (its env and its teacher)
``"policy"``                  the policy network's initial weights
``"bc"``                      BC: the train/validation split, then ``"epoch", k``
``"dagger"``                  DAgger: ``"round", r, <scene>`` per rollout, and its BC
``"critic"``                  critic warmup: ``"iteration", k``
``"ppo"``                     PPO: ``"iteration", k``, and ``"evaluation"`` at the end
``"stage0"``                  Stage-0: ``"gated" | "reported"`` then ``<scene>``
============================  =========================================================

A stage's seed is ``derive_seed(spec.seed, "<stage>")`` and its parts derive from that seed in
turn (``derive_seed(stage_seed, "iteration", k)``), so a stage run on its own with a seed gives
the same draws as in the pipeline. Paths never collide (a hash, not a sum), so no two tasks
share a stream, however many shards, rounds or iterations a campaign has, and a resumed task
draws exactly what the uninterrupted one drew.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager

import torch


def derive_seed(root: int, *path: str | int) -> int:
    """The 63-bit seed of ``path`` under ``root``: the top 63 bits of the first 8 bytes of
    SHA-256 of ``"parallelcbf:<root>:<part>..."`` (see the module doc)."""
    if isinstance(root, bool) or not isinstance(root, int):
        raise TypeError(f"root seed must be an int, got {root!r}")
    for part in path:
        if isinstance(part, bool) or not isinstance(part, (str, int)):
            raise TypeError(f"seed path parts are str or int, got {part!r}")
    text = ":".join(["parallelcbf", str(root), *map(str, path)])
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") >> 1


def seeded_rng(seed: int, device: torch.device) -> AbstractContextManager[None]:
    """A context in which torch's global RNG (CPU, and ``device`` if it is a GPU) is seeded
    with ``seed``, restored on exit: a policy that samples from the global RNG gives the same
    actions on every run, and the caller's RNG stream is left untouched."""
    if device.type == "cuda":
        context = torch.random.fork_rng(devices=[device.index or 0], device_type="cuda")
    else:
        context = torch.random.fork_rng(devices=[])

    @contextmanager
    def seeded() -> Iterator[None]:
        with context:
            torch.manual_seed(seed)
            yield

    return seeded()
