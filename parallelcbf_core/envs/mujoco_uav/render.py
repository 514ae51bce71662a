"""Offscreen rendering of one simulation of a ``MuJoCoUAVVecEnv`` episode to PNG frames.

MuJoCo picks its OpenGL backend when it is first imported, from ``MUJOCO_GL``: offscreen
rendering on a machine without a display needs ``MUJOCO_GL=egl`` (GPU or Mesa EGL) or
``MUJOCO_GL=osmesa`` (software) in the environment before ``mujoco`` is imported. Where no
context can be made, ``render_episode_frames`` raises ``RenderingUnavailable`` saying so.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from PIL import Image
from torch import Tensor

from parallelcbf_core.envs.mujoco_uav.world import UAVWorld
from parallelcbf_core.types import SafetyState

#: ``(observation, safety_state) -> (N, 3) action``
Policy = Callable[[Tensor, SafetyState], Tensor]


class RenderingUnavailable(RuntimeError):
    """No OpenGL context for offscreen rendering (see the module docstring)."""


def render_episode_frames(
    env: Any,
    policy: Policy,
    steps: int = 100,
    sim: int = 0,
    out_dir: str | Path | None = None,
    width: int = 320,
    height: int = 240,
    camera: str = "overview",
) -> list[np.ndarray]:
    """Step ``env`` (a ``MuJoCoUAVVecEnv`` or a wrapper of one, e.g. a ``SafetyWrapper``)
    ``steps`` times from a reset with ``policy``, rendering simulation ``sim`` after the reset
    and after every step.

    Returns the frames, (height, width, 3) uint8 each; with ``out_dir``, also writes them there
    as ``frame_0000.png``, ``frame_0001.png``, ...
    """
    world: UAVWorld = env.unwrapped.world
    if not 0 <= sim < world.num_envs:
        raise ValueError(f"sim must be in [0, {world.num_envs}), got {sim}")
    model = world.batch.get_model(sim)  # with this simulation's obstacle sizes
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as err:  # the GL backends raise assorted types
        raise RenderingUnavailable(
            "offscreen rendering needs MUJOCO_GL=egl or MUJOCO_GL=osmesa set before mujoco is "
            f"imported (could not create an OpenGL context: {err})"
        ) from err
    folder = None if out_dir is None else Path(out_dir)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    data = mujoco.MjData(model)
    frames: list[np.ndarray] = []
    with renderer:

        def snapshot() -> None:
            world.batch.get_model(sim, model)  # respawns resize obstacles
            world.batch.get_data(sim, data)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            frame = renderer.render().copy()
            if folder is not None:
                Image.fromarray(frame).save(folder / f"frame_{len(frames):04d}.png")
            frames.append(frame)

        obs, _ = env.reset()
        snapshot()
        for _ in range(steps):
            obs, *_ = env.step(policy(obs, env.safety_state()))
            snapshot()
    return frames
