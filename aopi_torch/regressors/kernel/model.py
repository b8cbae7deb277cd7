"""The source's policy derivation (section 3.1.1, eq. 1): Nadaraya-Watson kernel regression with a
learned diagonal Σ⁻¹.

``a(z) = Σ_i w_i a_i``, ``w = softmax_i(−(z_i − z)ᵀ diag(s) (z_i − z))``, ``s = exp(log_s)``. The
source prints the exponent without its minus sign; the Gaussian kernel needs it. Weights come from a
softmax (log-sum-exp), so a query far from every point gets the nearest point's action instead of 0/0.
``s`` is fitted by minimising the leave-one-out squared error over D (each row predicted from the
others, its own weight masked); each experiment of a batch ``[E, N, .]`` has its own ``s``, all
fitted in one computation.

:class:`KernelRegressor` is a ``torch.nn.Module`` whose parameter ``log_inv_bandwidth [E, P, 3]`` holds
log Σ⁻¹. ``predict`` and ``loo_mse`` are differentiable in it (and ``predict`` in the queries) on every
backend (:mod:`.autograd`), so any ``torch.optim`` optimizer can fit Σ⁻¹. The kernels come from one
of three backends (:mod:`.backends`): a g++-built C++ kernel, the same algorithm compiled by numba
(no system compiler needed), or dense torch; ``auto`` takes the first that works here.

The built-in :meth:`KernelRegressor.fit` is a second-order gradient method, the same on every backend:
a batched, box-bounded Newton method on ``log s`` with the analytic Hessian (the weights are a softmax
of a linear function of ``s``, so all derivatives are weighted moments of the pairwise squared
differences, accumulated in the same fused pass). A cold fit of more than 512 rows starts from a fit on
a 256-row subsample, the first phase (in the data's dtype) stops in the optimum's quadratic basin, and
full-LOO fits of up to 2²¹ kernel pairs finish with a float64 Newton polish, so their result is the
float64 optimum whichever backend computed it (larger or sampled fits stop at ``tol`` in the data's dtype).
A cold fit of up to 2²³ pairs (a seed's demonstrations) then restarts from a fixed grid around its optimum
and keeps the lowest float64 LOO error (ties to the earliest start): the LOO surface of dense demonstrations
has narrow wells beside broad ones, and which one a single Newton path reaches can hang on a last bit.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any, NamedTuple

import torch
from torch import nn

from ...helpers import intra_op_threads
from .._inputs import MAX_ABS_INPUT, fit_inputs, masked_mean_std, query_inputs
from .._state_checks import checked_kernel_tensors
from ..base import FitReport, register
from . import autograd, backends
from .backends import BackendName
from .fit import FitSettings, minimise, query_rows
from .layout import Layout, layout_key
from .loo import loo_mse, loo_terms
from .newton import MinimizeResult
from .index import PermCache
from .weights import centred_layout, kernel_weights

__all__ = ["KernelPolicy", "KernelRegressor", "kernel_weights", "loo_terms"]  # the kernel and the objective, re-exported


class KernelPolicy(NamedTuple):
    """Eq. 1 policies of ``E`` experiments as the execution engine reads them: ``predict(q)`` of experiment e is
    the fused kernel over ``xt [E, 3, N]``, ``yt [E, 2, N]`` (its first ``lengths [E]`` centres) at
    ``s [E, P, 3]``, plus ``ymean [E, 2]`` (float32, contiguous); ``backend``: ``native`` or ``numba``."""

    backend: str
    xt: torch.Tensor
    yt: torch.Tensor
    lengths: torch.Tensor
    s: torch.Tensor
    ymean: torch.Tensor


def _distinct_experiments(
    x: torch.Tensor, y: torch.Tensor, n: torch.Tensor, theta0: torch.Tensor, frozen: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``uniq [U]``, ``inv [E]``: the first experiment of each class of bit-identical (valid rows of ``x``, ``y``,
    ``n``, start ``theta0``, ``frozen``) and each experiment's class; ``x[uniq][inv]`` is ``x`` on the valid rows."""
    e = x.shape[0]
    bits = {torch.float32: torch.int32, torch.float64: torch.int64}
    x, y, theta0 = (t.view(bits[t.dtype]) if t.dtype in bits else t for t in (x, y, theta0))  # -0.0 is not 0.0
    inv = torch.empty(e, dtype=torch.int64)
    firsts: list[int] = []
    groups: dict[tuple[int, bool], list[int]] = {}  # (rows, frozen) -> the classes' first experiments
    for i, (ni, fi) in enumerate(zip(n.tolist(), frozen.tolist())):
        cands = groups.setdefault((ni, fi), [])
        for j in cands:
            if torch.equal(theta0[j], theta0[i]) and torch.equal(x[j, :ni], x[i, :ni]) and \
                    torch.equal(y[j, :ni], y[i, :ni]):
                inv[i] = inv[j]
                break
        else:
            inv[i] = len(firsts)
            firsts.append(i)
            cands.append(i)
    return torch.tensor(firsts, dtype=torch.int64), inv


def _carried_layout(
    x: torch.Tensor, y: torch.Tensor, n: torch.Tensor, log_s: torch.Tensor,
    plan: tuple[Any, ...] | None,
) -> tuple[torch.Tensor, Layout]:
    """:func:`~.weights.centred_layout` of every experiment, built only for the experiments that need it: ``plan``
    (from the last fit) = (the layouts of the fit before, ``(key, ymean, layout)`` or None; ``unchanged [E]``:
    experiments whose rows and Σ⁻¹ that fit kept, so their layouts carry over; ``classes [E]`` or None: copies
    of one experiment share its layout; the fit's k-d orders, a :class:`~.index.PermCache` or None, and each
    experiment's token in it). The same tensors :func:`centred_layout` gives for the whole batch."""
    e = x.shape[0]
    if plan is None:
        return centred_layout(x, y, n, log_s)
    old, unchanged, classes, orders, tokens = plan
    if old is None and classes is None:
        return centred_layout(x, y, n, log_s, orders=orders, source=tokens)
    todo = torch.ones(e, dtype=torch.bool) if old is None else ~unchanged | (old[2].key != layout_key(log_s.detach().exp()))
    cls = torch.arange(e) if classes is None else classes
    idx = todo.nonzero().squeeze(1)
    if old is not None:
        ymean, lay = old[1].clone(), Layout(*(t.clone() for t in old[2]))
    if idx.numel():
        uniq, pos = torch.unique(cls[idx], return_inverse=True)
        first = torch.full((uniq.numel(),), idx.numel(), dtype=torch.int64).scatter_reduce(
            0, pos, torch.arange(idx.numel()), "amin")
        rep = idx[first]
        ym, new = centred_layout(x[rep], y[rep], n[rep], log_s[rep], orders=orders,
                                 source=None if tokens is None else tokens[rep])
        if old is None:
            return ym[pos], Layout(*(t[pos] for t in new))
        ymean[idx] = ym[pos]
        for dst, src in zip(lay, new):
            dst[idx] = src[pos]
    return ymean, lay


def _expand(r: MinimizeResult, inv: torch.Tensor, p: int) -> MinimizeResult:
    """A result over the distinct experiments' ``U · P`` problems, copied out to every experiment's (``inv [E]``)."""
    e = inv.numel()
    return MinimizeResult(r.x.view(-1, p, 3)[inv].reshape(e * p, 3), r.f.view(-1, p)[inv].reshape(e * p),
                          r.converged.view(-1, p)[inv].reshape(e * p), r.iterations, r.evaluations)


@register("kernel")
class KernelRegressor(nn.Module):
    """Eq. 1 kernel regression with Σ⁻¹ = diag(s) learned by leave-one-out cross-validation.

    Args:
        per_output: False (the source): one Σ⁻¹ for both action dimensions, ``inv_bandwidth [3]``;
            True: one per action dimension, ``inv_bandwidth [2, 3]`` (leading ``E`` after a batched fit).
        max_iter: Newton iterations per fit phase.
        tol: stop when ``max |d loss / d log s| <= tol * loss`` (a fit with a float64 polish runs its first
            phase to ``max(tol, 1e-3)`` and the polish to ``min(tol, 1e-10)``).
        max_loo_queries: experiments with more valid rows than this fit on a uniformly sampled subset of
            this many query rows (drawn once per fit; every valid row stays a kernel centre, the query's
            own row excluded), an unbiased estimate of the full LOO error and its gradient.
            ``None``: always the full LOO error.
        inv_bandwidth_bounds: bounds on ``s_d · var(z_d)`` (so in units of the data's spread); keeps an
            irrelevant input's s from collapsing to 0 and a repeated point's from exploding.
        backend: ``"auto"`` (``native`` where the C++ kernel builds, else ``numba``, else ``torch``),
            ``"native"``, ``"numba"`` or ``"torch"``. ``native`` and ``numba`` follow one numerical contract
            (docs/numerics.md) and give the same bits on any x86-64 CPU; ``torch`` is the float64 reference
            (the same optimum to ~1e-5 on demonstration data, kernel values to float32 rounding).
        num_threads: threads of the compiled kernels (default ``torch.get_num_threads()``).
        seed: keys the counter-based hash that samples the LOO query rows (with the experiment's row count).

    Parameter ``log_inv_bandwidth [E, P, 3]`` (``P = 1`` shared, 2 per output; ``None`` before a fit):
    log Σ⁻¹. Inputs beyond ``±MAX_ABS_INPUT`` (1e6) are refused by ``fit``; ``predict`` clamps query
    coordinates to ``±10 · MAX_ABS_INPUT``, so every finite input gives finite outputs.

    Shapes: ``fit(obs [N, 3], act [N, 2])`` then ``predict([B, 3]) -> [B, 2]``; or batched
    ``fit(obs [E, N, 3], act [E, N, 2], lengths=[E])`` (or ``mask=[E, N]``, or a Dataset) then
    ``predict([E, B, 3]) -> [E, B, 2]``.

    >>> from aopi_torch.regressors.synthetic import positioning_like_data
    >>> obs, act = positioning_like_data(200, generator=torch.Generator().manual_seed(0))
    >>> reg = KernelRegressor()
    >>> report = reg.fit(obs, act)
    >>> reg.inv_bandwidth.shape, reg.predict(obs[:4]).shape, reg.log_inv_bandwidth.shape
    (torch.Size([3]), torch.Size([4, 2]), torch.Size([1, 1, 3]))
    >>> abs(reg.loocv_mse(obs, act) - report.fit_error) < 1e-5
    True
    >>> reg.loo_mse(obs, act).sum().backward()  # per-output LOO-MSE [2], differentiable in log Σ⁻¹
    >>> reg.log_inv_bandwidth.grad.shape
    torch.Size([1, 1, 3])
    """

    log_inv_bandwidth: nn.Parameter | None

    def __init__(
        self,
        per_output: bool = False,
        *,
        max_iter: int = 100,
        tol: float = 1e-5,
        max_loo_queries: int | None = 4096,
        inv_bandwidth_bounds: tuple[float, float] = (1e-12, 1e6),
        backend: BackendName = "auto",
        num_threads: int | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self._configure(per_output=per_output, max_iter=max_iter, tol=tol, max_loo_queries=max_loo_queries,
                        inv_bandwidth_bounds=inv_bandwidth_bounds, backend=backend, num_threads=num_threads,
                        seed=seed)
        self.register_parameter("log_inv_bandwidth", None)
        self._loo_draws = 0  # loocv_mse / loo_mse(max_queries=...) samples drawn (fits hash their own, draw 0)
        self._x: torch.Tensor | None = None  # [E, N, 3], valid rows first
        self._y: torch.Tensor | None = None  # [E, N, 2]
        self._len: torch.Tensor | None = None  # [E]
        self._batched = False
        self._centres: tuple[Any, torch.Tensor, Layout] | None = None  # (key, ymean, layout) for predict
        # what the last fit left for predict's next layouts: (the layouts before it, unchanged [E], copy classes [E])
        self._centres_plan: tuple[Any, ...] | None = None
        self._fit_threads: int | None = None  # the caller's torch thread count, kept for the kernel
        # what the last fit saw and found: [E] LOO error, log Σ⁻¹ and the config (an experiment whose data,
        # Σ⁻¹ and config are unchanged since is not re-fitted)
        self._loocv: torch.Tensor | None = None
        self._fitted: tuple[torch.Tensor, dict[str, Any]] | None = None

    def _configure(
        self, *, per_output: bool, max_iter: int, tol: float, max_loo_queries: int | None,
        inv_bandwidth_bounds: tuple[float, float], backend: BackendName, num_threads: int | None, seed: int,
    ) -> None:
        if backend not in ("auto", "native", "numba", "torch"):
            raise ValueError(f"backend must be 'auto', 'native', 'numba' or 'torch', got {backend!r}")
        if max_loo_queries is not None and int(max_loo_queries) < 1:
            raise ValueError(f"max_loo_queries must be >= 1 or None, got {max_loo_queries}")
        lo, hi = (float(v) for v in inv_bandwidth_bounds)
        if not 0 < lo < hi < float("inf"):
            raise ValueError(f"inv_bandwidth_bounds must satisfy 0 < low < high, got {inv_bandwidth_bounds}")
        if int(max_iter) < 0 or not 0 <= float(tol) < float("inf"):
            raise ValueError(f"max_iter must be >= 0 and tol finite and >= 0, got {max_iter}, {tol}")
        if num_threads is not None and int(num_threads) < 1:
            raise ValueError(f"num_threads must be >= 1 or None, got {num_threads}")
        self.per_output = bool(per_output)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.max_loo_queries = None if max_loo_queries is None else int(max_loo_queries)
        self.inv_bandwidth_bounds = (lo, hi)
        self.backend: BackendName = backend
        self.num_threads = None if num_threads is None else int(num_threads)
        self.seed = int(seed)

    # ------------------------------------------------------------------ helpers
    @property
    def _groups(self) -> int:
        return 2 if self.per_output else 1

    def _threads(self) -> int:
        return int(self.num_threads or self._fit_threads or torch.get_num_threads())

    def _kernels(self) -> backends.Backend:
        return backends.get(self.backend)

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
        if bool((inp.obs.abs() > MAX_ABS_INPUT).any() or (inp.act.abs() > MAX_ABS_INPUT).any()):
            raise ValueError(f"KernelRegressor needs |obs| and |act| <= {MAX_ABS_INPUT:g} (rescale the data)")
        x, y, n = self._compact(inp.obs, inp.act, inp.mask)
        return x, y, n, torch.tensor(inp.batched)

    def _set_log_s(self, log_s: torch.Tensor) -> None:
        """Store log Σ⁻¹; in place when the shape and dtype are unchanged, so an optimizer keeps its parameter."""
        p = self.log_inv_bandwidth
        if p is not None and p.shape == log_s.shape and p.dtype == log_s.dtype:
            with torch.no_grad():
                p.copy_(log_s)
        else:
            self.log_inv_bandwidth = nn.Parameter(log_s.detach().clone())
        self._centres = None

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

        An experiment whose valid rows, Σ⁻¹ and config are bit for bit those of the previous fit is not
        fitted again: it keeps exactly its Σ⁻¹ and reports the same LOO error (``extra["refitted"] [E]``).
        Experiments of one batch that hold bit for bit the same rows and start (the variants of a seed after
        their shared demonstrations) are fitted once and all take that result: the same bits as fitting each.

        A batched, box-bounded Newton method (second order: the exact Hessian of the LOO error in
        ``log s``), the same on every backend; see the module doc.

        Args:
            obs: ``[N, 3]``, ``[E, N, 3]``, or a Dataset (``.observation``, ``.action``, ``.length``).
            act: ``[N, 2]`` or ``[E, N, 2]``.
            lengths / mask: valid rows per experiment (batched).

        Returns:
            :class:`FitReport`; ``fit_error`` is the mean over rows and both action dims of the LOO
            squared error at the fitted Σ⁻¹ (a float, or ``[E]`` when batched; NaN for an experiment
            with fewer than 2 rows). ``extra``: ``inv_bandwidth``, ``sampled_queries`` (rows per
            experiment the LOO was estimated on, or None), ``converged [E]``, ``evaluations`` (full-data
            objective evaluations, both phases), ``float64_polish`` / ``float64_evaluations`` (the float64
            Newton polish), ``prefit_evaluations`` (on the subsample a cold fit starts from), ``backend``.

        >>> reg = KernelRegressor(per_output=True)
        >>> obs, act = torch.rand(3, 50, 3, generator=torch.Generator().manual_seed(0)), torch.rand(3, 50, 2)
        >>> reg.fit(obs, act, lengths=torch.tensor([50, 40, 30])).fit_error.shape
        torch.Size([3])
        """
        t0 = time.perf_counter()
        x, y, n, batched = self._prepare(obs, act, lengths, mask)
        e, nmax, _ = x.shape
        p = self._groups
        dt = x.dtype
        kern = self._kernels()
        valid = torch.arange(nmax)[None, :] < n[:, None]
        _, std = masked_mean_std(x, valid)
        var = std.squeeze(1) ** 2  # [E, 3]
        ymean, _ = masked_mean_std(y, valid)
        yc = torch.where(valid[..., None], y - ymean, torch.zeros((), dtype=dt))

        lo = torch.log(self.inv_bandwidth_bounds[0] / var)[:, None, :].expand(e, p, 3)
        hi = torch.log(self.inv_bandwidth_bounds[1] / var)[:, None, :].expand(e, p, 3)
        prev = self.log_inv_bandwidth
        cold = not (prev is not None and tuple(prev.shape) == (e, p, 3))
        if not cold:
            assert prev is not None
            theta0 = prev.detach().to(dt)
        else:  # normal-reference bandwidth (what statsmodels starts cv_ls from): h = 1.06 σ n^(-1/7)
            # n^(-1/7) as exp(log(n) / -7): ATen's pow rounds differently in its scalar and vector builds,
            # its exp and log do not (docs/numerics.md)
            h = 1.06 * std.squeeze(1) * torch.exp(torch.log(n.clamp_min(1).to(dt)[:, None]) * (-1.0 / 7.0))
            theta0 = torch.log(0.5 / h**2)[:, None, :].expand(e, p, 3)
        qidx = query_rows(n, nmax, self.max_loo_queries, seed=self.seed)
        limit = self.max_loo_queries
        sampled = n > limit if limit is not None else torch.zeros(e, dtype=torch.bool)
        # an experiment whose D is what the last fit saw keeps exactly its Σ⁻¹ (and LOO error): not re-fitted
        same = torch.zeros(e, dtype=torch.bool) if cold else self._unchanged(x, y, n)

        self._fit_threads = torch.get_num_threads()
        settings = FitSettings(p, self.max_iter, self.tol, self._threads())
        classes: torch.Tensor | None = None  # each experiment's class of copies, where some are copies
        orders, tokens = None, None
        if bool(same.all()):
            res = MinimizeResult(theta0.reshape(e * p, 3).double(), torch.zeros(e * p, dtype=torch.float64),
                                 torch.ones(e * p, dtype=torch.bool), 0, 0)
            polish, prefit_evals, polished = None, 0, torch.zeros(e * p, dtype=torch.bool)
        else:
            # experiments with the same rows, start and frozen flag have the same fit (each experiment's fit is a
            # function of its own data): each is fitted once, its copies take the result
            uniq, inv = _distinct_experiments(x, y, n, theta0, same)
            u = uniq if uniq.numel() < e else None
            orders = PermCache()  # the fit's k-d orders, by (position among the distinct experiments, key)
            tokens = inv if u is not None else torch.arange(e)
            sub = (lambda t: t[u]) if u is not None else (lambda t: t)  # noqa: E731
            try:
                compiled = kern.name != "torch"
                with torch.no_grad(), intra_op_threads(1) if compiled else contextlib.nullcontext():
                    res, polish, prefit_evals, polished = minimise(
                        sub(x), sub(yc), sub(n), sub(var), sub(qidx), sub(theta0), sub(lo), sub(hi), settings=settings,
                        kern=kern, sampled=sub(sampled), prefit=cold, y_exact=sub(y), frozen=sub(same),
                        perms=orders,
                    )
            finally:
                self._fit_threads = None
            if u is not None:
                classes = inv
                res, polish = _expand(res, inv, p), None if polish is None else _expand(polish, inv, p)
                polished = polished.view(-1, p)[inv].reshape(e * p)
        iterations, evaluations = res.iterations, res.evaluations
        converged = res.converged
        if polish is not None:  # the polished problems take the float64 result
            iterations += polish.iterations
            evaluations += polish.evaluations
            converged = torch.where(polished, converged | polish.converged, converged)
            res = type(res)(torch.where(polished[:, None], polish.x, res.x), torch.where(polished, polish.f, res.f),
                            converged, iterations, evaluations)
        keep_e = same.repeat_interleave(p)
        converged = converged | keep_e
        log_s = res.x.view(e, p, 3).to(dt)
        per_exp = res.f.view(e, p).mean(1).to(dt)
        if bool(same.any()):
            assert prev is not None and self._loocv is not None
            log_s = torch.where(same[:, None, None], prev.detach().to(dt), log_s)
            per_exp = torch.where(same, self._loocv.to(dt), per_exp)
        old = self._centres if prev is not None and self._centres is not None and \
            self._centres[0] == (id(prev), prev._version) and self._x is not None and self._x.shape == x.shape else None
        self._set_log_s(log_s)
        self._x, self._y, self._len = x, y, n
        # predict's layouts: an unchanged experiment keeps its own, copies share one
        self._centres_plan = ((id(self.log_inv_bandwidth), self.log_inv_bandwidth._version), old, same, classes,
                              orders, tokens)
        self._batched = bool(batched)
        per_exp = torch.where(n >= 2, per_exp, torch.full((), float("nan"), dtype=dt))
        self._loocv = per_exp.clone()
        self._fitted = (log_s.detach().clone(), self._config())
        loocv: float | torch.Tensor = per_exp if self._batched else float(per_exp[0])
        inv_bw = self.inv_bandwidth.detach().reshape(e, -1)  # [E, 3] or [E, 6] (per output)
        return FitReport(
            scalars={f"inv_bandwidth/{i}": inv_bw[:, i] for i in range(inv_bw.shape[1])},
            fit_error=loocv,
            iterations=iterations,
            seconds=time.perf_counter() - t0,
            extra={
                "inv_bandwidth": self.inv_bandwidth,
                "sampled_queries": self.max_loo_queries if bool(sampled.any()) else None,
                "converged": converged.view(e, p).all(1),
                "evaluations": evaluations,
                "refitted": ~same,
                "float64_polish": polish is not None,
                "float64_evaluations": 0 if polish is None else polish.evaluations,
                "prefit_evaluations": prefit_evals,
                "backend": kern.name,
            },
        )

    def _unchanged(self, x: torch.Tensor, y: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        """``[E]`` bool: the experiments whose valid rows ``x, y, n`` equal those of the last fit (bit for bit)
        and whose LOO error from it is known."""
        old_x, old_y, old_n, prev, e = self._x, self._y, self._len, self.log_inv_bandwidth, x.shape[0]
        if old_x is None or old_y is None or old_n is None or self._loocv is None or self._fitted is None or prev is \
                None or old_x.shape[0] != e or old_x.dtype != x.dtype or self._loocv.shape != (e,) or \
                self._fitted[1] != self._config() or self._fitted[0].shape != prev.shape:
            return torch.zeros(e, dtype=torch.bool)
        w = min(old_x.shape[1], x.shape[1])
        valid = torch.arange(w)[None, :] < n[:, None]
        same = (old_n == n) & (n <= w) & (prev.detach() == self._fitted[0]).flatten(1).all(1)
        for new_t, old_t in ((x, old_x), (y, old_y)):
            same &= ((new_t[:, :w] == old_t[:, :w]).all(-1) | ~valid).all(1)
        return same

    def _require_fit(self) -> torch.Tensor:
        if self.log_inv_bandwidth is None or self._x is None:
            raise RuntimeError("KernelRegressor is not fitted: call fit() or load_state_dict() first")
        return self.log_inv_bandwidth

    @property
    def inv_bandwidth(self) -> torch.Tensor:
        """The diagonal s of Σ⁻¹: ``[3]`` shared / ``[2, 3]`` per output; leading ``E`` when batched."""
        s = self._require_fit().detach().exp()
        s = s[:, 0] if not self.per_output else s
        return s if self._batched else s[0]

    def _predict_centres(self) -> tuple[torch.Tensor, Layout]:
        """``ymean [E, 1, 2]`` and the centred, sorted centres, cached until D or log Σ⁻¹ changes."""
        log_s = self._require_fit()
        assert self._x is not None and self._y is not None and self._len is not None
        key = (id(log_s), log_s._version)
        if self._centres is None or self._centres[0] != key:
            plan, self._centres_plan = self._centres_plan, None
            plan = plan[1:] if plan is not None and plan[0] == key else None  # only right after the fit that left it
            self._centres = (key, *_carried_layout(self._x, self._y, self._len, log_s, plan))
        return self._centres[1], self._centres[2]

    def predict(self, obs: torch.Tensor) -> torch.Tensor:
        """Eq. 1 actions for observations ``[B, 3]`` (unbatched fit) or ``[E, B, 3]`` (batched) -> ``[.., 2]``.

        Differentiable with respect to ``obs`` and ``log_inv_bandwidth`` (a fused kernel computes the
        derivatives with the values when either requires grad).

        >>> reg = KernelRegressor()
        >>> _ = reg.fit(torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 1, 0]]), torch.tensor([[0.0, 1], [1.0, 0], [2.0, 2]]))
        >>> [f"{v:.3g}" for v in reg.inv_bandwidth.tolist()]  # LOO finds x uninformative: its weight goes to the bound
        ['1.5e-12', '1.39', '0.609']
        >>> reg.predict(torch.tensor([[0.0, 1e6, 0.0]])).tolist()  # far from every point: the nearest one's action
        [[2.0, 2.0]]
        """
        self._require_fit()
        assert self._x is not None and self._len is not None
        q = query_inputs(obs, batched=self._batched, num_experiments=self._x.shape[0], obs_dim=3, dtype=self._x.dtype)
        out = self._predict_all(q, self._len)
        return out if self._batched else out[0]

    def _predict_all(self, q: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """Eq. 1 for queries ``q [E, B, 3]`` of every experiment over its first ``lengths [E]`` centres."""
        log_s = self._require_fit()
        q = q.clamp(-10 * MAX_ABS_INPUT, 10 * MAX_ABS_INPUT)
        ymean, layout = self._predict_centres()
        out = autograd.predict(q, log_s, layout.xt, layout.yt, lengths, self._kernels(), threads=self._threads())
        return out + ymean

    forward = predict

    def fused_policy(self, experiments: torch.Tensor | None = None) -> KernelPolicy | None:
        """The fitted policies of experiments ``experiments [E']`` (None: all) as a :class:`KernelPolicy` (the
        :class:`~aopi_torch.regressors.base.FusedPolicy` capability), or None where compiled code cannot give
        ``predict``'s bits: the ``torch`` backend, or float64 data.

        >>> reg = KernelRegressor(backend="numba")
        >>> _ = reg.fit(torch.rand(2, 20, 3), torch.rand(2, 20, 2))
        >>> pol = reg.fused_policy(torch.tensor([1]))
        >>> pol.backend, tuple(pol.xt.shape), tuple(pol.ymean.shape)
        ('numba', (1, 3, 20), (1, 2))
        """
        log_s = self._require_fit()
        assert self._x is not None and self._len is not None
        name = backends.resolve(self.backend)
        if name == "torch" or self._x.dtype != torch.float32:
            return None
        ymean, layout = self._predict_centres()
        if ymean.dtype != torch.float32:
            return None
        idx = torch.arange(self._x.shape[0]) if experiments is None else torch.as_tensor(experiments, dtype=torch.int64)
        c = lambda t: t.detach()[idx].to(torch.float32).contiguous()  # noqa: E731
        return KernelPolicy(name, c(layout.xt), c(layout.yt), self._len[idx].to(torch.int64).contiguous(),
                            c(log_s.exp()), c(ymean[:, 0]))

    def predict_experiments(self, obs: torch.Tensor, experiments: torch.Tensor) -> torch.Tensor:
        """Eq. 1 actions of experiments ``experiments [E']`` (int64) of a batched fit for ``obs [E', B, 3]``
        -> ``[E', B, 2]``, bit-identical to ``predict(full)[experiments]``: the other experiments are asked
        with no centres (the kernels cost nothing there, and each experiment's sums are its own).

        >>> reg = KernelRegressor()
        >>> _ = reg.fit(torch.rand(3, 20, 3), torch.rand(3, 20, 2), lengths=torch.tensor([20, 15, 10]))
        >>> q = torch.rand(3, 4, 3)
        >>> bool((reg.predict_experiments(q[[2, 0]], torch.tensor([2, 0])) == reg.predict(q)[[2, 0]]).all())
        True
        """
        self._require_fit()
        assert self._x is not None and self._len is not None
        if not self._batched:
            raise ValueError("predict_experiments needs a batched fit ([E, N, 3] data)")
        experiments = torch.as_tensor(experiments, dtype=torch.int64)
        q = query_inputs(obs, batched=True, num_experiments=len(experiments), obs_dim=3, dtype=self._x.dtype)
        full = q.new_zeros(self._x.shape[0], *q.shape[1:])
        full[experiments] = q
        lengths = torch.zeros_like(self._len)
        lengths[experiments] = self._len[experiments]
        return self._predict_all(full, lengths)[experiments]

    def loo_mse(
        self,
        obs: Any,
        act: torch.Tensor | None = None,
        *,
        lengths: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        max_queries: int | None = None,
    ) -> torch.Tensor:
        """Per-output leave-one-out MSE of eq. 1 on ``(obs, act)`` at the current Σ⁻¹, differentiable in
        ``log_inv_bandwidth``: ``[2]`` (unbatched) or ``[E, 2]`` (NaN for an experiment with < 2 rows).

        Same inputs as :meth:`fit` (the batch size must match the fit). ``max_queries``: estimate it on
        a uniform sample of that many rows per experiment (unbiased); default all rows.
        """
        log_s = self._require_fit()
        x, y, n, batched = self._prepare(obs, act, lengths, mask)
        e = x.shape[0]
        if e != log_s.shape[0]:
            raise ValueError(f"loo_mse got {e} experiments, the fit has {log_s.shape[0]}")
        self._loo_draws += 1  # each call draws a new sample (fits use draw 0)
        qidx = query_rows(n, x.shape[1], max_queries, seed=self.seed, draw=self._loo_draws)
        mse = loo_mse(log_s, x, y, n, qidx, self._kernels(), threads=self._threads())
        return mse if bool(batched) else mse[0]

    def loocv_mse(
        self,
        obs: Any,
        act: torch.Tensor | None = None,
        *,
        lengths: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        max_queries: int | None = None,
    ) -> float | torch.Tensor:
        """:meth:`loo_mse` averaged over the two outputs, detached: a float (unbatched) or ``[E]``."""
        with torch.no_grad():
            mse = self.loo_mse(obs, act, lengths=lengths, mask=mask, max_queries=max_queries).mean(-1)
        return mse if mse.dim() else float(mse)

    def _config(self) -> dict[str, Any]:
        return {
            "per_output": self.per_output,
            "max_iter": self.max_iter,
            "tol": self.tol,
            "max_loo_queries": self.max_loo_queries,
            "inv_bandwidth_bounds": list(self.inv_bandwidth_bounds),
            "backend": self.backend,
            "num_threads": self.num_threads,
            "seed": self.seed,
        }

    def state_dict(self, *args: Any, **kwargs: Any) -> dict[str, Any]:  # type: ignore[override]
        """Config plus tensors (log Σ⁻¹ and the fitted data, so ``predict`` works after loading). A fit's
        sampled LOO rows are hashed from (seed, row index), so a re-fit after loading draws what it would
        have drawn; ``loo_draws`` keeps :meth:`loocv_mse`'s sample counter, ``loocv_mse`` (``[E]``, while Σ⁻¹ is
        the last fit's) the LOO error per experiment, so a re-fit after loading skips the experiments whose
        data did not change, as it would have without the save."""
        state: dict[str, Any] = {"kind": "kernel", "config": self._config(), "batched": self._batched,
                                 "loo_draws": self._loo_draws}
        if self.log_inv_bandwidth is not None:
            state.update(log_s=self.log_inv_bandwidth.detach().clone(), obs=self._x, act=self._y, lengths=self._len)
            if self._loocv is not None and self._fitted is not None and torch.equal(
                    self._fitted[0], self.log_inv_bandwidth.detach()):
                state["loocv_mse"] = self._loocv.clone()  # so a re-fit after loading skips what it would skip
        return state

    def load_state_dict(self, state: dict[str, Any], *args: Any, **kwargs: Any) -> None:  # type: ignore[override]
        """Restore what :meth:`state_dict` saved. Everything is checked first (config, tensor shapes and
        dtypes, lengths within the data, finite values in range); a malformed state is refused with a
        one-line ``ValueError`` and leaves the regressor as it was."""
        if not isinstance(state, dict) or state.get("kind") != "kernel" or not isinstance(state.get("config"), dict):
            raise ValueError("not a KernelRegressor state_dict")
        cfg = dict(state["config"])
        known = set(self._config())
        if set(cfg) != known:
            raise ValueError(f"KernelRegressor state_dict config keys {sorted(cfg)} != {sorted(known)}")
        try:
            cfg["inv_bandwidth_bounds"] = tuple(cfg["inv_bandwidth_bounds"])
            probe = KernelRegressor.__new__(KernelRegressor)
            KernelRegressor._configure(probe, **cfg)  # validates without touching self
        except (TypeError, ValueError, OverflowError) as err:
            raise ValueError(f"KernelRegressor state_dict config is invalid: {err}") from None
        batched, draws = state.get("batched"), state.get("loo_draws", 0)
        if not isinstance(batched, bool) or not isinstance(draws, int) or draws < 0:
            raise ValueError("KernelRegressor state_dict needs a bool 'batched' and an int 'loo_draws' >= 0")
        tensors = None
        names = ("log_s", "obs", "act", "lengths")
        if any(k in state for k in names):
            if not all(isinstance(state.get(k), torch.Tensor) for k in names):
                raise ValueError(f"KernelRegressor state_dict needs tensors {names} together")
            tensors = checked_kernel_tensors(*(state[k] for k in names), groups=2 if cfg["per_output"] else 1,
                                            batched=batched)
        self._configure(**cfg)
        self._batched, self._loo_draws = batched, draws
        loocv = state.get("loocv_mse")
        if loocv is not None:
            if tensors is None or not isinstance(loocv, torch.Tensor) or not loocv.is_floating_point() \
                    or tuple(loocv.shape) != (tensors[0].shape[0],):
                raise ValueError("KernelRegressor state_dict loocv_mse must be a float tensor [E] beside the fit")
        self.log_inv_bandwidth = None
        self._x = self._y = self._len = self._centres = self._centres_plan = self._loocv = self._fitted = None
        if tensors is not None:
            log_s, self._x, self._y, self._len = tensors
            self._set_log_s(log_s)
            if loocv is not None:
                self._loocv = loocv.detach().to(log_s.dtype).clone()
                self._fitted = (log_s.detach().clone(), self._config())
