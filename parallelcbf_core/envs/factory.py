"""Building vector envs by name: the factory signature rollouts, collection and evaluation share,
so tests can inject an env (a fault, a short horizon) without touching the algorithms."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from parallelcbf_core.envs.toy2d import Toy2DAvoidanceVecEnv

#: ``(num_envs, scene, seed) -> vector env``
EnvFactory = Callable[[int, str, int], Toy2DAvoidanceVecEnv]


def toy2d_factory(num_envs: int, scene: str, seed: int) -> Toy2DAvoidanceVecEnv:
    return Toy2DAvoidanceVecEnv(num_envs, scene=scene, seed=seed)


def nominal_dim(env: Any) -> int:
    """The action dimension D of a vector env (or a wrapper of one)."""
    shape = env.single_action_space.shape
    if not shape:
        raise ValueError("the env's single_action_space must be a Box with a shape")
    return int(shape[0])
