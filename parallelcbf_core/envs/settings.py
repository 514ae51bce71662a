"""The environment's settings, defined once: what the pipeline builds its envs from and a
campaign spec commits (``environment``). One model per simulator, chosen by ``name``::

    environment:
      name: toy2d
      scene: {arena_half_width: 3.0, robot_radius: 0.1, moving_speed: [0.2, 0.6], ...}
      perception_noise: 0.0

    environment:
      name: mujoco_uav
      scene: {moving_speed: [0.2, 0.6], static_radius: [0.2, 0.45]}
      perception_noise: 0.0

Every scene parameter of Toy2D (arena, radii, obstacle counts and speeds, clearances) is
``SceneConfig``'s, and the env takes it as it is. The quadrotor's scene is ``SpawnSettings``
(the obstacles' radii and speeds, clearances, the spawn box: ``SceneConfig``'s own fields); its
plane, arena, obstacle slots and the drone's radius are its MJCF model's. ``dt``,
``episode_steps`` and ``accel_limit`` are fixed by each simulator in this version: the spec
still writes them out, so the committed hash covers the values that ran, and a spec that asks
for other values is refused with the field named rather than silently run at the simulator's
own.

``environment_section`` validates a section's plain form (a task's input that crossed a process
boundary); ``envs.factory.environment`` turns a section into the factory every stage uses.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field, TypeAdapter, ValidationError, model_validator

from parallelcbf_core.envs.scenes import SceneConfig, SpawnSettings
from parallelcbf_core.settings import Settings

#: the simulators' fixed constants (``dt`` seconds, ``episode_steps``, ``accel_limit`` m/s^2):
#: Toy2D's are ``envs.toy2d``'s, the quadrotor's ``envs.mujoco_uav.world``'s (a test holds them
#: together, so this table stays importable without mujoco)
FIXED: dict[str, dict[str, float | int]] = {
    "toy2d": {"dt": 0.05, "episode_steps": 200, "accel_limit": 1.0},
    "mujoco_uav": {"dt": 0.05, "episode_steps": 200, "accel_limit": 1.0},
}
#: the torch device types each simulator steps on (a spec's ``device``, ``parallelcbf_core
#: .device``): Toy2D's physics are tensor operations on any device; the quadrotor's are
#: ``mujoco.batch``'s, on the CPU only
DEVICE_TYPES: dict[str, tuple[str, ...]] = {
    "toy2d": ("cpu", "cuda"),
    "mujoco_uav": ("cpu",),
}


class _Environment(Settings):
    perception_noise: float = Field(
        default=0.0, ge=0, le=10,
        description="std (m) of the Gaussian noise on the obstacles' observed positions")
    perception_noise_velocity: float | None = Field(
        default=None, ge=0, le=10,
        description="std (m/s) on the observed velocities (None: perception_noise)")
    dt: float = Field(default=0.05, description="seconds per step (fixed by the simulator)")
    episode_steps: int = Field(default=200, description="steps before a timeout (fixed)")
    accel_limit: float = Field(default=1.0, description="actuator box |a_i| (fixed)")

    @model_validator(mode="after")
    def _fixed(self) -> _Environment:
        name = getattr(self, "name")  # noqa: B009 - each branch defines its own literal
        for field, value in FIXED[name].items():
            if getattr(self, field) != value:
                raise ValueError(f"{field}: the {name} simulator runs with {field} = {value} "
                                 f"(fixed in this version), got {getattr(self, field)}")
        return self

    def env_kwargs(self) -> dict[str, Any]:
        """The vector env's keyword arguments these settings set."""
        return {"perception_noise": self.perception_noise,
                "perception_noise_velocity": self.perception_noise_velocity}


class Toy2DSettings(_Environment):
    """``environment`` for ``Toy2DAvoidanceVecEnv``."""

    name: Literal["toy2d"] = Field(description="the simulator")
    scene: SceneConfig = Field(default=SceneConfig(), description="the scenes' geometry")

    def env_kwargs(self) -> dict[str, Any]:
        return {**super().env_kwargs(), "config": self.scene}


#: the quadrotor's arena half-width (its MJCF walls, ``mujoco_uav.world.ARENA_HALF_WIDTH``)
UAV_ARENA_HALF_WIDTH = 3.0


class UAVSettings(_Environment):
    """``environment`` for ``MuJoCoUAVVecEnv``: its obstacle and spawn settings (the sampling
    plane, the arena, the slots and the drone's radius are the MJCF model's)."""

    name: Literal["mujoco_uav"] = Field(description="the simulator")
    scene: SpawnSettings = Field(default=SpawnSettings(),
                                 description="the spawn sampler's settings")

    @model_validator(mode="after")
    def _scene(self) -> UAVSettings:
        if self.scene.spawn_half_width >= UAV_ARENA_HALF_WIDTH:
            raise ValueError(f"scene.spawn_half_width {self.scene.spawn_half_width} must lie "
                             f"inside the arena (half-width {UAV_ARENA_HALF_WIDTH})")
        return self

    def env_kwargs(self) -> dict[str, Any]:
        return {**super().env_kwargs(), "scene_settings": self.scene.model_dump()}


#: a validated ``environment`` section
EnvironmentSection = Toy2DSettings | UAVSettings
#: the spec's ``environment`` field: one branch per simulator, chosen by ``name``
EnvironmentSpec = Annotated[EnvironmentSection, Field(discriminator="name")]
#: the simulators a campaign spec may name
ENVIRONMENTS = tuple(FIXED)

_ADAPTER: TypeAdapter[EnvironmentSection] = TypeAdapter(EnvironmentSpec)


def environment_section(data: Mapping[str, Any] | BaseModel | str) -> EnvironmentSection:
    """An ``environment`` section from its plain form, or the defaults of a simulator's name;
    ``ValueError`` naming the setting when it is not valid."""
    if isinstance(data, EnvironmentSection):
        return data
    if isinstance(data, str):
        data = {"name": data}
    plain = data.model_dump() if isinstance(data, BaseModel) else dict(data)
    try:
        return _ADAPTER.validate_python(plain)
    except ValidationError as err:
        raise ValueError("; ".join(
            f"environment.{'.'.join(str(p) for p in e['loc'][1:]) or 'name'}: {e['msg']}"
            for e in err.errors())) from None
