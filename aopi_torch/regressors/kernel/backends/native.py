"""Build-on-first-use native (C++) kernels for :class:`~aopi_torch.regressors.kernel.KernelRegressor`.

The C++ source (``native.cpp`` beside this module) is compiled once per machine and ISA level
into a small shared library (no torch headers, so it builds in a few seconds) cached under
``$AOPI_TORCH_CACHE`` (default ``~/.cache/aopi_torch``), and called through :mod:`ctypes` on contiguous
tensors, after :func:`check_layout` has checked every shape, length and index the kernels use.
If no compiler is found or the build fails, :func:`library` returns ``None`` and the regressor uses the
numba kernels (``numba_jit``), which compute the same bits.

Environment:

- ``AOPI_TORCH_NATIVE=0``: do not build or load the native kernel (``backend="auto"`` then takes numba).
- ``AOPI_TORCH_NATIVE_ISA``: the ISA level to compile for, ``native`` (default: this CPU, 512-bit vectors
  where it has them), ``x86-64``, ``x86-64-v2``, ``x86-64-v3`` (AVX2 + FMA) or ``x86-64-v4`` (AVX-512).
  Each level is its own cached library. By the numerical contract every level gives the same bits;
  the level changes speed only (and a level above the CPU's cannot run on it).

The numerical contract (the source's header and ``docs/numerics.md``): IEEE arithmetic in the written
order (``-ffp-contract=off``, no ``-ffast-math``, no FMA), every sum over centres in 16 explicit lanes
combined in a fixed tree, block sums in a fixed visiting order, our own ``exp``. So the results are the
same bits on any x86-64 CPU, at any ISA level and thread count, and from the numba backend.

The kernels are fused, blocked, online-softmax passes over the centres: logits with exact differences
(never the ``|q|^2 + |x|^2 - 2 q.x`` expansion, which loses the logits that matter once Σ⁻¹ is large in
float32), weights below ``exp(-80)`` relative to the running maximum exactly zero (so subnormals never
slow the arithmetic and no global floating-point state is touched), threads over (experiment, query block).
Groups and blocks of centres whose bounding box cannot reach that threshold are skipped; callers put the
centres in a k-d order (:func:`~aopi_torch.regressors.kernel.index.spatial_layout`, whose order
:func:`kd_order` computes) so that most of them are skipped once Σ⁻¹ is large. Inside
:func:`~aopi_torch.regressors.kernel.backends.counters.count_pairs` the kernels also count the centre pairs
they visit and those whose weight is not zero. :func:`nw_loo_hess` (float32 or float64) returns the leave-one-out predictions, their first and
(optionally) second derivatives in ``log s`` and the loss sums of the fit's Newton steps;
:func:`nw_predict_jac` the prediction's derivatives in the queries and ``log s``, for autograd.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

from ..layout import BLOCK, check_layout
from . import counters

__all__ = ["ISA_ENV", "ISA_LEVELS", "SOURCE", "build_info", "isa_level", "isa_supported", "kd_order", "library", "load",
           "nw_loo_hess", "nw_predict", "nw_predict_jac"]

_log = logging.getLogger(__name__)

SOURCE_PATH = Path(__file__).with_name("native.cpp")
SOURCE = SOURCE_PATH.read_text()

# IEEE semantics where order matters: no -ffast-math, no FMA contraction (GCC's default for GNU C is
# -ffp-contract=fast); errno and trapping do not change any value. Max reductions may vectorise
# (-fopenmp-simd): a maximum is exact in any order.
_COMMON = ["-O3", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math", "-fopenmp-simd"]
ISA_LEVELS = ("native", "x86-64", "x86-64-v2", "x86-64-v3", "x86-64-v4")
ISA_ENV = "AOPI_TORCH_NATIVE_ISA"


def isa_level() -> str:
    """The ISA level named by ``$AOPI_TORCH_NATIVE_ISA`` (default ``native``); ``ValueError`` for another name."""
    isa = os.environ.get(ISA_ENV, "native").strip() or "native"
    if isa not in ISA_LEVELS:
        raise ValueError(f"{ISA_ENV} must be one of {', '.join(ISA_LEVELS)}, got {isa!r}")
    return isa


def flag_sets(isa: str) -> tuple[list[str], ...]:
    """The compiler flags tried in order for ISA level ``isa``: ``native`` tries this CPU with 512-bit vectors,
    then this CPU, then portable code; a named level is that level only."""
    if isa == "native":
        return ([*_COMMON, "-march=native", "-mprefer-vector-width=512"], [*_COMMON, "-march=native"], _COMMON)
    return ([*_COMMON, f"-march={isa}", "-mtune=generic"],)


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


def _build(out: Path, isa: str = "native", source: Path = SOURCE_PATH) -> bool:
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        _log.info("no C++ compiler found; KernelRegressor uses its numba kernels")
        return False
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        lib = Path(tmp) / out.name
        for flags in flag_sets(isa):
            cmd = [cxx, *flags, "-std=c++17", "-shared", "-fPIC", "-pthread", str(source), "-o", str(lib)]
            try:
                res = subprocess.run(cmd, check=False, capture_output=True, text=True)
            except OSError as err:  # CXX names something that cannot be run
                _log.warning("native kernel build failed: %s", err)
                return False
            if res.returncode == 0:
                meta = Path(tmp) / "flags.json"
                meta.write_text(json.dumps({"isa": isa, "compiler": cxx, "flags": flags}))
                os.replace(meta, out.with_suffix(".json"))
                os.replace(lib, out)  # atomic: concurrent builders never see a half-written file
                return True
            _log.warning("native kernel build failed (%s): %s", " ".join(flags), res.stderr.strip()[-500:])
    return False


def library_path(isa: str | None = None, source: Path = SOURCE_PATH, prefix: str = "aopi_nw") -> Path:
    """Where the library for ISA level ``isa`` (default: :func:`isa_level`) is cached on this machine (``source``:
    another C++ file built the same way, e.g. the execution engine's)."""
    isa = isa_level() if isa is None else isa
    text = SOURCE if source == SOURCE_PATH else source.read_text()
    key = hashlib.sha256((text + repr(flag_sets(isa)) + isa).encode()).hexdigest()[:16]
    return _cache_dir() / f"{prefix}_{isa}_{key}_{_machine_key()}.so"


def build_info() -> dict[str, object] | None:
    """``{"isa", "compiler", "flags", "path"}`` of the library :func:`library` loaded; ``None`` when there is none."""
    if library() is None:
        return None
    path = library_path()
    try:
        info = json.loads(path.with_suffix(".json").read_text())
    except (OSError, ValueError):
        info = {"isa": isa_level(), "compiler": None, "flags": None}
    return {**info, "path": str(path)}


# the CPU features each named level needs (the x86-64 psABI levels), as /proc/cpuinfo spells them
_ISA_FEATURES = {
    "x86-64": (),
    "x86-64-v2": ("cx16", "popcnt", "sse4_1", "sse4_2", "ssse3"),
    "x86-64-v3": ("cx16", "popcnt", "sse4_1", "sse4_2", "ssse3", "avx", "avx2", "bmi1", "bmi2", "f16c", "fma",
                  "movbe", "xsave"),
    "x86-64-v4": ("cx16", "popcnt", "sse4_1", "sse4_2", "ssse3", "avx", "avx2", "bmi1", "bmi2", "f16c", "fma",
                  "movbe", "xsave", "avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"),
}


def _cpu_flags() -> set[str]:
    try:
        line = next((ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")), "")
    except OSError:
        return set()
    return set(line.partition(":")[2].split())


def isa_supported(isa: str) -> bool:
    """Whether this CPU can run code built for ISA level ``isa`` (``native`` always; a named level: an x86-64
    CPU with the level's features)."""
    if isa == "native":
        return True
    if isa not in _ISA_FEATURES:
        raise ValueError(f"{ISA_ENV} must be one of {', '.join(ISA_LEVELS)}, got {isa!r}")
    return os.uname().machine == "x86_64" and set(_ISA_FEATURES[isa]) <= _cpu_flags()


_SYMBOLS = ("aopi_nw_predict", "aopi_nw_predict_f64", "aopi_nw_loo_hess_f32", "aopi_nw_loo_hess_f64",
            "aopi_nw_predict_jac_f32", "aopi_nw_predict_jac_f64", "aopi_nw_block", "aopi_kd_order", "aopi_nw_boxes",
            "aopi_nw_predict_boxed")


def _load_verified(path: Path, isa: str, source: Path = SOURCE_PATH,
                   symbols: tuple[str, ...] = _SYMBOLS) -> ctypes.CDLL | None:
    """The library cached at ``path``, loaded only when it matches the sha256 written beside it when it was
    built (``NAME.sha256``) and exports every kernel; a missing, cut or foreign file is rebuilt first (never
    loaded: mapping a cut library is a bus error). None (with a warning) when it cannot be built or loaded."""
    stamp = path.with_name(path.name + ".sha256")

    def digest() -> str:
        return hashlib.sha256(path.read_bytes()).hexdigest()

    try:
        if not (path.is_file() and stamp.is_file() and stamp.read_text().strip() == digest()):
            if path.exists():
                _log.warning("native kernel cache %s fails its check; rebuilding it", path)
                path.unlink()
            if not (_build(path, isa) if source == SOURCE_PATH else _build(path, isa, source)):
                return None
            tmp = stamp.with_name(f".{stamp.name}.{os.getpid()}")
            tmp.write_text(digest() + "\n")
            os.replace(tmp, stamp)  # atomic: a reader sees no stamp (and rebuilds) or a whole one
        lib = ctypes.CDLL(str(path))
        for name in symbols:
            getattr(lib, name)
        return lib
    except (OSError, AttributeError) as err:  # unwritable cache, unloadable library, a symbol missing, ...
        _log.warning("native kernel unavailable (%s); using the numba kernels", str(err).splitlines()[0][:200])
        return None


@functools.cache
def load(isa: str) -> ctypes.CDLL | None:
    """The kernels compiled for ISA level ``isa``, building them on first use; ``None`` when unavailable.
    ``ValueError`` for a level this CPU cannot run (its code would stop on an illegal instruction)."""
    if not isa_supported(isa):
        raise ValueError(f"{ISA_ENV}={isa}: this CPU lacks the instructions of that level")
    lib = _load_verified(library_path(isa), isa)
    if lib is None:
        return None
    i64, ptr, cint = ctypes.c_int64, ctypes.c_void_p, ctypes.c_int
    lib.aopi_nw_block.argtypes, lib.aopi_nw_block.restype = [], i64
    if lib.aopi_nw_block() != BLOCK:  # the layout's blocks and the kernels' must be the same
        _log.warning("native kernel blocks of %d centres, the layout's of %d; using the numba kernels",
                     lib.aopi_nw_block(), BLOCK)
        return None
    for fn in (lib.aopi_nw_predict, lib.aopi_nw_predict_f64):
        fn.argtypes = [i64, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, cint]
        fn.restype = cint
    for fn in (lib.aopi_nw_loo_hess_f32, lib.aopi_nw_loo_hess_f64):
        fn.argtypes = [i64, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, cint]
        fn.restype = cint
    for fn in (lib.aopi_nw_predict_jac_f32, lib.aopi_nw_predict_jac_f64):
        fn.argtypes = [i64, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, cint]
        fn.restype = cint
    lib.aopi_kd_order.argtypes, lib.aopi_kd_order.restype = [i64, i64, ptr, ptr, ptr, ptr], cint
    lib.aopi_nw_boxes.argtypes, lib.aopi_nw_boxes.restype = [i64, i64, ptr, ptr, ptr, ptr], cint
    lib.aopi_nw_predict_boxed.argtypes = [i64, i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, cint, ptr, ptr]
    lib.aopi_nw_predict_boxed.restype = cint
    return lib


def library() -> ctypes.CDLL | None:
    """The compiled kernels for ``$AOPI_TORCH_NATIVE_ISA`` (built on first use); ``None`` when unavailable or
    ``AOPI_TORCH_NATIVE=0``."""
    if os.environ.get("AOPI_TORCH_NATIVE", "1") == "0":
        return None
    return load(isa_level())


# the Hessian pass does ~3x the work per pair, but a fit makes ~10 calls in a row: measured at N=900
# per output (1.6 M pairs) on 2 shared cores, one thread gave a 24 ms median fit (p90 27), two 26 (p90 35)
_LOO_HESS_THREADED = 1 << 22


def _threads(requested: int, work: int, minimum: int = 1 << 20) -> int:
    # below ~1 M kernel pairs a call takes about a millisecond: a second thread's start-up and join
    # cost more than it saves, and on a loaded machine the join waits for a descheduled thread
    return 1 if work < minimum else max(1, requested)


def _lib() -> ctypes.CDLL:
    lib = library()
    if lib is None:
        raise RuntimeError("the native kernel is unavailable (no working C++ compiler, or AOPI_TORCH_NATIVE=0)")
    return lib


def _c(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return t.detach().to(dtype).contiguous()


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def kd_order(x: torch.Tensor, lengths: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``perm [E, N]`` int64: the k-d order of :func:`~aopi_torch.regressors.kernel.layout.spatial_layout` for
    ``x [E, N, 3]`` (first ``lengths[e]`` rows valid), ``scale [E, 3]`` (float64)."""
    lib = _lib()
    e, n, _ = x.shape
    xd, sc, lens = _c(x, torch.float64), _c(scale, torch.float64), _c(lengths, torch.int64)
    perm = torch.empty(e, n, dtype=torch.int64)
    lib.aopi_kd_order(e, n, xd.data_ptr(), lens.data_ptr(), sc.data_ptr(), perm.data_ptr())
    return perm


def nw_predict(
    q: torch.Tensor, xt: torch.Tensor, yt: torch.Tensor, lengths: torch.Tensor, s: torch.Tensor, *, threads: int
) -> torch.Tensor:
    """``q [E, B, 3]``, centres ``xt [E, 3, N]``, ``yt [E, 2, N]``, ``lengths [E]``, ``s [E, P, 3]`` -> ``[E, B, 2]``
    (float32 or float64, in ``xt``'s dtype)."""
    lib = _lib()
    check_layout(xt, yt, lengths, s, q=q)
    dt = xt.dtype
    fn = lib.aopi_nw_predict_f64 if dt == torch.float64 else lib.aopi_nw_predict
    e, b, _ = q.shape
    n, p = xt.shape[-1], s.shape[1]
    q, xt, yt, s = (_c(t, dt) for t in (q, xt, yt, s))
    lengths = _c(lengths, torch.int64)
    out = torch.empty(e, b, 2, dtype=dt)
    stats = counters.new_buffer()
    fn(e, b, n, p, q.data_ptr(), xt.data_ptr(), yt.data_ptr(), lengths.data_ptr(), s.data_ptr(), out.data_ptr(),
       _ptr(stats), _threads(threads, e * b * n * p))
    counters.record("predict", stats)
    return out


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
    """Leave-one-out ``yhat [E, M, 2]``, ``d yhat / d log s`` ``[E, M, 2, 3]`` and the second derivatives, for
    rows ``qidx [E, M]`` (-1 = unused), in ``xt``'s dtype; ``active [E, P]`` bool (optional): groups to compute.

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
    stats = counters.new_buffer()
    fn(
        e, m, n, p, qidx.data_ptr(), xt.data_ptr(), yt.data_ptr(), lengths.data_ptr(), s.data_ptr(), _ptr(act),
        yhat.data_ptr(), jac.data_ptr(), _ptr(hess), _ptr(sums), _ptr(stats),
        _threads(threads, e * m * n * p, _LOO_HESS_THREADED),
    )
    counters.record("loo", stats)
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
    stats = counters.new_buffer()
    fn(e, b, n, p, q.data_ptr(), xt.data_ptr(), yt.data_ptr(), lengths.data_ptr(), s.data_ptr(), out.data_ptr(),
       dq.data_ptr(), dls.data_ptr(), _ptr(stats), _threads(threads, 3 * e * b * n * p))
    counters.record("predict", stats)
    return out, dq, dls
