"""Evaluation metrics of the positioning task (section 3.1.2) and statistics over seeds.

Accuracy is scored on the final **true** pose (not odometry): ``e_xy`` is the Euclidean distance from the
final robot position to the goal position, ``e_θ`` the absolute wrapped difference between the final and the
goal heading. *Success* is ``e_xy < 1.0 m`` and ``e_θ < π/2 rad``, as in the source.

Over seeds, a statistic is reported as its mean with a two-sided 95 % confidence interval from the Student t
distribution (``mean ± t_{0.975, n-1} · s / √n``). The t quantile is computed here (numerical inversion of the
t CDF) so the package needs no scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

from .envs.features import wrap_angle

__all__ = [
    "SUCCESS_POS_M",
    "SUCCESS_HEADING_RAD",
    "FinalErrors",
    "final_errors",
    "success",
    "t_quantile",
    "mean_ci95",
]

SUCCESS_POS_M = 1.0
SUCCESS_HEADING_RAD = math.pi / 2


@dataclass
class FinalErrors:
    """Per-execution scores, all shaped like the batch (e.g. ``[E, B]``).

    ``pos_error_m`` and ``heading_error_rad`` are float; ``success`` is bool.
    """

    pos_error_m: torch.Tensor
    heading_error_rad: torch.Tensor
    success: torch.Tensor

    def mean(self, dim: int = -1) -> dict[str, torch.Tensor]:
        """Means over ``dim`` (default: the goals): ``success_rate``, ``pos_error_m``, ``heading_error_rad``."""
        return {
            "success_rate": self.success.float().mean(dim),
            "pos_error_m": self.pos_error_m.mean(dim),
            "heading_error_rad": self.heading_error_rad.mean(dim),
        }


def success(
    pos_error_m: torch.Tensor,
    heading_error_rad: torch.Tensor,
    *,
    pos_tol_m: float = SUCCESS_POS_M,
    heading_tol_rad: float = SUCCESS_HEADING_RAD,
) -> torch.Tensor:
    """The source's success test, ``e_xy < 1.0 m and e_θ < π/2``; shapes broadcast, returns bool.

    >>> success(torch.tensor([0.5, 0.5, 1.0]), torch.tensor([1.0, 1.6, 0.0])).tolist()
    [True, False, False]
    """
    return (pos_error_m < pos_tol_m) & (heading_error_rad < heading_tol_rad)


def final_errors(
    final_pose: torch.Tensor,
    goal: torch.Tensor,
    *,
    pos_tol_m: float = SUCCESS_POS_M,
    heading_tol_rad: float = SUCCESS_HEADING_RAD,
) -> FinalErrors:
    """Score final true poses against goals.

    final_pose: ``[..., 3]`` (x, y, θ); goal: ``[..., 3]`` (x_g, y_g, θ_g), broadcastable.
    Returns :class:`FinalErrors` with tensors shaped ``[...]``. The heading error is wrapped, so a robot at
    θ = π - 0.1 facing a goal heading of -π + 0.1 is 0.2 rad off, not 2π - 0.2.

    >>> e = final_errors(torch.tensor([[3.0, 4.0, 3.0]]), torch.tensor([[0.0, 0.0, -3.0]]))
    >>> round(e.pos_error_m.item(), 4), round(e.heading_error_rad.item(), 4), e.success.item()
    (5.0, 0.2832, False)
    """
    diff = final_pose[..., :2] - goal[..., :2]
    pos = torch.linalg.vector_norm(diff, dim=-1)
    head = wrap_angle(final_pose[..., 2] - goal[..., 2]).abs()
    return FinalErrors(pos, head, success(pos, head, pos_tol_m=pos_tol_m, heading_tol_rad=heading_tol_rad))


# ---------------------------------------------------------------------------------------------- statistics


def _t_cdf_upper_half(t: float, df: float, n: int = 4096) -> float:
    """P(0 < T < t) for t >= 0 by composite Simpson's rule on the density (smooth, so n=4096 is ~1e-12)."""
    if t == 0.0:
        return 0.0
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    # substitute x = t·u, u ∈ [0, 1]
    u = torch.linspace(0.0, 1.0, n + 1, dtype=torch.float64)
    x = t * u
    pdf = torch.exp(log_c - (df + 1) / 2 * torch.log1p(x * x / df))
    w = torch.ones(n + 1, dtype=torch.float64)
    w[1:-1:2] = 4.0
    w[2:-1:2] = 2.0
    return float((w * pdf).sum() * t / (3 * n))


def t_quantile(p: float, df: float) -> float:
    """The ``p`` quantile of Student's t distribution with ``df`` degrees of freedom (no scipy).

    Inverts the CDF by bisection on a Simpson-integrated density; accurate to ~1e-9.

    >>> round(t_quantile(0.975, 1), 6)  # Cauchy: tan(π (p - 1/2))
    12.706205
    >>> round(t_quantile(0.975, 4), 4)
    2.7764
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if df <= 0:
        raise ValueError(f"df must be positive, got {df}")
    if p == 0.5:
        return 0.0
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    target = p - 0.5
    lo, hi = 0.0, 1.0
    while _t_cdf_upper_half(hi, df) < target:  # bracket
        lo, hi = hi, hi * 2.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if _t_cdf_upper_half(mid, df) < target:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def mean_ci95(values: Sequence[float] | torch.Tensor) -> dict[str, object]:
    """Mean and two-sided 95 % t confidence interval of per-seed values.

    values: ``[S]``. Returns ``{"mean": float, "ci95": [lo, hi], "per_seed": [...]}`` — the ``STAT`` of
    ``summary.json``. With a single seed the interval is undefined and written as ``[null, null]``.

    >>> s = mean_ci95([1.0, 2.0, 3.0])
    >>> s["mean"], [round(v, 4) for v in s["ci95"]]
    (2.0, [-0.4841, 4.4841])
    """
    x = torch.as_tensor(values, dtype=torch.float64).flatten()
    if x.numel() == 0:
        raise ValueError("mean_ci95 needs at least one value")
    n = x.numel()
    mean = float(x.mean())
    per_seed = [float(v) for v in x.tolist()]
    if n < 2:
        return {"mean": mean, "ci95": [None, None], "per_seed": per_seed}
    half = t_quantile(0.975, n - 1) * float(x.std(unbiased=True)) / math.sqrt(n)
    return {"mean": mean, "ci95": [mean - half, mean + half], "per_seed": per_seed}
