"""SafetyWrapper: puts a SafetyFilter between an algorithm's nominal action and any SafeEnv.

``SafetyWrapper(env, filter)`` over a single env is a ``gymnasium.Wrapper`` (and a ``SafeEnv``);
over a vector env it is a ``gymnasium.vector.VectorWrapper`` (and a ``SafeVectorEnv``). Either
way ``step(nominal)`` reads the env's safety state, filters, steps with the filtered action, and
adds ``info["safety"]`` = {intervened, fallback, h_hard, h_soft, action}. The env is unchanged.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium.vector import VectorEnv, VectorWrapper
from torch import Tensor

from parallelcbf_core.envs.base import SafetyAPI
from parallelcbf_core.safety.base import SafetyFilter
from parallelcbf_core.types import ConstraintViolations, SafetyFilterResult, SafetyState


class SafetyWrapper(SafetyAPI):
    """Factory base: instantiating it returns the single-env or the vector-env wrapper."""

    env: Any
    safety_filter: SafetyFilter
    _counts: list[int]
    _obs: Any

    def _attach(self, safety_filter: SafetyFilter) -> None:
        self.safety_filter = safety_filter
        self._obs = None
        # the env certifies its spawns for this filter's backup library, not a default one
        dodge_steps = getattr(getattr(safety_filter, "settings", None), "dodge_steps", None)
        certify_for = getattr(self.env.unwrapped, "certify_spawns_for", None)
        if isinstance(dodge_steps, int) and callable(certify_for):
            certify_for(dodge_steps)
        #: filter calls (env-steps), interventions, fallbacks (the rates follow on reading)
        self._counts = [0, 0, 0]

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env and remember the observation the next filter call will see."""
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        return obs, info

    def __new__(cls, env: Any, safety_filter: SafetyFilter) -> SafetyWrapper:
        if cls is SafetyWrapper:
            if not isinstance(env, SafetyAPI):
                raise TypeError(
                    f"SafetyWrapper needs an env with safety_state() (a SafeEnv or SafeVectorEnv),"
                    f" got {type(env).__name__}"
                )
            if not isinstance(safety_filter, SafetyFilter):
                raise TypeError(
                    f"safety_filter must be a SafetyFilter, got {type(safety_filter).__name__}"
                )
            target = VectorSafetyWrapper if isinstance(env, VectorEnv) else SingleSafetyWrapper
            return super().__new__(target)
        return super().__new__(cls)

    def _filter(self, observation: Any, nominal: Any) -> SafetyFilterResult:
        state = self.env.safety_state()
        position = state.position
        n = position.shape[0]
        nominal_t = nominal
        if not (isinstance(nominal, Tensor) and nominal.shape == position.shape
                and nominal.dtype == position.dtype and nominal.device == position.device):
            nominal_t = torch.as_tensor(nominal, dtype=position.dtype, device=position.device)
            if nominal_t.numel() == position.numel():
                nominal_t = nominal_t.reshape(position.shape)
        obs_t = observation
        if observation is not None and not (isinstance(observation, Tensor)
                                            and observation.dim() == 2
                                            and observation.shape[0] == n):
            obs_t = torch.as_tensor(observation).reshape(n, -1)
        return self.safety_filter.filter_action(obs_t, nominal_t, state)

    def safety_state(self) -> SafetyState:
        state: SafetyState = self.env.safety_state()
        return state

    def safety_metrics(self) -> dict[str, float]:
        metrics: dict[str, float] = self.env.safety_metrics()
        calls, interventions, fallbacks = (float(x) for x in self._counts)
        total = max(calls, 1.0)
        return {**metrics, "filter_calls": calls, "interventions": interventions,
                "fallbacks": fallbacks, "intervention_rate": interventions / total,
                "fallback_rate": fallbacks / total}

    def hard_constraint_violations(self) -> ConstraintViolations:
        violations: ConstraintViolations = self.env.hard_constraint_violations()
        return violations

    def _count(self, result: SafetyFilterResult) -> None:
        c = self._counts
        c[0] += result.action.shape[0]
        counted = result.flag_counts
        if counted is not None:  # the filter counted them
            c[1] += counted[0]
            c[2] += counted[1]
        else:
            c[1] += _count_true(result.intervened)
            c[2] += _count_true(result.fallback)


def _count_true(flags: Tensor) -> int:
    """How many of the (N,) bool ``flags`` are set: through NumPy on the CPU (~1 us against
    torch's ~5 at 4,096 envs, one thread), else torch's ``count_nonzero`` (a third less than
    sum's promotion of bools to int64 at 65,536 envs)."""
    if flags.device.type == "cpu" and not flags.requires_grad:
        return int(np.count_nonzero(flags.numpy()))
    return int(torch.count_nonzero(flags))


class VectorSafetyWrapper(SafetyWrapper, VectorWrapper):
    """The vector-env flavour: tensors in, tensors out."""

    def __init__(self, env: VectorEnv, safety_filter: SafetyFilter):
        VectorWrapper.__init__(self, env)
        self._attach(safety_filter)

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        result = self._filter(self._obs, actions)
        obs, reward, terminated, truncated, info = self.env.step(result.action)
        self._obs = obs
        self._count(result)
        info["safety"] = {
            "action": result.action,
            "intervened": result.intervened,
            "fallback": result.fallback,
            **result.barriers,
        }
        return obs, reward, terminated, truncated, info


class SingleSafetyWrapper(SafetyWrapper, gymnasium.Wrapper[Any, Any, Any, Any]):
    """The single-env flavour: numpy in and out, scalars in ``info["safety"]``."""

    def __init__(self, env: gymnasium.Env[Any, Any], safety_filter: SafetyFilter):
        gymnasium.Wrapper.__init__(self, env)
        self._attach(safety_filter)

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        result = self._filter(self._obs, action)
        executed: Tensor = result.action[0]
        obs, reward, terminated, truncated, info = self.env.step(executed.cpu().numpy())
        self._obs = obs
        self._count(result)
        info["safety"] = {
            "action": np.asarray(executed.cpu().numpy()),
            "intervened": bool(result.intervened[0]),
            "fallback": bool(result.fallback[0]),
            **{k: float(v[0]) for k, v in result.barriers.items()},
        }
        return obs, reward, terminated, truncated, info
