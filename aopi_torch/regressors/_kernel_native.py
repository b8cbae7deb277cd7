"""Build-on-first-use native (C++) kernels for :class:`~aopi_torch.regressors.kernel.KernelRegressor`.

The C++ source (``_kernel_native.cpp`` beside this module) is compiled once per machine with
``g++ -O3 -march=native`` into a small shared library (no torch headers, so it builds in a few seconds)
cached under ``$AOPI_TORCH_CACHE`` (default ``~/.cache/aopi_torch``), and called through :mod:`ctypes` on
contiguous tensors, after :func:`check_layout` has checked every shape, length and index the kernels use.
If no compiler is found or the build fails, :func:`library` returns ``None`` and the regressor uses the
numba kernels (``_kernel_numba``), which compute the same quantities. ``AOPI_TORCH_NATIVE=0`` disables
the native path.

The kernels are fused, blocked, online-softmax passes over the centres: logits with exact differences
(never the ``|q|^2 + |x|^2 - 2 q.x`` expansion, which loses the logits that matter once Σ⁻¹ is large in
float32), weights below ``exp(-80)`` relative to the running maximum flushed to zero (so subnormals never
slow the arithmetic and no global floating-point state is touched), threads over (experiment, query block).
Blocks of centres whose bounding box cannot reach that threshold are skipped; callers sort the centres
along the input whose kernel is narrowest (:func:`sorted_layout`) so that most blocks are skipped once Σ⁻¹
is large. :func:`nw_loo_hess` (float32 or float64) also returns the second derivatives of the
leave-one-out prediction in ``log s``, for the fit's Newton steps; :func:`nw_predict_jac` the prediction's
derivatives in the queries and ``log s``, for autograd.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import NamedTuple

import torch

__all__ = ["SOURCE", "Layout", "check_layout", "library", "nw_loo", "nw_loo_hess", "nw_predict", "nw_predict_jac",
           "sorted_layout"]

_log = logging.getLogger(__name__)

SOURCE_PATH = Path(__file__).with_name("_kernel_native.cpp")
SOURCE = SOURCE_PATH.read_text()

_COMMON = ["-O3", "-ffast-math", "-fno-finite-math-only", "-fopenmp-simd"]
# -march=native with 512-bit vectors where the CPU has them (2x the pairs/s of 256-bit here), then
# plain -march=native, then portable code.
_FLAG_SETS = (
    [*_COMMON, "-march=native", "-mprefer-vector-width=512"],
    [*_COMMON, "-march=native"],
    _COMMON,
)


def _cache_dir() -> Path:
    return Path(os.environ.get("AOPI_TORCH_CACHE", Path.home() / ".cache" / "aopi_torch"))


def _machine_key() -> str:
    try:
        flags = next(
            (ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith(("flags", "Features"))),
            "",
        )
    except OSError:
        flags = ""
    return hashlib.sha256((flags + os.uname().machine).encode()).hexdigest()[:12]


def _build(out: Path) -> bool:
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        _log.info("no C++ compiler found; KernelRegressor uses its numba kernels")
        return False
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        lib = Path(tmp) / out.name
        for flags in _FLAG_SETS:
            cmd = [cxx, *flags, "-std=c++17", "-shared", "-fPIC", "-pthread", str(SOURCE_PATH), "-o", str(lib)]
            try:
                res = subprocess.run(cmd, check=False, capture_output=True, text=True)
            except OSError as err:  # CXX names something that cannot be run
                _log.warning("native kernel build failed: %s", err)
                return False
            if res.returncode == 0:
                os.replace(lib, out)  # atomic: concurrent builders never see a half-written file
                return True
            _log.warning("native kernel build failed (%s): %s", " ".join(flags), res.stderr.strip()[-500:])
    return False


@functools.lru_cache(maxsize=1)
def library() -> ctypes.CDLL | None:
    """The compiled kernels, building them on first use; ``None`` when unavailable."""
    if os.environ.get("AOPI_TORCH_NATIVE", "1") == "0":
        return None
    key = hashlib.sha256((SOURCE + repr(_FLAG_SETS)).encode()).hexdigest()[:16]
    path = _cache_dir() / f"aopi_nw_{key}_{_machine_key()}.so"
    try:
        if not path.exists() and not _build(path):
            return None
        lib = ctypes.CDLL(str(path))
    except OSError as err:  # unwritable cache, unloadable library, ...
        _log.warning("native kernel unavailable (%s); using the pure-torch path", err)
        return None
    i64, ptr, cint = ctypes.c_int64, ctypes.c_void_p, ctypes.c_int
    lib.aopi_nw_predict.argtypes = [i64, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, cint]
    lib.aopi_nw_loo.argtypes = [i64, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, cint]
    lib.aopi_nw_predict.restype = cint
    lib.aopi_nw_loo.restype = cint
    for fn in (lib.aopi_nw_loo_hess_f32, lib.aopi_nw_loo_hess_f64):
        fn.argtypes = [i64, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, cint]
        fn.restype = cint
    for fn in (lib.aopi_nw_predict_jac_f32, lib.aopi_nw_predict_jac_f64):
        fn.argtypes = [i64, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, cint]
        fn.restype = cint
    return lib


class Layout(NamedTuple):
    """Centres in the kernels' layout: sorted per experiment along input ``dim [E]``.

    ``xt [E, 3, N]``, ``yt [E, 2, N]`` (structure of arrays), ``rank [E, N]``: where original row i went.
    """

    dim: torch.Tensor
    xt: torch.Tensor
    yt: torch.Tensor
    rank: torch.Tensor


def sort_dim(s: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """The input along which the kernel is narrowest relative to the data: ``s [E, P, 3]``, ``var [E, 3]`` -> ``[E]``."""
    return (s * var[:, None, :]).amax(1).argmax(-1)


def sorted_layout(
    x: torch.Tensor, y: torch.Tensor, lengths: torch.Tensor, dim: torch.Tensor, dtype: torch.dtype = torch.float32
) -> Layout:
    """Sort each experiment's valid rows (``x [E, N, 3]``, ``y [E, N, 2]``, first ``lengths[e]``) by ``x[..., dim]``.

    ``dtype``: of ``xt`` / ``yt`` (float32 for every kernel; float64 only for :func:`nw_loo_hess`).
    """
    e, n, _ = x.shape
    key = x.gather(2, dim.view(e, 1, 1).expand(e, n, 1)).squeeze(-1)
    key = key.masked_fill(torch.arange(n)[None, :] >= lengths[:, None], float("inf"))
    perm = torch.argsort(key, dim=1, stable=True)
    xs = x.gather(1, perm[..., None].expand_as(x))
    ys = y.gather(1, perm[..., None].expand_as(y))
    rank = torch.empty_like(perm).scatter_(1, perm, torch.arange(n).expand(e, n).contiguous())
    return Layout(dim, _c(xs.transpose(1, 2), dtype), _c(ys.transpose(1, 2), dtype), rank)


# the Hessian pass does ~3x the work per pair, but a fit makes ~10 calls in a row: measured at N=900
# per output (1.6 M pairs) on 2 shared cores, one thread gave a 24 ms median fit (p90 27), two 26 (p90 35)
_LOO_HESS_THREADED = 1 << 22


def _threads(requested: int, work: int, minimum: int = 1 << 20) -> int:
    # below ~1 M kernel pairs a call takes about a millisecond: a second thread's start-up and join
    # cost more than it saves, and on a loaded machine the join waits for a descheduled thread
    return 1 if work < minimum else max(1, requested)


def check_layout(
    xt: torch.Tensor,
    yt: torch.Tensor,
    lengths: torch.Tensor,
    s: torch.Tensor,
    *,
    q: torch.Tensor | None = None,
    qidx: torch.Tensor | None = None,
    active: torch.Tensor | None = None,
) -> None:
    """Raise ``ValueError`` unless the tensors have the shapes, dtypes and index ranges the kernels assume."""
    if xt.dim() != 3 or xt.shape[1] != 3:
        raise ValueError(f"centres xt must be [E, 3, N], got {tuple(xt.shape)}")
    e, _, n = xt.shape
    if xt.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"centres must be float32 or float64, got {xt.dtype}")
    if tuple(yt.shape) != (e, 2, n):
        raise ValueError(f"yt must be [E={e}, 2, N={n}], got {tuple(yt.shape)}")
    if s.dim() != 3 or s.shape[0] != e or s.shape[1] not in (1, 2) or s.shape[2] != 3:
        raise ValueError(f"s must be [E={e}, P in (1, 2), 3], got {tuple(s.shape)}")
    if tuple(lengths.shape) != (e,) or lengths.is_floating_point():
        raise ValueError(f"lengths must be an integer tensor [E={e}], got {lengths.dtype} {tuple(lengths.shape)}")
    if e and bool(((lengths < 0) | (lengths > n)).any()):
        raise ValueError(f"lengths must lie in [0, N={n}], got {lengths.tolist()}")
    if q is not None and (q.dim() != 3 or q.shape[0] != e or q.shape[2] != 3):
        raise ValueError(f"queries must be [E={e}, B, 3], got {tuple(q.shape)}")
    if qidx is not None:
        if qidx.dim() != 2 or qidx.shape[0] != e or qidx.is_floating_point():
            raise ValueError(f"qidx must be an integer tensor [E={e}, M], got {qidx.dtype} {tuple(qidx.shape)}")
        if qidx.numel() and bool(((qidx < -1) | (qidx >= lengths[:, None])).any()):
            raise ValueError("qidx entries must be -1 or a valid row of their experiment")
    if active is not None and tuple(active.shape) != (e, s.shape[1]):
        raise ValueError(f"active must be [E={e}, P={s.shape[1]}], got {tuple(active.shape)}")


def _lib() -> ctypes.CDLL:
    lib = library()
    if lib is None:
        raise RuntimeError("the native kernel is unavailable (no working C++ compiler, or AOPI_TORCH_NATIVE=0)")
    return lib


def _c(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return t.detach().to(dtype).contiguous()


def nw_predict(
    q: torch.Tensor, xt: torch.Tensor, yt: torch.Tensor, lengths: torch.Tensor, s: torch.Tensor, *, threads: int
) -> torch.Tensor:
    """``q [E, B, 3]``, centres ``xt [E, 3, N]``, ``yt [E, 2, N]``, ``lengths [E]``, ``s [E, P, 3]`` -> ``[E, B, 2]``."""
    lib = _lib()
    check_layout(xt, yt, lengths, s, q=q)
    e, b, _ = q.shape
    n, p = xt.shape[-1], s.shape[1]
    q, xt, yt, s = (_c(t, torch.float32) for t in (q, xt, yt, s))
    lengths = _c(lengths, torch.int64)
    out = torch.empty(e, b, 2, dtype=torch.float32)
    lib.aopi_nw_predict(
        e, b, n, p, q.data_ptr(), xt.data_ptr(), yt.data_ptr(), lengths.data_ptr(), s.data_ptr(), out.data_ptr(),
        _threads(threads, e * b * n * p),
    )
    return out


def nw_loo(
    qidx: torch.Tensor,
    xt: torch.Tensor,
    yt: torch.Tensor,
    lengths: torch.Tensor,
    s: torch.Tensor,
    *,
    threads: int,
    active: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Leave-one-out ``yhat [E, M, 2]`` and ``d yhat / d log s`` ``[E, M, 2, 3]`` for rows ``qidx [E, M]``.

    ``active [E, P]`` bool (optional): groups to compute; the others come back as zeros.
    """
    lib = _lib()
    check_layout(xt, yt, lengths, s, qidx=qidx, active=active)
    e, m = qidx.shape
    n, p = xt.shape[-1], s.shape[1]
    xt, yt, s = (_c(t, torch.float32) for t in (xt, yt, s))
    qidx, lengths = _c(qidx, torch.int64), _c(lengths, torch.int64)
    act = None if active is None else _c(active, torch.uint8)
    yhat = torch.empty(e, m, 2, dtype=torch.float32)
    jac = torch.empty(e, m, 2, 3, dtype=torch.float32)
    lib.aopi_nw_loo(
        e, m, n, p, qidx.data_ptr(), xt.data_ptr(), yt.data_ptr(), lengths.data_ptr(), s.data_ptr(),
        None if act is None else act.data_ptr(), yhat.data_ptr(), jac.data_ptr(), _threads(threads, e * m * n * p),
    )
    return yhat, jac


def nw_loo_hess(
    qidx: torch.Tensor,
    xt: torch.Tensor,
    yt: torch.Tensor,
    lengths: torch.Tensor,
    s: torch.Tensor,
    *,
    threads: int,
    active: torch.Tensor | None = None,
    hessian: bool = True,
    sums: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Like :func:`nw_loo`, plus the second derivatives of ``yhat`` in ``log s``, in ``xt``'s dtype.

    ``xt``/``yt`` float32 or float64 (the float64 kernel is about 2x slower and exact to ~1e-15).
    Returns ``yhat [E, M, 2]``, ``jac [E, M, 2, 3]`` and ``hess [E, M, 2, 6]`` (upper triangle of the
    symmetric 3x3, pairs (0,0) (0,1) (0,2) (1,1) (1,2) (2,2); ``None`` unless ``hessian``).
    ``sums`` (optional, float64 ``[E, P, 10]``, contiguous) receives per group, with residual
    ``r = yhat - y_row``: ``Σ r²``, ``Σ r J`` (3) and ``Σ (J Jᵀ + r H)`` (6 pairs), over its outputs and rows.
    """
    lib = _lib()
    check_layout(xt, yt, lengths, s, qidx=qidx, active=active)
    dt = xt.dtype
    fn = lib.aopi_nw_loo_hess_f64 if dt == torch.float64 else lib.aopi_nw_loo_hess_f32
    e, m = qidx.shape
    n, p = xt.shape[-1], s.shape[1]
    xt, yt, s = (_c(t, dt) for t in (xt, yt, s))
    qidx, lengths = _c(qidx, torch.int64), _c(lengths, torch.int64)
    act = None if active is None else _c(active, torch.uint8)
    yhat = torch.empty(e, m, 2, dtype=dt)
    jac = torch.empty(e, m, 2, 3, dtype=dt)
    hess = torch.empty(e, m, 2, 6, dtype=dt) if hessian else None
    if sums is not None and (sums.dtype != torch.float64 or tuple(sums.shape) != (e, p, 10) or not sums.is_contiguous()):
        raise ValueError(f"sums must be a contiguous float64 [{e}, {p}, 10] tensor")
    fn(
        e, m, n, p, qidx.data_ptr(), xt.data_ptr(), yt.data_ptr(), lengths.data_ptr(), s.data_ptr(),
        None if act is None else act.data_ptr(), yhat.data_ptr(), jac.data_ptr(),
        None if hess is None else hess.data_ptr(),
        None if sums is None else sums.data_ptr(), _threads(threads, e * m * n * p, _LOO_HESS_THREADED),
    )
    return yhat, jac, hess


def nw_predict_jac(
    q: torch.Tensor, xt: torch.Tensor, yt: torch.Tensor, lengths: torch.Tensor, s: torch.Tensor, *, threads: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Like :func:`nw_predict` (float32 or float64, in ``xt``'s dtype), plus ``d out / d q`` and
    ``d out / d log s`` (``[E, B, 2, 3]`` each; for ``P = 2`` output o's derivative in ``s[:, o]``)."""
    lib = _lib()
    check_layout(xt, yt, lengths, s, q=q)
    dt = xt.dtype
    fn = lib.aopi_nw_predict_jac_f64 if dt == torch.float64 else lib.aopi_nw_predict_jac_f32
    e, b, _ = q.shape
    n, p = xt.shape[-1], s.shape[1]
    q, xt, yt, s = (_c(t, dt) for t in (q, xt, yt, s))
    lengths = _c(lengths, torch.int64)
    out = torch.empty(e, b, 2, dtype=dt)
    dq = torch.empty(e, b, 2, 3, dtype=dt)
    dls = torch.empty(e, b, 2, 3, dtype=dt)
    fn(e, b, n, p, q.data_ptr(), xt.data_ptr(), yt.data_ptr(), lengths.data_ptr(), s.data_ptr(), out.data_ptr(),
       dq.data_ptr(), dls.data_ptr(), _threads(threads, 3 * e * b * n * p))
    return out, dq, dls
