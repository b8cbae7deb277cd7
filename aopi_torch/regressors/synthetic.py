"""Generated "positioning-like" data: observations and actions shaped like the Segway positioning task.

Used by the kernel benchmark, the tests and ``aopi fit-demo``; no simulator involved.
"""

from __future__ import annotations

import math

import torch

__all__ = ["positioning_like_data"]


def positioning_like_data(
    n: int,
    *,
    num_experiments: int | None = None,
    generator: torch.Generator | None = None,
    noise: float = 0.05,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``n`` (observation, action) pairs from a smooth controller-like policy plus Gaussian noise.

    Observation ``z = (squared distance to the goal in [0, 16] m², bearing to the goal in (-π, π],
    heading difference in (-π, π])``; action ``a = (v, ω)`` with
    ``v = clip(0.4 √d cos(bearing), -0.3, 0.6)`` and
    ``ω = clip(1.2 bearing tanh(√d) + 0.6 heading (1 - tanh(√d)), -1, 1)``, each plus ``N(0, noise²)``.

    Args:
        n: rows per experiment.
        num_experiments: ``None`` -> ``obs [n, 3], act [n, 2]``; ``E`` -> ``[E, n, 3], [E, n, 2]``.
        generator: the random source (default: a fresh generator seeded 0, so calls are reproducible).
        noise: standard deviation of the action noise.

    >>> obs, act = positioning_like_data(5, generator=torch.Generator().manual_seed(1))
    >>> obs.shape, act.shape
    (torch.Size([5, 3]), torch.Size([5, 2]))
    """
    g = generator if generator is not None else torch.Generator().manual_seed(0)
    lead = () if num_experiments is None else (num_experiments,)
    u = torch.rand(*lead, n, 3, generator=g, dtype=torch.float64)
    dist = 4.0 * u[..., 0]
    bearing = math.pi * (1.0 - 2.0 * u[..., 1])
    heading = math.pi * (1.0 - 2.0 * u[..., 2])
    obs = torch.stack([dist**2, bearing, heading], dim=-1)
    near = torch.tanh(dist)
    v = (0.4 * dist * torch.cos(bearing)).clamp(-0.3, 0.6)
    w = (1.2 * bearing * near + 0.6 * heading * (1.0 - near)).clamp(-1.0, 1.0)
    act = torch.stack([v, w], dim=-1) + noise * torch.randn(*lead, n, 2, generator=g, dtype=torch.float64)
    return obs.to(dtype), act.to(dtype)
