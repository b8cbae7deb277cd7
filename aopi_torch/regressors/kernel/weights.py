"""The Gaussian kernel of eq. 1 with its inverse bandwidths Σ⁻¹ = diag(s), ``s = exp(log_s)``.

``w = softmax_i(−(z_i − z)ᵀ diag(s) (z_i − z))``: :func:`kernel_weights` is the reference form (dense, any
dtype); the fused backends (:mod:`.backends`) compute the same sums over :func:`centred_layout`, the
data each experiment's kernel sums run over — outputs centred, rows in a k-d order scaled by the bandwidth,
so whole blocks of centres whose weights fall below e⁻⁸⁰ of the largest are skipped.
"""

from __future__ import annotations

import torch

from .._inputs import masked_mean_std
from .backends.dense import softmax_flushed
from .index import PermCache, gathered_layout, spatial_layout
from .layout import Layout, layout_key

__all__ = ["centred_layout", "kernel_weights"]



def kernel_weights(
    query: torch.Tensor, obs: torch.Tensor, inv_bandwidth: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. 1 weights ``w = softmax_i(−(z_i − z)ᵀ diag(s) (z_i − z))`` of every data row for every query.

    Args:
        query: ``[B, 3]`` observations z.
        obs: ``[N, 3]`` data rows z_i.
        inv_bandwidth: ``[3]``, the diagonal s of Σ⁻¹.
        mask: ``[N]`` bool, False rows get weight 0.

    Returns:
        ``[B, N]``; each row sums to 1 (0 if no row is valid).

    >>> kernel_weights(torch.zeros(1, 3), torch.tensor([[0.0, 0, 0], [1.0, 0, 0]]), torch.ones(3))
    tensor([[0.7311, 0.2689]])
    """
    logits = -(((query[:, None, :] - obs[None, :, :]) ** 2) * inv_bandwidth).sum(-1)
    if mask is not None:
        logits = logits.masked_fill(~mask[None, :], float("-inf"))
    return softmax_flushed(logits)


def centred_layout(x: torch.Tensor, y: torch.Tensor, lengths: torch.Tensor, log_s: torch.Tensor, *,
                   orders: PermCache | None = None, source: torch.Tensor | None = None) -> tuple[torch.Tensor, Layout]:
    """``ymean [E, 1, 2]`` and the kernel sums' layout of ``x [E, N, 3]``, ``y [E, N, 2]`` (valid rows first,
    ``lengths [E]``) at ``log_s [E, P, 3]``: outputs centred on their mean, rows in the k-d order of the block
    pruning (:func:`~.layout.spatial_layout`); ``orders`` / ``source [E]``: k-d orders already computed for
    these rows (a fit's), looked up by (source, key)."""
    valid = torch.arange(x.shape[1])[None, :] < lengths[:, None]
    ymean, _ = masked_mean_std(y, valid)
    yc = torch.where(valid[..., None], y - ymean, torch.zeros((), dtype=y.dtype))
    key = layout_key(log_s.detach().exp())
    if orders is None or source is None:
        return ymean, spatial_layout(x, yc, lengths, key, x.dtype)
    return ymean, gathered_layout(x, yc, orders.perms(x, lengths, source, key), key, x.dtype)
