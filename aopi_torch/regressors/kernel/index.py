"""The spatial index of the kernel sums: each experiment's centres in the k-d order of :mod:`.layout`, computed by
the C++ kernel library where it builds, else by its numba twin (the same permutation)."""

from __future__ import annotations

import torch

from .backends import native
from .layout import Layout, key_scale

__all__ = ["PermCache", "kd_order", "spatial_layout"]


def _c(t: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return t.detach().to(dtype).contiguous()


def kd_order(x: torch.Tensor, lengths: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """``perm [E, N]``: the k-d order of each experiment's first ``lengths[e]`` rows of ``x [E, N, 3]``
    (padding rows last, in their order), for per-input scales ``scale [E, 3]`` (float64).

    A complete binary tree over ``2^K >= ceil(lengths[e] / BLOCK)`` blocks (``K`` from the experiment's own
    length, so its order does not depend on the batch): at each level ``t`` every node of ``BLOCK · 2^(K-t)``
    consecutive rows (the last one cut at the length) is stably sorted along the input of largest
    ``extent² · scale`` (ties to the lowest input). Computed by the C++ kernel library where it builds, else by
    its numba twin: the same permutation (comparisons and exactly rounded products only).
    """
    e, n = x.shape[:2]
    if x.dim() != 3 or x.shape[2] != 3 or tuple(scale.shape) != (e, 3):
        raise ValueError(f"kd_order needs x [E, N, 3] and scale [E, 3], got {tuple(x.shape)}, {tuple(scale.shape)}")
    if tuple(lengths.shape) != (e,) or lengths.is_floating_point() or (e and bool(((lengths < 0) | (lengths > n)).any())):
        raise ValueError(f"lengths must be an integer tensor [E={e}] in [0, N={n}]")
    if native.library() is not None:
        return native.kd_order(x, lengths, scale)
    from .backends import numba_jit

    return numba_jit.kd_order(x, lengths, scale)


def spatial_layout(
    x: torch.Tensor, y: torch.Tensor, lengths: torch.Tensor, key: torch.Tensor, dtype: torch.dtype = torch.float32
) -> Layout:
    """Each experiment's valid rows (``x [E, N, 3]``, ``y [E, N, 2]``, first ``lengths[e]``) in the k-d order
    for layout key ``key [E]`` (:func:`layout_key`); padding rows last.

    ``dtype``: of ``xt`` / ``yt`` (float32 for every kernel; float64 only for :func:`nw_loo_hess`). The order
    is computed from comparisons and exactly rounded float64 arithmetic only, so it is the same on every
    machine, and both compiled backends sum over the same blocks.
    """
    return gathered_layout(x, y, kd_order(x, lengths, key_scale(key)), key, dtype)


def gathered_layout(x: torch.Tensor, y: torch.Tensor, perm: torch.Tensor, key: torch.Tensor,
                    dtype: torch.dtype = torch.float32) -> Layout:
    """The :class:`Layout` of rows ``x [E, N, 3]``, ``y [E, N, 2]`` in the order ``perm [E, N]`` (a :func:`kd_order`)."""
    e, n, _ = x.shape
    xs = x.gather(1, perm[..., None].expand_as(x))
    ys = y.gather(1, perm[..., None].expand_as(y))
    rank = torch.empty_like(perm).scatter_(1, perm, torch.arange(n).expand(e, n).contiguous())
    return Layout(key, _c(xs.transpose(1, 2), dtype), _c(ys.transpose(1, 2), dtype), rank)


class PermCache:
    """k-d orders (:func:`kd_order`) kept per (source, layout key): problems of one source hold the same rows, so
    an order computed once serves every problem, dtype and later layout of that source at that key.

    ``perms(x, lengths, source [E], key [E])`` -> ``[E, N]``, computing only the (source, key) pairs not seen."""

    def __init__(self) -> None:
        self._perm: dict[tuple[int, int], torch.Tensor] = {}

    def get(self, source: int, key: int) -> torch.Tensor | None:
        return self._perm.get((source, key))

    def perms(self, x: torch.Tensor, lengths: torch.Tensor, source: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
        e, n = x.shape[:2]
        pairs = list(zip(source.tolist(), key.tolist()))
        missing = {pr: i for i, pr in enumerate(pairs) if pr not in self._perm}
        if missing:
            idx = torch.tensor(list(missing.values()), dtype=torch.int64)
            new = kd_order(x[idx], lengths[idx], key_scale(key[idx]))
            for j, pr in enumerate(missing):
                self._perm[pr] = new[j]
        if e == 0:
            return torch.empty(0, n, dtype=torch.int64)
        return torch.stack([self._perm[pr] for pr in pairs])
