"""The kernel regressor's fused kernels compiled by numba: the algorithm of ``_kernel_native.cpp``
(blocked online softmax, exact differences, weights below ``exp(-80)`` flushed to 0, centre blocks
pruned by their bounding box) without a system compiler — numba's wheel ships its own LLVM.

Same functions, arguments and results as :mod:`._kernel_torch` (float32 or float64, in ``xt``'s
dtype); compiled on first use and cached on disk (``NUMBA_CACHE_DIR``, default beside this file).
Every call goes through :func:`~._kernel_native.check_layout` first, so no input indexes outside the
tensors given.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from numba import njit, prange

from ._kernel_native import check_layout

__all__ = ["loo", "predict"]

NB = 256  # centres per block
QB = 16  # query rows per task (they share each centre block)
CUT = -80.0
NEG = -1e30
_PA = np.array([0, 0, 0, 1, 1, 2], dtype=np.int64)  # the Hessian's pairs (a, b), a <= b
_PB = np.array([0, 1, 2, 1, 2, 2], dtype=np.int64)
_OPTS = {"fastmath": True, "cache": True, "error_model": "numpy", "nogil": True}


@njit(**_OPTS)
def _boxes(xt: np.ndarray, lens: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """Per-block bounding boxes ``[E, nblocks, 6]`` (min, max of each input), in float32."""
    e_, _, n_ = xt.shape
    nbmax = (n_ + NB - 1) // NB
    out = np.zeros((e_, max(nbmax, 1), 6), dtype=np.float32)
    for e in range(e_):
        n = lens[e]
        for k in range((n + NB - 1) // NB):
            j0 = k * NB
            j1 = min(n, j0 + NB)
            for d in range(3):
                lo = xt[e, d, j0]
                hi = lo
                for j in range(j0 + 1, j1):
                    v = xt[e, d, j]
                    lo = min(lo, v)
                    hi = max(hi, v)
                out[e, k, 2 * d] = lo
                out[e, k, 2 * d + 1] = hi
    return out


@njit(inline="always", **_OPTS)
def _bound(box: np.ndarray, q0: float, q1: float, q2: float, s0: float, s1: float, s2: float) -> float:  # pragma: no cover
    g0 = max(0.0, max(box[0] - q0, q0 - box[1]))
    g1 = max(0.0, max(box[2] - q1, q1 - box[3]))
    g2 = max(0.0, max(box[4] - q2, q2 - box[5]))
    return -(s0 * g0 * g0 + s1 * g1 * g1 + s2 * g2 * g2)


@njit(inline="always", **_OPTS)
def _block(x0, x1, x2, j0, nb, q0, q1, q2, s0, s1, s2, self_j, buf, ib):  # pragma: no cover - compiled
    """Minus the logits (``Σ_d s_d (q_d - x_jd)² >= 0``) of one query against centres ``[j0, j0 + nb)`` into
    ``buf`` (``self_j`` set to 1e30, so its weight is 0); returns the largest logit. The minimum is taken on
    the integer view of the non-negative floats (same order), a reduction LLVM vectorises; a float max is not.
    """
    for j in range(nb):
        d0 = q0 - x0[j0 + j]
        d1 = q1 - x1[j0 + j]
        d2 = q2 - x2[j0 + j]
        buf[j] = s0 * d0 * d0 + s1 * d1 * d1 + s2 * d2 * d2
    if 0 <= self_j - j0 < nb:
        buf[self_j - j0] = -NEG
    iv = buf.view(ib.dtype)
    lo = iv[0]
    for j in range(nb):
        lo = min(lo, iv[j])
    return -iv[:1].view(buf.dtype)[0] if lo == iv[0] else -_as_float(buf, iv, nb, lo)


@njit(inline="always", **_OPTS)
def _as_float(buf, iv, nb, lo):  # pragma: no cover - compiled
    for j in range(nb):
        if iv[j] == lo:
            return buf[j]
    return buf[0]


@njit(inline="always", **_OPTS)
def _weights(buf, nb, mm, cut, fast, ib):  # pragma: no cover - compiled
    """``buf[j] <- exp(-buf[j] - mm)``, 0 below ``cut``; returns their sum. A polynomial with the exponent
    set through an integer view (branch-free, so the loop vectorises): ``fast`` (float32) the Cephes expf
    one (~1 ulp), else (float64) a degree-12 Taylor polynomial."""
    T = buf.dtype.type
    z = T(0.0)
    if fast:
        fb = ib.view(buf.dtype)
        for j in range(nb):
            u0 = -buf[j] - mm
            u = max(u0, cut)
            n = np.floor(u * T(1.44269504088896341) + T(0.5))
            r = u - n * T(0.693359375) + n * T(2.12194440e-4)
            p = T(1.9875691500e-4)
            p = p * r + T(1.3981999507e-3)
            p = p * r + T(8.3334519073e-3)
            p = p * r + T(4.1665795894e-2)
            p = p * r + T(1.6666665459e-1)
            p = p * r + T(5.0000001201e-1)
            p = p * r * r + r + T(1.0)
            ib[j] = (ib.dtype.type(n) + 127) << 23
            buf[j] = p if u0 >= cut else T(0.0)
        for j in range(nb):
            w = buf[j] * fb[j]
            buf[j] = w
            z += w
    else:  # float64: a degree-12 Taylor polynomial on |r| <= ln2/2 (~1e-15 relative), as in the C++ kernel
        fb = ib.view(buf.dtype)
        for j in range(nb):
            u0 = -buf[j] - mm
            u = max(u0, cut)
            n = np.floor(u * T(1.4426950408889634) + T(0.5))
            r = u - n * T(0.6931471803691238) - n * T(1.9082149292705877e-10)
            p = T(2.08767569878681e-09)
            p = p * r + T(2.505210838544172e-08)
            p = p * r + T(2.755731922398589e-07)
            p = p * r + T(2.755731922398589e-06)
            p = p * r + T(2.48015873015873e-05)
            p = p * r + T(1.984126984126984e-04)
            p = p * r + T(1.388888888888889e-03)
            p = p * r + T(8.333333333333333e-03)
            p = p * r + T(4.166666666666666e-02)
            p = p * r + T(1.666666666666667e-01)
            p = p * r + T(0.5)
            p = p * r + T(1.0)
            p = p * r + T(1.0)
            ib[j] = (ib.dtype.type(n) + 1023) << 52
            buf[j] = p if u0 >= cut else T(0.0)
        for j in range(nb):
            w = buf[j] * fb[j]
            buf[j] = w
            z += w
    return z


@njit(inline="always", **_OPTS)
def _rescale(a, m_old, bm, cut):  # pragma: no cover - compiled
    """A new running maximum ``bm``: scale the accumulators ``a`` by exp(m_old - bm) (0 below the cut)."""
    f = math.exp(max(m_old - bm, 2.5 * cut)) if m_old - bm >= cut else 0.0
    for t in range(a.shape[0]):
        a[t] *= f


@njit(inline="always", **_OPTS)
def _moments(v, d0, d1, d2, nb, want_h, a, base):  # pragma: no cover - compiled
    """``a[base + 1 + d] += Σ v D_d`` and, with ``want_h``, ``a[base + 4 + k] += Σ v D_a D_b`` (pairs k)."""
    T = v.dtype.type
    m0 = T(0.0)
    m1 = T(0.0)
    m2 = T(0.0)
    if not want_h:
        for j in range(nb):
            m0 += v[j] * d0[j]
            m1 += v[j] * d1[j]
            m2 += v[j] * d2[j]
    else:
        h0 = T(0.0)
        h1 = T(0.0)
        h2 = T(0.0)
        h3 = T(0.0)
        h4 = T(0.0)
        h5 = T(0.0)
        for j in range(nb):
            va = v[j] * d0[j]
            vb = v[j] * d1[j]
            vc = v[j] * d2[j]
            m0 += va
            m1 += vb
            m2 += vc
            h0 += va * d0[j]
            h1 += va * d1[j]
            h2 += va * d2[j]
            h3 += vb * d1[j]
            h4 += vb * d2[j]
            h5 += vc * d2[j]
        a[base + 4] += h0
        a[base + 5] += h1
        a[base + 6] += h2
        a[base + 7] += h3
        a[base + 8] += h4
        a[base + 9] += h5
    a[base + 1] += m0
    a[base + 2] += m1
    a[base + 3] += m2


@njit(parallel=True, **_OPTS)
def _predict_kernel(q, xt, yt, lens, s, boxes, want_jac, fast, itype, out, dq, dls):  # pragma: no cover
    e_, b_, _ = q.shape
    p_ = s.shape[1]
    qblocks = (b_ + QB - 1) // QB
    nout = 2 if p_ == 1 else 1
    T = xt.dtype.type
    cut, neg = T(CUT), T(NEG)
    for task in prange(e_ * qblocks):
        e = task // qblocks
        b0 = (task % qblocks) * QB
        nq = min(QB, b_ - b0)
        n = lens[e]
        nblk = (n + NB - 1) // NB
        x0, x1, x2 = xt[e, 0], xt[e, 1], xt[e, 2]
        buf = np.empty(NB, dtype=xt.dtype)
        ib = np.empty(NB, dtype=itype.dtype)
        wy = np.empty(NB, dtype=xt.dtype)
        dd = np.empty((6, NB), dtype=xt.dtype)  # Δ_d, then D_d = Δ_d²
        m = np.full((nq, p_), neg, dtype=xt.dtype)
        acc = np.zeros((nq, p_, 30), dtype=xt.dtype)  # Σw, ΣwΔ(3), ΣwD(3) | per output (10 + 10 o): Σwy, ΣwyΔ, ΣwyD
        first = np.zeros((nq, p_), dtype=np.int64)
        for i in range(nq):
            for p in range(p_):
                best = NEG
                for k in range(nblk):
                    ub = _bound(boxes[e, k], q[e, b0 + i, 0], q[e, b0 + i, 1], q[e, b0 + i, 2],
                                s[e, p, 0], s[e, p, 1], s[e, p, 2])
                    if ub > best:
                        best = ub
                        first[i, p] = k
        for kk in range(-1, nblk):
            for i in range(nq):
                q0, q1, q2 = q[e, b0 + i, 0], q[e, b0 + i, 1], q[e, b0 + i, 2]
                for p in range(p_):
                    if nblk == 0:
                        continue
                    s0, s1, s2 = s[e, p, 0], s[e, p, 1], s[e, p, 2]
                    if kk == -1:
                        k = first[i, p]
                    else:
                        k = kk
                        if k == first[i, p] or _bound(boxes[e, k], q0, q1, q2, s0, s1, s2) - m[i, p] < CUT - 1.0:
                            continue
                    j0 = k * NB
                    nb = min(NB, n - j0)
                    bm = _block(x0, x1, x2, j0, nb, q0, q1, q2, s0, s1, s2, -1, buf, ib)
                    a = acc[i, p]
                    if bm > m[i, p]:
                        _rescale(a, m[i, p], bm, cut)
                        m[i, p] = bm
                    a[0] += _weights(buf, nb, m[i, p], cut, fast, ib)
                    if want_jac:
                        for j in range(nb):
                            dd[0, j] = q0 - x0[j0 + j]
                            dd[1, j] = q1 - x1[j0 + j]
                            dd[2, j] = q2 - x2[j0 + j]
                            dd[3, j] = dd[0, j] * dd[0, j]
                            dd[4, j] = dd[1, j] * dd[1, j]
                            dd[5, j] = dd[2, j] * dd[2, j]
                        _moments(buf, dd[0], dd[1], dd[2], nb, False, a, 0)
                        _moments(buf, dd[3], dd[4], dd[5], nb, False, a, 3)
                    for o in range(nout):
                        yo = yt[e, o if p_ == 1 else p]
                        c = 10 + 10 * o
                        sy = T(0.0)
                        for j in range(nb):
                            v = buf[j] * yo[j0 + j]
                            wy[j] = v
                            sy += v
                        a[c] += sy
                        if want_jac:
                            _moments(wy, dd[0], dd[1], dd[2], nb, False, a, c)
                            _moments(wy, dd[3], dd[4], dd[5], nb, False, a, c + 3)
        for i in range(nq):
            row = b0 + i
            for o in range(2):
                p = o if p_ == 2 else 0
                a = acc[i, p]
                c = 10 + 10 * (0 if p_ == 2 else o)
                out[e, row, o] = 0.0
                for d in range(3):
                    dq[e, row, o, d] = 0.0
                    dls[e, row, o, d] = 0.0
                if not a[0] > 0:
                    continue
                inv = T(1.0) / a[0]
                ey = a[c] * inv
                out[e, row, o] = ey
                if want_jac:
                    for d in range(3):
                        dq[e, row, o, d] = -2.0 * s[e, p, d] * (a[c + 1 + d] * inv - ey * a[1 + d] * inv)
                        dls[e, row, o, d] = -s[e, p, d] * (a[c + 4 + d] * inv - ey * a[4 + d] * inv)


@njit(parallel=True, **_OPTS)
def _loo_kernel(qidx, xt, yt, lens, s, boxes, active, want_h, fast, itype, pa, pb, yhat, jac, hess):  # pragma: no cover
    e_, m_ = qidx.shape
    p_ = s.shape[1]
    qblocks = (m_ + QB - 1) // QB
    nout = 2 if p_ == 1 else 1
    T = xt.dtype.type
    cut, neg = T(CUT), T(NEG)
    for task in prange(e_ * qblocks):
        e = task // qblocks
        r0 = (task % qblocks) * QB
        nq = min(QB, m_ - r0)
        n = lens[e]
        nblk = (n + NB - 1) // NB
        x0, x1, x2 = xt[e, 0], xt[e, 1], xt[e, 2]
        buf = np.empty(NB, dtype=xt.dtype)
        ib = np.empty(NB, dtype=itype.dtype)
        wy = np.empty(NB, dtype=xt.dtype)
        dd = np.empty((3, NB), dtype=xt.dtype)
        m = np.full((nq, p_), neg, dtype=xt.dtype)
        # Σw, ΣwD(3), ΣwDaDb(6); per output (10 + 10 o): Σw(y - y_q), Σw(y - y_q)D(3), Σw(y - y_q)DaDb(6)
        acc = np.zeros((nq, p_, 30), dtype=xt.dtype)
        for kk in range(-1, nblk):
            for i in range(nq):
                me = qidx[e, r0 + i]
                if me < 0 or me >= n:
                    continue
                q0, q1, q2 = x0[me], x1[me], x2[me]
                own = me // NB
                for p in range(p_):
                    if not active[e, p]:
                        continue
                    s0, s1, s2 = s[e, p, 0], s[e, p, 1], s[e, p, 2]
                    if kk == -1:
                        k = own  # the row's own block first: its box holds the query, so its bound is the best
                    else:
                        k = kk
                        if k == own or _bound(boxes[e, k], q0, q1, q2, s0, s1, s2) - m[i, p] < CUT - 1.0:
                            continue
                    j0 = k * NB
                    nb = min(NB, n - j0)
                    bm = _block(x0, x1, x2, j0, nb, q0, q1, q2, s0, s1, s2, me, buf, ib)
                    if bm <= 0.5 * NEG:
                        continue
                    a = acc[i, p]
                    if bm > m[i, p]:
                        _rescale(a, m[i, p], bm, cut)
                        m[i, p] = bm
                    a[0] += _weights(buf, nb, m[i, p], cut, fast, ib)
                    for j in range(nb):
                        d0 = q0 - x0[j0 + j]
                        d1 = q1 - x1[j0 + j]
                        d2 = q2 - x2[j0 + j]
                        dd[0, j] = d0 * d0
                        dd[1, j] = d1 * d1
                        dd[2, j] = d2 * d2
                    _moments(buf, dd[0], dd[1], dd[2], nb, want_h, a, 0)
                    for o in range(nout):
                        oc = o if p_ == 1 else p
                        yo = yt[e, oc]
                        yq = yo[me]
                        sy = T(0.0)
                        for j in range(nb):
                            v = buf[j] * (yo[j0 + j] - yq)
                            wy[j] = v
                            sy += v
                        base = 10 + 10 * o
                        a[base] += sy
                        _moments(wy, dd[0], dd[1], dd[2], nb, want_h, a, base)
        for i in range(nq):
            row = r0 + i
            me = qidx[e, row]
            for o in range(2):
                yhat[e, row, o] = 0.0
                for d in range(3):
                    jac[e, row, o, d] = 0.0
                for t in range(6):
                    hess[e, row, o, t] = 0.0
            if me < 0 or me >= n:
                continue
            for o in range(2):
                p = o if p_ == 2 else 0
                a = acc[i, p]
                if not a[0] > 0:
                    continue
                inv = T(1.0) / a[0]
                base = 10 + 10 * (0 if p_ == 2 else o)
                ey = a[base] * inv
                yhat[e, row, o] = yt[e, o, me] + ey
                ed = np.empty(3, dtype=xt.dtype)
                eyd = np.empty(3, dtype=xt.dtype)
                for d in range(3):
                    ed[d] = a[1 + d] * inv
                    eyd[d] = a[base + 1 + d] * inv
                    jac[e, row, o, d] = -s[e, p, d] * (eyd[d] - ey * ed[d])
                if want_h:
                    for t in range(6):
                        ia, ib2 = pa[t], pb[t]
                        c3 = (a[base + 4 + t] * inv - ed[ib2] * eyd[ia] - ed[ia] * eyd[ib2] - ey * a[4 + t] * inv
                              + 2 * ey * ed[ia] * ed[ib2])
                        hess[e, row, o, t] = s[e, p, ia] * s[e, p, ib2] * c3 + (jac[e, row, o, ia] if ia == ib2 else 0.0)


def _np(t: torch.Tensor, dtype: torch.dtype) -> np.ndarray:
    return t.detach().to(dtype).contiguous().numpy()


_ITYPE = {torch.float32: np.empty(0, np.int32), torch.float64: np.empty(0, np.int64)}


def _exp_mode(dt: torch.dtype) -> tuple[bool, np.ndarray]:
    """Which polynomial exp (float32 or float64) and the integer type of the same width, for the bit views."""
    return dt == torch.float32, _ITYPE[dt]


def _set_threads(threads: int) -> None:
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


def predict(
    q: torch.Tensor, xt: torch.Tensor, yt: torch.Tensor, lengths: torch.Tensor, s: torch.Tensor, *,
    jac: bool = False, threads: int = 1,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """See :func:`._kernel_torch.predict`."""
    check_layout(xt, yt, lengths, s, q=q)
    dt = xt.dtype
    e, b, _ = q.shape
    xn = _np(xt, dt)
    lens = _np(lengths, torch.int64)
    out = torch.empty(e, b, 2, dtype=dt)
    dq = torch.empty(e, b, 2, 3, dtype=dt)
    dls = torch.empty(e, b, 2, 3, dtype=dt)
    _set_threads(threads)
    fast, itype = _exp_mode(dt)
    _predict_kernel(_np(q, dt), xn, _np(yt, dt), lens, _np(s, dt), _boxes(xn, lens), jac, fast, itype, out.numpy(),
                    dq.numpy(), dls.numpy())
    return (out, dq, dls) if jac else (out, None, None)


def loo(
    qidx: torch.Tensor, xt: torch.Tensor, yt: torch.Tensor, lengths: torch.Tensor, s: torch.Tensor, *,
    hessian: bool = False, threads: int = 1, active: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """See :func:`._kernel_torch.loo`; ``active [E, P]`` bool: groups to compute (the others come back 0)."""
    check_layout(xt, yt, lengths, s, qidx=qidx, active=active)
    dt = xt.dtype
    e, m = qidx.shape
    p = s.shape[1]
    xn = _np(xt, dt)
    lens = _np(lengths, torch.int64)
    act = np.ones((e, p), dtype=np.bool_) if active is None else _np(active, torch.bool)
    yhat = torch.empty(e, m, 2, dtype=dt)
    jac = torch.empty(e, m, 2, 3, dtype=dt)
    hess = torch.empty(e, m, 2, 6, dtype=dt)
    _set_threads(threads)
    fast, itype = _exp_mode(dt)
    _loo_kernel(_np(qidx, torch.int64), xn, _np(yt, dt), lens, _np(s, dt), _boxes(xn, lens), act, hessian, fast, itype,
                _PA, _PB, yhat.numpy(), jac.numpy(), hess.numpy())
    return yhat, jac, (hess if hessian else None)
