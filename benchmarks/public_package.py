"""The public ``parallelcbf`` package (PyPI, Apache-2.0), for side-by-side benchmarks.

Not vendored and not a dependency of the library or its tests: ``load()`` downloads the
pinned wheel once with pip (``pip download --no-deps parallelcbf==0.1.1``) into
``benchmarks/.cache/public/`` (``$PARALLELCBF_PUBLIC_CACHE`` overrides the directory; the
cache is git-ignored), and imports it from the wheel file itself (a pure-Python wheel is a
zip that ``sys.path`` can hold). Its import name ``parallelcbf`` does not clash with this
project's packages. Only its public classes are used, as its own source shows them:

* ``parallelcbf.envs.Toy2DAvoidanceVecEnv(num_envs=N)``: a NumPy vec env of one obstacle,
  with no ``safety_state()`` (it is not a ``SafeEnv``), so its ``SafetyWrapper`` cannot be
  built over it;
* ``parallelcbf.safety.DualBarrierCBF().filter_action(observation, nominal, state)`` with a
  ``parallelcbf.api.types.SafetyState``.

So its safe step (``SafeStep``) is what its wrapper would do, done by hand: build its
``SafetyState`` from the vec env's arrays (zero-copy ``torch.from_numpy``), call its filter,
step its env with the filtered action.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

NAME = "parallelcbf"
VERSION = "0.1.1"
CACHE = Path(__file__).resolve().parent / ".cache" / "public"


def cache_dir() -> Path:
    configured = os.environ.get("PARALLELCBF_PUBLIC_CACHE")
    return Path(configured) if configured else CACHE


def wheel() -> Path:
    """The wheel of ``parallelcbf==0.1.1``, downloaded into the cache on first use."""
    directory = cache_dir()
    found = sorted(directory.glob(f"{NAME}-{VERSION}-*.whl"))
    if not found:
        directory.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--quiet",
                        f"{NAME}=={VERSION}", "-d", str(directory)], check=True)
        found = sorted(directory.glob(f"{NAME}-{VERSION}-*.whl"))
    if not found:
        raise RuntimeError(f"pip download left no {NAME}-{VERSION} wheel in {directory}")
    return found[0]


def load() -> dict[str, Any]:
    """Import the public package from its wheel; returns what the benchmarks record of it."""
    path = wheel()
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))
    import parallelcbf

    origin = Path(parallelcbf.__file__).resolve()
    if str(path.resolve()) not in str(origin):
        raise RuntimeError(f"'parallelcbf' was imported from {origin}, not from {path}")
    return {"package": f"{NAME}=={VERSION}", "wheel": path.name,
            "wheel_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


class SafeStep:
    """One safe step of the public package: its vec env of N envs and its ``DualBarrierCBF``
    called on the env's state before every step (what its ``SafetyWrapper`` does per call)."""

    def __init__(self, num_envs: int):
        from parallelcbf.envs import Toy2DAvoidanceVecEnv
        from parallelcbf.safety import DualBarrierCBF

        self.env = Toy2DAvoidanceVecEnv(num_envs=num_envs)
        self.filter = DualBarrierCBF()
        self.obs, _ = self.env.reset(seed=0)
        self.n = num_envs

    def state(self) -> Any:
        from parallelcbf.api.types import SafetyState

        env, cfg = self.env, self.env.config
        return SafetyState(
            position=torch.from_numpy(env._pos), velocity=torch.from_numpy(env._vel),
            goal=env._goal, obstacles=torch.from_numpy(env._obstacle).reshape(self.n, 1, 2),
            robot_radius=cfg.robot_radius, obstacle_radius=cfg.obstacle_radius,
            arena_bounds=np.array([-cfg.arena_radius, cfg.arena_radius], dtype=np.float32),
            metadata={})

    def step(self, nominal: torch.Tensor) -> None:
        result = self.filter.filter_action(self.obs, nominal, self.state())
        self.obs, *_ = self.env.step(result.safe_action.numpy())
