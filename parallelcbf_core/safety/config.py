"""The safety filter's settings, defined once: the model ``DualBarrierCBF`` takes and a campaign
spec pre-registers.

``DualBarrierCBF(gamma=0.3)`` and ``DualBarrierCBF(DualBarrierSettings(gamma=0.3))`` build the
same filter; every default lives here. A bad value raises ``ValueError`` with one line naming
the setting (``settings_error``).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, ValidationError

from parallelcbf_core.safety.backup import DODGE_STEPS, HORIZON, MAX_DODGE_STEPS, MAX_HORIZON
from parallelcbf_core.settings import Settings, settings_error

Backend = Literal["torch", "osqp"]


class DualBarrierSettings(Settings):
    """Every setting of ``DualBarrierCBF``."""

    gamma: float = Field(
        default=0.25, gt=0, le=1,
        description="class-K rate of the discrete-time CBF condition; smaller is smoother",
    )
    backend: Backend = Field(
        default="torch", description="torch (batched, CPU or CUDA) or osqp (per env, the oracle)"
    )
    refinements: int = Field(
        default=2, ge=0, description="re-linearise-and-solve passes after a failed verification"
    )
    compile: bool = Field(
        default=False, description="torch path: fuse the full-batch passes with torch.compile"
    )
    native: bool | None = Field(
        default=None,
        description="the C kernels for CPU float32: None where available, True to require them",
    )
    horizon: int = Field(
        default=HORIZON, ge=1, le=MAX_HORIZON,
        description="steps kept safe around moving obstacles when the state carries no horizon",
    )
    dodge_steps: int = Field(
        default=DODGE_STEPS, ge=1, le=MAX_DODGE_STEPS,
        description="longest dodge of the backup library (steps of full acceleration)",
    )
    backup_slack: float = Field(
        default=1e-3, ge=0, le=1, allow_inf_nan=False,
        description="metres a new acceptance needs above a committed backup maneuver's margin: "
                    "commitments survive estimate errors up to half this per step",
    )
    moving_obstacles: Literal["backup", "relative"] = Field(
        default="backup",
        description="backup: the backup gate's guarantee; relative: the earlier filter (moving "
                    "obstacles as relative-velocity barriers, no guarantee), kept as a baseline",
    )


def resolve_settings(model: type[DualBarrierSettings], settings: DualBarrierSettings | None,
                     overrides: dict[str, Any]) -> Any:
    """``settings`` (or the defaults) with ``overrides`` applied, validated as ``model``."""
    base = {} if settings is None else settings.model_dump()
    try:
        return model(**{**base, **overrides})
    except ValidationError as exc:
        raise settings_error(exc) from None


class ChanceConstrainedSettings(DualBarrierSettings):
    """Every setting of ``ChanceConstrainedDualBarrierCBF``: those of ``DualBarrierCBF`` and
    the noise model of the obstacle states (``safety.chance``)."""

    delta: float = Field(
        default=0.01, gt=0, lt=0.5,
        description="allowed probability that one barrier condition fails under the noise",
    )
    sigma: float = Field(
        default=0.0, ge=0, allow_inf_nan=False,
        description="std of the observed obstacle positions, metres (isotropic Gaussian)",
    )
    sigma_velocity: float | None = Field(
        default=None, ge=0, allow_inf_nan=False,
        description="std of the observed velocities of moving obstacles, m/s (None: sigma)",
    )
    bound: Literal["norm", "gaussian"] = Field(
        default="norm",
        description="norm: the chi quantile of the noise vector's norm (rigorous); gaussian: "
                    "the standard normal quantile (first-order, along the barrier's normal)",
    )
