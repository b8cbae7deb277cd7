"""The `Regressor` protocol (policy derivation π: z → a), its fit report, and the registry.

Shapes: a regressor is fitted on ``obs [N, 3]``, ``act [N, 2]`` (one experiment) or on
``obs [E, N, 3]``, ``act [E, N, 2]`` with ``lengths [E]`` (or ``mask [E, N]``) — E independent
experiments, each with its own data and parameters, fitted in one computation. ``predict`` takes
``[B, 3]`` (unbatched fit) or ``[E, B, 3]`` (batched fit) and returns the matching ``[.., 2]``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import torch

from ..registry import Registry

__all__ = ["REGRESSORS", "FitReport", "Regressor", "available", "make", "register"]


@dataclass
class FitReport:
    """What a fit did. ``loocv_mse`` is a float (unbatched) or a tensor ``[E]`` (batched)."""

    loocv_mse: float | torch.Tensor
    iterations: int = 0
    seconds: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Regressor(Protocol):
    """Policy derivation from a dataset D: ``fit`` then ``predict``."""

    def fit(self, obs: Any, act: torch.Tensor | None = None, **kw: Any) -> FitReport: ...

    def predict(self, obs: torch.Tensor) -> torch.Tensor: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


REGRESSORS: Registry[Callable[..., Regressor]] = Registry("regressor")


def register(name: str) -> Callable[[Callable[..., Regressor]], Callable[..., Regressor]]:
    """Register a regressor factory (usually the class) under ``name``; duplicates are rejected."""
    return REGRESSORS.register(name)


def make(name: str, **kw: Any) -> Regressor:
    """Build a registered regressor by name: ``make("kernel", per_output=True)``."""
    return REGRESSORS.get(name)(**kw)


def available() -> list[str]:
    return REGRESSORS.names()
