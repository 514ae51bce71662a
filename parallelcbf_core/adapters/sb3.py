"""Stable-Baselines3 over a batched env: ``SB3VecEnv`` is a ``VecEnv`` whose ``step_wait`` is one
batched step of the whole env (filter included), not a Python loop over single envs.

    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor
    from parallelcbf_core.adapters.sb3 import SafetyLogCallback, SB3VecEnv

    env = VecMonitor(SB3VecEnv(SafetyWrapper(Toy2DAvoidanceVecEnv(256), DualBarrierCBF())))
    PPO("MlpPolicy", env).learn(100_000, callback=SafetyLogCallback())

SB3's conventions, from the env's torch tensors: observations, rewards and dones as NumPy
arrays; same-step autoreset with ``infos[i]["terminal_observation"]`` and
``infos[i]["TimeLimit.truncated"]``; each ``infos[i]`` also holds ``termination_reason`` and
``scene`` (ints) and, under a ``SafetyWrapper``, ``safety`` (``intervened``, ``fallback`` and
each barrier, as Python scalars). ``SafetyLogCallback`` logs the filter's intervention and
fallback rates and barrier minima to SB3's logger (``safety/...``, next to ``rollout/...``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)
from torch import Tensor

from parallelcbf_core.adapters.common import require_same_step

_PER_ENV = ("termination_reason", "scene")


def _numpy(value: Any) -> np.ndarray:
    if isinstance(value, Tensor):
        array: np.ndarray = value.detach().cpu().numpy()
        return array
    return np.asarray(value)


class SB3VecEnv(VecEnv):
    """A Stable-Baselines3 ``VecEnv`` over one batched env (``Toy2DAvoidanceVecEnv``,
    ``MuJoCoUAVVecEnv``, or a ``SafetyWrapper`` over one) with same-step autoreset.

    Attribute and method access (``get_attr``, ``set_attr``, ``env_method``) reach the one
    batched env, so they answer the same for every index.
    """

    def __init__(self, env: Any) -> None:
        require_same_step(env, "Stable-Baselines3's VecEnv")
        self.env = env
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)
        self._actions: Tensor | None = None
        self._device = getattr(getattr(env, "unwrapped", env), "device", torch.device("cpu"))

    def reset(self) -> VecEnvObs:
        seed = self._seeds[0] if self._seeds else None
        options = self._options[0] if self._options else None
        obs, _ = self.env.reset(seed=seed, options=options or None)
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return _numpy(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = torch.as_tensor(np.asarray(actions, dtype=np.float32),
                                        device=self._device)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async(actions)")
        obs, reward, terminated, truncated, info = self.env.step(self._actions)
        self._actions = None
        done = _numpy(terminated | truncated)
        return (_numpy(obs), _numpy(reward).astype(np.float32), done,
                self._infos(info, done, _numpy(truncated) & ~_numpy(terminated)))

    def _infos(self, info: dict[str, Any], done: np.ndarray, time_limit: np.ndarray
               ) -> list[dict[str, Any]]:
        """One dict per env, each column converted once (no per-env tensor indexing)."""
        columns: dict[str, list[Any]] = {
            key: _numpy(info[key]).tolist() for key in _PER_ENV if key in info
        }
        truncated = time_limit.tolist()
        infos: list[dict[str, Any]] = [
            {key: values[i] for key, values in columns.items()} | {"TimeLimit.truncated": t}
            for i, t in enumerate(truncated)
        ]
        safety = info.get("safety")
        if isinstance(safety, dict):
            fields = {key: _numpy(value).tolist() for key, value in safety.items()
                      if key != "action"}
            for i, row in enumerate(infos):
                row["safety"] = {key: values[i] for key, values in fields.items()}
        if done.any():
            final = _numpy(info["final_obs"])
            for i in np.flatnonzero(done).tolist():
                infos[i]["terminal_observation"] = final[i]
        return infos

    def close(self) -> None:
        self.env.close()

    def _count(self, indices: VecEnvIndices) -> int:
        return len(list(self._get_indices(indices)))

    def _layers(self) -> list[Any]:
        """The env and every layer under it (gymnasium's vector wrappers do not forward
        attribute access to the env they wrap)."""
        layers, layer = [], self.env
        while layer is not None and layer not in layers:
            layers.append(layer)
            layer = getattr(layer, "env", None)
        return layers

    def _attr(self, name: str) -> Any:
        for layer in self._layers():
            if hasattr(layer, name):
                return getattr(layer, name)
        raise AttributeError(f"no layer of {self.env} has an attribute {name!r}")

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [self._attr(attr_name)] * self._count(indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        layers = self._layers()
        owner = next((layer for layer in layers if hasattr(layer, attr_name)), layers[-1])
        setattr(owner, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        result = self._attr(method_name)(*method_args, **method_kwargs)
        return [result] * self._count(indices)

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        wrapped = any(isinstance(layer, wrapper_class) for layer in self._layers())
        return [wrapped] * self._count(indices)


class SafetyLogCallback(BaseCallback):
    """Logs the filter's record to SB3's logger, averaged over each rollout:
    ``safety/intervention_rate``, ``safety/fallback_rate`` and ``safety/<barrier>_min`` (the
    smallest value seen). Needs ``infos[i]["safety"]`` (an ``SB3VecEnv`` over a
    ``SafetyWrapper``)."""

    def __init__(self, verbose: int = 0) -> None:
        super().__init__(verbose)
        self._minima: dict[str, float] = {}

    def _on_step(self) -> bool:
        infos: Sequence[dict[str, Any]] = self.locals.get("infos", ())
        records = [info["safety"] for info in infos if "safety" in info]
        if records:
            self.logger.record_mean("safety/intervention_rate",
                                    _mean(r["intervened"] for r in records))
            self.logger.record_mean("safety/fallback_rate",
                                    _mean(r["fallback"] for r in records))
            for key in records[0]:
                if key.startswith("h_"):
                    low = min(float(r[key]) for r in records)
                    self._minima[key] = min(self._minima.get(key, low), low)
        return True

    def _on_rollout_end(self) -> None:
        for key, value in self._minima.items():
            self.logger.record(f"safety/{key}_min", value)
        self._minima = {}


def _mean(values: Iterable[Any]) -> float:
    items = [float(v) for v in values]
    return sum(items) / len(items) if items else 0.0
