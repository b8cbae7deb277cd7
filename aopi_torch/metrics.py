"""Evaluation metrics of the positioning task (section 3.1.2) and statistics over seeds.

Accuracy is scored on the final **true** pose (not odometry): ``e_xy`` is the Euclidean distance from the
final robot position to the goal position, ``e_θ`` the absolute wrapped difference between the final and the
goal heading. *Success* is ``e_xy < 1.0 m`` and ``e_θ < π/2 rad``, as in the source.

Over seeds, a statistic is reported as its mean with a two-sided 95 % confidence interval from the Student t
distribution (``mean ± t_{0.975, n-1} · s / √n``). The t quantile is computed here (the t CDF through the
regularized incomplete beta function, inverted by bisection), so the package needs no scipy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .envs.features import wrap_angle

__all__ = [
    "SUCCESS_HEADING_RAD",
    "SUCCESS_POS_M",
    "FinalErrors",
    "final_errors",
    "mean_ci95",
    "success",
    "t_quantile",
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


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularized incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        aa = m * (b - m) * x / ((qam + m2) * (a + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        h *= d * c
        aa = -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))
        d = 1.0 + aa * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + aa / c
        c = c if abs(c) > tiny else tiny
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta ``I_x(a, b)``."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def _t_upper_tail(t: float, df: float) -> float:
    """P(T > t) for t >= 0: ``I_{df / (df + t²)}(df / 2, 1 / 2) / 2``."""
    return 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))


def t_quantile(p: float, df: float) -> float:
    """The ``p`` quantile of Student's t distribution with ``df`` degrees of freedom (no scipy).

    Inverts the CDF (through the regularized incomplete beta function) by bisection; accurate to ~1e-10.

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
    tail = 1.0 - p
    lo, hi = 0.0, 1.0
    while _t_upper_tail(hi, df) > tail:  # bracket
        lo, hi = hi, hi * 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _t_upper_tail(mid, df) > tail:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def mean_ci95(
    values: Sequence[float] | torch.Tensor, bounds: tuple[float, float] | None = None
) -> dict[str, object]:
    """Mean and two-sided 95 % t confidence interval of per-seed values.

    values: ``[S]``; bounds: ``(low, high)`` the statistic cannot leave, the interval is clipped to it
    (``(0, 1)`` for a success rate, ``(0, math.inf)`` for errors and sizes; None: unclipped). Returns
    ``{"mean": float, "ci95": [lo, hi], "per_seed": [...]}`` — the ``STAT`` of ``summary.json``. With a
    single seed the interval is undefined and written as ``[null, null]``.

    >>> s = mean_ci95([1.0, 2.0, 3.0])
    >>> s["mean"], [round(v, 4) for v in s["ci95"]]
    (2.0, [-0.4841, 4.4841])
    >>> [round(v, 4) for v in mean_ci95([0.9, 1.0, 1.0], bounds=(0.0, 1.0))["ci95"]]
    [0.8232, 1.0]
    """
    if bounds is not None and not bounds[0] <= bounds[1]:
        raise ValueError(f"mean_ci95 bounds must be (low, high) with low <= high, got {bounds}")
    x = torch.as_tensor(values, dtype=torch.float64).flatten()
    if x.numel() == 0:
        raise ValueError("mean_ci95 needs at least one value")
    n = x.numel()
    mean = float(x.mean())
    per_seed = [float(v) for v in x.tolist()]
    if n < 2:
        return {"mean": mean, "ci95": [None, None], "per_seed": per_seed}
    half = t_quantile(0.975, n - 1) * float(x.std(unbiased=True)) / math.sqrt(n)
    lo, hi = mean - half, mean + half
    if bounds is not None:
        lo, hi = max(lo, float(bounds[0])), min(hi, float(bounds[1]))
    return {"mean": mean, "ci95": [lo, hi], "per_seed": per_seed}
