"""Layer 1: safety-aware environments."""

from parallelcbf_core.envs.base import SafeEnv, SafetyAPI, SafeVectorEnv
from parallelcbf_core.envs.scenes import SCENES, SceneConfig
from parallelcbf_core.envs.toy2d import Toy2DAvoidanceEnv, Toy2DAvoidanceVecEnv, Toy2DWorld

__all__ = [
    "SCENES",
    "SafeEnv",
    "SafeVectorEnv",
    "SafetyAPI",
    "SceneConfig",
    "Toy2DAvoidanceEnv",
    "Toy2DAvoidanceVecEnv",
    "Toy2DWorld",
]
