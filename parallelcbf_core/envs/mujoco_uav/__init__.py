"""The 3-D MuJoCo quadrotor environment (``mujoco.batch``), the counterpart of Toy2D."""

from parallelcbf_core.envs.mujoco_uav.env import MuJoCoUAVEnv, MuJoCoUAVVecEnv
from parallelcbf_core.envs.mujoco_uav.render import RenderingUnavailable, render_episode_frames
from parallelcbf_core.envs.mujoco_uav.world import (
    ACCEL_LIMIT,
    DT,
    MAX_STEPS,
    OBS_DIM,
    TRACKING_MARGIN,
    ContactFlags,
    UAVWorld,
)

__all__ = [
    "ACCEL_LIMIT",
    "DT",
    "MAX_STEPS",
    "OBS_DIM",
    "TRACKING_MARGIN",
    "ContactFlags",
    "MuJoCoUAVEnv",
    "MuJoCoUAVVecEnv",
    "RenderingUnavailable",
    "UAVWorld",
    "render_episode_frames",
]
