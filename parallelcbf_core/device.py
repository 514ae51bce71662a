"""Where the pipeline's stages compute: a campaign spec's ``device`` setting, resolved.

``device`` is one of ``DEVICE_SETTINGS``:

* ``cpu`` (the default): everything on the CPU.
* ``cuda``: the policy networks (BC, DAgger's retraining, the critic warmup, PPO, every
  rollout's and Stage-0's inference) and the envs and the safety filter of every stage
  (collection, DAgger's rollouts and labels, the critic's and PPO's rollouts, Stage-0) on the
  current CUDA device. A machine without one refuses it, in one line naming the field.
* ``auto``: ``cuda`` where ``torch.cuda.is_available()``, else ``cpu``.

A simulator whose physics runs on the CPU only (``envs.settings.DEVICE_TYPES``: the MuJoCo
quadrotor, ``mujoco.batch``) keeps the whole run on the CPU under ``auto``, and refuses
``cuda`` (the spec says so when it is validated): one device per run, so the env, the filter
and the networks never trade tensors between devices every step.

The setting is resolved where a stage runs (``compute_device``; a Dask worker resolves
``auto`` on its own machine), not when a spec is loaded: a spec committed for a GPU machine
still loads, verifies and reports on a CPU-only one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch

#: the values of a spec's ``device``
DEVICE_SETTINGS = ("cpu", "cuda", "auto")
#: a spec's ``device`` field
DeviceSetting = Literal["cpu", "cuda", "auto"]


def compute_device(setting: str, supported: Sequence[str] = ("cpu", "cuda")) -> torch.device:
    """The device a stage computes on for the ``device`` setting ``setting``, on this machine.

    Args:
        setting: one of ``DEVICE_SETTINGS``.
        supported: the device types the run's simulator steps on (``envs.settings
            .DEVICE_TYPES[name]``); ``auto`` picks CUDA only where it is listed.

    Raises:
        ValueError: one line naming ``device``: an unknown setting, ``cuda`` where the
            simulator is CPU-only, or ``cuda`` on a machine without CUDA (``device: cuda
            requested but torch.cuda.is_available() is False``).
    """
    if setting not in DEVICE_SETTINGS:
        raise ValueError(f"device: expected one of {list(DEVICE_SETTINGS)}, got {setting!r}")
    if setting == "cpu":
        return torch.device("cpu")
    if setting == "cuda" and "cuda" not in supported:
        raise ValueError(f"device: cuda requested but this simulator steps on "
                         f"{'/'.join(supported)} only; use device: cpu (or auto)")
    available = torch.cuda.is_available()
    if setting == "cuda" and not available:
        raise ValueError("device: cuda requested but torch.cuda.is_available() is False")
    return torch.device("cuda") if available and "cuda" in supported else torch.device("cpu")
