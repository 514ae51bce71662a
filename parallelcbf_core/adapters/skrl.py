"""skrl over a batched env: ``SkrlVecEnv`` is an skrl env wrapper whose ``step`` is one batched
step of the whole env (filter included), torch in and out on the env's device, no NumPy round
trip (as skrl's own Isaac Lab wrapper does for Isaac Lab's envs).

    from skrl.trainers.torch import SequentialTrainer
    from parallelcbf_core.adapters.skrl import SkrlVecEnv

    env = SkrlVecEnv(SafetyWrapper(Toy2DAvoidanceVecEnv(256), DualBarrierCBF()))
    ... PPO(models=..., memory=RandomMemory(..., num_envs=env.num_envs), ...)
    SequentialTrainer(cfg={"timesteps": 10_000}, env=env, agents=agent).train()

skrl's conventions: single-env observation and action spaces; rewards, terminated and
truncated as (N, 1); same-step autoreset (the trainer carries ``next_observations`` on).
``infos["safety"]`` keeps the filter's per-env tensors, and ``infos["episode"]`` (the key
skrl's trainers log, ``environment_info``) holds the step's ``Safety / intervention_rate``,
``Safety / fallback_rate`` and ``Safety / <barrier>_min`` as scalar tensors, so they reach
skrl's TensorBoard / W&B logs beside its reward curves.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import torch
from skrl.envs.wrappers.torch.base import Wrapper
from torch import Tensor

from parallelcbf_core.adapters.common import require_same_step, safety_summary

#: the infos key skrl's trainers log scalars from (their ``environment_info`` default)
LOG_KEY = "episode"


class SkrlVecEnv(Wrapper):  # type: ignore[misc]  # skrl ships no type information
    """An skrl env over one batched env (``Toy2DAvoidanceVecEnv``, ``MuJoCoUAVVecEnv``, or a
    ``SafetyWrapper`` over one) with same-step autoreset."""

    def __init__(self, env: Any) -> None:
        require_same_step(env, "skrl")
        super().__init__(env)

    @property
    def observation_space(self) -> gymnasium.Space[Any]:
        space: gymnasium.Space[Any] = self._env.single_observation_space
        return space

    @property
    def action_space(self) -> gymnasium.Space[Any]:
        space: gymnasium.Space[Any] = self._env.single_action_space
        return space

    def reset(self) -> tuple[Tensor, dict[str, Any]]:
        obs, info = self._env.reset()
        return obs, info

    def step(self, actions: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self._env.step(actions)
        summary = safety_summary(info)
        if summary:
            info[LOG_KEY] = {f"Safety / {key}": torch.tensor(value)
                             for key, value in summary.items()}
        return (obs, reward.view(-1, 1), terminated.view(-1, 1), truncated.view(-1, 1), info)

    def state(self) -> Tensor | None:
        return None

    def render(self, *args: Any, **kwargs: Any) -> Any:
        return None

    def close(self) -> None:
        self._env.close()
