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
def _block(x0, x1, x2, j0, nb, q0, q1, q2, s0, s1, s2, self_j, buf):  # pragma: no cover - compiled
    """Logits of one query against centres ``[j0, j0 + nb)`` into ``buf`` (``self_j`` masked); their max."""
    bm = buf.dtype.type(NEG)
    for j in range(nb):
        d0 = q0 - x0[j0 + j]
        d1 = q1 - x1[j0 + j]
        d2 = q2 - x2[j0 + j]
        v = -(s0 * d0 * d0 + s1 * d1 * d1 + s2 * d2 * d2)
        buf[j] = v
        bm = max(bm, v)
    if 0 <= self_j - j0 < nb:
        buf[self_j - j0] = NEG
        bm = buf.dtype.type(NEG)
        for j in range(nb):
            bm = max(bm, buf[j])
    return bm


@njit(parallel=True, **_OPTS)
def _predict_kernel(q, xt, yt, lens, s, boxes, want_jac, out, dq, dls):  # pragma: no cover - compiled
    e_, b_, _ = q.shape
    p_ = s.shape[1]
    qblocks = (b_ + QB - 1) // QB
    nout = 2 if p_ == 1 else 1
    for task in prange(e_ * qblocks):
        e = task // qblocks
        b0 = (task % qblocks) * QB
        nq = min(QB, b_ - b0)
        n = lens[e]
        nblk = (n + NB - 1) // NB
        x0, x1, x2 = xt[e, 0], xt[e, 1], xt[e, 2]
        buf = np.empty(NB, dtype=xt.dtype)
        m = np.full((nq, p_), NEG, dtype=xt.dtype)
        acc = np.zeros((nq, p_, 21), dtype=xt.dtype)  # Σw, ΣwΔ(3), ΣwD(3); per output: Σwy, ΣwyΔ, ΣwyD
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
                    bm = _block(x0, x1, x2, j0, nb, q0, q1, q2, s0, s1, s2, -1, buf)
                    a = acc[i, p]
                    if bm > m[i, p]:
                        f = math.exp(max(m[i, p] - bm, -200.0)) if m[i, p] - bm >= CUT else 0.0
                        for t in range(21):
                            a[t] *= f
                        m[i, p] = bm
                    mm = m[i, p]
                    for j in range(nb):
                        u = buf[j] - mm
                        buf[j] = math.exp(max(u, CUT)) if u >= CUT else 0.0
                    z = buf.dtype.type(0.0)
                    for j in range(nb):
                        z += buf[j]
                    a[0] += z
                    for o in range(nout):
                        yo = yt[e, o if p_ == 1 else p]
                        c = 7 + 7 * o
                        sy = buf.dtype.type(0.0)
                        for j in range(nb):
                            sy += buf[j] * yo[j0 + j]
                        a[c] += sy
                    if want_jac:
                        for j in range(nb):
                            w = buf[j]
                            d0 = q0 - x0[j0 + j]
                            d1 = q1 - x1[j0 + j]
                            d2 = q2 - x2[j0 + j]
                            a[1] += w * d0
                            a[2] += w * d1
                            a[3] += w * d2
                            a[4] += w * d0 * d0
                            a[5] += w * d1 * d1
                            a[6] += w * d2 * d2
                            for o in range(nout):
                                wy = w * yt[e, o if p_ == 1 else p, j0 + j]
                                c = 7 + 7 * o
                                a[c + 1] += wy * d0
                                a[c + 2] += wy * d1
                                a[c + 3] += wy * d2
                                a[c + 4] += wy * d0 * d0
                                a[c + 5] += wy * d1 * d1
                                a[c + 6] += wy * d2 * d2
        for i in range(nq):
            row = b0 + i
            for o in range(2):
                p = o if p_ == 2 else 0
                a = acc[i, p]
                c = 7 + 7 * (0 if p_ == 2 else o)
                out[e, row, o] = 0.0
                for d in range(3):
                    dq[e, row, o, d] = 0.0
                    dls[e, row, o, d] = 0.0
                if not a[0] > 0:
                    continue
                inv = 1.0 / a[0]
                ey = a[c] * inv
                out[e, row, o] = ey
                if want_jac:
                    for d in range(3):
                        dq[e, row, o, d] = -2.0 * s[e, p, d] * (a[c + 1 + d] * inv - ey * a[1 + d] * inv)
                        dls[e, row, o, d] = -s[e, p, d] * (a[c + 4 + d] * inv - ey * a[4 + d] * inv)


@njit(parallel=True, **_OPTS)
def _loo_kernel(qidx, xt, yt, lens, s, boxes, active, want_h, pa, pb, yhat, jac, hess):  # pragma: no cover
    e_, m_ = qidx.shape
    p_ = s.shape[1]
    qblocks = (m_ + QB - 1) // QB
    nout = 2 if p_ == 1 else 1
    for task in prange(e_ * qblocks):
        e = task // qblocks
        r0 = (task % qblocks) * QB
        nq = min(QB, m_ - r0)
        n = lens[e]
        nblk = (n + NB - 1) // NB
        x0, x1, x2 = xt[e, 0], xt[e, 1], xt[e, 2]
        buf = np.empty(NB, dtype=xt.dtype)
        dd = np.empty((3, NB), dtype=xt.dtype)
        m = np.full((nq, p_), NEG, dtype=xt.dtype)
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
                    bm = _block(x0, x1, x2, j0, nb, q0, q1, q2, s0, s1, s2, me, buf)
                    if bm <= 0.5 * NEG:
                        continue
                    a = acc[i, p]
                    if bm > m[i, p]:
                        f = math.exp(max(m[i, p] - bm, -200.0)) if m[i, p] - bm >= CUT else 0.0
                        for t in range(30):
                            a[t] *= f
                        m[i, p] = bm
                    mm = m[i, p]
                    for j in range(nb):
                        u = buf[j] - mm
                        buf[j] = math.exp(max(u, CUT)) if u >= CUT else 0.0
                        d0 = q0 - x0[j0 + j]
                        d1 = q1 - x1[j0 + j]
                        d2 = q2 - x2[j0 + j]
                        dd[0, j] = d0 * d0
                        dd[1, j] = d1 * d1
                        dd[2, j] = d2 * d2
                    for c in range(1 + nout):
                        base = 0 if c == 0 else 10 + 10 * (c - 1)
                        oc = (c - 1 if p_ == 1 else p) if c > 0 else 0
                        yq = yt[e, oc, me]
                        t0 = buf.dtype.type(0.0)
                        t1 = buf.dtype.type(0.0)
                        t2 = buf.dtype.type(0.0)
                        t3 = buf.dtype.type(0.0)
                        h0 = buf.dtype.type(0.0)
                        h1 = buf.dtype.type(0.0)
                        h2 = buf.dtype.type(0.0)
                        h3 = buf.dtype.type(0.0)
                        h4 = buf.dtype.type(0.0)
                        h5 = buf.dtype.type(0.0)
                        for j in range(nb):
                            v = buf[j] if c == 0 else buf[j] * (yt[e, oc, j0 + j] - yq)
                            va, vb, vc = v * dd[0, j], v * dd[1, j], v * dd[2, j]
                            t0 += v
                            t1 += va
                            t2 += vb
                            t3 += vc
                            if want_h:
                                h0 += va * dd[0, j]
                                h1 += va * dd[1, j]
                                h2 += va * dd[2, j]
                                h3 += vb * dd[1, j]
                                h4 += vb * dd[2, j]
                                h5 += vc * dd[2, j]
                        a[base] += t0
                        a[base + 1] += t1
                        a[base + 2] += t2
                        a[base + 3] += t3
                        a[base + 4] += h0
                        a[base + 5] += h1
                        a[base + 6] += h2
                        a[base + 7] += h3
                        a[base + 8] += h4
                        a[base + 9] += h5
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
                inv = 1.0 / a[0]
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
                        ia, ib = pa[t], pb[t]
                        c3 = (a[base + 4 + t] * inv - ed[ib] * eyd[ia] - ed[ia] * eyd[ib] - ey * a[4 + t] * inv
                              + 2 * ey * ed[ia] * ed[ib])
                        hess[e, row, o, t] = s[e, p, ia] * s[e, p, ib] * c3 + (jac[e, row, o, ia] if ia == ib else 0.0)


def _np(t: torch.Tensor, dtype: torch.dtype) -> np.ndarray:
    return t.detach().to(dtype).contiguous().numpy()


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
    _predict_kernel(_np(q, dt), xn, _np(yt, dt), lens, _np(s, dt), _boxes(xn, lens), jac, out.numpy(), dq.numpy(),
                    dls.numpy())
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
    _loo_kernel(_np(qidx, torch.int64), xn, _np(yt, dt), lens, _np(s, dt), _boxes(xn, lens), act, hessian, _PA, _PB,
                yhat.numpy(), jac.numpy(), hess.numpy())
    return yhat, jac, (hess if hessian else None)
