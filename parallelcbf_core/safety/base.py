"""The safety-filter interface (Layer 2)."""

from __future__ import annotations

from abc import ABC, abstractmethod

from torch import Tensor

from parallelcbf_core.types import SafetyFilterResult, SafetyState


class SafetyFilter(ABC):
    """Maps a batch of nominal actions to actions that keep the state safe.

    Algorithms produce nominal actions and never see the filter's internals; ``SafetyWrapper``
    calls ``filter_action`` between the algorithm and the environment.
    """

    @abstractmethod
    def filter_action(
        self, observation: Tensor | None, nominal_action: Tensor, safety_state: SafetyState
    ) -> SafetyFilterResult:
        """Return the action to execute for each env, with diagnostics.

        Args:
            observation: (N, obs_dim) the env's observation (filters may ignore it).
            nominal_action: (N, D) what the algorithm wants to do.
            safety_state: the physical state the guarantee is about.
        """
