// The execution engine: a batch of executions of a kernel policy run natively, step after step, until every
// episode has ended or a chunk of steps is done. Per step and live execution: the positioning features of its
// odometry (already recorded) -> the Nadaraya-Watson prediction (the kernel library's own aopi_nw_predict_boxed,
// called through a pointer with the arguments the Python side passes) + the outputs' mean -> clip ->
// envs/segway.py segway_step (rate limit, lag, non-minimum-phase response, speed noise, odometry with slip,
// midpoint unicycle) -> envs/features.py positioning_features -> termination, written into the rollout's
// time-major buffers exactly where envs/rollout.py writes them.
//
// Built on first use by engine.py beside it (plain C ABI, ctypes), with the kernel's flags.
//
// NUMERICAL CONTRACT (docs/numerics.md): every float32 / float64 operation of the torch step, in its order,
// with its roundings: -ffp-contract=off and no -ffast-math, so a * b + c is two roundings; a float32 op with
// a Python scalar uses the scalar rounded to float32 (as ATen does); the sine is helpers.sin and the
// bearing helpers.atan2 (float64 inside, rounded once), wrap_angle is ATen's remainder (fmod, then the
// divisor's sign). No libm function whose bits depend on the CPU is called (fmod, sqrt and nearbyint are
// exact). The noise is drawn by the caller (helpers.CounterNoise, the torch code itself), chunk by chunk.
#include <cmath>
#include <cstdint>
#include <cstring>

namespace {

using predict_t = int (*)(int64_t, int64_t, int64_t, int64_t, const float*, const float*, const float*,
                          const int64_t*, const float*, float*, int64_t*, int, const float*, const float*);

// constants, in the order engine.py packs them (float32, from SegwayConstants)
enum K {
  ACT_LOW = 0, ACT_HIGH = 2, RATE = 4, NEG_RATE = 6, LAG = 8, NMP = 10, NOISE0 = 12, NOISE1 = 14,
  SLIP = 16,  // slip_var_t [2][2], row-major
  STOP = 20, PHASE = 22, MID_MASK = 25, ONE = 28, ZERO = 29, MOVING = 30, STOPPED_STEPS = 31, DT = 32,
  HALF_DT = 33, PI_F = 34, TWO_PI_F = 35, NEG_PI_F = 36, Q_BOUND = 37, NK = 38
};

// ---- helpers.atan2 (float64), operation for operation
constexpr double ATAN_P[5] = {-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
                              -1.228866684490136173410e2, -6.485021904942025371773e1};
constexpr double ATAN_Q[5] = {2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
                              4.853903996359136964868e2, 1.945506571482613964425e2};
constexpr double PIO4_HI = 7.85398163397448279000e-01, PIO4_LO = 3.061616997868383017e-17;
constexpr double PIO2_HI = 1.57079632679489655800e00, PIO2_LO = 6.123233995736766036e-17;

inline double atan_unit(double t) {
  const bool far = t > 0.66;
  const double z = far ? (t - 1.0) / (t + 1.0) : t;
  const double zz = z * z;
  double p = zz * ATAN_P[0];
  p = p + ATAN_P[1];
  for (int i = 2; i < 5; ++i) p = p * zz + ATAN_P[i];
  double q = zz + ATAN_Q[0];
  for (int i = 1; i < 5; ++i) q = q * zz + ATAN_Q[i];
  const double r = ((p * zz) / q) * z + z;
  return far ? (r + PIO4_LO) + PIO4_HI : r;
}

inline float atan2_f32(float yf, float xf) {
  const double y = yf, x = xf;
  const double ay = std::fabs(y), ax = std::fabs(x);
  const bool steep = ay > ax;
  const double lo = steep ? ax : ay, hi = steep ? ay : ax;
  double t = lo == hi ? 1.0 : lo / hi;
  t = hi == 0.0 ? lo : t;
  const double a = atan_unit(t);
  const bool left = std::signbit(x);
  const double k = steep ? 1.0 : (left ? 2.0 : 0.0);
  const double sgn = (steep != left) ? -a : a;
  const double r = (k * PIO2_LO + sgn) + k * PIO2_HI;
  return static_cast<float>(std::copysign(r, y));
}

// ---- helpers.sin (float64), operation for operation
constexpr double PIO2_1 = 1.57079632673412561417e00, PIO2_2 = 6.07710050630396597660e-11,
                 PIO2_3 = 2.02226624871116645580e-21, TWO_OVER_PI = 6.36619772367581382433e-01;
constexpr double SIN_C[6] = {1.58969099521155010221e-10, -2.50507602534068634195e-08, 2.75573137070700676789e-06,
                             -1.98412698298579493134e-04, 8.33333333332248946124e-03, -1.66666666666666324348e-01};
constexpr double COS_C[6] = {-1.13596475577881948265e-11, 2.08757232129817482790e-09, -2.75573143513906633035e-07,
                             2.48015872894767294178e-05, -1.38888888888741095749e-03, 4.16666666666666019037e-02};

inline float sin_f32(float xf) {
  const double x = xf;
  const double k = std::nearbyint(x * TWO_OVER_PI);  // ties to even (the default rounding mode), as torch.round
  double r = x - k * PIO2_1;
  r = r - k * PIO2_2;
  r = r - k * PIO2_3;
  const double z = r * r;
  double ps = z * SIN_C[0], pc = z * COS_C[0];
  for (int i = 1; i < 6; ++i) {
    ps = (ps + SIN_C[i]) * z;
    pc = (pc + COS_C[i]) * z;
  }
  const double s = ps * r + r;
  const double c = (pc * z - z * 0.5) + 1.0;
  double q = std::fmod(k, 4.0);  // torch.remainder(k, 4): fmod, then the divisor's sign
  if (q != 0.0 && q < 0.0) q += 4.0;
  double out = (q == 1.0 || q == 3.0) ? c : s;
  out = q >= 2.0 ? -out : out;
  return static_cast<float>(out);
}

// ---- helpers.wrap_angle (float32): remainder(angle + π, 2π) − π, then (−π → π)
inline float remainder_f32(float a, float b) {
  float mod = std::fmod(a, b);
  if (mod != 0.0f && ((b < 0.0f) != (mod < 0.0f))) mod += b;
  return mod;
}

inline float wrap_f32(float angle, const float* k) {
  const float w = remainder_f32(angle + k[PI_F], k[TWO_PI_F]) - k[PI_F];
  return w <= k[NEG_PI_F] ? w + k[TWO_PI_F] : w;
}

// torch.clamp(x, lo, hi): NaN stays NaN
inline float clampf(float x, float lo, float hi) {
  const float m = x < lo ? lo : x;  // std::max(x, lo) keeps x when x is NaN
  return hi < m ? hi : m;
}

// envs/features.py positioning_features of pose [3] relative to goal [3] -> obs [3]
inline void features(const float* pose, const float* goal, const float* k, float* obs) {
  const float dx = goal[0] - pose[0];
  const float dy = goal[1] - pose[1];
  obs[0] = dx * dx + dy * dy;
  obs[1] = wrap_f32(atan2_f32(dy, dx) - pose[2], k);
  obs[2] = wrap_f32(goal[2] - pose[2], k);
}

// envs/segway.py segway_step for one execution: poses_in / poses_out [2][3] (true, odometry), a the clipped command
inline void step(const float* k, const float* a, const float* nz, float* ref, float* body, const float* gain,
                 float* still, uint8_t* moved, const float* poses_in, float* poses_out, float* vel_out, uint8_t* term) {
  float vel[2], vabs[2], vo[2];
  for (int i = 0; i < 2; ++i) {
    const float d = clampf(a[i] - ref[i], k[NEG_RATE + i], k[RATE + i]);
    ref[i] = ref[i] + d;
    body[i] = body[i] + k[LAG + i] * (ref[i] - body[i]);
    float v = body[i] + k[NMP + i] * (ref[i] - body[i]);
    v = v + nz[i] * (k[NOISE0 + i] + k[NOISE1 + i] * std::fabs(ref[i]));
    vel[i] = v;
    vabs[i] = std::fabs(v);
  }
  for (int i = 0; i < 2; ++i) vo[i] = gain[2 * i] * vel[0] + gain[2 * i + 1] * vel[1];
  for (int j = 0; j < 2; ++j) {
    const float sv = vabs[0] * k[SLIP + j] + vabs[1] * k[SLIP + 2 + j];
    vo[j] = vo[j] + nz[2 + j] * std::sqrt(sv);
  }
  const float* vels[2] = {vel, vo};
  for (int r = 0; r < 2; ++r) {
    const float th_mid = poses_in[3 * r + 2] + vels[r][1] * k[HALF_DT];
    const float rates[3] = {vels[r][0], vels[r][0], vels[r][1]};
    for (int m = 0; m < 3; ++m) {
      const float trig = sin_f32(k[PHASE + m] + th_mid * k[MID_MASK + m]);
      poses_out[3 * r + m] = poses_in[3 * r + m] + (rates[m] * k[DT]) * trig;
    }
  }
  vel_out[0] = vel[0], vel_out[1] = vel[1];
  *still = (vabs[0] < k[STOP] && vabs[1] < k[STOP + 1]) ? *still + k[ONE] : k[ZERO];
  *moved = *moved | (vabs[0] > k[MOVING]);
  *term = *moved & (*still >= k[STOPPED_STEPS]);
}

}  // namespace

extern "C" {

// the version of the step this source mirrors (envs/segway.py segway_step, envs/features.py)
const char* aopi_engine_contract() { return "segway-step-v1+portable-sin"; }

int aopi_engine_constants() { return NK; }

// Run steps t0 .. t0 + steps - 1 of R = E * B executions (row r = e * B + b; experiment e predicts from its
// centres xt [E, 3, N], yt [E, 2, N], len [E], s [E, P, 3], outputs' mean ymean [E, 2]). State per row:
// ref, body [R, 2], gain [R, 2, 2], goal [R, 3], still [R], moved, ended [R] (uint8; ended rows are not
// stepped: their later records are padding that envs.rollout's _assemble overwrites). noise [R, C, 4]: the
// standard normals of steps t0 .. t0 + C - 1 (slot t - t0). Buffers (time-major, as envs.rollout's):
// poses [T + 1, R, 2, 3], obs [T + 1, R, 3] (row t holds the state before step t; row t0 must be written),
// act, vel [T, R, 2], term [T, R]. Scratch: q [B, 3], out [B, 2], idx [B]. predict is the kernel library's
// aopi_nw_predict_boxed with the centres' boxes (aopi_nw_boxes: box_stride, gbox_stride floats per experiment),
// built once for the whole rollout.
// Returns the steps run (< steps when every execution ended first), or -(t + 1) when a live execution's
// observation at step t is not finite (the regressor would refuse it).
int64_t aopi_engine_run(predict_t predict, const float* boxes, const float* gboxes, int64_t box_stride,
                        int64_t gbox_stride, int64_t E, int64_t B, int64_t N, int64_t P, const float* xt,
                        const float* yt, const int64_t* len, const float* s, const float* ymean, const float* k,
                        float* ref, float* body, const float* gain, const float* goal, float* still, uint8_t* moved,
                        uint8_t* ended, const float* noise, int64_t C, int64_t t0, int64_t steps, float* poses,
                        float* obs, float* act, float* vel, uint8_t* term, float* q, float* out, int64_t* idx) {
  const int64_t R = E * B;
  for (int64_t t = t0; t < t0 + steps; ++t) {
    const float* poses_t = poses + t * R * 6;
    float* poses_n = poses + (t + 1) * R * 6;
    const float* obs_t = obs + t * R * 3;
    float* obs_n = obs + (t + 1) * R * 3;
    float* act_t = act + t * R * 2;
    float* vel_t = vel + t * R * 2;
    uint8_t* term_t = term + t * R;
    bool all_ended = true;
    for (int64_t e = 0; e < E; ++e) {
      int64_t m = 0;
      for (int64_t b = 0; b < B; ++b) {
        const int64_t r = e * B + b;
        if (ended[r]) {  // padding: the final state carried on, no command, no motion
          std::memcpy(poses_n + r * 6, poses_t + r * 6, 6 * sizeof(float));
          std::memcpy(obs_n + r * 3, obs_t + r * 3, 3 * sizeof(float));
          act_t[2 * r] = act_t[2 * r + 1] = vel_t[2 * r] = vel_t[2 * r + 1] = 0.0f;
          term_t[r] = 0;
          continue;
        }
        const float* o = obs_t + r * 3;
        for (int d = 0; d < 3; ++d) {
          if (!std::isfinite(o[d])) return -(t + 1);
          q[3 * m + d] = clampf(o[d], -k[Q_BOUND], k[Q_BOUND]);
        }
        idx[m++] = b;
      }
      if (m == 0) continue;
      all_ended = false;
      predict(1, m, N, P, q, xt + e * 3 * N, yt + e * 2 * N, len + e, s + e * P * 3, out, nullptr, 1,
              boxes + e * box_stride, gboxes + e * gbox_stride);
      for (int64_t i = 0; i < m; ++i) {
        const int64_t r = e * B + idx[i];
        float a[2];
        for (int o = 0; o < 2; ++o) {
          const float raw = out[2 * i + o] + ymean[2 * e + o];
          a[o] = clampf(raw, k[ACT_LOW + o], k[ACT_HIGH + o]);
          act_t[2 * r + o] = a[o];
        }
        step(k, a, noise + (r * C + (t - t0)) * 4, ref + 2 * r, body + 2 * r, gain + 4 * r, still + r, moved + r,
             poses_t + r * 6, poses_n + r * 6, vel_t + 2 * r, term_t + r);
        features(poses_n + r * 6 + 3, goal + 3 * r, k, obs_n + r * 3);
        if (term_t[r]) ended[r] = 1;
      }
    }
    if (all_ended) return t - t0;  // every execution had ended before step t: nothing was run at t
    bool done = true;
    for (int64_t r = 0; r < R && done; ++r) done = ended[r] != 0;
    if (done) return t - t0 + 1;
  }
  return steps;
}

// One step of R executions on given commands act [R, 2] (clipped here, as segway_step(clip=True)), noise [R, 4]:
// the same code as aopi_engine_run's, for the one-step comparison with the torch step.
void aopi_engine_step(const float* k, int64_t R, const float* act, const float* noise, float* ref, float* body,
                      const float* gain, const float* goal, float* still, uint8_t* moved, const float* poses_in,
                      float* poses_out, float* vel, float* obs, uint8_t* term) {
  for (int64_t r = 0; r < R; ++r) {
    const float a[2] = {clampf(act[2 * r], k[ACT_LOW], k[ACT_HIGH]), clampf(act[2 * r + 1], k[ACT_LOW + 1], k[ACT_HIGH + 1])};
    step(k, a, noise + 4 * r, ref + 2 * r, body + 2 * r, gain + 4 * r, still + r, moved + r, poses_in + 6 * r,
         poses_out + 6 * r, vel + 2 * r, term + r);
    features(poses_out + 6 * r + 3, goal + 3 * r, k, obs + 3 * r);
  }
}

// helpers.sin and helpers.atan2 of float32 arguments, elementwise (for their tests)
void aopi_engine_sin(int64_t n, const float* x, float* out) {
  for (int64_t i = 0; i < n; ++i) out[i] = sin_f32(x[i]);
}

void aopi_engine_atan2(int64_t n, const float* y, const float* x, float* out) {
  for (int64_t i = 0; i < n; ++i) out[i] = atan2_f32(y[i], x[i]);
}

}  // extern "C"
