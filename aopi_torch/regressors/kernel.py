"""The source's policy derivation (section 3.1.1, eq. 1): Nadaraya-Watson kernel regression with a
learned diagonal Σ⁻¹.

``a(z) = Σ_i w_i a_i``, ``w = softmax_i(−(z_i − z)ᵀ diag(s) (z_i − z))``, ``s = exp(log_s)``. The
source prints the exponent without its minus sign; the Gaussian kernel needs it. Weights come from a
softmax (log-sum-exp), so a query far from every point gets the nearest point's action instead of 0/0.
``s`` is fitted by minimising the leave-one-out squared error over D (each row predicted from the
others, its own weight masked); each experiment of a batch ``[E, N, .]`` has its own ``s``, all
fitted in one computation.

Two numerical paths compute the same quantities: a fused C++ kernel (built on first use, see
``_kernel_native``) for float32, and a chunked pure-torch path (any float dtype; the fallback).
The native fit is a batched, box-bounded Newton method on ``log s`` with the analytic Hessian (the
weights are a softmax of a linear function of ``s``, so all derivatives are weighted moments of the
pairwise squared differences, accumulated in the same fused pass): a cold fit of more than 512 rows
starts from a fit on a 256-row subsample, the float32 phase stops in the optimum's quadratic basin,
and full-LOO fits of up to 2²³ kernel pairs finish with a float64 Newton polish (exact data, a float64
kernel), so the result is the float64 optimum. The torch path uses an analytic-gradient BFGS.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any, Literal

import torch

from ..envs.threads import intra_op_threads
from ._inputs import fit_inputs, masked_mean_std, query_inputs
from ._kernel_native import Layout, library, nw_loo, nw_loo_hess, nw_predict, sort_dim, sorted_layout
from ._kernel_optim import MinimizeResult, minimize_bfgs, minimize_newton
from .base import FitReport, register

__all__ = ["KernelRegressor", "kernel_weights", "loo_terms"]

_CUT = -80.0  # weights below exp(-80) of the largest are exactly 0 (no subnormals; same in C++)
_PAIRS_PER_CHUNK = 1 << 20  # torch path: query rows per chunk so that E·rows·N stays near this
_POLISH_PAIRS = 1 << 21  # experiments whose full LOO has at most this many kernel pairs end with a float64 polish
_MAX_STEP = 2.0  # the largest change of any log s in one Newton iteration
_PREFIT_ROWS = 256  # polished cold fits of more than twice this many rows start from a subsample's fit


def kernel_weights(
    query: torch.Tensor, obs: torch.Tensor, inv_bandwidth: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 1 weights ``w = softmax_i(−(z_i − z)ᵀ diag(s) (z_i − z))`` of every data row for every query.

    Args:
        query: ``[B, 3]`` observations z.
        obs: ``[N, 3]`` data rows z_i.
        inv_bandwidth: ``[3]``, the diagonal s of Σ⁻¹.
        mask: ``[N]`` bool, False rows get weight 0.

    Returns:
        ``[B, N]``; each row sums to 1 (0 if no row is valid).

    >>> kernel_weights(torch.zeros(1, 3), torch.tensor([[0.0, 0, 0], [1.0, 0, 0]]), torch.ones(3))
    tensor([[0.7311, 0.2689]])
    """
    logits = -(((query[:, None, :] - obs[None, :, :]) ** 2) * inv_bandwidth).sum(-1)
    if mask is not None:
        logits = logits.masked_fill(~mask[None, :], float("-inf"))
    return _softmax_flushed(logits)


def _softmax_flushed(logits: torch.Tensor) -> torch.Tensor:
    """Softmax over the last dim; weights below exp(_CUT) of the largest become 0, all -inf rows give 0."""
    top = logits.amax(-1, keepdim=True)
    top = torch.where(torch.isfinite(top), top, torch.zeros((), dtype=logits.dtype))
    u = logits - top
    w = torch.exp(u.clamp_min(_CUT)).masked_fill(u < _CUT, 0.0)
    z = w.sum(-1, keepdim=True)
    return w / torch.where(z > 0, z, torch.ones((), dtype=w.dtype))


def _torch_terms(
    q: torch.Tensor,
    self_idx: torch.Tensor | None,
    x: torch.Tensor,
    y: torch.Tensor,
    lengths: torch.Tensor,
    log_s: torch.Tensor,
    *,
    need_jac: bool,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Pure-torch NW prediction (and d yhat / d log s) for queries ``q [E, M, 3]``; chunked over M."""
    e, m, _ = q.shape
    n = x.shape[1]
    p = log_s.shape[1]
    s = log_s.exp()
    cols = torch.arange(n)
    valid = cols[None, :] < lengths[:, None]  # [E, N]
    chunk = max(1, _PAIRS_PER_CHUNK // max(1, e * n * p))
    yhats, jacs = [], []
    for c0 in range(0, m, chunk):
        qc = q[:, c0 : c0 + chunk]
        # exact squared differences per input, [E, c, N] each (no [c, N, 3] intermediate, no expansion)
        diff2 = [(qc[:, :, None, d] - x[:, None, :, d]) ** 2 for d in range(3)]
        logits = -s[:, :, 0, None, None] * diff2[0][:, None]
        for d in (1, 2):
            logits = logits.addcmul_(s[:, :, d, None, None], diff2[d][:, None], value=-1.0)  # [E, P, c, N]
        keep = valid[:, None, :].expand(e, qc.shape[1], n)
        if self_idx is not None:
            keep = keep & (cols[None, None, :] != self_idx[:, c0 : c0 + chunk, None])
        w = _softmax_flushed(logits.masked_fill_(~keep[:, None], float("-inf")))
        ey = w @ y[:, None]  # [E, P, c, 2]
        yhats.append(ey[:, 0] if p == 1 else torch.stack([ey[:, 0, :, 0], ey[:, 1, :, 1]], dim=-1))
        if need_jac:
            wd = [w * diff2[d][:, None] for d in range(3)]  # [E, P, c, N]
            ed = torch.stack([t.sum(-1) for t in wd], dim=-1)  # [E, P, c, 3]
            eyd = torch.stack([t @ y[:, None] for t in wd], dim=-1)  # [E, P, c, 2, 3]
            jac = -s[:, :, None, None, :] * (eyd - ey[..., None] * ed[:, :, :, None, :])  # [E, P, c, 2, 3]
            jacs.append(jac[:, 0] if p == 1 else torch.stack([jac[:, 0, :, 0], jac[:, 1, :, 1]], dim=2))
    yhat = torch.cat(yhats, dim=1)
    return yhat, (torch.cat(jacs, dim=1) if need_jac else None)


def loo_terms(
    x: torch.Tensor,
    y: torch.Tensor,
    lengths: torch.Tensor,
    log_s: torch.Tensor,
    qidx: torch.Tensor,
    *,
    native: bool,
    threads: int = 1,
    active: torch.Tensor | None = None,
    layout: Layout | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Leave-one-out prediction of rows ``qidx [E, M]`` (-1 = unused) and its Jacobian in ``log s``.

    ``x [E, N, 3]``, ``y [E, N, 2]`` with valid rows first (``lengths [E]``), ``log_s [E, P, 3]``;
    returns ``yhat [E, M, 2]`` and ``d yhat / d log s`` ``[E, M, 2, 3]`` (for ``P = 2``, output o's
    row is its derivative in ``log_s[:, o]``). ``active [E, P]`` bool: the native kernel may skip
    the other groups (their entries are then meaningless). ``layout``: the centres already sorted for
    the native kernel (:func:`~._kernel_native.sorted_layout`); computed here when not given.

    >>> x = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]]])
    >>> y = torch.tensor([[[0.0, 0], [1.0, 0], [3.0, 0]]])
    >>> yhat, _ = loo_terms(x, y, torch.tensor([3]), torch.zeros(1, 1, 3), torch.tensor([[0]]), native=False)
    >>> round(yhat[0, 0, 0].item(), 4)  # (e^-1 * 1 + e^-9 * 3) / (e^-1 + e^-9)
    1.0007
    """
    if native:
        if layout is None:
            valid = torch.arange(x.shape[1])[None, :] < lengths[:, None]
            var = masked_mean_std(x, valid)[1].squeeze(1) ** 2
            layout = sorted_layout(x, y, lengths, sort_dim(log_s.exp(), var))
        sq = torch.where(qidx >= 0, layout.rank.gather(1, qidx.clamp_min(0)), -1)
        return nw_loo(sq, layout.xt, layout.yt, lengths, log_s.exp(), threads=threads, active=active)
    q = x.gather(1, qidx.clamp_min(0)[..., None].expand(-1, -1, x.shape[-1]))
    yhat, jac = _torch_terms(q, qidx, x, y, lengths, log_s, need_jac=True)
    assert jac is not None
    return yhat, jac


_PAIR_INDEX = torch.tensor([[0, 1, 2], [1, 3, 4], [2, 4, 5]])


def _loss_grad_hess(
    yhat: torch.Tensor, jac: torch.Tensor, hess: torch.Tensor, target: torch.Tensor, row_ok: torch.Tensor, p: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Like :func:`_loss_and_grad`, plus the Hessian ``[E, P, 3, 3]`` from ``hess [E, M, 2, 6]`` (d² yhat)."""
    r = (yhat - target) * row_ok[..., None]
    jac = jac * row_ok[..., None, None]
    h2 = hess[..., _PAIR_INDEX]  # [E, M, 2, 3, 3]
    count = row_ok.sum(1).clamp_min(1).to(r.dtype)  # [E]
    if p == 1:
        f = (r**2).sum((1, 2)) / (2 * count)
        g = torch.einsum("emo,emod->ed", r, jac) / count[:, None]
        h = (torch.einsum("emod,emoc->edc", jac, jac) + torch.einsum("emo,emodc->edc", r, h2)) / count[:, None, None]
        return f[:, None], g[:, None, :], h[:, None]
    f = (r**2).sum(1) / count[:, None]
    g = 2 * torch.einsum("emo,emod->eod", r, jac) / count[:, None, None]
    h = 2 * (torch.einsum("emod,emoc->eodc", jac, jac) + torch.einsum("emo,emodc->eodc", r, h2))
    return f, g, h / count[:, None, None, None]


def _loss_and_grad(
    yhat: torch.Tensor, jac: torch.Tensor, target: torch.Tensor, row_ok: torch.Tensor, p: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean squared LOO error per (experiment, Σ⁻¹ group) ``[E, P]`` and its gradient ``[E, P, 3]``."""
    r = (yhat - target) * row_ok[..., None]
    count = row_ok.sum(1).clamp_min(1).to(r.dtype)  # [E]
    if p == 1:
        f = (r**2).sum((1, 2)) / (2 * count)
        g = torch.einsum("emo,emod->ed", r, jac) / count[:, None]
        return f[:, None], g[:, None, :]
    f = (r**2).sum(1) / count[:, None]
    g = 2 * torch.einsum("emo,emod->eod", r, jac) / count[:, None, None]
    return f, g


@register("kernel")
class KernelRegressor:
    """Eq. 1 kernel regression with Σ⁻¹ = diag(s) learned by leave-one-out gradient descent.

    Args:
        per_output: False (the source): one Σ⁻¹ for both action dimensions, ``inv_bandwidth [3]``;
            True: one per action dimension, ``inv_bandwidth [2, 3]`` (leading ``E`` after a batched fit).
        max_iter: Newton (native) or BFGS (torch) iterations per fit phase.
        tol: stop when ``max |d loss / d log s| <= tol * loss`` (a native fit with a float64 polish runs
            its float32 phase to ``max(tol, 1e-3)`` and the polish to ``min(tol, 1e-10)``).
        max_loo_queries: experiments with more valid rows than this fit on a uniformly sampled subset of
            this many query rows (drawn once per fit; every valid row stays a kernel centre, the query's
            own row excluded), an unbiased estimate of the full LOO error and its gradient.
            ``None``: always the full LOO error.
        inv_bandwidth_bounds: bounds on ``s_d · var(z_d)`` (so in units of the data's spread); keeps an
            irrelevant input's s from collapsing to 0 and a repeated point's from exploding.
        backend: ``"auto"`` (C++ kernel for float32 when it builds, else torch), ``"native"``, ``"torch"``.
        num_threads: threads of the C++ kernel (default ``torch.get_num_threads()``).
        seed: keys the counter-based hash that samples the LOO query rows (with the experiment's row count).

    Shapes: ``fit(obs [N, 3], act [N, 2])`` then ``predict([B, 3]) -> [B, 2]``; or batched
    ``fit(obs [E, N, 3], act [E, N, 2], lengths=[E])`` (or ``mask=[E, N]``, or a Dataset) then
    ``predict([E, B, 3]) -> [E, B, 2]``.

    >>> from aopi_torch.regressors.synthetic import positioning_like_data
    >>> obs, act = positioning_like_data(200, generator=torch.Generator().manual_seed(0))
    >>> reg = KernelRegressor()
    >>> report = reg.fit(obs, act)
    >>> reg.inv_bandwidth.shape, reg.predict(obs[:4]).shape
    (torch.Size([3]), torch.Size([4, 2]))
    >>> abs(reg.loocv_mse(obs, act) - report.loocv_mse) < 1e-5
    True
    """

    def __init__(
        self,
        per_output: bool = False,
        *,
        max_iter: int = 100,
        tol: float = 1e-5,
        max_loo_queries: int | None = 4096,
        inv_bandwidth_bounds: tuple[float, float] = (1e-12, 1e6),
        backend: Literal["auto", "native", "torch"] = "auto",
        num_threads: int | None = None,
        seed: int = 0,
    ) -> None:
        if backend not in ("auto", "native", "torch"):
            raise ValueError(f"backend must be 'auto', 'native' or 'torch', got {backend!r}")
        if max_loo_queries is not None and max_loo_queries < 1:
            raise ValueError(f"max_loo_queries must be >= 1 or None, got {max_loo_queries}")
        lo, hi = inv_bandwidth_bounds
        if not 0 < lo < hi:
            raise ValueError(f"inv_bandwidth_bounds must satisfy 0 < low < high, got {inv_bandwidth_bounds}")
        self.per_output = bool(per_output)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.max_loo_queries = max_loo_queries
        self.inv_bandwidth_bounds = (float(lo), float(hi))
        self.backend = backend
        self.num_threads = num_threads
        self.seed = int(seed)
        self._loo_draws = 0  # loocv_mse(max_queries=...) samples drawn (fits hash their own, draw 0)
        self._log_s: torch.Tensor | None = None  # [E, P, 3]
        self._x: torch.Tensor | None = None  # [E, N, 3], valid rows first
        self._y: torch.Tensor | None = None  # [E, N, 2]
        self._len: torch.Tensor | None = None  # [E]
        self._batched = False
        self._centres: tuple[torch.Tensor, torch.Tensor, Layout | None] | None = None
        self._fit_threads: int | None = None  # the caller's torch thread count, kept for the kernel

    # ------------------------------------------------------------------ helpers
    @property
    def _groups(self) -> int:
        return 2 if self.per_output else 1

    def _threads(self) -> int:
        return int(self.num_threads or self._fit_threads or torch.get_num_threads())

    def _use_native(self, dtype: torch.dtype) -> bool:
        if self.backend == "torch":
            return False
        ok = dtype == torch.float32 and library() is not None
        if self.backend == "native" and not ok:
            raise RuntimeError("backend='native' needs float32 data and a working C++ compiler")
        return ok

    @staticmethod
    def _compact(obs: torch.Tensor, act: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Move each experiment's valid rows to the front (stable), so ``lengths`` describes the mask."""
        order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)
        x = obs.gather(1, order[..., None].expand_as(obs)).contiguous()
        y = act.gather(1, order[..., None].expand_as(act)).contiguous()
        return x, y, mask.sum(1)

    def _prepare(self, obs: Any, act: Any, lengths: Any, mask: Any) -> tuple[torch.Tensor, ...]:
        inp = fit_inputs(obs, act, lengths=lengths, mask=mask, dtype=None)
        if inp.obs.shape[-1] != 3 or inp.act.shape[-1] != 2:
            raise ValueError(f"KernelRegressor expects obs [.., 3] and act [.., 2], got {tuple(inp.obs.shape)}")
        x, y, n = self._compact(inp.obs, inp.act, inp.mask)
        return x, y, n, torch.tensor(inp.batched)

    def _loo(
        self,
        x: torch.Tensor,
        y: torch.Tensor,
        n: torch.Tensor,
        log_s: torch.Tensor,
        qidx: torch.Tensor,
        native: bool,
        active: torch.Tensor | None = None,
        layout: Layout | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """LOO loss ``[E, P]`` and gradient ``[E, P, 3]``, float64 (y centred; ``active [E, P]`` optional)."""
        yhat, jac = loo_terms(
            x, y, n, log_s, qidx, native=native, threads=self._threads(), active=active, layout=layout
        )
        # residuals and sums in float64: the line search compares losses that differ in the 8th digit
        target = y.gather(1, qidx.clamp_min(0)[..., None].expand(-1, -1, 2)).double()
        row_ok = (qidx >= 0) & (n[:, None] >= 2)
        return _loss_and_grad(yhat.double(), jac.double(), target, row_ok, log_s.shape[1])

    def _query_rows(self, n: torch.Tensor, max_rows: int, limit: int | None, draw: int = 0) -> torch.Tensor:
        """``qidx [E, M]``: each experiment's valid rows in order, or — where it has more than ``limit`` — a
        uniform sample of ``limit`` of them. The sample is a pure function of the regressor's seed, the
        experiment's row count and ``draw`` (counter-based hashing, no shared generator): an experiment's
        fit does not depend on the other experiments in the batch, and a re-fit on unchanged data sees
        the same objective."""
        idx = torch.arange(max_rows).expand(n.shape[0], max_rows)
        if limit is None or max_rows <= limit:
            return torch.where(idx < n[:, None], idx, -1)
        from ..envs.noise import CounterNoise, mix_key

        sampled = n > limit
        streams = CounterNoise(torch.tensor([mix_key(self.seed, int(k), draw) for k in n.tolist()], dtype=torch.int64))
        keys = torch.where(sampled[:, None], streams.uniform(0, (n.shape[0], max_rows))[..., 0],
                           idx.to(torch.float64) / (max_rows + 1))  # unsampled: rows in order
        keys = keys.masked_fill(idx >= n[:, None], 2.0)
        order = torch.argsort(keys, dim=1, stable=True)[:, :limit]
        return torch.where(keys.gather(1, order) < 2.0, order, -1)

    def _minimise(
        self,
        x: torch.Tensor,
        yc: torch.Tensor,
        n: torch.Tensor,
        var: torch.Tensor,
        qidx: torch.Tensor,
        theta0: torch.Tensor,
        lo: torch.Tensor,
        hi: torch.Tensor,
        *,
        native: bool,
        sampled: torch.Tensor,
        prefit: bool = False,
        y_exact: torch.Tensor | None = None,
    ) -> tuple[MinimizeResult, MinimizeResult | None, int, torch.Tensor]:
        """Minimise the LOO error over ``log s`` from ``theta0 [E, P, 3]`` within ``[lo, hi]``.

        Native: Newton with the exact Hessian on the float32 kernel, then (full LOO with at most
        ``_POLISH_PAIRS`` kernel pairs) a float64 Newton polish to the float64 optimum; ``prefit``:
        start from a fit on a subsample (:meth:`_prefit`) where that has fewer rows. Torch: BFGS.
        ``sampled [E]``: experiments whose LOO is estimated on a sample of query rows (never polished).
        Every choice is made per experiment (whether to polish, to prefit, the tolerance), so an
        experiment's fit depends on its own data only. Returns the float32 (or BFGS) result, the polish's
        (or None), the subsample fit's evaluations and ``polished [E·P]``.
        """
        e, nmax, _ = x.shape
        p = self._groups
        dt = x.dtype
        q0 = theta0.reshape(e * p, 3).double()
        lo2, hi2 = lo.reshape(e * p, 3).double(), hi.reshape(e * p, 3).double()
        if not native:

            def objective(theta: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                f, g = self._loo(x, yc, n, theta.view(e, p, 3).to(dt), qidx, False)
                return f.reshape(e * p), g.reshape(e * p, 3)

            none = torch.zeros(e * p, dtype=torch.bool)
            return minimize_bfgs(objective, q0, lo2, hi2, max_iter=self.max_iter, tol=self.tol), None, 0, none

        # the float64 polish sees the data exactly (y centred in float64, not float32-rounded)
        valid = torch.arange(nmax)[None, :] < n[:, None]
        y64 = yc.double() if y_exact is None else y_exact.double()
        y64 = torch.where(valid[..., None], y64 - masked_mean_std(y64, valid)[0], torch.zeros((), dtype=torch.float64))
        data = {torch.float32: (x, yc), torch.float64: (x.double(), y64)}
        row_ok = (qidx >= 0) & (n[:, None] >= 2)
        count = row_ok.sum(1).clamp_min(1).double()[:, None]  # [E, 1]
        threads = self._threads()

        def make_objective(kdt: torch.dtype) -> Any:
            layouts: dict[tuple[int, ...], tuple[Layout, torch.Tensor]] = {}

            def objective(theta: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, ...]:
                log_s = theta.view(e, p, 3)
                s = log_s.exp()
                dims = sort_dim(s, var)
                key = tuple(dims.tolist())
                if key not in layouts:
                    lay = sorted_layout(*data[kdt], n, dims, kdt)
                    sq = torch.where(qidx >= 0, lay.rank.gather(1, qidx.clamp_min(0)), -1)
                    layouts[key] = (lay, sq)
                lay, sq = layouts[key]
                sums = torch.empty(e, p, 10, dtype=torch.float64)
                nw_loo_hess(sq, lay.xt, lay.yt, n, s.to(kdt), threads=threads, active=active.view(e, p), sums=sums)
                # per group: Σ r², Σ r J, Σ (J Jᵀ + r H) over rows and the group's outputs (see _loss_grad_hess)
                scale = (0.5 if p == 1 else 1.0) / count
                f = sums[..., 0] * scale
                g = sums[..., 1:4] * (2 * scale)[..., None]
                h = sums[..., 4:][..., _PAIR_INDEX] * (2 * scale)[..., None, None]
                return f.reshape(e * p), g.reshape(e * p, 3), h.reshape(e * p, 3, 3)

            return objective

        queries = row_ok.sum(1)  # [E]
        polish_e = ~sampled & (queries * n * p <= _POLISH_PAIRS) & (self.max_iter > 0)
        polish = polish_e.repeat_interleave(p)  # [E·P]
        prefit_evals = 0
        do_prefit = polish_e & (n > 2 * _PREFIT_ROWS) if prefit else torch.zeros(e, dtype=torch.bool)
        if bool(do_prefit.any()):
            start, prefit_evals = self._prefit(x, yc, n, var, theta0, lo, hi)
            start = torch.minimum(torch.maximum(start.reshape(e * p, 3).double(), lo2), hi2)
            q0 = torch.where(do_prefit.repeat_interleave(p)[:, None], start, q0)
        # with a polish to follow, the float32 phase only has to land in the optimum's quadratic basin
        tol32 = torch.where(polish, max(self.tol, 1e-3), self.tol).double()
        res = minimize_newton(
            make_objective(torch.float32), q0, lo2, hi2, max_iter=self.max_iter, tol=tol32, max_step=_MAX_STEP
        )
        if not bool(polish.any()):
            return res, None, prefit_evals, polish
        fine = minimize_newton(
            make_objective(torch.float64), res.x, lo2, hi2, max_iter=min(self.max_iter, 5),
            tol=min(self.tol, 1e-10), stall=1e-15, decrement=1e-14, active=polish,
        )
        return res, fine, prefit_evals, polish

    def _prefit(
        self,
        x: torch.Tensor,
        yc: torch.Tensor,
        n: torch.Tensor,
        var: torch.Tensor,
        theta0: torch.Tensor,
        lo: torch.Tensor,
        hi: torch.Tensor,
    ) -> tuple[torch.Tensor, int]:
        """A starting ``log s [E, P, 3]`` from a loose float32 fit on an evenly strided subsample.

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
        tol, self.tol = self.tol, 1e-2
        try:
            res, _, _, _ = self._minimise(xs, ys, m, var, qidx, theta0, lo, hi, native=True,
                                          sampled=torch.ones(e, dtype=torch.bool))
        finally:
            self.tol = tol
        shift = (2.0 / 7.0) * torch.log(n.clamp_min(1).double() / m.clamp_min(1).double())
        return res.x.view(e, self._groups, 3) + shift[:, None, None], res.evaluations

    # ------------------------------------------------------------------ API
    def fit(
        self,
        obs: Any,
        act: torch.Tensor | None = None,
        *,
        lengths: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> FitReport:
        """Store D and learn Σ⁻¹ by minimising the leave-one-out squared error (warm-started).

        Args:
            obs: ``[N, 3]``, ``[E, N, 3]``, or a Dataset (``.observation``, ``.action``, ``.length``).
            act: ``[N, 2]`` or ``[E, N, 2]``.
            lengths / mask: valid rows per experiment (batched).

        Returns:
            :class:`FitReport`; ``loocv_mse`` is the mean over rows and both action dims of the LOO
            squared error at the fitted Σ⁻¹ (a float, or ``[E]`` when batched; NaN for an experiment
            with fewer than 2 rows). ``extra``: ``inv_bandwidth``, ``sampled_queries`` (rows per
            experiment the LOO was estimated on, or None), ``converged [E]``, ``evaluations`` (full-data
            objective evaluations, float32 and float64), ``float64_polish`` / ``float64_evaluations``
            (the native fit's float64 Newton polish), ``prefit_evaluations`` (on the subsample a cold
            native fit starts from), ``backend``.

        >>> reg = KernelRegressor(per_output=True)
        >>> obs, act = torch.rand(3, 50, 3, generator=torch.Generator().manual_seed(0)), torch.rand(3, 50, 2)
        >>> reg.fit(obs, act, lengths=torch.tensor([50, 40, 30])).loocv_mse.shape
        torch.Size([3])
        """
        t0 = time.perf_counter()
        x, y, n, batched = self._prepare(obs, act, lengths, mask)
        e, nmax, _ = x.shape
        p = self._groups
        dt = x.dtype
        native = self._use_native(dt)
        valid = torch.arange(nmax)[None, :] < n[:, None]
        _, std = masked_mean_std(x, valid)
        var = std.squeeze(1) ** 2  # [E, 3]
        ymean, _ = masked_mean_std(y, valid)
        yc = torch.where(valid[..., None], y - ymean, torch.zeros((), dtype=dt))

        lo = torch.log(self.inv_bandwidth_bounds[0] / var)[:, None, :].expand(e, p, 3)
        hi = torch.log(self.inv_bandwidth_bounds[1] / var)[:, None, :].expand(e, p, 3)
        cold = not (self._log_s is not None and tuple(self._log_s.shape) == (e, p, 3))
        if not cold:
            assert self._log_s is not None
            theta0 = self._log_s.to(dt)
        else:  # normal-reference bandwidth (what statsmodels starts cv_ls from): h = 1.06 σ n^(-1/7)
            h = 1.06 * std.squeeze(1) * n.clamp_min(1).to(dt)[:, None] ** (-1.0 / 7.0)
            theta0 = torch.log(0.5 / h**2)[:, None, :].expand(e, p, 3)
        qidx = self._query_rows(n, nmax, self.max_loo_queries)
        limit = self.max_loo_queries
        sampled = n > limit if limit is not None else torch.zeros(e, dtype=torch.bool)

        self._fit_threads = torch.get_num_threads()
        try:
            with intra_op_threads(1) if native else contextlib.nullcontext():
                res, polish, prefit_evals, polished = self._minimise(
                    x, yc, n, var, qidx, theta0, lo, hi, native=native, sampled=sampled, prefit=cold, y_exact=y
                )
        finally:
            self._fit_threads = None
        iterations, evaluations = res.iterations, res.evaluations
        converged = res.converged
        if polish is not None:  # the polished problems take the float64 result
            iterations += polish.iterations
            evaluations += polish.evaluations
            converged = torch.where(polished, converged | polish.converged, converged)
            res = type(res)(torch.where(polished[:, None], polish.x, res.x), torch.where(polished, polish.f, res.f),
                            converged, iterations, evaluations)
        self._log_s = res.x.view(e, p, 3).to(dt)
        self._x, self._y, self._len = x, y, n
        self._batched = bool(batched)
        self._centres = None
        per_exp = res.f.view(e, p).mean(1).to(dt)
        per_exp = torch.where(n >= 2, per_exp, torch.full((), float("nan"), dtype=dt))
        loocv: float | torch.Tensor = per_exp if self._batched else float(per_exp[0])
        return FitReport(
            loocv_mse=loocv,
            iterations=iterations,
            seconds=time.perf_counter() - t0,
            extra={
                "inv_bandwidth": self.inv_bandwidth,
                "sampled_queries": self.max_loo_queries if bool(sampled.any()) else None,
                "converged": converged.view(e, p).all(1),
                "evaluations": evaluations,
                "float64_polish": polish is not None,
                "float64_evaluations": 0 if polish is None else polish.evaluations,
                "prefit_evaluations": prefit_evals,
                "backend": "native" if native else "torch",
            },
        )

    def _require_fit(self) -> None:
        if self._log_s is None or self._x is None:
            raise RuntimeError("KernelRegressor is not fitted: call fit() or load_state_dict() first")

    @property
    def inv_bandwidth(self) -> torch.Tensor:
        """The diagonal s of Σ⁻¹: ``[3]`` shared / ``[2, 3]`` per output; leading ``E`` when batched."""
        self._require_fit()
        assert self._log_s is not None
        s = self._log_s.exp()
        s = s[:, 0] if not self.per_output else s
        return s if self._batched else s[0]

    def predict(self, obs: torch.Tensor) -> torch.Tensor:
        """Eq. 1 actions for observations ``[B, 3]`` (unbatched fit) or ``[E, B, 3]`` (batched) -> ``[.., 2]``.

        >>> reg = KernelRegressor()
        >>> _ = reg.fit(torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 1, 0]]), torch.tensor([[0.0, 1], [1.0, 0], [2.0, 2]]))
        >>> reg.predict(torch.tensor([[1e6, 0.0, 0.0]]))  # far from every point: the nearest point's action
        tensor([[2., 2.]])
        """
        self._require_fit()
        assert self._x is not None and self._y is not None and self._len is not None and self._log_s is not None
        e = self._x.shape[0]
        q = query_inputs(obs, batched=self._batched, num_experiments=e, obs_dim=3, dtype=self._x.dtype)
        native = self._use_native(self._x.dtype)
        if self._centres is None:
            valid = torch.arange(self._x.shape[1])[None, :] < self._len[:, None]
            ymean, _ = masked_mean_std(self._y, valid)
            yc = torch.where(valid[..., None], self._y - ymean, torch.zeros((), dtype=self._y.dtype))
            layout = None
            if native:
                var = masked_mean_std(self._x, valid)[1].squeeze(1) ** 2
                layout = sorted_layout(self._x, yc, self._len, sort_dim(self._log_s.exp(), var))
            self._centres = (yc, ymean, layout)
        yc, ymean, layout = self._centres
        if native and layout is not None:
            out = nw_predict(q, layout.xt, layout.yt, self._len, self._log_s.exp(), threads=self._threads())
        else:
            out, _ = _torch_terms(q, None, self._x, yc, self._len, self._log_s, need_jac=False)
        out = out.to(self._x.dtype) + ymean
        return out if self._batched else out[0]

    def loocv_mse(
        self,
        obs: Any,
        act: torch.Tensor | None = None,
        *,
        lengths: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        max_queries: int | None = None,
    ) -> float | torch.Tensor:
        """The leave-one-out mean squared error of eq. 1 on ``(obs, act)`` at the current Σ⁻¹.

        Same inputs as :meth:`fit` (the batch size must match the fit). ``max_queries``: estimate it on
        a uniform sample of that many rows per experiment (unbiased); default all rows.
        Returns a float (unbatched) or ``[E]``.
        """
        self._require_fit()
        assert self._log_s is not None
        x, y, n, batched = self._prepare(obs, act, lengths, mask)
        e = x.shape[0]
        if e != self._log_s.shape[0]:
            raise ValueError(f"loocv_mse got {e} experiments, the fit has {self._log_s.shape[0]}")
        valid = torch.arange(x.shape[1])[None, :] < n[:, None]
        ymean, _ = masked_mean_std(y, valid)
        yc = torch.where(valid[..., None], y - ymean, torch.zeros((), dtype=x.dtype))
        self._loo_draws += 1  # each call draws a new sample (fits use draw 0)
        qidx = self._query_rows(n, x.shape[1], max_queries, draw=self._loo_draws)
        f, _ = self._loo(x, yc, n, self._log_s.to(x.dtype), qidx, self._use_native(x.dtype))
        per_exp = torch.where(n >= 2, f.mean(1).to(x.dtype), torch.full((), float("nan"), dtype=x.dtype))
        return per_exp if bool(batched) else float(per_exp[0])

    def state_dict(self) -> dict[str, Any]:
        """Config plus tensors (Σ⁻¹ and the fitted data, so ``predict`` works after loading). A fit's sampled
        LOO rows are hashed from (seed, row count), so a re-fit after loading draws what it would have drawn;
        ``loo_draws`` keeps :meth:`loocv_mse`'s sample counter."""
        config = {
            "per_output": self.per_output,
            "max_iter": self.max_iter,
            "tol": self.tol,
            "max_loo_queries": self.max_loo_queries,
            "inv_bandwidth_bounds": list(self.inv_bandwidth_bounds),
            "backend": self.backend,
            "num_threads": self.num_threads,
            "seed": self.seed,
        }
        state: dict[str, Any] = {"kind": "kernel", "config": config, "batched": self._batched,
                                 "loo_draws": self._loo_draws}
        if self._log_s is not None:
            state.update(log_s=self._log_s.clone(), obs=self._x, act=self._y, lengths=self._len)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved; a malformed state is refused with a ``ValueError``."""
        if state.get("kind") != "kernel" or "config" not in state:
            raise ValueError("not a KernelRegressor state_dict")
        cfg = dict(state["config"])
        cfg["inv_bandwidth_bounds"] = tuple(cfg["inv_bandwidth_bounds"])
        self.__init__(**cfg)  # type: ignore[misc]
        self._batched = bool(state["batched"])
        self._loo_draws = int(state.get("loo_draws", 0))  # (a "generator" entry of older states is unused)
        if "log_s" in state:
            log_s, x, y, n = (torch.as_tensor(state[k]) for k in ("log_s", "obs", "act", "lengths"))
            e = x.shape[0]
            if (
                tuple(log_s.shape) != (e, self._groups, 3)
                or x.dim() != 3
                or tuple(y.shape) != (*x.shape[:2], 2)
                or tuple(n.shape) != (e,)
            ):
                raise ValueError("KernelRegressor state_dict tensors have inconsistent shapes")
            self._log_s, self._x, self._y, self._len = log_s.clone(), x.clone(), y.clone(), n.clone().long()
