"""Safety-aware environment interfaces (Layer 1).

``SafetyAPI`` is what a safety filter and the pipeline need from any environment, single or
batched, 2-D or 3-D. ``SafeEnv`` is the gymnasium single-env flavour and ``SafeVectorEnv`` the
batched one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import gymnasium
from gymnasium.vector import VectorEnv

from parallelcbf_core.types import ConstraintViolations, SafetyState


class SafetyAPI(ABC):
    """The three queries the safety layer relies on."""

    @abstractmethod
    def safety_state(self) -> SafetyState:
        """The current physical state as batched tensors (a single env is the batch of one)."""

    @abstractmethod
    def safety_metrics(self) -> dict[str, float]:
        """Running counts and rates: episodes, successes, collisions, exits, barrier minima."""

    @abstractmethod
    def hard_constraint_violations(self) -> ConstraintViolations:
        """Violations of the state reached by the last step, before any autoreset."""


class SafeEnv(gymnasium.Env[Any, Any], SafetyAPI):
    """A gymnasium environment that exposes its safety state."""


class SafeVectorEnv(VectorEnv[Any, Any, Any], SafetyAPI):
    """A gymnasium vector environment that exposes its safety state."""
