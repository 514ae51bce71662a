"""The ``Algorithm`` interface (Layer 3), shaped like Stable-Baselines3's.

Algorithms map observations to nominal actions; they never see the safety filter, which
``SafetyWrapper`` applies. Saved files are torch archives of plain data (config, tensors) so they
load with ``weights_only=True``: a checkpoint can never run code on load.
"""

from __future__ import annotations

import io
import os
import pickle
from abc import ABC, abstractmethod
from typing import Any, ClassVar, Self

import torch
from torch import Tensor

from parallelcbf_core.data.integrity import atomic_write_bytes

_REGISTRY: dict[str, type[Algorithm]] = {}


class Algorithm(ABC):
    """``learn`` -> self, ``predict`` -> (action, state), ``save``/``load``, state dicts."""

    #: the name written into saved files; ``load`` dispatches on it
    algorithm_name: ClassVar[str]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = getattr(cls, "algorithm_name", None)
        if name is not None:
            _REGISTRY[name] = cls

    def learn(self, *args: Any, **kwargs: Any) -> Self:
        """Train; algorithms without parameters to fit return themselves unchanged."""
        return self

    @abstractmethod
    def predict(
        self,
        observation: Tensor,
        state: Any = None,
        episode_start: Tensor | None = None,
        deterministic: bool = False,
    ) -> tuple[Tensor, Any]:
        """(N, obs_dim) observations -> ((N, D) nominal actions, next recurrent state)."""

    @abstractmethod
    def config(self) -> dict[str, Any]:
        """Plain-data constructor arguments (rebuilds the algorithm without its weights)."""

    def state_dict(self) -> dict[str, Any]:
        """Learned tensors (none for scripted algorithms)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state:
            raise ValueError(f"{type(self).__name__} has no learned state, got keys {list(state)}")

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> Self:
        return cls(**config)

    def save(self, path: str | os.PathLike[str]) -> str:
        """Write the algorithm atomically; returns the file's SHA-256. Tensors are written as
        CPU tensors, wherever they live (a policy trained on CUDA loads on a CPU-only machine,
        and its file does not name the device it trained on)."""
        buffer = io.BytesIO()
        state = {k: v.detach().cpu() if isinstance(v, Tensor) else v
                 for k, v in self.state_dict().items()}
        torch.save(
            {"algorithm": self.algorithm_name, "config": self.config(), "state_dict": state},
            buffer,
        )
        return atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Self:
        """Load a file written by ``save`` (``weights_only=True``)."""
        algorithm = load(path)
        if not isinstance(algorithm, cls):
            raise TypeError(f"{path} holds a {type(algorithm).__name__}, not a {cls.__name__}")
        return algorithm


def load(path: str | os.PathLike[str]) -> Algorithm:
    """Load any saved algorithm, whatever its class, with ``weights_only=True``, on the CPU
    (``map_location="cpu"``: a file with CUDA tensors loads on a machine without CUDA); move a
    policy with ``PolicyAlgorithm.to``."""
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise FileNotFoundError(f"no saved algorithm at {path}") from None
    except IsADirectoryError:
        raise ValueError(f"{path} is a directory, not a saved algorithm") from None
    except (RuntimeError, EOFError, ValueError, OSError, pickle.UnpicklingError) as err:
        reason = " ".join(str(err).split())[:200] or type(err).__name__
        raise ValueError(f"{path} is not a readable saved algorithm (empty, truncated or "
                         f"corrupt): {reason}") from None
    if not isinstance(saved, dict) or "algorithm" not in saved:
        raise ValueError(f"{path} is not a saved parallelcbf algorithm")
    name = saved["algorithm"]
    if not isinstance(name, str) or name not in _REGISTRY:
        raise ValueError(f"{path}: unknown algorithm {name!r}; known: {sorted(_REGISTRY)}")
    config, state = saved.get("config"), saved.get("state_dict")
    if not isinstance(config, dict) or not isinstance(state, dict):
        raise ValueError(f"{path}: a saved algorithm needs a config and a state_dict mapping")
    try:  # the config is validated (sizes bounded) before any weight is allocated
        algorithm = _REGISTRY[name].from_config(config)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: invalid {name} config: {err}") from None
    try:
        algorithm.load_state_dict(state)
    except ValueError as err:  # weights that do not fit the config, named in one line
        raise ValueError(f"{path}: {err}") from None
    return algorithm
