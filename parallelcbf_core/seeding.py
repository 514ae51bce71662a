"""Seeded use of torch's global RNG without disturbing the caller's stream."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager

import torch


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
