"""The centres' k-d layout and the kernels' box pruning over it: the order both compiled backends compute against
an independent torch reference, pruning that is exact (no pair with a non-zero weight is ever skipped, counted
against a dense float64 computation) and that prunes (visited pairs counted, not timed, against the one-input
sort the kernels used before)."""

from __future__ import annotations

import pytest
import torch

from aopi_torch.regressors.kernel import backends
from aopi_torch.regressors.kernel.backends import counters, native, numba_jit
from aopi_torch.regressors.kernel.index import spatial_layout
from aopi_torch.regressors.kernel.layout import BLOCK, key_scale, layout_key
from aopi_torch.regressors.synthetic import positioning_like_data

COMPILED = ["native", "numba"]
CUT = -80.0


def _reference_order(x: torch.Tensor, n: int, scale: torch.Tensor) -> torch.Tensor:
    """The k-d order of one experiment's first ``n`` rows of ``x [N, 3]``, written from its definition (layout.py):
    a complete tree of ``2^K >= ceil(n / BLOCK)`` blocks, every node stably sorted along its widest input."""
    perm = torch.arange(x.shape[0])
    blocks = -(-n // BLOCK)
    levels = max(blocks - 1, 0).bit_length()
    for t in range(levels):
        rows = BLOCK << (levels - t)
        for a in range(0, n, rows):
            idx = perm[a:min(n, a + rows)]
            pts = x[idx].double()
            span = pts.amax(0) - pts.amin(0)
            dim = int((span * span * scale).argmax())
            perm[a:a + idx.numel()] = idx[torch.argsort(pts[:, dim], stable=True)]
    return perm


def _demonstrations(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The 9 scripted demonstrations the trainer starts a seed from (valid rows of obs [N, 3], act [N, 2])."""
    from aopi_torch.envs.goals import sample_goals
    from aopi_torch.envs.segway import SegwayParams
    from aopi_torch.teachers.simulated.demonstrator import Demonstrator

    goals = sample_goals((1, 9), generator=torch.Generator().manual_seed(seed))
    ro = Demonstrator(seed=seed, robot=SegwayParams()).demonstrate(goals)
    valid = ro["valid"].reshape(-1)
    return ro["observation"].reshape(valid.shape[0], -1)[valid], ro["action"].reshape(valid.shape[0], -1)[valid]


@pytest.fixture(scope="module")
def demo0() -> tuple[torch.Tensor, torch.Tensor]:
    return _demonstrations(0)


# Σ⁻¹ of seed 0's demonstrations (the shared fit, docs/numerics.md) and wider ones, where more blocks take part
S_DEMO = torch.tensor([150.5, 305.6, 740.1])


def test_both_compiled_backends_compute_the_reference_k_d_order() -> None:
    gen = torch.Generator().manual_seed(3)
    x = positioning_like_data(700, num_experiments=3, generator=gen)[0]
    x[1, 100:200] = x[1, 0]  # ties: 100 copies of one point
    x[2, :, 1] = 0.5  # one input constant
    lengths = torch.tensor([700, 533, 31])
    scale = key_scale(layout_key(torch.tensor([[[3.0, 40.0, 9.0]], [[100.0, 1.0, 1.0]], [[1.0, 1.0, 1.0]]])))
    want = torch.stack([_reference_order(x[e], int(lengths[e]), scale[e]) for e in range(3)])
    assert not bool((want[0] == torch.arange(700)).all())  # a real reordering
    assert native.kd_order(x, lengths, scale).equal(want)
    assert numba_jit.kd_order(x, lengths, scale).equal(want)
    # padding rows stay last, in order; each experiment's order depends on its own rows only
    assert want[1, 533:].equal(torch.arange(533, 700))
    assert native.kd_order(x[1:2, :533], lengths[1:2], scale[1:2]).equal(want[1:2, :533])


def test_the_layout_key_changes_only_with_the_binary_exponent_of_s() -> None:
    s = torch.tensor([[[300.0, 2.0, 0.3]], [[500.0, 3.9, 0.26]], [[513.0, 3.9, 0.26]]])
    k = layout_key(s)
    assert k[0] == k[1] and k[1] != k[2]
    assert key_scale(k)[0].tolist() == [512.0, 4.0, 0.5]


def _dense_nonzero(q: torch.Tensor, xt: torch.Tensor, s: torch.Tensor, n: int, self_rows: torch.Tensor | None,
                   cut: float) -> int:
    """Pairs (query, centre) whose logit minus the query's largest is at least ``cut`` (float64, dense)."""
    x = xt[0, :, :n].T.double()
    logits = -(((q.double()[:, None, :] - x[None]) ** 2) * s.double()).sum(-1)  # [Q, n]
    if self_rows is not None:
        logits[torch.arange(len(self_rows)), self_rows] = -float("inf")
    return int((logits - logits.amax(1, keepdim=True) >= cut).sum())


@pytest.mark.parametrize("backend", COMPILED)
@pytest.mark.parametrize("widen", [1.0, 0.05])
def test_pruning_never_skips_a_pair_whose_weight_is_not_zero(backend: str, widen: float, demo0) -> None:
    """Every skipped group and block holds only exact zeros: the kernels' own count of non-zero pairs in blocks
    they skipped is 0, and their count of non-zero pairs in visited blocks is the dense count (float64: between
    the pairs above the cut + 0.1 and those above the cut - 0.1)."""
    obs, act = demo0
    n = obs.shape[0]
    s = (S_DEMO * widen).view(1, 1, 3)
    lay = spatial_layout(obs[None], act[None] - act.mean(0), torch.tensor([n]), layout_key(s))
    kern = backends.get(backend)  # type: ignore[arg-type]
    q = (obs[::7] + 0.3 / S_DEMO.sqrt())[None]
    rows = torch.arange(0, n, 5)
    with counters.count_pairs() as c:
        kern.predict(q, lay.xt, lay.yt, torch.tensor([n]), s)
        kern.loss_sums(rows[None], lay.xt, lay.yt, torch.tensor([n]), s)
    xq = lay.xt[0, :, rows].T
    for kind, qq, self_rows in (("predict", q[0], None), ("loo", xq, rows)):
        got = c[kind]
        assert got.missed == 0, (kind, got)
        lo = _dense_nonzero(qq, lay.xt, s[0], n, self_rows, CUT + 0.1)
        hi = _dense_nonzero(qq, lay.xt, s[0], n, self_rows, CUT - 0.1)
        assert lo <= got.needed <= hi, (kind, lo, got.needed, hi)
        assert got.queries == qq.shape[0] and got.visited >= got.needed > qq.shape[0]
        assert got.visited < n * qq.shape[0]  # something was pruned


def _one_input_order(x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """The order the kernels ran over before the k-d layout: rows sorted along the input of largest s · var."""
    dim = int((s * x.var(0)).argmax())
    return torch.argsort(x[:, dim], stable=True)


def _visited_before(q: torch.Tensor, x: torch.Tensor, s: torch.Tensor, self_rows: torch.Tensor | None) -> int:
    """The pairs the kernels visited before the k-d layout (float64 model): ``x [N, 3]`` sorted along one input,
    blocks of 256 with their boxes, the best-bound block first (a LOO row: its own), then every block whose
    bound reaches the running maximum - 81, in index order."""
    perm = _one_input_order(x, s)
    xs = x[perm].double()
    n, nb = xs.shape[0], 256
    logits = -(((q.double()[:, None, :] - xs[None]) ** 2) * s.double()).sum(-1)  # [Q, N]
    blocks = [(k, min(n, k + nb)) for k in range(0, n, nb)]
    lo = torch.stack([xs[a:b].amin(0) for a, b in blocks])
    hi = torch.stack([xs[a:b].amax(0) for a, b in blocks])
    gap = torch.clamp(torch.maximum(lo[None] - q.double()[:, None], q.double()[:, None] - hi[None]), min=0)
    bound = -(gap * gap * s.double()).sum(-1)  # [Q, blocks]
    if self_rows is not None:
        pos = torch.empty_like(perm).scatter_(0, perm, torch.arange(n))[self_rows]
        logits[torch.arange(len(pos)), pos] = -float("inf")
        first = pos // nb
    else:
        first = bound.argmax(1)
    bmax = torch.stack([logits[:, a:b].amax(1) for a, b in blocks], dim=1)  # [Q, blocks]
    m = bmax.gather(1, first[:, None]).squeeze(1)
    sizes = torch.tensor([b - a for a, b in blocks])
    visited = sizes[first].clone()
    for k in range(len(blocks)):
        go = (bound[:, k] - m >= CUT - 1.0) & (first != k)
        visited += torch.where(go, sizes[k], 0)
        m = torch.where(go, torch.maximum(m, bmax[:, k]), m)
    return int(visited.sum())


@pytest.mark.parametrize("backend", COMPILED)
def test_the_k_d_layout_visits_far_fewer_pairs_than_a_one_input_sort(backend: str, demo0) -> None:
    """Counted, not timed, on seed 0's demonstrations at their fitted Σ⁻¹, for the fit's LOO rows and for
    predictions near the data: the k-d layout visits at most 0.35 of the pairs the one-input sort in blocks of 256
    visited before (measured: ~0.28), at most 0.65 of that sort's in today's blocks of 32 (~0.5), and at most 4
    times the exact floor (~3); the floor itself does not depend on the order (it is the same pairs)."""
    obs, act = demo0
    n = obs.shape[0]
    s = S_DEMO.view(1, 1, 3)
    yc = act - act.mean(0)
    kern = backends.get(backend)  # type: ignore[arg-type]
    q = (obs[::3] + 0.3 / S_DEMO.sqrt())[None]
    seen = {}
    outs = {}
    for name in ("kd", "one input"):
        if name == "kd":
            lay = spatial_layout(obs[None], yc[None], torch.tensor([n]), layout_key(s))
            xt, yt, rank = lay.xt, lay.yt, lay.rank[0]
        else:
            perm = _one_input_order(obs, S_DEMO)
            xt, yt = obs[perm].T[None].contiguous(), yc[perm].T[None].contiguous()
            rank = torch.empty_like(perm).scatter_(0, perm, torch.arange(n))
        with counters.count_pairs() as c:
            pred = kern.predict(q, xt, yt, torch.tensor([n]), s)[0]
            yhat = kern.loo(rank[None], xt, yt, torch.tensor([n]), s)[0]
        seen[name] = c
        outs[name] = (pred, yhat)  # LOO rows in the original order
    before = {"predict": _visited_before(q[0], obs, S_DEMO, None), "loo": _visited_before(obs, obs, S_DEMO, torch.arange(n))}
    for kind in ("predict", "loo"):
        kd, old = seen["kd"][kind], seen["one input"][kind]
        assert kd.missed == old.missed == 0
        assert kd.needed == old.needed
        assert kd.visited <= 0.35 * before[kind], (kind, kd.visited, before[kind])
        assert kd.visited <= 0.65 * old.visited, (kind, kd.visited, old.visited)
        assert kd.visited <= 4 * kd.needed, (kind, kd.visited, kd.needed)
    # the same numbers to float32 summation order
    for a, b in zip(outs["kd"], outs["one input"]):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_counting_is_off_outside_a_count_block() -> None:
    assert counters.new_buffer() is None and not counters.counting()
    with counters.count_pairs() as c:
        assert counters.counting()
    assert not counters.counting() and c["loo"].calls == 0


@pytest.mark.parametrize("groups", [1, 2])
@pytest.mark.parametrize("widen", [1.0, 0.3])
def test_the_native_leave_one_out_pass_computes_half_blocks_with_the_bits_of_whole_ones(groups: int, widen: float,
                                                                                        demo0) -> None:
    """The C++ pass tests both halves of each block it visits and computes only a half that can hold a non-zero
    weight; numba computes whole blocks. Fewer pairs, and the same bits of every output (float32 and float64)."""
    obs, act = demo0
    n = obs.shape[0]
    s = (S_DEMO * widen).repeat(groups, 1)[None] * torch.tensor([1.0, 1.3])[:groups, None]
    rows = torch.arange(0, n, 3)[None]
    for dtype in (torch.float32, torch.float64):
        lay = spatial_layout(obs[None], act[None] - act.mean(0), torch.tensor([n]), layout_key(s), dtype)
        sq = lay.rank.gather(1, rows)
        got, visited = {}, {}
        for name in COMPILED:
            kern = backends.get(name)  # type: ignore[arg-type]
            with counters.count_pairs() as c:
                terms = kern.loo(sq, lay.xt, lay.yt, torch.tensor([n]), s.to(dtype), hessian=True)
                sums = kern.loss_sums(sq, lay.xt, lay.yt, torch.tensor([n]), s.to(dtype))
            got[name], visited[name] = [*terms, sums], c["loo"].visited
            assert c["loo"].missed == 0
        assert visited["native"] < 0.9 * visited["numba"], visited  # halves were left out
        for a, b in zip(got["native"], got["numba"]):
            assert a.dtype == b.dtype and torch.equal(a, b) and torch.equal(a.signbit(), b.signbit())
