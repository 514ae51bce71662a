"""Building vector envs by name: the factory signature rollouts, collection and evaluation share,
so tests can inject an env (a fault, a short horizon) without touching the algorithms, and a
campaign spec can name its simulator (``toy2d`` or ``mujoco_uav``)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cache
from typing import Any

from parallelcbf_core.envs.toy2d import Toy2DAvoidanceVecEnv

#: a scene name, or a dict of weights over scene names (the curriculum)
SceneArg = str | Mapping[str, float]

#: ``(num_envs, scene, seed) -> vector env``
EnvFactory = Callable[[int, Any, int], Any]


def toy2d_factory(num_envs: int, scene: SceneArg, seed: int) -> Toy2DAvoidanceVecEnv:
    return Toy2DAvoidanceVecEnv(num_envs, scene=scene, seed=seed)


def mujoco_uav_factory(num_envs: int, scene: SceneArg, seed: int) -> Any:
    """The MuJoCo quadrotor env (imported on first use: mujoco is not needed for Toy2D)."""
    from parallelcbf_core.envs.mujoco_uav import MuJoCoUAVVecEnv

    return MuJoCoUAVVecEnv(num_envs, scene=scene, seed=seed)


@dataclass(frozen=True)
class EnvironmentInfo:
    """What the pipeline needs to know about a simulator before it builds one."""

    name: str
    make: EnvFactory
    #: spatial dimension D (the action is the (N, D) commanded acceleration)
    dim: int
    obs_dim: int
    accel_limit: float
    #: observation entries per obstacle slot (position, velocity, R, mask, then extras)
    slot_size: int


_FACTORIES: dict[str, EnvFactory] = {"toy2d": toy2d_factory, "mujoco_uav": mujoco_uav_factory}

#: the simulators a campaign spec may name
ENVIRONMENTS = tuple(_FACTORIES)


@cache
def environment(name: str) -> EnvironmentInfo:
    """The simulator ``name`` (one of ``ENVIRONMENTS``), its spaces read from a one-env
    instance."""
    if name not in _FACTORIES:
        raise ValueError(f"environment must be one of {list(ENVIRONMENTS)}, got {name!r}")
    make = _FACTORIES[name]
    probe = make(1, "open", 0)
    state = probe.safety_state()
    dim, obs_dim = state.dim, int(probe.single_observation_space.shape[0])
    slots = int(state.obstacle_mask.shape[1])
    if (obs_dim - 3 * dim) % slots:
        raise ValueError(f"{name}: observation length {obs_dim} is not 3 D + slots x size")
    probe.close()
    return EnvironmentInfo(name=name, make=make, dim=dim, obs_dim=obs_dim,
                           accel_limit=float(state.accel_limit),
                           slot_size=(obs_dim - 3 * dim) // slots)


def nominal_dim(env: Any) -> int:
    """The action dimension D of a vector env (or a wrapper of one)."""
    shape = env.single_action_space.shape
    if not shape:
        raise ValueError("the env's single_action_space must be a Box with a shape")
    return int(shape[0])
