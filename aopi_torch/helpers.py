"""Small helpers every layer uses: random-stream keys, counter-based noise, angles, thread counts.

Layer 0 of the package (it imports torch only), so the regressors, the simulator, the teachers and the
trainer share one implementation of each.

**The randomness map.** Every random number of a run comes from one of two places, both pure functions of
a seed:

- *counter-based noise* (:class:`CounterNoise`): per-row streams keyed by ``mix_key(seed, stream, count)``,
  where ``stream`` is a :class:`Stream` and ``count`` says which draw (a run index, runs done, a fit number).
  The number at step ``t`` and position ``i`` of a row is ``hash(key, t, i)``: the same whether the row runs
  alone or beside a thousand others, and nothing to save for an exact resume. ``CounterNoise.derive(tag)``
  splits one stream by purpose; the tags are :class:`Derive`.
- *torch generators* seeded by :func:`mix_seeds(seeds, salt) <mix_seeds>` with a :class:`Salt` (goal sets per
  seed; the teachers' batch-wide generators).

**Why not numpy's Philox?** ``numpy.random.Philox(key=, counter=)`` is a vetted counter-based generator with
the same property, but one ``Generator`` serves one key, so a step's noise for ``R`` rows is ``R`` generator
constructions in a Python loop. ``scripts/bench_noise.py`` (one core, a loaded 2-core machine) drew one step's
6 normals per row: Philox took 0.2× the time of :class:`CounterNoise` for 1 row (torch's per-op overhead),
3.3× for 40 rows, ~250× for 400-4000 rows (the batched evaluations: 40 experiments × 100 test goals), and
rollouts here are batched. Both pass the same checks there (mean, variance, skew, kurtosis of the normals;
lag-1 correlation between neighbouring keys and counters at the level of chance, ~1e-3 over 6·10⁵ numbers).
So the hash stays: Wellons' ``lowbias32`` finaliser (a bijective 32-bit hash chosen by search for avalanche
quality) chained over the key's halves, the counter and the position, vectorised over every row in a few int64
tensor ops; ``tests/test_streams.py`` checks its uniformity and independence. Switching would also change
every number the project has published.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from enum import IntEnum

import numpy as np
import torch

__all__ = [
    "CounterNoise",
    "Derive",
    "Salt",
    "Stream",
    "atan2",
    "hypot",
    "intra_op_threads",
    "mix_key",
    "mix_seeds",
    "planar_norm",
    "sin",
    "sqrt",
    "wrap_angle",
]


# ------------------------------------------------------------------------------------ the stream table


class Stream(IntEnum):
    """Counter-noise streams: ``key = mix_key(seed, Stream.X, count)``."""

    #: the teacher's demonstrations; count = the run they are given at (0: the demonstration phase)
    DEMO = 1
    #: the learner's practice executions; count = the run
    PRACTICE = 2
    #: test-set evaluations; count = the experiment's practice runs done
    EVAL = 3


class Derive(IntEnum):
    """Tags of ``CounterNoise.derive(tag)``: one purpose each within a stream."""

    #: the scripted demonstrator's per-demonstration gain factors (``teachers/simulated/demonstrator.py``)
    DEMO_GAINS = 1
    #: its preferred top speed and reaction delay
    DEMO_SPEED_DELAY = 2
    #: its initial joystick tremor
    DEMO_TREMOR = 3
    #: its joystick shake over the episode
    DEMO_SHAKES = 4
    #: the robot's own noise during a demonstration
    DEMO_ROBOT = 5
    #: the human-like teleoperator's per-demonstration perception biases (``teachers/simulated/teleoperator.py``)
    EYE_BIAS = 6
    #: its step-to-step perception noise
    EYE_NOISE = 7
    #: DAgger's β coins, one per rollout (``interactive.expert_rollout``)
    DAGGER_COINS = 11


class Salt(IntEnum):
    """Salts of :func:`mix_seeds`: seeds of torch generators, one purpose each."""

    #: the practice environment's generator (a carrier of the robot model; rollouts draw counter noise)
    PRACTICE_ENV = 0
    #: the evaluation environment's generator (likewise)
    EVAL_ENV = 1
    #: the teacher's batch-wide generator (``make_teacher(seed=mix_seeds(seeds, Salt.TEACHER))``)
    TEACHER = 2
    #: the scripted demonstrator inside a teacher (per teacher seed)
    DEMONSTRATOR = 3
    #: the scripted advisor inside a teacher (per teacher seed)
    ADVISOR = 4
    #: each seed's test goals
    TEST_GOALS = 7
    #: the human teacher's own generator behind the teacher page (``aopi teach``)
    PAGE_TEACHER = 9


# the kernel fit's sampled leave-one-out rows are keyed mix_key(fit_seed, rows, draw) (regressors/kernel/fit.py)


def mix_key(*parts: int) -> int:
    """One 63-bit key from integers (e.g. ``seed, stream, round``), order-sensitive.

    >>> mix_key(3, 1, 0) == mix_key(3, 1, 0), mix_key(3, 1, 0) == mix_key(3, 0, 1)
    (True, False)
    """
    h = 0x6A09E667F3BCC909
    for p in parts:
        h ^= int(p) & 0xFFFFFFFFFFFFFFFF
        h = (h * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
        h ^= h >> 29
    return h & 0x7FFFFFFFFFFFFFFF


def mix_seeds(seeds: Sequence[int], salt: int = 0) -> int:
    """One deterministic 63-bit seed from a seed list (for the batch-wide env / teacher generators).

    >>> mix_seeds([0, 1]) == mix_seeds([0, 1]), mix_seeds([0, 1]) == mix_seeds([1, 0])
    (True, False)
    """
    h = 1469598103934665603 ^ (salt * 0x9E3779B97F4A7C15)
    for s in seeds:
        h = ((h ^ (int(s) & 0xFFFFFFFFFFFFFFFF)) * 1099511628211) % (1 << 64)
    return h % (1 << 63)


# ---------------------------------------------------------------------------------- counter noise

_M32 = 0xFFFFFFFF
_GOLDEN = 0x9E3779B9


def _lowbias32(x: torch.Tensor) -> torch.Tensor:
    """The lowbias32 integer hash of ``0 ≤ x < 2^34`` (int64 in, int64 out in ``[0, 2^32)``): numpy's uint32 arithmetic, which
    wraps modulo 2^32 exactly (a fifth of the CPU of the same steps in int64 torch ops)."""
    a = x.detach().numpy().astype(np.uint64)  # inputs up to 2^33 occur (a key's high half ^ (hash + 1))
    a = (a ^ (a >> np.uint64(16))).astype(np.uint32)  # from here on only the value mod 2^32 matters
    a *= _C1
    a ^= a >> _S15
    a *= _C2
    a ^= a >> _S16
    return torch.from_numpy(a.astype(np.int64))


_S15, _S16, _C1, _C2 = np.uint32(15), np.uint32(16), np.uint32(0x7FEB352D), np.uint32(0x846CA68B)


def _lowbias32_int(x: int) -> int:
    """:func:`_lowbias32` on a Python int (no tensor ops for per-step constants)."""
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & _M32
    return x ^ (x >> 16)



class CounterNoise:
    """Per-row noise streams for a batch whose leading dims are ``keys.shape``.

    keys: int64 ``[*lead]`` (any values; one per row, e.g. per experiment). ``normal(t, shape)`` returns
    standard normals of ``shape = (*lead, *rest)``: entry ``(r, i)`` depends only on ``keys[r]``, the
    counter ``t`` and the flat position ``i`` within ``rest``.

    >>> a = CounterNoise(torch.tensor([7, 8])).normal(0, (2, 3))
    >>> b = CounterNoise(torch.tensor([8])).normal(0, (1, 3))
    >>> torch.equal(a[1:], b)  # row 8 is the same alone and in a batch
    True
    """

    def __init__(self, keys: torch.Tensor | Sequence[int]) -> None:
        keys = torch.as_tensor(keys, dtype=torch.int64)
        self.keys = keys
        self._lo = _lowbias32(keys & _M32)
        self._hi = _lowbias32(((keys >> 32) & _M32) ^ _GOLDEN)
        self._pos: dict[tuple[int, ...], torch.Tensor] = {}  # hashed positions, per trailing shape

    @property
    def lead_shape(self) -> torch.Size:
        return self.keys.shape

    def derive(self, tag: int) -> CounterNoise:
        """Independent streams for another purpose: keys hashed with ``tag``."""
        k = _lowbias32(_lowbias32(self.keys & _M32) ^ (int(tag) & _M32))
        k2 = _lowbias32(((self.keys >> 32) & _M32) ^ (_lowbias32_int(int(tag) & _M32) + 1))
        return CounterNoise((k2 << 31) ^ k)

    def select(self, index: torch.Tensor) -> CounterNoise:
        """The streams of rows ``index`` (along the first lead dim)."""
        return CounterNoise(self.keys[index])

    def bits(self, t: int, shape: Sequence[int]) -> torch.Tensor:
        """Uniform 32-bit integers (int64 in ``[0, 2^32)``) of ``(*shape, 2)`` (``shape = (*lead, *rest)``)."""
        lead = self.keys.shape
        shape = tuple(int(s) for s in shape)
        if shape[: len(lead)] != tuple(lead):
            raise ValueError(f"shape {shape} must start with the keys' shape {tuple(lead)}")
        rest = shape[len(lead):]
        pos = self._pos.get(rest)
        if pos is None:  # positions (and the two lanes) hashed once per shape
            pos = _lowbias32(torch.arange(2 * math.prod(rest), dtype=torch.int64).reshape(*rest, 2))
            self._pos[rest] = pos
        h = _lowbias32(self._lo ^ _lowbias32_int((int(t) * _GOLDEN) & _M32))
        h = _lowbias32(h ^ self._hi)  # [*lead]: one hash per row and step
        return _lowbias32(h.reshape(*lead, *([1] * (len(rest) + 1))) ^ pos)

    def uniform(self, t: int, shape: Sequence[int]) -> torch.Tensor:
        """Uniforms in (0, 1) of ``(*shape, 2)``, float64."""
        return (self.bits(t, shape).to(torch.float64) + 0.5) * (1.0 / 2**32)

    def normal(self, t: int, shape: Sequence[int], *, out: torch.Tensor | None = None) -> torch.Tensor:
        """Standard normals of ``shape`` (float32), or written into ``out``."""
        u = self.uniform(t, shape)
        z = torch.sqrt(-2.0 * torch.log(u[..., 0])) * torch.cos((2.0 * math.pi) * u[..., 1])
        if out is None:
            return z.to(torch.float32)
        return out.copy_(z)


# ----------------------------------------------------------------------------------------- angles

_CONSTANTS: dict[torch.dtype, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}


def _constants(dtype: torch.dtype) -> tuple[torch.Tensor | float, ...]:
    """π, 2π and -π as 0-dim tensors of ``dtype``: the same values as the Python floats after the cast a
    float32 op applies to them, without the per-op scalar conversion (about 1.5 µs each; these run every
    simulator step). Other dtypes keep the Python floats."""
    if dtype != torch.float32:
        return math.pi, 2 * math.pi, -math.pi
    if dtype not in _CONSTANTS:
        _CONSTANTS[dtype] = tuple(torch.tensor(v, dtype=dtype) for v in (math.pi, 2 * math.pi, -math.pi))
    return _CONSTANTS[dtype]


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles to (-π, π].

    >>> wrap_angle(torch.tensor([math.pi, -math.pi, 3 * math.pi / 2])).tolist()  # doctest: +ELLIPSIS
    [3.14159..., 3.14159..., -1.5707...]
    """
    pi, two_pi, neg_pi = _constants(angle.dtype)
    wrapped = torch.remainder(angle + pi, two_pi) - pi  # [-π, π)
    return torch.where(wrapped <= neg_pi, wrapped + two_pi, wrapped)


# ------------------------------------------------------------- atan2 and hypot, the same bits everywhere

# ATen's ``atan2`` and ``hypot`` have a scalar implementation (``ATEN_CPU_CAPABILITY=default``) and vector ones
# (AVX2, AVX-512) that round differently (docs/numerics.md). These two are written in exactly rounded
# elementwise operations only (+ − × ÷ √, comparisons, ``where``, ``abs``, ``copysign``), each a separate
# kernel (nothing is fused into an FMA), so their bits are a function of the arguments alone. Both compute in
# float64; a float32 result is the float64 one rounded once (so within ~0.5 ulp of the exact value).

#: Cephes ``atan``: atan(z) = z + z³ P(z²) / Q(z²) on |z| ≤ 0.66, relative error ≤ 1.8e-16
_ATAN_P = (-8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
           -1.228866684490136173410e2, -6.485021904942025371773e1)
_ATAN_Q = (2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
           4.853903996359136964868e2, 1.945506571482613964425e2)  # leading coefficient 1
_PIO4_HI, _PIO4_LO = 7.85398163397448279000e-01, 3.061616997868383017e-17  # π/4 = hi + lo
_PIO2_HI, _PIO2_LO = 1.57079632679489655800e00, 6.123233995736766036e-17


def _f64(*values: float) -> tuple[torch.Tensor, ...]:
    """0-dim float64 tensors of ``values`` (an op with a Python float also launches a conversion kernel; the
    same value either way, so the same bits)."""
    return tuple(torch.tensor(v, dtype=torch.float64) for v in values)


_P = _f64(*_ATAN_P)
_Q = _f64(*_ATAN_Q)
_ONE, _TWO, _ZERO, _FAR, _PIO4 = _f64(1.0, 2.0, 0.0, 0.66, _PIO4_HI)
_PIO4_LO_T, _PIO2, _PIO2_LO_T = _f64(_PIO4_LO, _PIO2_HI, _PIO2_LO)
_INF, _BIG, _SMALL, _DOWN, _UP = _f64(math.inf, 2.0**500, 2.0**-500, 2.0**-600, 2.0**600)


def _atan_unit(t: torch.Tensor) -> torch.Tensor:
    """atan(t) for float64 ``t`` in [0, 1] (NaN passes through): Cephes' reduction and rational function.
    In place on its own temporaries (the same operations, fewer buffers)."""
    far = t > _FAR  # atan(t) = π/4 + atan((t − 1) / (t + 1))
    z = torch.where(far, (t - _ONE).div_(t + _ONE), t)
    zz = z * z
    p = zz * _P[0]
    p.add_(_P[1])
    for c in _P[2:]:
        p.mul_(zz).add_(c)
    q = zz + _Q[0]
    for c in _Q[1:]:
        q.mul_(zz).add_(c)
    r = p.mul_(zz).div_(q).mul_(z).add_(z)  # z (z² P / Q) + z
    return torch.where(far, (r + _PIO4_LO_T).add_(_PIO4), r)


def atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``torch.atan2(y, x)`` (broadcast, float32 or float64) with the same bits on every CPU and ATen build.

    Within 2 ulp of the exact value in float64 (1 ulp in float32), IEEE's special values included: signed
    zeros (``atan2(±0, −0) = ±π``), infinities (``atan2(±∞, −∞) = ±3π/4``) and NaN.

    >>> atan2(torch.tensor([1.0, 1.0, -1.0, 0.0]), torch.tensor([1.0, -1.0, -1.0, -0.0])).tolist()  # doctest: +ELLIPSIS
    [0.785398..., 2.356194..., -2.356194..., 3.141592...]
    """
    dtype = torch.promote_types(y.dtype, x.dtype)
    y64, x64 = y.to(torch.float64), x.to(torch.float64)
    ay, ax = y64.abs(), x64.abs()
    steep = ay > ax  # |y| > |x|: atan2 = π/2 − atan(|x| / |y|)
    lo, hi = torch.where(steep, ax, ay), torch.where(steep, ay, ax)
    t = torch.where(lo == hi, _ONE, lo / hi)  # ∞ / ∞ -> 1
    t = torch.where(hi == _ZERO, lo, t)  # 0 / 0 -> 0 (NaN stays NaN: it compares equal to nothing)
    a = _atan_unit(t)
    # |atan2| = k π/2 ± a: k = 0 (+), right and flat; 1 (−), right and steep; 1 (+), left and steep;
    # 2 (−), left and flat. The left half-plane includes x = −0; k π/2 is exact in two parts.
    left = torch.signbit(x64)
    k = torch.where(steep, _ONE, torch.where(left, _TWO, _ZERO))
    signed = torch.where(steep ^ left, -a, a)
    a = (k * _PIO2_LO_T).add_(signed).add_(k.mul_(_PIO2))
    return torch.copysign(a, y64).to(dtype)


def hypot(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``torch.hypot(x, y)`` (broadcast, float32 or float64) with the same bits on every CPU and ATen build.

    √(x² + y²) in float64, scaled by a power of two where a square would overflow or underflow: within 1 ulp
    in float64, correctly rounded but for double rounding in float32; ∞ if either is infinite, else NaN if
    either is NaN.

    >>> hypot(torch.tensor([3.0, 1e-200], dtype=torch.float64), torch.tensor([4.0, 1e-200], dtype=torch.float64)).tolist()
    [5.0, 1.414213562373095e-200]
    """
    dtype = torch.promote_types(x.dtype, y.dtype)
    x64, y64 = x.to(torch.float64), y.to(torch.float64)
    if dtype == torch.float64:
        big = torch.maximum(x64.abs(), y64.abs())  # NaN if either is
        scale = torch.where(big > _BIG, _DOWN, torch.where(big < _SMALL, _UP, _ONE))
        xs, ys = x64 * scale, y64 * scale  # exact: a power of two
        r = xs.mul_(xs).add_(ys.mul_(ys)).sqrt_().div_(scale)
        return torch.where(torch.isinf(x64) | torch.isinf(y64), _INF, r)
    # float32 arguments: their squares are exact in float64 and cannot overflow; ∞ + NaN is NaN, so ∞ is set
    r = (x64 * x64 + y64 * y64).sqrt_()
    return torch.where(torch.isinf(x64) | torch.isinf(y64), _INF, r).to(dtype)


def planar_norm(v: torch.Tensor) -> torch.Tensor:
    """The Euclidean length of 2-D vectors ``v [..., 2]``, ``[...]``: :func:`hypot` of the two components (what
    ``v.norm(dim=-1)`` computes, with the same bits on every CPU).

    >>> planar_norm(torch.tensor([[3.0, 4.0], [0.0, -2.0]])).tolist()
    [5.0, 2.0]
    """
    return hypot(v[..., 0], v[..., 1])


# ----------------------------------------------------------------------- sin, the same bits everywhere

# ATen's float32 ``sin`` is neither glibc's nor the correctly rounded value (about 5 % of arguments differ from the
# rounded float64 sine), so no compiled code can reproduce its bits. This one is written like ``atan2`` above:
# float64 inside, exactly rounded elementwise operations only, a float32 result rounded once; the execution
# engine's C++ (``envs/engine.cpp``) and numba code compute it operation for operation.

#: fdlibm's π/2 in three parts of 33 bits (k · part is exact for |k| < 2^20) and its kernels' coefficients
_PIO2_1, _PIO2_2, _PIO2_3 = 1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21
_SIN_C = (1.58969099521155010221e-10, -2.50507602534068634195e-08, 2.75573137070700676789e-06,
          -1.98412698298579493134e-04, 8.33333333332248946124e-03, -1.66666666666666324348e-01)
_COS_C = (-1.13596475577881948265e-11, 2.08757232129817482790e-09, -2.75573143513906633035e-07,
          2.48015872894767294178e-05, -1.38888888888741095749e-03, 4.16666666666666019037e-02)
_TWO_OVER_PI = 6.36619772367581382433e-01
_SIN_T = _f64(*_SIN_C)
_COS_T = _f64(*_COS_C)
_PIO2_T = _f64(_PIO2_1, _PIO2_2, _PIO2_3)
_TWO_OVER_PI_T, _HALF, _FOUR = _f64(_TWO_OVER_PI, 0.5, 4.0)


def sin(x: torch.Tensor) -> torch.Tensor:
    """``torch.sin(x)`` (float32 or float64) with the same bits on every CPU and ATen build.

    x = k π/2 + r, |r| ≤ π/4 (fdlibm's three-part π/2, exact for |x| < 2^20 · π/2), then fdlibm's degree-13
    sine or degree-14 cosine polynomial of r by the quadrant k mod 4, in float64; a float32 result is the
    float64 one rounded once. Within 1 ulp of the exact value in float32 for |x| < 10^6 (beyond, a fixed
    function of ``x`` that loses accuracy); ±∞ and NaN give NaN.

    >>> sin(torch.tensor([0.0, math.pi / 6, math.pi / 2, -3.0])).tolist()  # doctest: +ELLIPSIS
    [0.0, 0.5, 1.0, -0.14112...]
    """
    x64 = x.to(torch.float64)
    k = (x64 * _TWO_OVER_PI_T).round_()  # to nearest, ties to even
    r = x64 - k * _PIO2_T[0]
    r.sub_(k * _PIO2_T[1]).sub_(k * _PIO2_T[2])
    z = r * r
    ps = z * _SIN_T[0]
    pc = z * _COS_T[0]
    for cs, cc in zip(_SIN_T[1:], _COS_T[1:]):
        ps.add_(cs).mul_(z)
        pc.add_(cc).mul_(z)
    s = ps.mul_(r).add_(r)  # r + r z (S1 + z (S2 + ...))
    c = pc.mul_(z).sub_(z * _HALF).add_(_ONE)  # 1 − z/2 + z² (C1 + z (C2 + ...))
    q = torch.remainder(k, _FOUR)  # the quadrant, exact: 0, 1, 2 or 3
    out = torch.where((q == _ONE) | (q == 3.0), c, s)
    out = torch.where(q >= _TWO, -out, out)
    return out.to(x.dtype) if x.dtype in (torch.float32, torch.float64) else out.to(torch.float32)


def sqrt(x: torch.Tensor) -> torch.Tensor:
    """The correctly rounded square root of float32 ``x`` (IEEE's ``sqrtf``), the same bits on every CPU.

    ATen's float32 ``sqrt`` on this build is not IEEE's (measured: 26 % of arguments differ from ``sqrtf``, by up
    to 0.75 ulp), so compiled code cannot reproduce it; its result is corrected here to the float32 nearest the
    exact root: a neighbour ``y ± 1 ulp`` replaces ``y`` when ``x`` lies beyond the midpoint between them (the
    midpoints' squares are exact in float64, and never equal a float32 ``x``). NaN for ``x < 0`` or NaN.

    >>> sqrt(torch.tensor([4.0, 2.0, 0.0])).tolist()
    [2.0, 1.4142135381698608, 0.0]
    """
    if x.dtype != torch.float32:
        raise TypeError(f"helpers.sqrt takes float32, got {x.dtype}")
    y = torch.sqrt(x)
    up = torch.nextafter(y, _F32_INF)
    down = torch.nextafter(y, _F32_ZERO)
    x64, y64 = x.to(torch.float64), y.to(torch.float64)
    hi = up.to(torch.float64).add_(y64).mul_(_HALF)
    lo = down.to(torch.float64).add_(y64).mul_(_HALF)
    y = torch.where(x64 > hi.mul_(hi), up, y)
    return torch.where(x64 < lo.mul_(lo), down, y)


_F32_INF, _F32_ZERO = torch.tensor(math.inf), torch.tensor(0.0)


# ---------------------------------------------------------------------------------------- threads


@contextlib.contextmanager
def intra_op_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the previous count.

    Many tiny tensor ops (a rollout step, the native fit's bookkeeping) run fastest on one thread, and
    on a loaded 2-core machine a second worker is often descheduled (measured: 0.35 s vs 0.06 s for one
    kernel fit).

    >>> before = torch.get_num_threads()
    >>> with intra_op_threads(1):
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
    """
    before = torch.get_num_threads()
    if n == before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
