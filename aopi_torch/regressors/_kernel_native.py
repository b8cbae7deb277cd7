"""Build-on-first-use native (C++) kernels for :class:`~aopi_torch.regressors.kernel.KernelRegressor`.

The C++ source below is compiled once per machine with ``g++ -O3 -march=native`` into a small shared
library (no torch headers, so it builds in about a second) cached under ``$AOPI_TORCH_CACHE`` (default
``~/.cache/aopi_torch``), and called through :mod:`ctypes` on contiguous float32 tensors. If no compiler
is found or the build fails, :func:`library` returns ``None`` and the regressor uses its pure-torch path,
which computes the same quantities. ``AOPI_TORCH_NATIVE=0`` disables the native path.

Both kernels are fused, blocked, online-softmax passes over the centres: logits with exact differences
(never the ``|q|^2 + |x|^2 - 2 q.x`` expansion, which loses the logits that matter once Σ⁻¹ is large in
float32), weights below ``exp(-80)`` relative to the running maximum flushed to zero (so subnormals never
slow the arithmetic and no global floating-point state is touched), threads over (experiment, query block).
Blocks of centres whose bounding box cannot reach that threshold are skipped; callers sort the centres
along the input whose kernel is narrowest (:func:`sorted_layout`) so that most blocks are skipped once Σ⁻¹
is large.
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

__all__ = ["SOURCE", "Layout", "library", "nw_loo", "nw_predict", "sorted_layout"]

_log = logging.getLogger(__name__)

SOURCE = r"""// Fused, blocked, online-softmax Nadaraya-Watson kernels for KernelRegressor (float32, CPU).
//
// Built on first use by _kernel_native.py (g++ -O3 -march=native, plain C ABI, called through
// ctypes); when it cannot be built the pure-torch path in kernel.py gives the same numbers.
//
// Layout: centres are structure-of-arrays, xt [E, 3, N] and yt [E, 2, N]; rows >= len[e] of
// experiment e are padding and never read. s [E, P, 3] is diag(Σ⁻¹); P = 1 (one Σ⁻¹ for both
// outputs) or P = 2 (output o uses s[e, o]). Logits are l_j = -Σ_d s_d (q_d - x_jd)² (exact
// differences, no |q|²+|x|²-2q·x expansion). Weights below exp(-80) relative to the running
// maximum are flushed to zero, so no subnormal ever enters the arithmetic.
//
// Pruning: each block of NB centres has a bounding box; a block whose largest possible logit (at
// the box's nearest point) is below the running maximum + CUT holds only weights that would be
// flushed to zero, so it is skipped. Each query first visits the block with the best bound, so the
// running maximum is high early. Callers sort centres along the input whose kernel is narrowest, which
// makes the boxes thin where it matters; the result does not depend on the order (up to rounding).
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <thread>
#include <vector>

namespace {

constexpr int64_t NB = 256;      // centres per block (5 KB of centre data: stays in L1; finer pruning)
constexpr int64_t QB = 16;       // query rows per task (they share each centre block)
constexpr float NEG = -1e30f;    // finite "-inf": the kernel is compiled with -ffast-math
constexpr float CUT = -80.0f;    // exp(-80) ≈ 1.8e-35: below it a weight is exactly 0

// exp(x) for x in [CUT, 0] (Cephes expf polynomial; ~1 ulp); branch-free so loops vectorise.
static inline float exp_neg(float x) {
  float t = x * 1.44269504088896341f;
  float n = std::floor(t + 0.5f);
  float r = x - n * 0.693359375f + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(float));
  return p * scale;
}

template <class F>
void run_tasks(int64_t ntasks, int nthreads, F&& body) {
  if (nthreads <= 1 || ntasks <= 1) {
    for (int64_t t = 0; t < ntasks; ++t) body(t);
    return;
  }
  std::atomic<int64_t> next{0};
  auto worker = [&]() {
    for (int64_t t = next.fetch_add(1); t < ntasks; t = next.fetch_add(1)) body(t);
  };
  int nt = static_cast<int>(std::min<int64_t>(nthreads, ntasks));
  std::vector<std::thread> pool;
  pool.reserve(nt - 1);
  for (int i = 0; i < nt - 1; ++i) pool.emplace_back(worker);
  worker();
  for (auto& th : pool) th.join();
}

// logits of one query against centres [j0, j0+nb) into buf; returns the block maximum.
static inline float block_logits(const float* __restrict__ x0, const float* __restrict__ x1,
                                 const float* __restrict__ x2, int64_t nb, float q0, float q1, float q2,
                                 float s0, float s1, float s2, float* __restrict__ buf) {
  float bm = NEG;
#pragma omp simd reduction(max : bm)
  for (int64_t j = 0; j < nb; ++j) {
    float d0 = q0 - x0[j], d1 = q1 - x1[j], d2 = q2 - x2[j];
    float l = -(s0 * d0 * d0 + s1 * d1 * d1 + s2 * d2 * d2);
    buf[j] = l;
    bm = bm > l ? bm : l;
  }
  return bm;
}

// per-block bounding boxes: out[(e * nbmax + k) * 6 + 2d + {0, 1}] = min, max of input d
static std::vector<float> block_boxes(int64_t E, int64_t N, const float* xt, const int64_t* len,
                                      int64_t nbmax) {
  std::vector<float> out(static_cast<size_t>(E * nbmax * 6), 0.0f);
  for (int64_t e = 0; e < E; ++e) {
    const int64_t n = len[e];
    for (int64_t k = 0; k * NB < n; ++k) {
      const int64_t j0 = k * NB, j1 = std::min(n, j0 + NB);
      float* box = out.data() + (e * nbmax + k) * 6;
      for (int d = 0; d < 3; ++d) {
        const float* xd = xt + (e * 3 + d) * N;
        float lo = xd[j0], hi = xd[j0];
        for (int64_t j = j0 + 1; j < j1; ++j) lo = std::min(lo, xd[j]), hi = std::max(hi, xd[j]);
        box[2 * d] = lo, box[2 * d + 1] = hi;
      }
    }
  }
  return out;
}

// the largest logit any centre in the box can give query q
static inline float box_bound(const float* box, const float* q, const float* sp) {
  float l = 0.0f;
  for (int d = 0; d < 3; ++d) {
    float g = std::max(0.0f, std::max(box[2 * d] - q[d], q[d] - box[2 * d + 1]));
    l -= sp[d] * g * g;
  }
  return l;
}

}  // namespace

extern "C" {

// Nadaraya-Watson prediction: out[e, b, o] = Σ_j softmax_j(l)_j y[e, o, j].
// q [E, B, 3], out [E, B, 2]. An experiment with no centres predicts 0.
int aopi_nw_predict(int64_t E, int64_t B, int64_t N, int64_t P, const float* q, const float* xt,
                    const float* yt, const int64_t* len, const float* s, float* out, int nthreads) {
  const int64_t qblocks = (B + QB - 1) / QB;
  const int64_t nbmax = (N + NB - 1) / NB;
  const std::vector<float> boxes = block_boxes(E, N, xt, len, nbmax);
  run_tasks(E * qblocks, nthreads, [&](int64_t task) {
    const int64_t e = task / qblocks, b0 = (task % qblocks) * QB, nq = std::min(QB, B - b0);
    const int64_t n = len[e], nblk = (n + NB - 1) / NB;
    const float* x0 = xt + e * 3 * N;
    const float* x1 = x0 + N;
    const float* x2 = x1 + N;
    const float* y0 = yt + e * 2 * N;
    const float* y1 = y0 + N;
    const float* se = s + e * P * 3;
    const float* bx = boxes.data() + e * nbmax * 6;
    // running state per (query, p): max, Σw, Σw·y_a, Σw·y_b; first block visited
    float m[QB][2], z[QB][2], a[QB][2], c[QB][2];
    int64_t first[QB][2];
    alignas(64) float buf[NB];
    auto visit = [&](int64_t i, int64_t p, int64_t k) {
      const int64_t j0 = k * NB, nb = std::min(NB, n - j0);
      const float* qi = q + (e * B + b0 + i) * 3;
      const float* sp = se + p * 3;
      float bm = block_logits(x0 + j0, x1 + j0, x2 + j0, nb, qi[0], qi[1], qi[2], sp[0], sp[1], sp[2], buf);
      if (bm > m[i][p]) {
        float f = std::exp(std::max(m[i][p] - bm, -200.0f));
        if (m[i][p] - bm < CUT) f = 0.0f;
        z[i][p] *= f, a[i][p] *= f, c[i][p] *= f;
        m[i][p] = bm;
      }
      const float mm = m[i][p];
      const float* ya = y0 + j0 + (P == 2 ? p * N : 0);
      float sz = 0.0f, sa = 0.0f, sc = 0.0f;
      if (P == 1) {
        const float* yb = y1 + j0;
        for (int64_t j = 0; j < nb; ++j) {
          float u = buf[j] - mm;
          float w = exp_neg(std::max(u, CUT));
          w = u < CUT ? 0.0f : w;
          sz += w, sa += w * ya[j], sc += w * yb[j];
        }
      } else {
        for (int64_t j = 0; j < nb; ++j) {
          float u = buf[j] - mm;
          float w = exp_neg(std::max(u, CUT));
          w = u < CUT ? 0.0f : w;
          sz += w, sa += w * ya[j];
        }
      }
      z[i][p] += sz, a[i][p] += sa, c[i][p] += sc;
    };
    for (int64_t i = 0; i < nq; ++i) {
      const float* qi = q + (e * B + b0 + i) * 3;
      for (int64_t p = 0; p < 2; ++p) {
        m[i][p] = NEG, z[i][p] = a[i][p] = c[i][p] = 0.0f, first[i][p] = -1;
        if (p >= P || nblk == 0) continue;
        float best = NEG;
        for (int64_t k = 0; k < nblk; ++k) {
          float ub = box_bound(bx + k * 6, qi, se + p * 3);
          if (ub > best) best = ub, first[i][p] = k;
        }
        visit(i, p, first[i][p]);
      }
    }
    for (int64_t k = 0; k < nblk; ++k) {
      for (int64_t i = 0; i < nq; ++i) {
        const float* qi = q + (e * B + b0 + i) * 3;
        for (int64_t p = 0; p < P; ++p) {
          if (k == first[i][p] || box_bound(bx + k * 6, qi, se + p * 3) - m[i][p] < CUT) continue;
          visit(i, p, k);
        }
      }
    }
    for (int64_t i = 0; i < nq; ++i) {
      float* o = out + (e * B + b0 + i) * 2;
      if (P == 1) {
        float inv = z[i][0] > 0.0f ? 1.0f / z[i][0] : 0.0f;
        o[0] = a[i][0] * inv, o[1] = c[i][0] * inv;
      } else {
        for (int p = 0; p < 2; ++p) o[p] = z[i][p] > 0.0f ? a[i][p] / z[i][p] : 0.0f;
      }
    }
  });
  return 0;
}

// Leave-one-out terms for query rows qidx [E, M] (indices into the centres, -1 = unused row):
// yhat [E, M, 2] = the prediction with row qidx excluded from the centres, and
// jac [E, M, 2, 3] = d yhat / d log s (for P = 2 only d yhat_o / d log s[o] is non-zero and stored).
// d yhat_o / d log s_d = -s_d (E_w[y_o D_d] - E_w[y_o] E_w[D_d]), D_d = (q_d - x_jd)²,
// accumulated in one online-softmax pass with the self weight masked out. active [E, P] (or null):
// groups that are 0 there are skipped (their outputs are 0), so converged problems cost nothing.
int aopi_nw_loo(int64_t E, int64_t M, int64_t N, int64_t P, const int64_t* qidx, const float* xt,
                const float* yt, const int64_t* len, const float* s, const uint8_t* active, float* yhat,
                float* jac, int nthreads) {
  const int64_t qblocks = (M + QB - 1) / QB;
  const int64_t nbmax = (N + NB - 1) / NB;
  const std::vector<float> boxes = block_boxes(E, N, xt, len, nbmax);
  run_tasks(E * qblocks, nthreads, [&](int64_t task) {
    const int64_t e = task / qblocks, r0 = (task % qblocks) * QB, nq = std::min(QB, M - r0);
    const int64_t n = len[e], nblk = (n + NB - 1) / NB;
    const float* x0 = xt + e * 3 * N;
    const float* x1 = x0 + N;
    const float* x2 = x1 + N;
    const float* y0 = yt + e * 2 * N;
    const float* y1 = y0 + N;
    const float* se = s + e * P * 3;
    const float* bx = boxes.data() + e * nbmax * 6;
    // state per (row, p): m, Σw, Σw y_o (2), Σw D_d (3), Σw y_o D_d (2x3)
    float m[QB][2], acc[QB][2][12];
    for (int64_t i = 0; i < nq; ++i)
      for (int p = 0; p < 2; ++p) {
        m[i][p] = NEG;
        for (int k = 0; k < 12; ++k) acc[i][p][k] = 0.0f;
      }
    alignas(64) float buf[NB];
    auto visit = [&](int64_t i, int64_t p, int64_t self, int64_t k) {
      const int64_t j0 = k * NB, nb = std::min(NB, n - j0);
      const float *bx0 = x0 + j0, *bx1 = x1 + j0, *bx2 = x2 + j0;
      const float q0 = x0[self], q1 = x1[self], q2 = x2[self];
      const float* sp = se + p * 3;
      float bm;
      if (self >= j0 && self < j0 + nb) {
        block_logits(bx0, bx1, bx2, nb, q0, q1, q2, sp[0], sp[1], sp[2], buf);
        buf[self - j0] = NEG;
        bm = NEG;
#pragma omp simd reduction(max : bm)
        for (int64_t j = 0; j < nb; ++j) bm = bm > buf[j] ? bm : buf[j];
      } else {
        bm = block_logits(bx0, bx1, bx2, nb, q0, q1, q2, sp[0], sp[1], sp[2], buf);
      }
      if (bm <= 0.5f * NEG) return;  // only the masked self row in this block
      float* A = acc[i][p];
      if (bm > m[i][p]) {
        float f = std::exp(std::max(m[i][p] - bm, -200.0f));
        if (m[i][p] - bm < CUT) f = 0.0f;
        for (int k2 = 0; k2 < 12; ++k2) A[k2] *= f;
        m[i][p] = bm;
      }
      const float mm = m[i][p];
      if (P == 1) {
        const float *ya = y0 + j0, *yb = y1 + j0;
        float sz = 0, sa = 0, sb = 0, d0s = 0, d1s = 0, d2s = 0;
        float a0 = 0, a1 = 0, a2 = 0, b0 = 0, b1 = 0, b2 = 0;
        for (int64_t j = 0; j < nb; ++j) {
          float u = buf[j] - mm;
          float w = exp_neg(std::max(u, CUT));
          w = u < CUT ? 0.0f : w;
          float e0 = q0 - bx0[j], e1 = q1 - bx1[j], e2 = q2 - bx2[j];
          float D0 = e0 * e0, D1 = e1 * e1, D2 = e2 * e2;
          float wa = w * ya[j], wb = w * yb[j];
          sz += w, sa += wa, sb += wb;
          d0s += w * D0, d1s += w * D1, d2s += w * D2;
          a0 += wa * D0, a1 += wa * D1, a2 += wa * D2;
          b0 += wb * D0, b1 += wb * D1, b2 += wb * D2;
        }
        A[0] += sz, A[1] += sa, A[2] += sb, A[3] += d0s, A[4] += d1s, A[5] += d2s;
        A[6] += a0, A[7] += a1, A[8] += a2, A[9] += b0, A[10] += b1, A[11] += b2;
      } else {
        const float* ya = y0 + p * N + j0;
        float sz = 0, sa = 0, d0s = 0, d1s = 0, d2s = 0, a0 = 0, a1 = 0, a2 = 0;
        for (int64_t j = 0; j < nb; ++j) {
          float u = buf[j] - mm;
          float w = exp_neg(std::max(u, CUT));
          w = u < CUT ? 0.0f : w;
          float e0 = q0 - bx0[j], e1 = q1 - bx1[j], e2 = q2 - bx2[j];
          float D0 = e0 * e0, D1 = e1 * e1, D2 = e2 * e2;
          float wa = w * ya[j];
          sz += w, sa += wa;
          d0s += w * D0, d1s += w * D1, d2s += w * D2;
          a0 += wa * D0, a1 += wa * D1, a2 += wa * D2;
        }
        A[0] += sz, A[1] += sa, A[3] += d0s, A[4] += d1s, A[5] += d2s;
        A[6] += a0, A[7] += a1, A[8] += a2;
      }
    };
    auto wanted = [&](int64_t p) { return active == nullptr || active[e * P + p] != 0; };
    // first the row's own block (its box holds the query, so its bound is the best), then the rest
    for (int64_t i = 0; i < nq; ++i) {
      const int64_t self = qidx[e * M + r0 + i];
      if (self < 0 || self >= n) continue;
      for (int64_t p = 0; p < P; ++p)
        if (wanted(p)) visit(i, p, self, self / NB);
    }
    for (int64_t k = 0; k < nblk; ++k) {
      for (int64_t i = 0; i < nq; ++i) {
        const int64_t self = qidx[e * M + r0 + i];
        if (self < 0 || self >= n || k == self / NB) continue;
        const float qv[3] = {x0[self], x1[self], x2[self]};
        for (int64_t p = 0; p < P; ++p) {
          if (!wanted(p) || box_bound(bx + k * 6, qv, se + p * 3) - m[i][p] < CUT) continue;
          visit(i, p, self, k);
        }
      }
    }
    for (int64_t i = 0; i < nq; ++i) {
      float* yh = yhat + (e * M + r0 + i) * 2;
      float* J = jac + (e * M + r0 + i) * 6;
      for (int k = 0; k < 6; ++k) J[k] = 0.0f;
      yh[0] = yh[1] = 0.0f;
      for (int64_t o = 0; o < 2; ++o) {
        const int64_t p = P == 2 ? o : 0;
        const float* A = acc[i][p];
        if (!(A[0] > 0.0f)) continue;
        const float inv = 1.0f / A[0];
        // for P == 2 the output's moments sit in the "a" slots of its own p
        const float sy = (P == 2 ? A[1] : A[1 + o]) * inv;
        const float* yd = A + (P == 2 ? 6 : 6 + 3 * o);
        yh[o] = sy;
        const float* sp = se + p * 3;
        for (int d = 0; d < 3; ++d) J[o * 3 + d] = -sp[d] * (yd[d] * inv - sy * A[3 + d] * inv);
      }
    }
  });
  return 0;
}

}  // extern "C"
"""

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
        _log.warning("no C++ compiler found; KernelRegressor uses its pure-torch path")
        return False
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        src = Path(tmp) / "kernel.cpp"
        src.write_text(SOURCE)
        lib = Path(tmp) / out.name
        for flags in _FLAG_SETS:
            cmd = [cxx, *flags, "-std=c++17", "-shared", "-fPIC", "-pthread", str(src), "-o", str(lib)]
            res = subprocess.run(cmd, check=False, capture_output=True, text=True)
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


def sorted_layout(x: torch.Tensor, y: torch.Tensor, lengths: torch.Tensor, dim: torch.Tensor) -> Layout:
    """Sort each experiment's valid rows (``x [E, N, 3]``, ``y [E, N, 2]``, first ``lengths[e]``) by ``x[..., dim]``."""
    e, n, _ = x.shape
    key = x.gather(2, dim.view(e, 1, 1).expand(e, n, 1)).squeeze(-1)
    key = key.masked_fill(torch.arange(n)[None, :] >= lengths[:, None], float("inf"))
    perm = torch.argsort(key, dim=1, stable=True)
    xs = x.gather(1, perm[..., None].expand_as(x))
    ys = y.gather(1, perm[..., None].expand_as(y))
    rank = torch.empty_like(perm).scatter_(1, perm, torch.arange(n).expand(e, n).contiguous())
    return Layout(dim, _c(xs.transpose(1, 2), torch.float32), _c(ys.transpose(1, 2), torch.float32), rank)


def _threads(requested: int, work: int) -> int:
    # below ~1 M kernel pairs a call takes about a millisecond: a second thread's start-up and join
    # cost more than it saves, and on a loaded machine the join waits for a descheduled thread
    return 1 if work < (1 << 20) else max(1, requested)


def _c(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return t.detach().to(dtype).contiguous()


def nw_predict(
    q: torch.Tensor, xt: torch.Tensor, yt: torch.Tensor, lengths: torch.Tensor, s: torch.Tensor, *, threads: int
) -> torch.Tensor:
    """``q [E, B, 3]``, centres ``xt [E, 3, N]``, ``yt [E, 2, N]``, ``lengths [E]``, ``s [E, P, 3]`` -> ``[E, B, 2]``."""
    lib = library()
    assert lib is not None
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
    lib = library()
    assert lib is not None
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
