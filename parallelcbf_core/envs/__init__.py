"""Layer 1: safety-aware environments.

The MuJoCo quadrotor env is imported on first use (``parallelcbf_core.envs.MuJoCoUAVVecEnv``),
so importing this package does not import MuJoCo.
"""

from typing import TYPE_CHECKING, Any

from parallelcbf_core.envs.base import SafeEnv, SafetyAPI, SafeVectorEnv
from parallelcbf_core.envs.scenes import SCENES, SceneConfig
from parallelcbf_core.envs.toy2d import Toy2DAvoidanceEnv, Toy2DAvoidanceVecEnv, Toy2DWorld

if TYPE_CHECKING:
    from parallelcbf_core.envs.mujoco_uav import MuJoCoUAVEnv, MuJoCoUAVVecEnv

_LAZY = ("MuJoCoUAVEnv", "MuJoCoUAVVecEnv")

__all__ = [
    "SCENES",
    "MuJoCoUAVEnv",
    "MuJoCoUAVVecEnv",
    "SafeEnv",
    "SafeVectorEnv",
    "SafetyAPI",
    "SceneConfig",
    "Toy2DAvoidanceEnv",
    "Toy2DAvoidanceVecEnv",
    "Toy2DWorld",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from parallelcbf_core.envs import mujoco_uav

        return getattr(mujoco_uav, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
