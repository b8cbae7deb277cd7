"""A batched, box-bounded BFGS: many small independent problems minimised in one computation.

Each of the ``Q`` problems (one per experiment and Σ⁻¹ group) has its own parameters, inverse-Hessian
estimate, step length and stopping decision, so a problem's trajectory depends only on its own
objective: fitting E experiments together gives what E separate fits give.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

__all__ = ["MinimizeResult", "minimize_bfgs"]

Objective = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


class MinimizeResult(NamedTuple):
    x: torch.Tensor  # [Q, D]
    f: torch.Tensor  # [Q]
    converged: torch.Tensor  # [Q] bool
    iterations: int
    evaluations: int


def minimize_bfgs(
    fun: Objective,
    x0: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    *,
    max_iter: int = 100,
    tol: float = 1e-4,
    max_step: float = 2.0,
    max_backtracks: int = 6,
) -> MinimizeResult:
    """Minimise ``Q`` independent smooth objectives over boxes ``[lower, upper]``.

    Args:
        fun: ``fun(x [Q, D], active [Q] bool) -> (f [Q], grad [Q, D])``; entries of inactive problems
            are ignored (the objective may skip computing them).
        x0, lower, upper: ``[Q, D]``.
        tol: a problem stops when its projected gradient satisfies ``max|g| <= tol * |f|``, when an
            iteration lowers ``f`` by less than ``1e-10 |f|`` (relative), or when no step along its
            search direction lowers ``f``.
        max_step: the largest change of any coordinate in one iteration.

    >>> lo, hi = torch.full((2, 1), -5.0), torch.full((2, 1), 5.0)
    >>> fun = lambda x, active: (((x - torch.tensor([[1.0], [2.0]])) ** 2).sum(1), 2 * (x - torch.tensor([[1.0], [2.0]])))
    >>> minimize_bfgs(fun, torch.zeros(2, 1), lo, hi).x.squeeze(1).tolist()
    [1.0, 2.0]
    """
    q, d = x0.shape
    dt = x0.dtype
    x = torch.minimum(torch.maximum(x0, lower), upper)
    every = torch.ones(q, dtype=torch.bool)
    f, g = fun(x, every)
    evaluations = 1
    eye = torch.eye(d, dtype=dt).expand(q, d, d)
    h = eye.clone()
    scaled = torch.zeros(q, dtype=torch.bool)
    done = torch.zeros(q, dtype=torch.bool)
    converged = torch.zeros(q, dtype=torch.bool)
    tiny = torch.finfo(dt).tiny
    iterations = 0
    for _ in range(max_iter):
        free = ~(((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0)))
        pg = g * free
        small = pg.abs().amax(-1) <= tol * f.abs()
        converged |= small & ~done
        done |= small
        if bool(done.all()):
            break
        iterations += 1
        step_dir = -(h @ g.unsqueeze(-1)).squeeze(-1) * free
        uphill = (step_dir * g).sum(-1) >= 0
        step_dir = torch.where(uphill[:, None], -pg, step_dir)
        h = torch.where(uphill[:, None, None], eye, h)
        scaled &= ~uphill
        biggest = step_dir.abs().amax(-1).clamp_min(tiny)
        step_dir = step_dir * (max_step / biggest).clamp(max=1.0)[:, None]
        slope = (step_dir * g).sum(-1)

        alpha = torch.ones(q, dtype=dt)
        searching = ~done
        x_new, f_new, g_new = x.clone(), f.clone(), g.clone()
        for _ in range(max_backtracks):
            trial = torch.minimum(torch.maximum(x + alpha[:, None] * step_dir, lower), upper)
            ft, gt = fun(trial, searching)
            evaluations += 1
            armijo = f + 1e-4 * ((trial - x) * g).sum(-1)
            ok = searching & torch.isfinite(ft) & (ft <= armijo)
            x_new = torch.where(ok[:, None], trial, x_new)
            f_new = torch.where(ok, ft, f_new)
            g_new = torch.where(ok[:, None], gt, g_new)
            searching = searching & ~ok
            alpha = torch.where(searching, alpha * 0.25, alpha)
            # a step whose predicted decrease is below the stall threshold cannot be told from noise
            hopeless = searching & (alpha * slope.abs() <= 1e-10 * f.abs())
            converged |= hopeless
            done |= hopeless
            searching &= ~hopeless
            if not bool(searching.any()):
                break
        # no acceptable step: the objective cannot be lowered along this direction at float precision
        done |= searching
        stalled = ~done & (f - f_new <= 1e-10 * f.abs())
        converged |= stalled
        done |= stalled

        s = x_new - x
        y = g_new - g
        sy = (s * y).sum(-1)
        update = ~done & (sy > 1e-12 * (s.norm(dim=-1) * y.norm(dim=-1)).clamp_min(tiny))
        # first update: scale the initial inverse Hessian to the observed curvature (Nocedal & Wright 6.20)
        first = update & ~scaled
        yy = (y * y).sum(-1).clamp_min(tiny)
        h = torch.where(first[:, None, None], eye * (sy / yy)[:, None, None], h)
        scaled |= first
        rho = torch.where(update, 1.0 / sy.where(update, torch.ones((), dtype=dt)), torch.zeros((), dtype=dt))
        v = eye - rho[:, None, None] * s.unsqueeze(-1) * y.unsqueeze(-2)
        h_bfgs = v @ h @ v.transpose(-1, -2) + rho[:, None, None] * s.unsqueeze(-1) * s.unsqueeze(-2)
        h = torch.where(update[:, None, None], h_bfgs, h)
        x, f, g = x_new, f_new, g_new
    return MinimizeResult(x, f, converged, iterations, evaluations)
