"""What every adapter needs from a batched env: the autoreset mode it assumes, and the
filter's per-step safety record summarised for a logger."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from gymnasium.vector import AutoresetMode
from torch import Tensor


def require_same_step(env: Any, library: str) -> None:
    """Refuse an env whose autoreset mode is not the library's convention (same step: the
    observation after a done is the next episode's first)."""
    mode = getattr(env, "metadata", {}).get("autoreset_mode")
    if mode is not AutoresetMode.SAME_STEP:
        raise ValueError(
            f"{library} expects same-step autoreset: build the env with "
            f"autoreset_mode='same_step' (the default), got {mode}"
        )


def safety_summary(info: Mapping[str, Any]) -> dict[str, float]:
    """The step's filter record as batch scalars: ``intervention_rate``, ``fallback_rate``
    and the smallest of each barrier (``h_hard_min``, ...); empty without a SafetyWrapper."""
    safety = info.get("safety")
    if not isinstance(safety, Mapping):
        return {}
    summary: dict[str, float] = {}
    for key in ("intervened", "fallback"):
        flags = safety.get(key)
        if isinstance(flags, Tensor) and flags.numel():
            rate = "intervention_rate" if key == "intervened" else "fallback_rate"
            summary[rate] = float(flags.to(torch.float32).mean())
    for key, value in safety.items():
        if key.startswith("h_") and isinstance(value, Tensor) and value.numel():
            summary[f"{key}_min"] = float(value.min())
    return summary
