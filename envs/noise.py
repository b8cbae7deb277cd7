"""Counter-based noise: random numbers that are a pure function of (key, counter, position).

A ``torch.Generator`` shared by a batch hands out numbers in the order they are asked for, so a row's noise
depends on what else is in the batch and on how long the batch ran. :class:`CounterNoise` gives every row
of a batch its own key; the number at step ``t`` and position ``i`` of that row is
``hash(key, t, i)`` — the same whether the row runs alone or beside a thousand others, whichever steps the
others take, and with nothing to save for an exact resume. Experiments spread over processes (or
machines) therefore draw exactly the numbers they would have drawn in one batch.

The hash is Wellons' 32-bit ``lowbias32`` finaliser applied in a chain over the key's two halves, the
counter and the position, in int64 arithmetic that never overflows; two 32-bit outputs make a normal by
Box-Muller (in float64, returned as float32).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

__all__ = ["CounterNoise", "mix_key"]

_M32 = 0xFFFFFFFF
_GOLDEN = 0x9E3779B9


def _mul32(x: torch.Tensor, c: int) -> torch.Tensor:
    """``x · c mod 2^32`` for ``0 ≤ x < 2^32`` without int64 overflow (the constant split in 16-bit halves)."""
    lo, hi = c & 0xFFFF, c >> 16
    return (x * lo + (((x * hi) & 0xFFFF) << 16)) & _M32


def _lowbias32(x: torch.Tensor) -> torch.Tensor:
    x = x ^ (x >> 16)
    x = _mul32(x, 0x7FEB352D)
    x = x ^ (x >> 15)
    x = _mul32(x, 0x846CA68B)
    return x ^ (x >> 16)


def _lowbias32_int(x: int) -> int:
    """:func:`_lowbias32` on a Python int (no tensor ops for per-step constants)."""
    x ^= x >> 16
    x = (x * 0x7FEB352D) & _M32
    x ^= x >> 15
    x = (x * 0x846CA68B) & _M32
    return x ^ (x >> 16)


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
