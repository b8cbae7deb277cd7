// Fused, blocked, online-softmax Nadaraya-Watson kernels for KernelRegressor (CPU): prediction
// (float32; with its derivatives in q and log s, float32 / float64) and the leave-one-out terms
// (float32; with the Hessian in log s and the loss sums, float32 / float64).
//
// Built on first use by _kernel_native.py (g++ -O3 -march=native, plain C ABI, called through
// ctypes); without a compiler _kernel_numba.py compiles the same algorithm with numba, and
// _kernel_torch.py is the dense reference both are tested against.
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

namespace {

// exp(x) for x in [CUT, 0] in double (~1e-15 relative; degree-12 Taylor on |r| <= ln2/2); branch-free.
static inline double exp_neg_d(double x) {
  double n = std::floor(x * 1.4426950408889634 + 0.5);
  double r = x - n * 0.6931471803691238 - n * 1.9082149292705877e-10;
  double p = 2.08767569878681e-09;  // 1/12!
  p = p * r + 2.505210838544172e-08;
  p = p * r + 2.755731922398589e-07;
  p = p * r + 2.755731922398589e-06;
  p = p * r + 2.48015873015873e-05;
  p = p * r + 1.984126984126984e-04;
  p = p * r + 1.388888888888889e-03;
  p = p * r + 8.333333333333333e-03;
  p = p * r + 4.166666666666666e-02;
  p = p * r + 1.666666666666667e-01;
  p = p * r + 0.5;
  p = p * r + 1.0;
  p = p * r + 1.0;
  int64_t bits = (static_cast<int64_t>(n) + 1023) << 52;
  double scale;
  std::memcpy(&scale, &bits, sizeof(double));
  return p * scale;
}
static inline float expn(float x) { return exp_neg(x); }
static inline double expn(double x) { return exp_neg_d(x); }

constexpr int PA[6] = {0, 0, 0, 1, 1, 2};  // input pairs (a, b), a <= b, of the 3x3 Hessian
constexpr int PB[6] = {0, 1, 2, 1, 2, 2};

// out[d] += Σ_j v_j D_dj; with hess also out[3 + k] += Σ_j v_j D_{PA[k]} D_{PB[k]} (one fused pass)
template <class T>
static inline void moments(const T* __restrict__ v, const T* __restrict__ Da, const T* __restrict__ Db,
                           const T* __restrict__ Dc, int64_t nb, bool hess, T* __restrict__ out) {
  T m0 = 0, m1 = 0, m2 = 0;
  if (!hess) {
#pragma omp simd reduction(+ : m0, m1, m2)
    for (int64_t j = 0; j < nb; ++j) m0 += v[j] * Da[j], m1 += v[j] * Db[j], m2 += v[j] * Dc[j];
    out[0] += m0, out[1] += m1, out[2] += m2;
    return;
  }
  T h0 = 0, h1 = 0, h2 = 0, h3 = 0, h4 = 0, h5 = 0;
#pragma omp simd reduction(+ : m0, m1, m2, h0, h1, h2, h3, h4, h5)
  for (int64_t j = 0; j < nb; ++j) {
    const T a = v[j] * Da[j], b = v[j] * Db[j], c = v[j] * Dc[j];
    m0 += a, m1 += b, m2 += c;
    h0 += a * Da[j], h1 += a * Db[j], h2 += a * Dc[j], h3 += b * Db[j], h4 += b * Dc[j], h5 += c * Dc[j];
  }
  out[0] += m0, out[1] += m1, out[2] += m2;
  out[3] += h0, out[4] += h1, out[5] += h2, out[6] += h3, out[7] += h4, out[8] += h5;
}

// Leave-one-out yhat [E, M, 2], d yhat / d log s jac [E, M, 2, 3] and, when hess is not null, the
// second derivatives hess [E, M, 2, 6] (pairs PA/PB) for rows qidx, in T (float or double). With
// a_d = -s_d D_d the logit's derivative, J_d = Cov_w(y, a_d) and
// H_de = E_w[(y - ȳ)(a_d - ā_d)(a_e - ā_e)] + δ_de J_d (the weights are a softmax of a linear function
// of log s, so its derivatives are moments). Moments are raw, shifted by the query row's own y.
template <class T>
void loo_hess(int64_t E, int64_t M, int64_t N, int64_t P, const int64_t* qidx, const T* xt, const T* yt,
              const int64_t* len, const T* s, const uint8_t* active, T* yhat, T* jac, T* hess, double* sums,
              int nthreads) {
  const int64_t qblocks = (M + QB - 1) / QB;
  // per-task partial sums of the loss terms, added up in task order afterwards (deterministic)
  std::vector<double> part(sums != nullptr ? static_cast<size_t>(E * qblocks * P * 10) : 0, 0.0);
  const int64_t nbmax = (N + NB - 1) / NB;
  // block boxes in float (pruning bound only)
  std::vector<float> xf(static_cast<size_t>(E * 3 * N));
  for (int64_t k = 0; k < E * 3 * N; ++k) xf[k] = static_cast<float>(xt[k]);
  const std::vector<float> boxes = block_boxes(E, N, xf.data(), len, nbmax);
  const bool want_h = hess != nullptr;
  run_tasks(E * qblocks, nthreads, [&](int64_t task) {
    const int64_t e = task / qblocks, r0 = (task % qblocks) * QB, nq = std::min(QB, M - r0);
    const int64_t n = len[e], nblk = (n + NB - 1) / NB;
    const T* x0 = xt + e * 3 * N;
    const T* x1 = x0 + N;
    const T* x2 = x1 + N;
    const T* y0 = yt + e * 2 * N;
    const T* se = s + e * P * 3;
    const float* bx = boxes.data() + e * nbmax * 6;
    // per (row, p): m; A[0] Σw, A[1+d] ΣwD_d, A[4+k] ΣwD_aD_b, per output o (b = 10 + 10 o):
    // A[b] Σwy, A[b+1+d] ΣwyD_d, A[b+4+k] ΣwyD_aD_b   (y shifted by the query row's y)
    T m[QB][2], acc[QB][2][30];
    for (int64_t i = 0; i < nq; ++i)
      for (int p = 0; p < 2; ++p) {
        m[i][p] = static_cast<T>(NEG);
        for (int k = 0; k < 30; ++k) acc[i][p][k] = 0;
      }
    alignas(64) T buf[NB], w[NB], D[3][NB], wy[NB];
    const int nout = P == 1 ? 2 : 1;
    auto visit = [&](int64_t i, int64_t p, int64_t self, int64_t k) {
      const int64_t j0 = k * NB, nb = std::min(NB, n - j0);
      const T *bx0 = x0 + j0, *bx1 = x1 + j0, *bx2 = x2 + j0;
      const T q0 = x0[self], q1 = x1[self], q2 = x2[self];
      const T* sp = se + p * 3;
      const T s0 = sp[0], s1 = sp[1], s2 = sp[2];
      T* __restrict__ lb = buf;
      T* __restrict__ wb = w;
      T* __restrict__ Da = D[0];
      T* __restrict__ Db = D[1];
      T* __restrict__ Dc = D[2];
      T bm = static_cast<T>(NEG);
#pragma omp simd reduction(max : bm)
      for (int64_t j = 0; j < nb; ++j) {
        T d0 = q0 - bx0[j], d1 = q1 - bx1[j], d2 = q2 - bx2[j];
        T e0 = d0 * d0, e1 = d1 * d1, e2 = d2 * d2;
        Da[j] = e0, Db[j] = e1, Dc[j] = e2;
        T l = -(s0 * e0 + s1 * e1 + s2 * e2);
        lb[j] = l;
        bm = bm > l ? bm : l;
      }
      if (self >= j0 && self < j0 + nb) {
        lb[self - j0] = static_cast<T>(NEG);
        bm = static_cast<T>(NEG);
#pragma omp simd reduction(max : bm)
        for (int64_t j = 0; j < nb; ++j) bm = bm > lb[j] ? bm : lb[j];
      }
      if (bm <= static_cast<T>(0.5f * NEG)) return;
      T* A = acc[i][p];
      if (bm > m[i][p]) {
        T f = std::exp(std::max(m[i][p] - bm, static_cast<T>(-200)));
        if (m[i][p] - bm < static_cast<T>(CUT)) f = 0;
        for (int k2 = 0; k2 < 30; ++k2) A[k2] *= f;
        m[i][p] = bm;
      }
      const T mm = m[i][p];
      const T cut = static_cast<T>(CUT);
      T z = 0;
#pragma omp simd reduction(+ : z)
      for (int64_t j = 0; j < nb; ++j) {
        T u = lb[j] - mm;
        T v = expn(std::max(u, cut));
        v = u < cut ? T(0) : v;
        wb[j] = v;
        z += v;
      }
      A[0] += z;
      moments(wb, Da, Db, Dc, nb, want_h, A + 1);
      for (int o = 0; o < nout; ++o) {
        const int64_t oc = P == 1 ? o : p;  // the output column
        const T* yo = y0 + oc * N + j0;
        const T yq = y0[oc * N + self];
        T sy = 0;
        T* __restrict__ wyb = wy;
#pragma omp simd reduction(+ : sy)
        for (int64_t j = 0; j < nb; ++j) {
          T v = wb[j] * (yo[j] - yq);
          wyb[j] = v;
          sy += v;
        }
        T* B = A + 10 + 10 * o;
        B[0] += sy;
        moments(wyb, Da, Db, Dc, nb, want_h, B + 1);
      }
    };
    auto wanted = [&](int64_t p) { return active == nullptr || active[e * P + p] != 0; };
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
        const float qv[3] = {static_cast<float>(x0[self]), static_cast<float>(x1[self]),
                             static_cast<float>(x2[self])};
        for (int64_t p = 0; p < P; ++p) {
          const float spf[3] = {static_cast<float>(se[p * 3]), static_cast<float>(se[p * 3 + 1]),
                                static_cast<float>(se[p * 3 + 2])};
          // margin: the bound is evaluated in float; keep blocks within 1 of the cut
          if (!wanted(p) || box_bound(bx + k * 6, qv, spf) - static_cast<float>(m[i][p]) < CUT - 1.0f) continue;
          visit(i, p, self, k);
        }
      }
    }
    double* ps = sums != nullptr ? part.data() + task * P * 10 : nullptr;
    for (int64_t i = 0; i < nq; ++i) {
      const int64_t row = e * M + r0 + i;
      const int64_t self = qidx[row];
      T* yh = yhat + row * 2;
      T* J = jac + row * 6;
      T* H = want_h ? hess + row * 12 : nullptr;
      for (int k = 0; k < 6; ++k) J[k] = 0;
      if (H)
        for (int k = 0; k < 12; ++k) H[k] = 0;
      yh[0] = yh[1] = 0;
      if (self < 0 || self >= n) continue;
      for (int64_t o = 0; o < 2; ++o) {
        const int64_t p = P == 2 ? o : 0;
        const T* A = acc[i][p];
        if (!(A[0] > 0)) continue;
        const T inv = T(1) / A[0];
        const T* B = A + 10 + 10 * (P == 2 ? 0 : o);
        const T ey = B[0] * inv;
        yh[o] = y0[o * N + self] + ey;
        const T* sp = se + p * 3;
        T ed[3], eyd[3];
        for (int d = 0; d < 3; ++d) {
          ed[d] = A[1 + d] * inv, eyd[d] = B[1 + d] * inv;
          J[o * 3 + d] = -sp[d] * (eyd[d] - ey * ed[d]);
        }
        if (H)
          for (int kk = 0; kk < 6; ++kk) {
            const int a = PA[kk], b = PB[kk];
            const T c3 = B[4 + kk] * inv - ed[b] * eyd[a] - ed[a] * eyd[b] - ey * A[4 + kk] * inv +
                         2 * ey * ed[a] * ed[b];
            H[o * 6 + kk] = sp[a] * sp[b] * c3 + (a == b ? J[o * 3 + a] : T(0));
          }
        if (ps != nullptr) {  // residual r = yhat - y_self = ey: Σ r², Σ r J, Σ (J Jᵀ + r H)
          double* q = ps + p * 10;
          const double r = ey;
          q[0] += r * r;
          for (int d = 0; d < 3; ++d) q[1 + d] += r * J[o * 3 + d];
          if (H)
            for (int kk = 0; kk < 6; ++kk)
              q[4 + kk] += double(J[o * 3 + PA[kk]]) * J[o * 3 + PB[kk]] + r * H[o * 6 + kk];
        }
      }
    }
  });
  if (sums != nullptr) {
    for (int64_t k = 0; k < E * P * 10; ++k) sums[k] = 0.0;
    for (int64_t task = 0; task < E * qblocks; ++task) {
      const int64_t e = task / qblocks;
      for (int64_t k = 0; k < P * 10; ++k) sums[e * P * 10 + k] += part[task * P * 10 + k];
    }
  }
}

}  // namespace

extern "C" {

int aopi_nw_loo_hess_f32(int64_t E, int64_t M, int64_t N, int64_t P, const int64_t* qidx, const float* xt,
                         const float* yt, const int64_t* len, const float* s, const uint8_t* active, float* yhat,
                         float* jac, float* hess, double* sums, int nthreads) {
  loo_hess<float>(E, M, N, P, qidx, xt, yt, len, s, active, yhat, jac, hess, sums, nthreads);
  return 0;
}

int aopi_nw_loo_hess_f64(int64_t E, int64_t M, int64_t N, int64_t P, const int64_t* qidx, const double* xt,
                         const double* yt, const int64_t* len, const double* s, const uint8_t* active,
                         double* yhat, double* jac, double* hess, double* sums, int nthreads) {
  loo_hess<double>(E, M, N, P, qidx, xt, yt, len, s, active, yhat, jac, hess, sums, nthreads);
  return 0;
}

}  // extern "C"

namespace {

// Prediction and its first derivatives for arbitrary queries q [E, B, 3], in T (float or double):
// out [E, B, 2], dq [E, B, 2, 3] = d out_o / d q_d and dls [E, B, 2, 3] = d out_o / d log s_d (for
// P = 2, output o's derivative in its own s[o]). With Δ_d = q_d - x_jd and D_d = Δ_d²:
// dq = -2 s_d Cov_w(y_o, Δ_d), dls = -s_d Cov_w(y_o, D_d); the moments accumulate in the same
// online-softmax pass (blocks pruned as in aopi_nw_predict, with a margin of 1 for the float bound).
template <class T>
void predict_jac(int64_t E, int64_t B, int64_t N, int64_t P, const T* q, const T* xt, const T* yt,
                 const int64_t* len, const T* s, T* out, T* dq, T* dls, int nthreads) {
  const int64_t qblocks = (B + QB - 1) / QB;
  const int64_t nbmax = (N + NB - 1) / NB;
  std::vector<float> xf(static_cast<size_t>(E * 3 * N));
  for (int64_t k = 0; k < E * 3 * N; ++k) xf[k] = static_cast<float>(xt[k]);
  const std::vector<float> boxes = block_boxes(E, N, xf.data(), len, nbmax);
  const int nout = P == 1 ? 2 : 1;
  run_tasks(E * qblocks, nthreads, [&](int64_t task) {
    const int64_t e = task / qblocks, b0 = (task % qblocks) * QB, nq = std::min(QB, B - b0);
    const int64_t n = len[e], nblk = (n + NB - 1) / NB;
    const T* x0 = xt + e * 3 * N;
    const T* x1 = x0 + N;
    const T* x2 = x1 + N;
    const T* y0 = yt + e * 2 * N;
    const T* se = s + e * P * 3;
    const float* bx = boxes.data() + e * nbmax * 6;
    // per (query, p): A[0] Σw, A[1+d] ΣwΔ_d, A[4+d] ΣwD_d; per output (c = 7 + 7 o): A[c] Σwy,
    // A[c+1+d] ΣwyΔ_d, A[c+4+d] ΣwyD_d
    T m[QB][2], acc[QB][2][21];
    int64_t first[QB][2];
    alignas(64) T buf[NB], w[NB];
    auto visit = [&](int64_t i, int64_t p, int64_t k) {
      const int64_t j0 = k * NB, nb = std::min(NB, n - j0);
      const T* qi = q + (e * B + b0 + i) * 3;
      const T q0 = qi[0], q1 = qi[1], q2 = qi[2];
      const T* sp = se + p * 3;
      const T s0 = sp[0], s1 = sp[1], s2 = sp[2];
      const T *bx0 = x0 + j0, *bx1 = x1 + j0, *bx2 = x2 + j0;
      T* __restrict__ lb = buf;
      T* __restrict__ wb = w;
      T bm = static_cast<T>(NEG);
#pragma omp simd reduction(max : bm)
      for (int64_t j = 0; j < nb; ++j) {
        T d0 = q0 - bx0[j], d1 = q1 - bx1[j], d2 = q2 - bx2[j];
        T l = -(s0 * d0 * d0 + s1 * d1 * d1 + s2 * d2 * d2);
        lb[j] = l;
        bm = bm > l ? bm : l;
      }
      T* A = acc[i][p];
      if (bm > m[i][p]) {
        T f = std::exp(std::max(m[i][p] - bm, static_cast<T>(-200)));
        if (m[i][p] - bm < static_cast<T>(CUT)) f = 0;
        for (int k2 = 0; k2 < 21; ++k2) A[k2] *= f;
        m[i][p] = bm;
      }
      const T mm = m[i][p];
      const T cut = static_cast<T>(CUT);
      T z = 0, a0 = 0, a1 = 0, a2 = 0, c0 = 0, c1 = 0, c2 = 0;
#pragma omp simd reduction(+ : z, a0, a1, a2, c0, c1, c2)
      for (int64_t j = 0; j < nb; ++j) {
        T u = lb[j] - mm;
        T v = expn(std::max(u, cut));
        v = u < cut ? T(0) : v;
        wb[j] = v;
        T d0 = q0 - bx0[j], d1 = q1 - bx1[j], d2 = q2 - bx2[j];
        z += v, a0 += v * d0, a1 += v * d1, a2 += v * d2;
        c0 += v * d0 * d0, c1 += v * d1 * d1, c2 += v * d2 * d2;
      }
      A[0] += z, A[1] += a0, A[2] += a1, A[3] += a2, A[4] += c0, A[5] += c1, A[6] += c2;
      for (int o = 0; o < nout; ++o) {
        const T* yo = y0 + (P == 1 ? o : p) * N + j0;
        T sy = 0, e0 = 0, e1 = 0, e2 = 0, f0 = 0, f1 = 0, f2 = 0;
#pragma omp simd reduction(+ : sy, e0, e1, e2, f0, f1, f2)
        for (int64_t j = 0; j < nb; ++j) {
          T v = wb[j] * yo[j];
          T d0 = q0 - bx0[j], d1 = q1 - bx1[j], d2 = q2 - bx2[j];
          sy += v, e0 += v * d0, e1 += v * d1, e2 += v * d2;
          f0 += v * d0 * d0, f1 += v * d1 * d1, f2 += v * d2 * d2;
        }
        T* C = A + 7 + 7 * o;
        C[0] += sy, C[1] += e0, C[2] += e1, C[3] += e2, C[4] += f0, C[5] += f1, C[6] += f2;
      }
    };
    for (int64_t i = 0; i < nq; ++i) {
      const T* qi = q + (e * B + b0 + i) * 3;
      const float qv[3] = {static_cast<float>(qi[0]), static_cast<float>(qi[1]), static_cast<float>(qi[2])};
      for (int64_t p = 0; p < 2; ++p) {
        m[i][p] = static_cast<T>(NEG), first[i][p] = -1;
        for (int k = 0; k < 21; ++k) acc[i][p][k] = 0;
        if (p >= P || nblk == 0) continue;
        const float spf[3] = {static_cast<float>(se[p * 3]), static_cast<float>(se[p * 3 + 1]),
                              static_cast<float>(se[p * 3 + 2])};
        float best = NEG;
        for (int64_t k = 0; k < nblk; ++k) {
          float ub = box_bound(bx + k * 6, qv, spf);
          if (ub > best) best = ub, first[i][p] = k;
        }
        visit(i, p, first[i][p]);
      }
    }
    for (int64_t k = 0; k < nblk; ++k) {
      for (int64_t i = 0; i < nq; ++i) {
        const T* qi = q + (e * B + b0 + i) * 3;
        const float qv[3] = {static_cast<float>(qi[0]), static_cast<float>(qi[1]), static_cast<float>(qi[2])};
        for (int64_t p = 0; p < P; ++p) {
          const float spf[3] = {static_cast<float>(se[p * 3]), static_cast<float>(se[p * 3 + 1]),
                                static_cast<float>(se[p * 3 + 2])};
          if (k == first[i][p] || box_bound(bx + k * 6, qv, spf) - static_cast<float>(m[i][p]) < CUT - 1.0f) continue;
          visit(i, p, k);
        }
      }
    }
    for (int64_t i = 0; i < nq; ++i) {
      const int64_t row = e * B + b0 + i;
      for (int64_t o = 0; o < 2; ++o) {
        const int64_t p = P == 2 ? o : 0;
        const T* A = acc[i][p];
        const T* C = A + 7 + 7 * (P == 2 ? 0 : o);
        T* dqo = dq + (row * 2 + o) * 3;
        T* dlo = dls + (row * 2 + o) * 3;
        out[row * 2 + o] = 0;
        for (int d = 0; d < 3; ++d) dqo[d] = 0, dlo[d] = 0;
        if (!(A[0] > 0)) continue;
        const T inv = T(1) / A[0];
        const T ey = C[0] * inv;
        out[row * 2 + o] = ey;
        const T* sp = se + p * 3;
        for (int d = 0; d < 3; ++d) {
          dqo[d] = -2 * sp[d] * (C[1 + d] * inv - ey * A[1 + d] * inv);
          dlo[d] = -sp[d] * (C[4 + d] * inv - ey * A[4 + d] * inv);
        }
      }
    }
  });
}

}  // namespace

extern "C" {

int aopi_nw_predict_jac_f32(int64_t E, int64_t B, int64_t N, int64_t P, const float* q, const float* xt,
                            const float* yt, const int64_t* len, const float* s, float* out, float* dq, float* dls,
                            int nthreads) {
  predict_jac<float>(E, B, N, P, q, xt, yt, len, s, out, dq, dls, nthreads);
  return 0;
}

int aopi_nw_predict_jac_f64(int64_t E, int64_t B, int64_t N, int64_t P, const double* q, const double* xt,
                            const double* yt, const int64_t* len, const double* s, double* out, double* dq,
                            double* dls, int nthreads) {
  predict_jac<double>(E, B, N, P, q, xt, yt, len, s, out, dq, dls, nthreads);
  return 0;
}

}  // extern "C"
