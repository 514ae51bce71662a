"""Building vector envs from the environment's settings: the factory signature rollouts,
collection and evaluation share, so tests can inject an env (a fault, a short horizon) without
touching the algorithms, and a campaign spec's ``environment`` section (``envs.settings``: the
simulator and every scene setting) is what every stage's envs are built from, on the device
the spec's ``device`` resolves to (``parallelcbf_core.device``)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cache, partial
from typing import Any

import torch

from parallelcbf_core.envs.settings import (
    DEVICE_TYPES,
    ENVIRONMENTS,
    EnvironmentSection,
    Toy2DSettings,
    UAVSettings,
    environment_section,
)
from parallelcbf_core.envs.toy2d import Toy2DAvoidanceVecEnv

#: a scene name, or a dict of weights over scene names (the curriculum)
SceneArg = str | Mapping[str, float]

#: ``(num_envs, scene, seed) -> vector env``
EnvFactory = Callable[[int, Any, int], Any]

_CPU = torch.device("cpu")


def _toy2d(settings: Toy2DSettings, device: torch.device, num_envs: int, scene: SceneArg,
           seed: int) -> Toy2DAvoidanceVecEnv:
    return Toy2DAvoidanceVecEnv(num_envs, scene=scene, seed=seed, device=device,
                                **settings.env_kwargs())


def _mujoco_uav(settings: UAVSettings, num_envs: int, scene: SceneArg, seed: int) -> Any:
    """The MuJoCo quadrotor env (imported on first use: mujoco is not needed for Toy2D)."""
    from parallelcbf_core.envs.mujoco_uav import MuJoCoUAVVecEnv

    return MuJoCoUAVVecEnv(num_envs, scene=scene, seed=seed, **settings.env_kwargs())


def make_factory(settings: EnvironmentSection,
                 device: str | torch.device = "cpu") -> EnvFactory:
    """``(num_envs, scene, seed) -> vector env`` of the simulator and settings ``settings``,
    its tensors on ``device``; ``ValueError`` for a device type the simulator does not step on
    (``DEVICE_TYPES``: the quadrotor is CPU physics)."""
    where = torch.device(device)
    if where.type not in DEVICE_TYPES[settings.name]:
        raise ValueError(f"device: the {settings.name} simulator steps on "
                         f"{'/'.join(DEVICE_TYPES[settings.name])} only, not {where}")
    if isinstance(settings, Toy2DSettings):
        return partial(_toy2d, settings, where)
    return partial(_mujoco_uav, settings)


#: Toy2D with its default settings
toy2d_factory: EnvFactory = make_factory(Toy2DSettings(name="toy2d"))
#: the quadrotor with its default settings
mujoco_uav_factory: EnvFactory = make_factory(UAVSettings(name="mujoco_uav"))


@dataclass(frozen=True)
class EnvironmentInfo:
    """What the pipeline needs to know about a simulator before it builds one."""

    name: str
    #: the settings ``make`` builds with
    settings: EnvironmentSection
    make: EnvFactory
    #: spatial dimension D (the action is the (N, D) commanded acceleration)
    dim: int
    obs_dim: int
    accel_limit: float
    #: observation entries per obstacle slot (position, velocity, R, mask, then extras)
    slot_size: int
    #: where ``make``'s envs keep their tensors (and so where the filter computes)
    device: torch.device = _CPU


def environment(settings: EnvironmentSection | Mapping[str, Any] | str,
                device: str | torch.device = "cpu") -> EnvironmentInfo:
    """The environment of ``settings`` (a spec's ``environment`` section, its plain form, or a
    simulator's name for its defaults: one of ``ENVIRONMENTS``), its spaces read from a one-env
    instance on the CPU; ``make`` builds its envs on ``device`` (a stage passes
    ``spec.compute_device()``)."""
    if isinstance(settings, str) and settings not in ENVIRONMENTS:
        raise ValueError(f"environment must be one of {list(ENVIRONMENTS)}, got {settings!r}")
    info = _environment(environment_section(settings))
    where = torch.device(device)
    if where == info.device:
        return info
    return dataclasses.replace(info, make=make_factory(info.settings, where), device=where)


@cache
def _environment(settings: EnvironmentSection) -> EnvironmentInfo:
    name = settings.name
    make = make_factory(settings)
    probe = make(1, "open", 0)
    state = probe.safety_state()
    dim, obs_dim = state.dim, int(probe.single_observation_space.shape[0])
    slots = int(state.obstacle_mask.shape[1])
    if (obs_dim - 3 * dim) % slots:
        raise ValueError(f"{name}: observation length {obs_dim} is not 3 D + slots x size")
    probe.close()
    return EnvironmentInfo(name=name, settings=settings, make=make, dim=dim, obs_dim=obs_dim,
                           accel_limit=float(state.accel_limit),
                           slot_size=(obs_dim - 3 * dim) // slots)


def nominal_dim(env: Any) -> int:
    """The action dimension D of a vector env (or a wrapper of one)."""
    shape = env.single_action_space.shape
    if not shape:
        raise ValueError("the env's single_action_space must be a Box with a shape")
    return int(shape[0])
