"""How :class:`~.kernel.KernelRegressor` fits Σ⁻¹: the same second-order method on every backend.

A batched, box-bounded Newton method on ``log s`` (:func:`~aopi_torch.regressors.kernel.newton.minimize_newton`) with the
analytic Hessian of the leave-one-out error, which a backend's ``loss_sums`` accumulates in one fused pass.
A cold fit of more than ``2 · _PREFIT_ROWS`` rows starts from a loose fit on a subsample; the first phase
(in the data's dtype) stops in the optimum's quadratic basin, and full-LOO fits of at most
``_POLISH_PAIRS`` kernel pairs finish with a float64 Newton polish. Experiments with more rows than
``max_loo_queries`` are fitted on a hashed sample of query rows (:func:`query_rows`) that persists as D
grows. A cold fit of at most ``_RESTART_PAIRS`` pairs restarts from a fixed grid around its first optimum
(:func:`_restart`: each candidate polished in float64, the lowest LOO error wins, ties to the earliest start),
so that a one-ulp change of the data cannot move it to another basin. Warm-started fits without a polish also stop once the Newton decrement is below ``_WARM_DECREMENT``
of the loss; experiments whose data did not change are not fitted at all (``frozen``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from .._inputs import masked_mean_std
from . import backends
from .index import PermCache, gathered_layout
from .layout import layout_key
from .newton import MinimizeResult, minimize_newton

__all__ = ["FitSettings", "minimise", "query_rows"]

_POLISH_PAIRS = 1 << 21  # experiments whose full LOO has at most this many kernel pairs end with a float64 polish
# warm-started fits without a float64 polish stop once the Newton decrement (the predicted excess of the
# loss over its minimum) is below this fraction of the loss. 1e-3 (1.49x less fit CPU on tuning seeds
# 1000-1019, FB unchanged there) lowered FB by 6.4 points paired on seeds 0-9 with the k-d layout and the
# portable Segway step (docs/scaling.md): kept at 1e-6
_WARM_DECREMENT = 1e-6
_MAX_STEP = 2.0  # the largest change of any log s in one Newton iteration
# a cold fit of at most this many full-LOO kernel pairs restarts from a fixed grid around its first optimum,
# each candidate polished in float64 (the LOO surface of dense demonstrations has narrow wells next to broad
# ones, docs/numerics.md); the lowest float64 LOO error wins, ties to the earliest start
_RESTART_PAIRS = 1 << 23
_RESTART_STEPS = (0.15, 0.7)  # the grid: the optimum itself, then ± each of these in log s along each input
_PREFIT_ROWS = 256  # polished cold fits of more than twice this many rows start from a subsample's fit
_PAIR_INDEX = torch.tensor([[0, 1, 2], [1, 3, 4], [2, 4, 5]])  # the Hessian's 6 stored pairs as a 3 x 3


class FitSettings(NamedTuple):
    """What a fit needs of the regressor: Σ⁻¹ groups ``P``, Newton iterations per phase, tolerance, threads."""

    groups: int
    max_iter: int
    tol: float
    threads: int


def query_rows(n: torch.Tensor, max_rows: int, limit: int | None, *, seed: int, draw: int = 0) -> torch.Tensor:
    """``qidx [E, M]``: each experiment's valid rows in order, or — where it has more than ``limit`` — a
    uniform sample of ``limit`` of them: the rows whose hashed keys are smallest, a row's key a pure
    function of ``seed``, its index and ``draw`` (counter-based hashing, no shared generator). So an
    experiment's fit does not depend on the other experiments in the batch, a re-fit on unchanged data
    sees the same objective, and as D grows the sample keeps its rows (of ``Δn`` new rows about
    ``limit · Δn / n`` join, as many leave): consecutive re-derivations see nearly the same objective, so
    a warm-started fit needs few Newton steps."""
    idx = torch.arange(max_rows).expand(n.shape[0], max_rows)
    if limit is None or max_rows <= limit:
        return torch.where(idx < n[:, None], idx, -1)
    from ...helpers import CounterNoise, mix_key

    sampled = n > limit
    stream = CounterNoise(torch.tensor([mix_key(seed, _STABLE_SAMPLE, draw)], dtype=torch.int64))
    row_keys = stream.uniform(0, (1, max_rows))[..., 0].expand(n.shape[0], max_rows)  # [E, max_rows]
    keys = torch.where(sampled[:, None], row_keys, idx.to(torch.float64) / (max_rows + 1))  # unsampled: in order
    keys = keys.masked_fill(idx >= n[:, None], 2.0)
    order = torch.argsort(keys, dim=1, stable=True)[:, :limit]
    return torch.where(keys.gather(1, order) < 2.0, order, -1)


_STABLE_SAMPLE = 0x5A3D  # the stream of the row keys (a tag: not the row count, so the sample persists)


def _active_sums(
    kern: backends.Backend, active: torch.Tensor, sq: torch.Tensor, xt: torch.Tensor, yt: torch.Tensor,
    n: torch.Tensor, s: torch.Tensor, *, threads: int,
) -> torch.Tensor:
    """``kern.loss_sums`` of the experiments with an active group only (``active [E, P]``), ``[E, P, 10]``
    with zeros elsewhere: the backend is handed a batch compacted to those experiments, so a Newton step
    that only the slowest few problems still take costs what those few cost, not the whole batch
    (a backend's per-experiment sums do not depend on the other experiments, so the values are the same)."""
    e, p = active.shape
    keep = active.any(1)
    if bool(keep.all()):
        return kern.loss_sums(sq, xt, yt, n, s, threads=threads, active=active)
    idx = keep.nonzero().squeeze(1)
    out = torch.zeros(e, p, 10, dtype=torch.float64)
    if idx.numel():
        out[idx] = kern.loss_sums(sq[idx], xt[idx], yt[idx], n[idx], s[idx], threads=threads, active=active[idx])
    return out

def minimise(
    x: torch.Tensor,
    yc: torch.Tensor,
    n: torch.Tensor,
    var: torch.Tensor,
    qidx: torch.Tensor,
    theta0: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
    *,
    settings: FitSettings,
    kern: backends.Backend,
    sampled: torch.Tensor,
    prefit: bool = False,
    y_exact: torch.Tensor | None = None,
    early_stop: bool = True,
    frozen: torch.Tensor | None = None,
    polish_pairs: int = _POLISH_PAIRS,
    source: torch.Tensor | None = None,
    perms: PermCache | None = None,
) -> tuple[MinimizeResult, MinimizeResult | None, int, torch.Tensor]:
    """Minimise the LOO error over ``log s`` from ``theta0 [E, P, 3]`` within ``[lo, hi]``.

    Newton with the exact Hessian on the data's dtype, then (full LOO with at most ``_POLISH_PAIRS``
    kernel pairs) a float64 Newton polish to the float64 optimum; ``prefit``: start from a fit on a
    subsample (:func:`_prefit`) where that has fewer rows. ``sampled [E]``: experiments whose LOO is
    estimated on a sample of query rows (never polished). Every choice is made per experiment (whether
    to polish, to prefit, the tolerance), so an experiment's fit depends on its own data only.
    ``early_stop``: a warm-started (not ``prefit``) problem without a polish also stops once its Newton
    decrement is below ``_WARM_DECREMENT`` of its loss. ``frozen [E]``: experiments not to fit (they come
    back at ``theta0``, unevaluated). ``polish_pairs``: the largest full LOO (kernel pairs) that is polished.
    ``source [E]``: experiments with one source hold the same rows (``x``, ``yc``, ``n``), so they share
    their layouts (default: every experiment its own); ``perms``: the k-d orders by (source, key), kept across
    calls on the same rows (default: a new one).
    A ``prefit`` (cold) fit of at most ``_RESTART_PAIRS`` pairs then restarts from a fixed grid around its
    optimum (:func:`_restart`). Returns
    the first phase's result, the polish's (or None), the subsample fit's evaluations and
    ``polished [E·P]``.
    """
    e, nmax, _ = x.shape
    p = settings.groups
    q0 = theta0.reshape(e * p, 3).double()
    lo2, hi2 = lo.reshape(e * p, 3).double(), hi.reshape(e * p, 3).double()
    # the float64 polish sees the data exactly (y centred in float64, not rounded to the data's dtype)
    valid = torch.arange(nmax)[None, :] < n[:, None]
    y64 = yc.double() if y_exact is None else y_exact.double()
    y64 = torch.where(valid[..., None], y64 - masked_mean_std(y64, valid)[0], torch.zeros((), dtype=torch.float64))
    data = {x.dtype: (x, yc), torch.float64: (x.double(), y64)}
    row_ok = (qidx >= 0) & (n[:, None] >= 2)
    count = row_ok.sum(1).clamp_min(1).double()[:, None]  # [E, 1]
    threads = settings.threads

    src = torch.arange(e) if source is None else source
    orders = PermCache() if perms is None else perms

    def make_objective(kdt: torch.dtype) -> Any:
        xs, ys = data[kdt]
        # each experiment's layout, rebuilt only for the experiments whose key moved (one k-d order per
        # distinct (source, key), shared by both dtypes' objectives and the restarts: one source, the same rows)
        key = torch.full((e,), -1, dtype=torch.int64)
        cache: dict[str, torch.Tensor] = {}

        def layout(dims: torch.Tensor, want: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            stale = want & (dims != key)
            if bool(stale.any()):
                idx = stale.nonzero().squeeze(1)
                lay = gathered_layout(xs[idx], ys[idx], orders.perms(x[idx], n[idx], src[idx], dims[idx]), dims[idx],
                                      kdt)
                sq_new = torch.where(qidx[idx] >= 0, lay.rank.gather(1, qidx[idx].clamp_min(0)), -1)
                if not cache:
                    cache["xt"] = torch.zeros((e, *lay.xt.shape[1:]), dtype=kdt)
                    cache["yt"] = torch.zeros((e, *lay.yt.shape[1:]), dtype=kdt)
                    cache["sq"] = torch.full_like(qidx, -1)
                cache["xt"][idx], cache["yt"][idx], cache["sq"][idx] = lay.xt, lay.yt, sq_new
                key[idx] = dims[idx]
            return cache["xt"], cache["yt"], torch.where(row_ok, cache["sq"], -1)

        def objective(theta: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, ...]:
            log_s = theta.view(e, p, 3)
            s = log_s.exp()
            xt, yt, sq = layout(layout_key(s), active.view(e, p).any(1))
            sums = _active_sums(kern, active.view(e, p), sq, xt, yt, n, s.to(kdt), threads=threads)
            # per group: Σ r², Σ r J, Σ (J Jᵀ + r H) over rows and the group's outputs
            scale = (0.5 if p == 1 else 1.0) / count
            f = sums[..., 0] * scale
            g = sums[..., 1:4] * (2 * scale)[..., None]
            h = sums[..., 4:][..., _PAIR_INDEX] * (2 * scale)[..., None, None]
            return f.reshape(e * p), g.reshape(e * p, 3), h.reshape(e * p, 3, 3)

        return objective

    queries = row_ok.sum(1)  # [E]
    polish_e = ~sampled & (queries * n * p <= polish_pairs) & (settings.max_iter > 0)
    todo_e = torch.ones(e, dtype=torch.bool) if frozen is None else ~frozen
    polish_e &= todo_e
    polish = polish_e.repeat_interleave(p)  # [E·P]
    prefit_evals = 0
    do_prefit = polish_e & (n > 2 * _PREFIT_ROWS) if prefit else torch.zeros(e, dtype=torch.bool)
    if bool(do_prefit.any()):
        start, prefit_evals = _prefit(x, yc, n, var, theta0, lo, hi, settings=settings, kern=kern, source=src)
        start = torch.minimum(torch.maximum(start.reshape(e * p, 3).double(), lo2), hi2)
        q0 = torch.where(do_prefit.repeat_interleave(p)[:, None], start, q0)
    # with a polish to follow, the first phase only has to land in the optimum's quadratic basin
    tol32 = torch.where(polish, max(settings.tol, 1e-3), settings.tol).double()
    res = minimize_newton(
        make_objective(x.dtype), q0, lo2, hi2, max_iter=settings.max_iter, tol=tol32, max_step=_MAX_STEP,
        decrement=torch.where(~polish & (early_stop and not prefit), _WARM_DECREMENT, 0.0).double(),
        active=todo_e.repeat_interleave(p),
    )
    fine = None
    if bool(polish.any()):
        fine = minimize_newton(
            make_objective(torch.float64), res.x, lo2, hi2, max_iter=min(settings.max_iter, 5),
            tol=min(settings.tol, 1e-10), stall=1e-15, decrement=1e-14, active=polish,
        )
    restart_e = (todo_e & ~sampled & (queries * n * p <= _RESTART_PAIRS) & (settings.max_iter > 0)) if prefit else \
        torch.zeros(e, dtype=torch.bool)
    if bool(restart_e.any()):
        best = res.x if fine is None else torch.where(polish[:, None], fine.x, res.x)
        res, fine, evals = _restart(x, yc, n, var, qidx, best.view(e, p, 3), lo, hi, restart_e, res, fine, polish,
                                    settings=settings, kern=kern, y_exact=y_exact, source=src, perms=orders)
        polish = polish | restart_e.repeat_interleave(p)
    return res, fine, prefit_evals, polish


def _restart(
    x: torch.Tensor,
    yc: torch.Tensor,
    n: torch.Tensor,
    var: torch.Tensor,
    qidx: torch.Tensor,
    centre: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
    which: torch.Tensor,
    res: MinimizeResult,
    fine: MinimizeResult | None,
    polished: torch.Tensor,
    *,
    settings: FitSettings,
    kern: backends.Backend,
    y_exact: torch.Tensor | None,
    source: torch.Tensor,
    perms: PermCache,
) -> tuple[MinimizeResult, MinimizeResult, int]:
    """Deterministic multi-start for experiments ``which [E]``: Newton (then a float64 polish) from
    ``centre [E, P, 3]`` and from ``centre ± step`` along each input for each step of ``_RESTART_STEPS`` (13
    starts), one batch of ``13 · E'`` problems; per Σ⁻¹ group the lowest float64 LOO error wins, ties to the earliest start
    (the centre first). Returns ``res`` and ``fine`` with those groups replaced (``fine`` then holds the
    winner for every restarted group) and the evaluations spent."""
    e, _, _ = x.shape
    p = settings.groups
    idx = which.nonzero().squeeze(1)
    k = idx.numel()
    offsets = torch.zeros(1 + 6 * len(_RESTART_STEPS), 3, dtype=torch.float64)
    for i, step in enumerate(_RESTART_STEPS):
        for d in range(3):
            offsets[1 + 6 * i + 2 * d, d], offsets[2 + 6 * i + 2 * d, d] = -step, step
    grid = offsets.shape[0]
    rep = idx.repeat(grid)  # start-major: [grid · k]
    starts = centre[idx].double().repeat(grid, 1, 1) + offsets.repeat_interleave(k, 0)[:, None, :]
    pick = lambda t: t[rep]  # noqa: E731
    y_ex = None if y_exact is None else pick(y_exact)
    r2, f2, _, pol2 = minimise(
        pick(x), pick(yc), pick(n), pick(var), pick(qidx), starts, pick(lo), pick(hi),
        settings=settings, kern=kern, sampled=torch.zeros(rep.numel(), dtype=torch.bool), y_exact=y_ex,
        early_stop=False, polish_pairs=_RESTART_PAIRS, source=source[rep], perms=perms,
    )
    assert f2 is not None and bool(pol2.all())
    fx = f2.x.view(grid, k, p, 3)
    ff = torch.where(torch.isfinite(f2.f), f2.f, torch.full_like(f2.f, float("inf"))).view(grid, k, p)
    win = ff.argmin(0)  # the first minimum: ties go to the earliest start
    best_x = fx.gather(0, win[None, :, :, None].expand(1, k, p, 3))[0].reshape(k * p, 3)
    best_f = ff.gather(0, win[None])[0].reshape(k * p)
    conv = f2.converged.view(grid, k, p).gather(0, win[None])[0].reshape(k * p)
    rows = (idx[:, None] * p + torch.arange(p)).reshape(-1)  # [k · P] problem indices
    base = fine if fine is not None else res
    fx_all = torch.where(polished[:, None], base.x, res.x).clone()
    ff_all = torch.where(polished, base.f, res.f).double().clone()
    fc_all = torch.where(polished, base.converged, res.converged).clone()
    fx_all[rows], ff_all[rows], fc_all[rows] = best_x, best_f, conv
    evals = r2.evaluations + f2.evaluations
    before = (0, 0) if fine is None else (fine.iterations, fine.evaluations)
    fine_out = MinimizeResult(fx_all, ff_all, fc_all, before[0] + r2.iterations + f2.iterations, before[1] + evals)
    return res, fine_out, evals

def _prefit(
    x: torch.Tensor,
    yc: torch.Tensor,
    n: torch.Tensor,
    var: torch.Tensor,
    theta0: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
    *,
    settings: FitSettings,
    kern: backends.Backend,
    source: torch.Tensor,
) -> tuple[torch.Tensor, int]:
    """A starting ``log s [E, P, 3]`` from a loose fit on an evenly strided subsample.

    Experiments with more than ``2 · _PREFIT_ROWS`` rows use ``_PREFIT_ROWS`` of them (rows
    ``⌊k n / m⌋``, so each experiment's subsample depends only on its own data), the others all rows;
    the subsample's optimum is moved by the normal-reference scaling ``s ∝ n^(2/7)``. Also returns
    the number of (subsample) objective evaluations.
    """
    e = x.shape[0]
    width = 2 * _PREFIT_ROWS
    big = n > width
    m = torch.where(big, _PREFIT_ROWS, n)
    k = torch.arange(width)[None, :]
    idx = torch.where(big[:, None], (k * n[:, None]) // _PREFIT_ROWS, k).clamp(max=x.shape[1] - 1)
    idx = torch.where(k < m[:, None], idx, 0)
    xs = x.gather(1, idx[..., None].expand(e, width, 3))
    ys = yc.gather(1, idx[..., None].expand(e, width, 2))
    qidx = torch.where(k < m[:, None], k, -1).expand(e, width)
    res, _, _, _ = minimise(xs, ys, m, var, qidx, theta0, lo, hi, settings=settings._replace(tol=1e-2), kern=kern,
                            sampled=torch.ones(e, dtype=torch.bool), early_stop=False, source=source)
    shift = (2.0 / 7.0) * torch.log(n.clamp_min(1).double() / m.clamp_min(1).double())
    return res.x.view(e, settings.groups, 3) + shift[:, None, None], res.evaluations
