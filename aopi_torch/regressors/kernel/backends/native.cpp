// Fused, blocked, online-softmax Nadaraya-Watson kernels for KernelRegressor (CPU): prediction
// (float32; with its derivatives in q and log s, float32 / float64) and the leave-one-out terms with
// the Hessian in log s and the loss sums (float32 / float64).
//
// Built on first use by native.py beside it (plain C ABI, called through ctypes); numba_jit.py is
// the same code, operation for operation, compiled by numba; dense.py is the dense float64
// reference both are tested against.
//
// NUMERICAL CONTRACT (docs/numerics.md). Every result is a fixed function of the inputs, the same bits
// for any x86-64 ISA level (x86-64 ... AVX-512), vector width, thread count and for the numba backend:
// - IEEE arithmetic in the written order: built without -ffast-math and with -ffp-contract=off; no
//   fused multiply-add anywhere (the FMA policy is "none": a * b + c is two roundings).
// - Every sum over centres is split into L = 16 lanes: element j of a block goes to lane j % 16, each
//   lane adds in increasing j, and the 16 lanes are combined in one fixed pairwise tree (lane_sum). The
//   compiler may vectorise across the lanes; it never reorders a lane.
// - Block sums join the running accumulators in block visiting order (fixed: the best-bound block
//   first, then increasing block index); loss sums join per query block, then in task order. The
//   coarse group test (below) only skips blocks the block test would skip: it changes no bit.
// - exp is ours (exp_neg, exp_neg_d: a range reduction and a polynomial written out), floor is exact;
//   no libm call depends on the CPU. Maxima are exact in any order (no NaN enters, every zero logit
//   is -0).
//
// Layout: centres are structure-of-arrays, xt [E, 3, N] and yt [E, 2, N]; rows >= len[e] of
// experiment e are padding and never read. s [E, P, 3] is diag(Σ⁻¹); P = 1 (one Σ⁻¹ for both
// outputs) or P = 2 (output o uses s[e, o]). Logits are l_j = -(s_0 D_0 + s_1 D_1 + s_2 D_2) with
// D_d = (q_d - x_jd)² (exact differences, no |q|²+|x|²-2q·x expansion). Weights below exp(-80)
// relative to the running maximum are exactly zero, so no subnormal ever enters the arithmetic.
//
// Pruning: each block of NB centres has a bounding box; a block whose largest possible logit (at
// the box's nearest point) is below the running maximum + CUT - 1 holds only weights that are zero,
// so it is skipped (visiting it would add exact zeros). Each query first visits the block with the
// best bound. Aligned groups of GB blocks have the box of their blocks: a group whose bound fails
// that test is skipped whole (each of its blocks' bounds is no larger, and the running maximum does
// not move while nothing is visited). Callers order the centres in a k-d order (kd_order below,
// layout.py), so the boxes are small in every input.
// The leave-one-out pass also tests the two halves of a block it visits (centres [0, L) and [L, NB), the k-d
// order's last split) and computes only a half that reaches, the same bits (loo_block): the prediction pass does
// not (its per-centre work is too small to pay for the test).
//
// Counters (stats, optional): per call, [0] (query, group) pairs, [1] visited centre pairs, [2] pairs
// whose final weight is non-zero (the exact-pruning floor), [3] box tests, [4] pairs whose final weight
// is non-zero in blocks that were skipped (exact pruning: always 0). [2] and [4] take a second pass over
// the blocks the block test admits at the final maximum, only when counting. Integers: the same whatever
// the thread count.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <thread>
#include <vector>

namespace {

constexpr int64_t NB = 32;       // centres per block (layout.py BLOCK): small boxes, ~10 % per-block overhead
constexpr int64_t GB = 8;        // blocks per group (layout.py GROUP): the coarse box level
constexpr int NSTATS = 5;        // counters per call (see the header)
constexpr int64_t QB = 16;       // query rows per task (they share each centre block)
constexpr int L = 16;            // lanes of every sum over centres
constexpr float NEG = -1e30f;    // "no logit yet" (finite)
constexpr float CUT = -80.0f;    // exp(-80) ≈ 1.8e-35: below it a weight is exactly 0
constexpr float MARGIN = 1.0f;   // the pruning bound is computed in float: keep blocks within 1 of the cut

// the 16 lanes combined in a fixed pairwise tree
template <class T>
static inline T lane_sum(const T* a) {
  T b[8], c[4];
  for (int i = 0; i < 8; ++i) b[i] = a[2 * i] + a[2 * i + 1];
  for (int i = 0; i < 4; ++i) c[i] = b[2 * i] + b[2 * i + 1];
  return (c[0] + c[1]) + (c[2] + c[3]);
}

// exp(x) for x in [CUT, 0] (Cephes expf polynomial; ~1 ulp); branch-free, no FMA.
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

// the weight of logit difference u = l - m <= 0: exp(u), exactly 0 below the cut
template <class T>
static inline T weight(T u) {
  const T cut = static_cast<T>(CUT);
  const T w = expn(std::max(u, cut));
  return u < cut ? T(0) : w;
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

// logits of one query against centres [j0, j0+nb) into lb (and D_d into D when given); the block maximum
template <class T>
static inline T block_logits(const T* __restrict__ x0, const T* __restrict__ x1, const T* __restrict__ x2,
                             int64_t nb, T q0, T q1, T q2, T s0, T s1, T s2, T* __restrict__ lb,
                             T* __restrict__ Da, T* __restrict__ Db, T* __restrict__ Dc) {
  T bm = static_cast<T>(NEG);
  if (Da != nullptr) {
#pragma omp simd reduction(max : bm)
    for (int64_t j = 0; j < nb; ++j) {
      const T d0 = q0 - x0[j], d1 = q1 - x1[j], d2 = q2 - x2[j];
      const T e0 = d0 * d0, e1 = d1 * d1, e2 = d2 * d2;
      Da[j] = e0, Db[j] = e1, Dc[j] = e2;
      const T l = -(s0 * e0 + s1 * e1 + s2 * e2);
      lb[j] = l;
      bm = bm > l ? bm : l;
    }
  } else {
#pragma omp simd reduction(max : bm)
    for (int64_t j = 0; j < nb; ++j) {
      const T d0 = q0 - x0[j], d1 = q1 - x1[j], d2 = q2 - x2[j];
      const T l = -(s0 * (d0 * d0) + s1 * (d1 * d1) + s2 * (d2 * d2));
      lb[j] = l;
      bm = bm > l ? bm : l;
    }
  }
  return bm;
}

// a new running maximum bm: the accumulators scale by exp(m_old - bm) (0 below the cut)
template <class T>
static inline void rescale(T* A, int na, T m_old, T bm) {
  const T f = weight<T>(m_old - bm);
  for (int k = 0; k < na; ++k) A[k] *= f;
}

// per-block bounding boxes: out[(e * nbmax + k) * 6 + 2d + {0, 1}] = min, max of input d (in float); and, where
// halves is given, in (*halves)[(e * nbmax + k) * 12 + 6 h + ...] the boxes of the block's halves h = 0 (centres
// [0, L)) and 1 ([L, nb); a block of nb <= L centres has none: its entry repeats half 0's), the block's box their union
template <class T>
static std::vector<float> block_boxes(int64_t E, int64_t N, const T* xt, const int64_t* len, int64_t nbmax,
                                      std::vector<float>* halves) {
  std::vector<float> out(static_cast<size_t>(E * nbmax * 6), 0.0f);
  float none[12];
  if (halves != nullptr) halves->assign(static_cast<size_t>(E * nbmax * 12), 0.0f);
  for (int64_t e = 0; e < E; ++e) {
    const int64_t n = len[e];
    for (int64_t k = 0; k * NB < n; ++k) {
      const int64_t j0 = k * NB, j1 = std::min(n, j0 + NB), jm = std::min(j1, j0 + L);
      float* box = out.data() + (e * nbmax + k) * 6;
      float* hb = halves != nullptr ? halves->data() + (e * nbmax + k) * 12 : none;
      for (int d = 0; d < 3; ++d) {
        const T* xd = xt + (e * 3 + d) * N;
        float lo = static_cast<float>(xd[j0]), hi = lo;
        for (int64_t j = j0 + 1; j < jm; ++j) {
          const float v = static_cast<float>(xd[j]);
          lo = std::min(lo, v), hi = std::max(hi, v);
        }
        hb[2 * d] = lo, hb[2 * d + 1] = hi;
        if (jm < j1) {
          float lo1 = static_cast<float>(xd[jm]), hi1 = lo1;
          for (int64_t j = jm + 1; j < j1; ++j) {
            const float v = static_cast<float>(xd[j]);
            lo1 = std::min(lo1, v), hi1 = std::max(hi1, v);
          }
          lo = std::min(lo, lo1), hi = std::max(hi, hi1);
          hb[6 + 2 * d] = lo1, hb[6 + 2 * d + 1] = hi1;
        } else {
          hb[6 + 2 * d] = hb[2 * d], hb[6 + 2 * d + 1] = hb[2 * d + 1];
        }
        box[2 * d] = lo, box[2 * d + 1] = hi;
      }
    }
  }
  return out;
}

// per-group boxes from the block boxes: group g of experiment e covers blocks [g GB, (g + 1) GB)
static std::vector<float> group_boxes(int64_t E, const std::vector<float>& blk, const int64_t* len, int64_t nbmax,
                                      int64_t ngmax) {
  std::vector<float> out(static_cast<size_t>(E * ngmax * 6), 0.0f);
  for (int64_t e = 0; e < E; ++e) {
    const int64_t nblk = (len[e] + NB - 1) / NB;
    for (int64_t g = 0; g * GB < nblk; ++g) {
      float* box = out.data() + (e * ngmax + g) * 6;
      const int64_t k1 = std::min(nblk, (g + 1) * GB);
      for (int64_t k = g * GB; k < k1; ++k) {
        const float* b = blk.data() + (e * nbmax + k) * 6;
        for (int d = 0; d < 3; ++d) {
          box[2 * d] = k == g * GB ? b[2 * d] : std::min(box[2 * d], b[2 * d]);
          box[2 * d + 1] = k == g * GB ? b[2 * d + 1] : std::max(box[2 * d + 1], b[2 * d + 1]);
        }
      }
    }
  }
  return out;
}

// the largest logit any centre in the box can give query q (all in float)
static inline float box_bound(const float* box, float q0, float q1, float q2, float s0, float s1, float s2) {
  const float g0 = std::max(0.0f, std::max(box[0] - q0, q0 - box[1]));
  const float g1 = std::max(0.0f, std::max(box[2] - q1, q1 - box[3]));
  const float g2 = std::max(0.0f, std::max(box[4] - q2, q2 - box[5]));
  return -(s0 * (g0 * g0) + s1 * (g1 * g1) + s2 * (g2 * g2));
}

// whether a block bounded by ub can hold a non-zero weight once the running maximum is m
template <class T>
static inline bool reaches(float ub, T m) {
  return !(ub - static_cast<float>(m) < CUT - MARGIN);
}

// Which part of a visited block a (query, p) pair computes, from the boxes of its halves (hb, block_boxes) at the
// running maximum m: -1 the whole block, 0 or 1 that half only (the other's weights are exact zeros), 2 neither
// (the block's box reached, neither half's does). A block of nb <= L centres has half 0 only. Adds the box tests.
template <class T>
static inline int half_test(const float* hb, int64_t nb, float q0, float q1, float q2, const float* sf, T m,
                            int64_t& tests) {
  const bool r0 = reaches(box_bound(hb, q0, q1, q2, sf[0], sf[1], sf[2]), m);
  if (nb <= L) return ++tests, r0 ? 0 : 2;
  const bool r1 = reaches(box_bound(hb + 6, q0, q1, q2, sf[0], sf[1], sf[2]), m);
  tests += 2;
  return r0 && r1 ? -1 : r0 ? 0 : r1 ? 1 : 2;
}

constexpr int PA[6] = {0, 0, 0, 1, 1, 2};  // input pairs (a, b), a <= b, of the 3x3 Hessian
constexpr int PB[6] = {0, 1, 2, 1, 2, 2};

static_assert(NB == 2 * L, "the fused block passes give lane l the centres l and l + L of a block");
static_assert(L == 16, "the fused block passes and lane_sums write out lane_sum's four rounds");

// t[k] = lane_sum over the lanes of sum k for k < K, from its first round b[k L / 2 + i] = a_2i + a_2i+1 (lanes
// a): lane_sum's other rounds are adjacent-pair sums too and no pair straddles two sums, so each round is one flat
// pass over all of them (the same additions). The lanes are taken without their starting zero (a lane is 0 + v_l +
// v_(l+L), in that order) and that zero is added to the tree's result instead: (0 + a) + b = 0 + (a + b) and
// (0 + a) + (0 + b) = 0 + (a + b) bit for bit (IEEE, no NaN: the zero only turns a -0 into +0, and a sum is -0 only
// when both its terms are), so it is the same value.
template <class T, int K>
static inline void lane_sums(const T* __restrict__ b, T* __restrict__ t) {
  alignas(64) T c[K * 4], d[K * 2];
  for (int i = 0; i < K * 4; ++i) c[i] = b[2 * i] + b[2 * i + 1];
  for (int i = 0; i < K * 2; ++i) d[i] = c[2 * i] + c[2 * i + 1];
  for (int k = 0; k < K; ++k) t[k] = T(0) + (d[2 * k] + d[2 * k + 1]);
}

// logits of one query against W centres (NB: a block, L: a half; x padded past nb) into lb, with NEG for j >= nb
// and j == js (the masked self row), and D_d into D when given; their maximum (NEG when all are masked)
template <class T, bool WITH_D, int W = NB>
static inline T masked_logits(const T* __restrict__ x0, const T* __restrict__ x1, const T* __restrict__ x2,
                              int64_t nb, int64_t js, T q0, T q1, T q2, T s0, T s1, T s2, T* __restrict__ lb,
                              T* __restrict__ Da, T* __restrict__ Db, T* __restrict__ Dc) {
  T bm = static_cast<T>(NEG);
#pragma omp simd reduction(max : bm)
  for (int64_t j = 0; j < W; ++j) {
    const T d0 = q0 - x0[j], d1 = q1 - x1[j], d2 = q2 - x2[j];
    const T e0 = d0 * d0, e1 = d1 * d1, e2 = d2 * d2;
    if (WITH_D) Da[j] = e0, Db[j] = e1, Dc[j] = e2;
    const T l = j < nb && j != js ? -(s0 * e0 + s1 * e1 + s2 * e2) : static_cast<T>(NEG);
    lb[j] = l;
    bm = bm > l ? bm : l;
  }
  return bm;
}

// One visited block of the leave-one-out pass in one pass over its centres: the weights w_j from logits lb and
// running maximum mm and, per u in (w, w (y_a - sa), w (y_b - sb)) (the first NU), the sums of u, u D_d and,
// with H, (u D_a) D_b (pairs PA/PB) join A[10 c + ...]: the terms and lanes of a weight sum, a weighted sum and
// moments each (lane l adds centre l, then l + L); padded centres (lb = NEG) add exact zeros. W = L: one half of a
// block whose other half holds only zero weights (the half test); lane l adds that half's centre l alone. The other
// half's terms are exact zeros, so each lane differs from the whole block's at most in the sign of a zero, and
// lane_sums' final 0 + (tree) gives the same bits (a tree's nonzero partial sums do not depend on zero signs).
template <class T, int NU, bool H, int W = NB>
static inline void loo_block(const T* __restrict__ lb, const T* __restrict__ Da, const T* __restrict__ Db,
                             const T* __restrict__ Dc, const T* __restrict__ ya, const T* __restrict__ yb, T sa,
                             T sb, T mm, T* __restrict__ A) {
  static_assert(W == NB || W == L, "a whole block or one half");
  constexpr bool FULL = W == NB;
  constexpr int KU = H ? 10 : 4, K = NU * KU;
  alignas(64) T part[K * L / 2];
  for (int i = 0; i < L / 2; ++i) {
    // lanes 2i and 2i + 1 (centres j, j + L and o, o + L; a half: j and o), joined: lane_sum's first round
    const int j = 2 * i, jj = FULL ? j + L : j, o = j + 1, oo = FULL ? o + L : o;
    auto put = [&](int k, T v, T vv, T u, T uu) { part[k * L / 2 + i] = FULL ? (v + vv) + (u + uu) : v + u; };
    auto terms = [&](int base, T v, T vv, T u, T uu) {
      const T a = v * Da[j], b = v * Db[j], c = v * Dc[j];
      const T aa = FULL ? vv * Da[jj] : T(0), bb = FULL ? vv * Db[jj] : T(0), cc = FULL ? vv * Dc[jj] : T(0);
      const T e = u * Da[o], f = u * Db[o], g = u * Dc[o];
      const T ee = FULL ? uu * Da[oo] : T(0), ff = FULL ? uu * Db[oo] : T(0), gg = FULL ? uu * Dc[oo] : T(0);
      put(base, v, vv, u, uu), put(base + 1, a, aa, e, ee), put(base + 2, b, bb, f, ff);
      put(base + 3, c, cc, g, gg);
      if (H) {
        put(base + 4, a * Da[j], aa * Da[jj], e * Da[o], ee * Da[oo]);
        put(base + 5, a * Db[j], aa * Db[jj], e * Db[o], ee * Db[oo]);
        put(base + 6, a * Dc[j], aa * Dc[jj], e * Dc[o], ee * Dc[oo]);
        put(base + 7, b * Db[j], bb * Db[jj], f * Db[o], ff * Db[oo]);
        put(base + 8, b * Dc[j], bb * Dc[jj], f * Dc[o], ff * Dc[oo]);
        put(base + 9, c * Dc[j], cc * Dc[jj], g * Dc[o], gg * Dc[oo]);
      }
    };
    const T w = weight<T>(lb[j] - mm), ww = FULL ? weight<T>(lb[jj] - mm) : T(0);
    const T x = weight<T>(lb[o] - mm), xx = FULL ? weight<T>(lb[oo] - mm) : T(0);
    terms(0, w, ww, x, xx);
    if (NU > 1) terms(KU, w * (ya[j] - sa), ww * (ya[jj] - sa), x * (ya[o] - sa), xx * (ya[oo] - sa));
    if (NU > 2) terms(2 * KU, w * (yb[j] - sb), ww * (yb[jj] - sb), x * (yb[o] - sb), xx * (yb[oo] - sb));
  }
  alignas(64) T t[K];
  lane_sums<T, K>(part, t);
  for (int c = 0; c < NU; ++c)
    for (int k = 0; k < KU; ++k) A[10 * c + k] += t[c * KU + k];
}

// One visited block of the prediction pass, likewise: per u in (w, w y_a, w y_b) (the first NU; w (y - 0) with
// JAC), the sums of u and, with JAC, u Δ_d and (u Δ_d) Δ_d (Δ_d = q_d - x_jd) join A[7 c + ...]
template <class T, int NU, bool JAC>
static inline void predict_block(const T* __restrict__ lb, const T* __restrict__ x0, const T* __restrict__ x1,
                                 const T* __restrict__ x2, T q0, T q1, T q2, const T* __restrict__ ya,
                                 const T* __restrict__ yb, T mm, T* __restrict__ A) {
  constexpr int KU = JAC ? 7 : 1, K = NU * KU;
  alignas(64) T part[K * L / 2];
  for (int i = 0; i < L / 2; ++i) {
    const int j = 2 * i, jj = j + L, o = j + 1, oo = o + L;  // lanes 2i and 2i + 1, as in loo_block
    auto put = [&](int k, T v, T vv, T u, T uu) { part[k * L / 2 + i] = (v + vv) + (u + uu); };
    auto terms = [&](int base, T v, T vv, T u, T uu) {
      put(base, v, vv, u, uu);
      if (JAC) {
        const T* xs[3] = {x0, x1, x2};
        const T qs[3] = {q0, q1, q2};
        for (int d = 0; d < 3; ++d) {
          const T dj = qs[d] - xs[d][j], djj = qs[d] - xs[d][jj], dO = qs[d] - xs[d][o], dOO = qs[d] - xs[d][oo];
          const T vd = v * dj, vvd = vv * djj, ud = u * dO, uud = uu * dOO;
          put(base + 1 + d, vd, vvd, ud, uud);
          put(base + 4 + d, vd * dj, vvd * djj, ud * dO, uud * dOO);
        }
      }
    };
    const T w = weight<T>(lb[j] - mm), ww = weight<T>(lb[jj] - mm);
    const T x = weight<T>(lb[o] - mm), xx = weight<T>(lb[oo] - mm);
    terms(0, w, ww, x, xx);
    if (JAC) {
      if (NU > 1) terms(KU, w * (ya[j] - T(0)), ww * (ya[jj] - T(0)), x * (ya[o] - T(0)), xx * (ya[oo] - T(0)));
      if (NU > 2) terms(2 * KU, w * (yb[j] - T(0)), ww * (yb[jj] - T(0)), x * (yb[o] - T(0)), xx * (yb[oo] - T(0)));
    } else {
      if (NU > 1) terms(KU, w * ya[j], ww * ya[jj], x * ya[o], xx * ya[oo]);
      if (NU > 2) terms(2 * KU, w * yb[j], ww * yb[jj], x * yb[o], xx * yb[oo]);
    }
  }
  alignas(64) T t[K];
  lane_sums<T, K>(part, t);
  for (int c = 0; c < NU; ++c)
    for (int k = 0; k < KU; ++k) A[7 * c + k] += t[c * KU + k];
}

// a block cut at nb < NB, padded to NB: x_d with q_d (Δ = 0), y with 0; the pointers are moved to the copies
template <class T>
static inline void pad_block(int64_t nb, T q0, T q1, T q2, const T*& x0, const T*& x1, const T*& x2, const T*& ya,
                             const T*& yb, T (&buf)[5][NB]) {
  const T qs[3] = {q0, q1, q2};
  const T** src[5] = {&x0, &x1, &x2, &ya, &yb};
  for (int r = 0; r < 5; ++r) {
    for (int64_t j = 0; j < NB; ++j) buf[r][j] = j < nb ? (*src[r])[j] : r < 3 ? qs[r] : T(0);
    *src[r] = buf[r];
  }
}

// The walk of a task's (query, group) pairs over an experiment's groups and blocks, after each pair's first block:
// a group's box is tested for the live pairs (nlive of them, counted as tests), then, where some pair can reach it,
// each of its blocks for those pairs (but not a pair's first block, first(p, i)); a pair whose block bound reaches
// its running maximum m visits the block: visit(i, p, k), queries in order, then groups. bounds(box) fills ub with
// every pair's bound of a box. Returns the box tests.
template <class T, class Bounds, class First, class Visit>
static inline int64_t walk_blocks(int64_t ngrp, int64_t nblk, int64_t P, int64_t nq, const float* gx, const float* bx,
                                  const bool (&live)[2][QB], int64_t nlive, const float (&ub)[2][QB],
                                  const T (&m)[2][QB], Bounds&& bounds, First&& first, Visit&& visit) {
  bool gm[2][QB], vis[2][QB];
  int64_t tests = 0;
  for (int64_t g = 0; g < ngrp; ++g) {
    bounds(gx + g * 6);
    tests += nlive;
    bool any = false;
    for (int64_t p = 0; p < P; ++p)
      for (int64_t i = 0; i < QB; ++i) {
        gm[p][i] = live[p][i] && reaches(ub[p][i], m[p][i]);
        any |= gm[p][i];
      }
    if (!any) continue;
    for (int64_t k = g * GB; k < std::min(nblk, (g + 1) * GB); ++k) {
      bounds(bx + k * 6);
      bool hit = false;
      for (int64_t p = 0; p < P; ++p)
        for (int64_t i = 0; i < QB; ++i) {
          const bool tested = gm[p][i] && k != first(p, i);
          tests += tested;
          vis[p][i] = tested && reaches(ub[p][i], m[p][i]);
          hit |= vis[p][i];
        }
      if (!hit) continue;
      for (int64_t i = 0; i < nq; ++i)
        for (int64_t p = 0; p < P; ++p)
          if (vis[p][i]) visit(i, p, k);
    }
  }
  return tests;
}

// Prediction (with_jac = false) or prediction and first derivatives, for queries q [E, B, 3] in T:
// out [E, B, 2], dq [E, B, 2, 3] = d out_o / d q_d and dls [E, B, 2, 3] = d out_o / d log s_d (for
// P = 2, output o's derivative in its own s[o]). With Δ_d = q_d - x_jd and D_d = Δ_d²:
// dq = -2 s_d Cov_w(y_o, Δ_d), dls = -s_d Cov_w(y_o, D_d). An experiment with no centres predicts 0.
// boxes_in / gboxes_in: the experiments' block and group boxes (aopi_nw_boxes) when the caller keeps them, else
// null (built here)
template <class T>
void predict_impl(int64_t E, int64_t B, int64_t N, int64_t P, const T* q, const T* xt, const T* yt,
                  const int64_t* len, const T* s, T* out, T* dq, T* dls, int64_t* stats, int nthreads,
                  const float* boxes_in = nullptr, const float* gboxes_in = nullptr) {
  const bool with_jac = dq != nullptr;
  const int64_t qblocks = (B + QB - 1) / QB;
  const int64_t nbmax = (N + NB - 1) / NB, ngmax = (nbmax + GB - 1) / GB;
  std::vector<float> boxes, gboxes;
  if (boxes_in == nullptr) {
    boxes = block_boxes(E, N, xt, len, nbmax, nullptr);
    gboxes = group_boxes(E, boxes, len, nbmax, ngmax);
    boxes_in = boxes.data(), gboxes_in = gboxes.data();
  }
  std::vector<int64_t> counts(stats != nullptr ? static_cast<size_t>(E * qblocks * NSTATS) : 0, 0);
  run_tasks(E * qblocks, nthreads, [&](int64_t task) {
    const int64_t e = task / qblocks, b0 = (task % qblocks) * QB, nq = std::min(QB, B - b0);
    const int64_t n = len[e], nblk = (n + NB - 1) / NB, ngrp = (nblk + GB - 1) / GB;
    int64_t* cnt = stats != nullptr ? counts.data() + task * NSTATS : nullptr;
    std::vector<uint8_t> seen(cnt != nullptr ? static_cast<size_t>(QB * 2 * nblk) : 0, 0);  // visited blocks
    const T* x0 = xt + e * 3 * N;
    const T* x1 = x0 + N;
    const T* x2 = x1 + N;
    const T* y0 = yt + e * 2 * N;
    const T* se = s + e * P * 3;
    const float* bx = boxes_in + e * nbmax * 6;
    const float* gx = gboxes_in + e * ngmax * 6;
    // per (query, p): A[0] Σw, A[1+d] ΣwΔ_d, A[4+d] ΣwD_d; per output (c = 7 + 7 o): A[c] Σwy,
    // A[c+1+d] ΣwyΔ_d, A[c+4+d] ΣwyD_d
    T m[2][QB], acc[QB][2][21];
    int64_t first[2][QB];
    // per query (padded to QB) in float; ub[p][i]: the bound of the current box for (query, p)
    alignas(64) float qf[3][QB], ub[2][QB];
    float sf[2][3];
    bool act[QB];
    int64_t tests = 0;
    alignas(64) T lb[NB], pad[5][NB];
    for (int64_t p = 0; p < P; ++p)
      for (int d = 0; d < 3; ++d) sf[p][d] = static_cast<float>(se[p * 3 + d]);
    for (int64_t i = 0; i < QB; ++i) {
      act[i] = i < nq;
      for (int d = 0; d < 3; ++d) qf[d][i] = i < nq ? static_cast<float>(q[(e * B + b0 + i) * 3 + d]) : 0.0f;
      for (int64_t p = 0; p < 2; ++p) {
        m[p][i] = static_cast<T>(NEG), first[p][i] = -1;
        for (int k = 0; k < 21; ++k) acc[i][p][k] = 0;
      }
    }
    auto bounds = [&](const float* box) {  // box_bound for every query at once
      const float bb[6] = {box[0], box[1], box[2], box[3], box[4], box[5]};
      for (int64_t p = 0; p < P; ++p)
        for (int64_t i = 0; i < QB; ++i)
          ub[p][i] = box_bound(bb, qf[0][i], qf[1][i], qf[2][i], sf[p][0], sf[p][1], sf[p][2]);
    };
    auto visit = [&](int64_t i, int64_t p, int64_t k) {
      const int64_t j0 = k * NB, nb = std::min(NB, n - j0);
      if (cnt != nullptr) cnt[1] += nb, seen[(i * 2 + p) * nblk + k] = 1;
      const T* qi = q + (e * B + b0 + i) * 3;
      const T q0 = qi[0], q1 = qi[1], q2 = qi[2];
      const T* sp = se + p * 3;
      const T *bx0 = x0 + j0, *bx1 = x1 + j0, *bx2 = x2 + j0;
      const T* ya = y0 + (P == 1 ? 0 : p) * N + j0;
      const T* yb = P == 1 ? ya + N : ya;
      if (nb < NB) pad_block(nb, q0, q1, q2, bx0, bx1, bx2, ya, yb, pad);
      const T bm = masked_logits<T, false>(bx0, bx1, bx2, nb, -1, q0, q1, q2, sp[0], sp[1], sp[2], lb, nullptr,
                                           nullptr, nullptr);
      T* A = acc[i][p];
      if (bm > m[p][i]) {
        rescale(A, 21, m[p][i], bm);
        m[p][i] = bm;
      }
      const T mm = m[p][i];
      if (with_jac) {
        if (P == 1) predict_block<T, 3, true>(lb, bx0, bx1, bx2, q0, q1, q2, ya, yb, mm, A);
        else predict_block<T, 2, true>(lb, bx0, bx1, bx2, q0, q1, q2, ya, yb, mm, A);
      } else {
        if (P == 1) predict_block<T, 3, false>(lb, bx0, bx1, bx2, q0, q1, q2, ya, yb, mm, A);
        else predict_block<T, 2, false>(lb, bx0, bx1, bx2, q0, q1, q2, ya, yb, mm, A);
      }
    };
    // first the block with the best bound (the first of equals); a group whose bound is no better than
    // the best so far holds no better block
    for (int64_t i = 0; i < nq; ++i)
      for (int64_t p = 0; p < P && nblk > 0; ++p) {
        auto bound = [&](const float* box) {
          ++tests;
          return box_bound(box, qf[0][i], qf[1][i], qf[2][i], sf[p][0], sf[p][1], sf[p][2]);
        };
        float best = NEG;
        for (int64_t g = 0; g < ngrp; ++g) {
          if (!(bound(gx + g * 6) > best)) continue;
          for (int64_t k = g * GB; k < std::min(nblk, (g + 1) * GB); ++k) {
            const float u = bound(bx + k * 6);
            if (u > best) best = u, first[p][i] = k;
          }
        }
        if (cnt != nullptr) cnt[0] += 1;
        if (first[p][i] >= 0) visit(i, p, first[p][i]);
      }
    bool live[2][QB];
    for (int64_t p = 0; p < 2; ++p)
      for (int64_t i = 0; i < QB; ++i) live[p][i] = act[i];
    tests += walk_blocks(ngrp, nblk, P, nq, gx, bx, live, nq * P, ub, m, bounds,
                         [&](int64_t p, int64_t i) { return first[p][i]; }, visit);
    if (cnt != nullptr) {  // the exact floor: pairs whose final weight is not zero
      cnt[3] += tests;
      for (int64_t i = 0; i < nq; ++i) {
        const T* qi = q + (e * B + b0 + i) * 3;
        for (int64_t p = 0; p < P; ++p) {
          const T* sp = se + p * 3;
          for (int64_t k = 0; k < nblk; ++k) {
            if (!reaches(box_bound(bx + k * 6, qf[0][i], qf[1][i], qf[2][i], sf[p][0], sf[p][1], sf[p][2]), m[p][i]))
              continue;
            const int64_t j0 = k * NB, nb = std::min(NB, n - j0);
            block_logits<T>(x0 + j0, x1 + j0, x2 + j0, nb, qi[0], qi[1], qi[2], sp[0], sp[1], sp[2], lb, nullptr,
                            nullptr, nullptr);
            int64_t c = 0;
            for (int64_t j = 0; j < nb; ++j) c += !(lb[j] - m[p][i] < static_cast<T>(CUT));
            cnt[seen[(i * 2 + p) * nblk + k] ? 2 : 4] += c;
          }
        }
      }
    }
    for (int64_t i = 0; i < nq; ++i) {
      const int64_t row = e * B + b0 + i;
      for (int64_t o = 0; o < 2; ++o) {
        const int64_t p = P == 2 ? o : 0;
        const T* A = acc[i][p];
        const T* C = A + 7 + 7 * (P == 2 ? 0 : o);
        out[row * 2 + o] = 0;
        if (with_jac) {
          T* dqo = dq + (row * 2 + o) * 3;
          T* dlo = dls + (row * 2 + o) * 3;
          for (int d = 0; d < 3; ++d) dqo[d] = 0, dlo[d] = 0;
        }
        if (!(A[0] > 0)) continue;
        const T inv = T(1) / A[0];
        const T ey = C[0] * inv;
        out[row * 2 + o] = ey;
        if (!with_jac) continue;
        T* dqo = dq + (row * 2 + o) * 3;
        T* dlo = dls + (row * 2 + o) * 3;
        const T* sp = se + p * 3;
        for (int d = 0; d < 3; ++d) {
          dqo[d] = T(-2) * sp[d] * (C[1 + d] * inv - ey * A[1 + d] * inv);
          dlo[d] = -sp[d] * (C[4 + d] * inv - ey * A[4 + d] * inv);
        }
      }
    }
  });
  if (stats != nullptr)
    for (size_t t = 0; t < counts.size(); ++t) stats[t % NSTATS] += counts[t];
}

// Leave-one-out yhat [E, M, 2], d yhat / d log s jac [E, M, 2, 3] and, when hess is not null, the
// second derivatives hess [E, M, 2, 6] (pairs PA/PB) for rows qidx (-1 = unused), in T (float or
// double). With a_d = -s_d D_d the logit's derivative, J_d = Cov_w(y, a_d) and
// H_de = E_w[(y - ȳ)(a_d - ā_d)(a_e - ā_e)] + δ_de J_d (the weights are a softmax of a linear function
// of log s, so its derivatives are moments). Moments are raw, shifted by the query row's own y.
// active [E, P] (or null): groups that are 0 there are skipped (their outputs are 0). sums [E, P, 10]
// (or null): per group, with r = yhat - y_row, Σ r², Σ r J (3), Σ (J Jᵀ + r H) (6), in double: each
// task's rows in order, then the tasks in order.
template <class T>
void loo_impl(int64_t E, int64_t M, int64_t N, int64_t P, const int64_t* qidx, const T* xt, const T* yt,
              const int64_t* len, const T* s, const uint8_t* active, T* yhat, T* jac, T* hess, double* sums,
              int64_t* stats, int nthreads) {
  const int64_t qblocks = (M + QB - 1) / QB;
  std::vector<double> part(sums != nullptr ? static_cast<size_t>(E * qblocks * P * 10) : 0, 0.0);
  const int64_t nbmax = (N + NB - 1) / NB, ngmax = (nbmax + GB - 1) / GB;
  std::vector<float> hboxes;
  const std::vector<float> boxes = block_boxes(E, N, xt, len, nbmax, &hboxes);
  const std::vector<float> gboxes = group_boxes(E, boxes, len, nbmax, ngmax);
  std::vector<int64_t> counts(stats != nullptr ? static_cast<size_t>(E * qblocks * NSTATS) : 0, 0);
  const bool want_h = hess != nullptr || sums != nullptr;
  run_tasks(E * qblocks, nthreads, [&](int64_t task) {
    const int64_t e = task / qblocks, r0 = (task % qblocks) * QB, nq = std::min(QB, M - r0);
    const int64_t n = len[e], nblk = (n + NB - 1) / NB, ngrp = (nblk + GB - 1) / GB;
    int64_t* cnt = stats != nullptr ? counts.data() + task * NSTATS : nullptr;
    std::vector<uint8_t> seen(cnt != nullptr ? static_cast<size_t>(QB * 2 * nblk * 2) : 0, 0);  // visited halves
    const T* x0 = xt + e * 3 * N;
    const T* x1 = x0 + N;
    const T* x2 = x1 + N;
    const T* y0 = yt + e * 2 * N;
    const T* se = s + e * P * 3;
    const float* bx = boxes.data() + e * nbmax * 6;
    const float* hx = hboxes.data() + e * nbmax * 12;
    const float* gx = gboxes.data() + e * ngmax * 6;
    // per (row, p): m; A[0] Σw, A[1+d] ΣwD_d, A[4+k] ΣwD_aD_b, per output o (b = 10 + 10 o):
    // A[b] Σwy, A[b+1+d] ΣwyD_d, A[b+4+k] ΣwyD_aD_b   (y shifted by the query row's y)
    T m[2][QB], acc[QB][2][30];
    for (int64_t i = 0; i < QB; ++i)
      for (int p = 0; p < 2; ++p) {
        m[p][i] = static_cast<T>(NEG);
        for (int k = 0; k < 30; ++k) acc[i][p][k] = 0;
      }
    alignas(64) T lb[NB], D[3][NB], pad[5][NB];
    // per row (padded to QB): the query in float, its own block (-1: an unused row), whether (row, p) is
    // computed; gm: whether the current group can reach (row, p), vis: whether (row, p) visits the current block
    alignas(64) float qf[3][QB], ub[2][QB];
    float sf[2][3];
    int64_t own[QB];
    bool ok[2][QB];
    int64_t tests = 0, nok = 0;
    auto wanted = [&](int64_t p) { return active == nullptr || active[e * P + p] != 0; };
    for (int64_t p = 0; p < P; ++p)
      for (int d = 0; d < 3; ++d) sf[p][d] = static_cast<float>(se[p * 3 + d]);
    for (int64_t i = 0; i < QB; ++i) {
      const int64_t self = i < nq ? qidx[e * M + r0 + i] : -1;
      const bool valid = self >= 0 && self < n;
      own[i] = valid ? self / NB : -1;
      for (int d = 0; d < 3; ++d) qf[d][i] = valid ? static_cast<float>(x0[d * N + self]) : 0.0f;
      for (int p = 0; p < 2; ++p) ok[p][i] = valid && p < P && wanted(p), nok += ok[p][i];
    }
    // ub[p][i]: the bound of one box for every row (box_bound, all rows at once)
    auto bounds = [&](const float* box) {
      const float b[6] = {box[0], box[1], box[2], box[3], box[4], box[5]};
      for (int64_t p = 0; p < P; ++p)
        for (int64_t i = 0; i < QB; ++i)
          ub[p][i] = box_bound(b, qf[0][i], qf[1][i], qf[2][i], sf[p][0], sf[p][1], sf[p][2]);
    };
    auto visit = [&](int64_t i, int64_t p, int64_t self, int64_t k) {
      const int64_t j0 = k * NB, nb = std::min(NB, n - j0);
      const int h = half_test(hx + k * 12, nb, qf[0][i], qf[1][i], qf[2][i], sf[p], m[p][i], tests);
      if (h == 2) return;
      const int64_t off = h == 1 ? L : 0, nv = h < 0 ? nb : std::min<int64_t>(L, nb - off);
      if (cnt != nullptr) {
        cnt[1] += nv;
        if (h != 1) seen[((i * 2 + p) * nblk + k) * 2] = 1;
        if (h != 0) seen[((i * 2 + p) * nblk + k) * 2 + 1] = 1;
      }
      const T *bx0 = x0 + j0, *bx1 = x1 + j0, *bx2 = x2 + j0;
      const T q0 = x0[self], q1 = x1[self], q2 = x2[self];
      const T* sp = se + p * 3;
      const int64_t ca = P == 1 ? 0 : p;  // the output column(s): ca, and 1 when P = 1
      const T* ya = y0 + ca * N + j0;
      const T* yb = P == 1 ? ya + N : ya;
      const T sa = y0[ca * N + self], sb = P == 1 ? y0[N + self] : sa;
      if (nb < NB) pad_block(nb, q0, q1, q2, bx0, bx1, bx2, ya, yb, pad);
      bx0 += off, bx1 += off, bx2 += off, ya += off, yb += off;
      const T bm = h < 0 ? masked_logits<T, true>(bx0, bx1, bx2, nb, self - j0, q0, q1, q2, sp[0], sp[1], sp[2], lb,
                                                  D[0], D[1], D[2])
                         : masked_logits<T, true, L>(bx0, bx1, bx2, nv, self - j0 - off, q0, q1, q2, sp[0], sp[1],
                                                     sp[2], lb, D[0], D[1], D[2]);
      if (bm <= static_cast<T>(0.5f * NEG)) return;  // only the masked self row in this block
      T* A = acc[i][p];
      if (bm > m[p][i]) {
        rescale(A, 30, m[p][i], bm);
        m[p][i] = bm;
      }
      const T mm = m[p][i];
      if (h < 0) {
        if (want_h) {
          if (P == 1) loo_block<T, 3, true>(lb, D[0], D[1], D[2], ya, yb, sa, sb, mm, A);
          else loo_block<T, 2, true>(lb, D[0], D[1], D[2], ya, yb, sa, sb, mm, A);
        } else {
          if (P == 1) loo_block<T, 3, false>(lb, D[0], D[1], D[2], ya, yb, sa, sb, mm, A);
          else loo_block<T, 2, false>(lb, D[0], D[1], D[2], ya, yb, sa, sb, mm, A);
        }
      } else {
        if (want_h) {
          if (P == 1) loo_block<T, 3, true, L>(lb, D[0], D[1], D[2], ya, yb, sa, sb, mm, A);
          else loo_block<T, 2, true, L>(lb, D[0], D[1], D[2], ya, yb, sa, sb, mm, A);
        } else {
          if (P == 1) loo_block<T, 3, false, L>(lb, D[0], D[1], D[2], ya, yb, sa, sb, mm, A);
          else loo_block<T, 2, false, L>(lb, D[0], D[1], D[2], ya, yb, sa, sb, mm, A);
        }
      }
    };
    // first the row's own block (its box holds the query, so its bound is the best), then the rest
    for (int64_t i = 0; i < nq; ++i) {
      const int64_t self = qidx[e * M + r0 + i];
      if (self < 0 || self >= n) continue;
      for (int64_t p = 0; p < P; ++p)
        if (wanted(p)) {
          if (cnt != nullptr) cnt[0] += 1;
          visit(i, p, self, self / NB);
        }
    }
    const int64_t walked = walk_blocks(ngrp, nblk, P, nq, gx, bx, ok, nok, ub, m, bounds,
                                       [&](int64_t, int64_t i) { return own[i]; },
                                       [&](int64_t i, int64_t p, int64_t k) { visit(i, p, qidx[e * M + r0 + i], k); });
    tests += walked;  // (visit counts its half tests into tests too)
    if (cnt != nullptr) {  // the exact floor: pairs whose final weight is not zero (the self row excluded)
      cnt[3] += tests;
      for (int64_t i = 0; i < nq; ++i) {
        const int64_t self = qidx[e * M + r0 + i];
        if (self < 0 || self >= n) continue;
        for (int64_t p = 0; p < P; ++p) {
          if (!wanted(p)) continue;
          const T* sp = se + p * 3;
          for (int64_t k = 0; k < nblk; ++k) {
            if (!reaches(box_bound(bx + k * 6, qf[0][i], qf[1][i], qf[2][i], sf[p][0], sf[p][1], sf[p][2]), m[p][i]))
              continue;
            const int64_t j0 = k * NB, nb = std::min(NB, n - j0);
            block_logits<T>(x0 + j0, x1 + j0, x2 + j0, nb, x0[self], x1[self], x2[self], sp[0], sp[1], sp[2], lb,
                            nullptr, nullptr, nullptr);
            for (int64_t j = 0; j < nb; ++j)
              if (j0 + j != self && !(lb[j] - m[p][i] < static_cast<T>(CUT)))
                cnt[seen[((i * 2 + p) * nblk + k) * 2 + (j >= L)] ? 2 : 4] += 1;
          }
        }
      }
    }
    double* ps = sums != nullptr ? part.data() + task * P * 10 : nullptr;
    for (int64_t i = 0; i < nq; ++i) {
      const int64_t row = e * M + r0 + i;
      const int64_t self = qidx[row];
      T* yh = yhat + row * 2;
      T* J = jac + row * 6;
      T Hrow[12];
      T* H = hess != nullptr ? hess + row * 12 : Hrow;
      for (int k = 0; k < 6; ++k) J[k] = 0;
      for (int k = 0; k < 12; ++k) H[k] = 0;
      yh[0] = yh[1] = 0;
      if (self < 0 || self >= n) continue;
      for (int64_t o = 0; o < 2; ++o) {
        const int64_t p = P == 2 ? o : 0;
        const T* A = acc[i][p];
        if (!(A[0] > 0)) continue;
        const T inv = T(1) / A[0];
        const T* Bo = A + 10 + 10 * (P == 2 ? 0 : o);
        const T ey = Bo[0] * inv;
        yh[o] = y0[o * N + self] + ey;
        const T* sp = se + p * 3;
        T ed[3], eyd[3];
        for (int d = 0; d < 3; ++d) {
          ed[d] = A[1 + d] * inv, eyd[d] = Bo[1 + d] * inv;
          J[o * 3 + d] = -sp[d] * (eyd[d] - ey * ed[d]);
        }
        if (want_h)
          for (int kk = 0; kk < 6; ++kk) {
            const int a = PA[kk], b = PB[kk];
            const T c3 = Bo[4 + kk] * inv - ed[b] * eyd[a] - ed[a] * eyd[b] - ey * A[4 + kk] * inv +
                         T(2) * ey * ed[a] * ed[b];
            H[o * 6 + kk] = sp[a] * sp[b] * c3 + (a == b ? J[o * 3 + a] : T(0));
          }
        if (ps != nullptr) {  // residual r = yhat - y_self = ey: Σ r², Σ r J, Σ (J Jᵀ + r H)
          double* qs = ps + p * 10;
          const double r = static_cast<double>(ey);
          qs[0] += r * r;
          for (int d = 0; d < 3; ++d) qs[1 + d] += r * static_cast<double>(J[o * 3 + d]);
          for (int kk = 0; kk < 6; ++kk)
            qs[4 + kk] += static_cast<double>(J[o * 3 + PA[kk]]) * static_cast<double>(J[o * 3 + PB[kk]]) +
                          r * static_cast<double>(H[o * 6 + kk]);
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
  if (stats != nullptr)
    for (size_t t = 0; t < counts.size(); ++t) stats[t % NSTATS] += counts[t];
}

// The k-d order of each experiment's rows (layout.py spatial_layout): x [E, N, 3] (double), the first
// len[e] rows valid, scale [E, 3]; perm [E, N] receives row indices, padding rows last in their order.
// A complete binary tree over 2^K >= ceil(len / NB) blocks: at level t every node of NB 2^(K - t) rows
// (the last one cut at len) is stably sorted along the input of largest extent² · scale (ties to the
// lowest input). Comparisons and exactly rounded products only: numba_jit.kd_order gives the same order.
void kd_order_impl(int64_t E, int64_t N, const double* x, const int64_t* len, const double* scale, int64_t* perm) {
  // rows are moved as contiguous records (the three inputs and the row index), so the extents and the sort
  // read memory in order; a stable sort's result is unique, so this is the order the index comparator gave
  struct Row {
    double v[3];
    int64_t j;
  };
  std::vector<Row> rec;
  for (int64_t e = 0; e < E; ++e) {
    const double* xe = x + e * N * 3;
    const double* sc = scale + e * 3;
    int64_t* pe = perm + e * N;
    const int64_t n = len[e], nblk = (n + NB - 1) / NB;
    rec.resize(static_cast<size_t>(n));
    for (int64_t j = 0; j < n; ++j) rec[j] = Row{{xe[j * 3], xe[j * 3 + 1], xe[j * 3 + 2]}, j};
    int levels = 0;
    while ((int64_t{1} << levels) < nblk) ++levels;
    for (int t = 0; t < levels; ++t) {
      const int64_t rows = NB << (levels - t);
      for (int64_t a = 0; a < n; a += rows) {
        const int64_t b = std::min(n, a + rows);
        double lo[3], hi[3];
        for (int d = 0; d < 3; ++d) lo[d] = hi[d] = rec[a].v[d];
        for (int64_t j = a + 1; j < b; ++j)
          for (int d = 0; d < 3; ++d) {
            const double v = rec[j].v[d];
            lo[d] = v < lo[d] ? v : lo[d], hi[d] = v > hi[d] ? v : hi[d];
          }
        int dim = 0;
        double best = -1.0;
        for (int d = 0; d < 3; ++d) {
          const double span = hi[d] > lo[d] ? hi[d] - lo[d] : 0.0;
          const double ext = span * span * sc[d];
          if (ext > best) best = ext, dim = d;
        }
        std::stable_sort(rec.begin() + a, rec.begin() + b,
                         [dim](const Row& r, const Row& q) { return r.v[dim] < q.v[dim]; });
      }
    }
    for (int64_t j = 0; j < n; ++j) pe[j] = rec[j].j;
    for (int64_t j = n; j < N; ++j) pe[j] = j;
  }
}

}  // namespace

extern "C" {

// the version of the numerical contract this source implements (docs/numerics.md)
const char* aopi_nw_contract() { return "lanes16-nofma-ownexp-v2-kd32"; }

// the centres per block the kernels assume (layout.py BLOCK must agree)
int64_t aopi_nw_block() { return NB; }

// the k-d order of layout.py spatial_layout (see kd_order_impl)
int aopi_kd_order(int64_t E, int64_t N, const double* x, const int64_t* len, const double* scale, int64_t* perm) {
  kd_order_impl(E, N, x, len, scale, perm);
  return 0;
}

// Nadaraya-Watson prediction: out[e, b, o] = Σ_j softmax_j(l)_j y[e, o, j]; q [E, B, 3], out [E, B, 2].
int aopi_nw_predict(int64_t E, int64_t B, int64_t N, int64_t P, const float* q, const float* xt, const float* yt,
                    const int64_t* len, const float* s, float* out, int64_t* stats, int nthreads) {
  predict_impl<float>(E, B, N, P, q, xt, yt, len, s, out, nullptr, nullptr, stats, nthreads);
  return 0;
}

// The block and group boxes of the prediction pass, for a caller that predicts from the same centres many times
// (the execution engine): boxes [E, ceil(N / NB), 6] and gboxes [E, ceil(ceil(N / NB) / GB), 6], float32.
int aopi_nw_boxes(int64_t E, int64_t N, const float* xt, const int64_t* len, float* boxes, float* gboxes) {
  const int64_t nbmax = (N + NB - 1) / NB, ngmax = (nbmax + GB - 1) / GB;
  const std::vector<float> b = block_boxes(E, N, xt, len, nbmax, nullptr);
  const std::vector<float> g = group_boxes(E, b, len, nbmax, ngmax);
  std::copy(b.begin(), b.end(), boxes);
  std::copy(g.begin(), g.end(), gboxes);
  return 0;
}

// aopi_nw_predict from boxes aopi_nw_boxes gave for these centres: the same bits, without rebuilding them
int aopi_nw_predict_boxed(int64_t E, int64_t B, int64_t N, int64_t P, const float* q, const float* xt,
                          const float* yt, const int64_t* len, const float* s, float* out, int64_t* stats,
                          int nthreads, const float* boxes, const float* gboxes) {
  predict_impl<float>(E, B, N, P, q, xt, yt, len, s, out, nullptr, nullptr, stats, nthreads, boxes, gboxes);
  return 0;
}

int aopi_nw_predict_f64(int64_t E, int64_t B, int64_t N, int64_t P, const double* q, const double* xt,
                        const double* yt, const int64_t* len, const double* s, double* out, int64_t* stats, int nthreads) {
  predict_impl<double>(E, B, N, P, q, xt, yt, len, s, out, nullptr, nullptr, stats, nthreads);
  return 0;
}

int aopi_nw_predict_jac_f32(int64_t E, int64_t B, int64_t N, int64_t P, const float* q, const float* xt,
                            const float* yt, const int64_t* len, const float* s, float* out, float* dq, float* dls,
                            int64_t* stats, int nthreads) {
  predict_impl<float>(E, B, N, P, q, xt, yt, len, s, out, dq, dls, stats, nthreads);
  return 0;
}

int aopi_nw_predict_jac_f64(int64_t E, int64_t B, int64_t N, int64_t P, const double* q, const double* xt,
                            const double* yt, const int64_t* len, const double* s, double* out, double* dq,
                            double* dls, int64_t* stats, int nthreads) {
  predict_impl<double>(E, B, N, P, q, xt, yt, len, s, out, dq, dls, stats, nthreads);
  return 0;
}

int aopi_nw_loo_hess_f32(int64_t E, int64_t M, int64_t N, int64_t P, const int64_t* qidx, const float* xt,
                         const float* yt, const int64_t* len, const float* s, const uint8_t* active, float* yhat,
                         float* jac, float* hess, double* sums, int64_t* stats, int nthreads) {
  loo_impl<float>(E, M, N, P, qidx, xt, yt, len, s, active, yhat, jac, hess, sums, stats, nthreads);
  return 0;
}

int aopi_nw_loo_hess_f64(int64_t E, int64_t M, int64_t N, int64_t P, const int64_t* qidx, const double* xt,
                         const double* yt, const int64_t* len, const double* s, const uint8_t* active,
                         double* yhat, double* jac, double* hess, double* sums, int64_t* stats, int nthreads) {
  loo_impl<double>(E, M, N, P, qidx, xt, yt, len, s, active, yhat, jac, hess, sums, stats, nthreads);
  return 0;
}

}  // extern "C"
