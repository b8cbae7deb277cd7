"""Per-seed noise streams: an experiment's results do not depend on the other seeds in its batch."""

from __future__ import annotations

import pytest
import torch
from aopi_torch.helpers import CounterNoise

from aopi_torch.config import TrainConfig
from aopi_torch.trainer import Trainer

SMALL = {"num_demos": 3, "num_test_goals": 6, "eval_every": 2, "max_steps": 240}


def _rows(result, variant, seed):
    e = result.experiments.index((variant, seed))
    n = int(result.dataset.length[e])
    return {k: result.dataset.data[k][e, :n] for k in ("observation", "action", "source", "run", "operator")}


@pytest.mark.slow  # a protocol run alone and in a batch of three: ~11 s (CI runs it)
def test_a_seed_alone_equals_the_same_seed_in_a_bigger_batch():
    # knn: every number of seed 3 is the same alone and beside other seeds, whatever the variants' order
    runs = {"fb": 3, "fb_h": 3, "m_demo": 2}
    kw = {**SMALL, "regressor": "knn", "fb_h_demo_runs": 1, "practice_runs": runs}
    alone = Trainer(TrainConfig(seeds=[3], **kw), path_figures=False).run()
    batch = Trainer(TrainConfig(seeds=[1, 3, 8], variants=["m_demo", "base", "fb", "fb_h"], **kw),
                    path_figures=False).run()
    for v in ("base", "fb", "fb_h", "m_demo"):
        a, b = alone.experiments.index((v, 3)), batch.experiments.index((v, 3))
        for key in ("success_rate", "pos_error_m", "heading_error_rad", "dataset_size"):
            assert torch.equal(alone.final[key][a], batch.final[key][b]), (v, key)
            assert torch.equal(alone.curve[key][a], batch.curve[key][b]), (v, key)
        ra, rb = _rows(alone, v, 3), _rows(batch, v, 3)
        assert all(torch.equal(ra[k], rb[k]) for k in ra), v
        assert torch.equal(alone.operator_counts[a], batch.operator_counts[b])


def test_kernel_fit_and_demonstrations_do_not_depend_on_the_batch():
    # the kernel's fit decisions (sampled LOO, float64 polish, prefit) are per experiment, so seed 3's
    # demonstrations and its fitted Σ⁻¹ are the same alone and in a batch. (Later rounds can differ in
    # the last bits: vectorised sin / cos / exp round a tensor's tail differently, and the closed loop
    # may amplify that.)
    kw = {**SMALL, "regressor": "kernel", "practice_runs": {"m_demo": 1}}
    alone = Trainer(TrainConfig(seeds=[3], variants=["m_demo"], **kw), path_figures=False)
    alone.run()
    batch = Trainer(TrainConfig(seeds=[3, 1, 8, 2], variants=["base", "m_demo"], **kw), path_figures=False)
    batch.run()
    b = batch.experiments.index(("m_demo", 3))
    ra, rb = _rows_of(alone.dataset, 0), _rows_of(batch.dataset, b)
    assert all(torch.equal(ra[k], rb[k]) for k in ra)
    assert torch.equal(alone.regressor.state_dict()["log_s"][0], batch.regressor.state_dict()["log_s"][b])


def _rows_of(dataset, e):
    n = int(dataset.length[e])
    return {k: dataset.data[k][e, :n] for k in ("observation", "action", "source", "run")}


def test_base_scores_the_same_at_every_evaluation():
    # the evaluation noise is keyed by (seed, runs done): an unchanged policy gets an unchanged score
    cfg = TrainConfig(seeds=[0], variants=["base", "fb"], practice_runs={"fb": 2}, regressor="knn", **SMALL)
    result = Trainer(cfg, path_figures=False).run()
    base, fb = result.index("base"), result.index("fb")
    curve = result.curve["pos_error_m"]
    assert torch.equal(curve[base, 0], curve[base, -1]) and torch.equal(curve[base, 0], curve[fb, 0])


def test_counter_noise_is_standard_normal_and_row_independent():
    z = CounterNoise(torch.arange(200)).normal(0, (200, 500))
    assert abs(float(z.mean())) < 0.01 and abs(float(z.std()) - 1.0) < 0.01
    assert abs(float(((z - z.mean()) ** 4).mean() / z.var() ** 2) - 3.0) < 0.1  # Gaussian kurtosis
    # distinct keys, steps and purposes give uncorrelated numbers
    other = [CounterNoise(torch.arange(200, 400)).normal(0, (200, 500)),
             CounterNoise(torch.arange(200)).normal(1, (200, 500)),
             CounterNoise(torch.arange(200)).derive(7).normal(0, (200, 500))]
    for w in other:
        assert abs(float(torch.corrcoef(torch.stack([z.flatten(), w.flatten()]))[0, 1])) < 0.01
    # a row is the same alone, in another batch, and with a longer trailing shape (prefix-consistent)
    keys = torch.tensor([5, 2**62 + 11, -3])
    full = CounterNoise(keys).normal(4, (3, 2, 4))
    assert torch.equal(full[1], CounterNoise(keys[1:2]).normal(4, (1, 2, 4))[0])
    with pytest.raises(ValueError, match="must start with"):
        CounterNoise(keys).normal(0, (2, 4))


def _lowbias32_reference(x: torch.Tensor) -> torch.Tensor:
    """lowbias32 written out in int64 torch ops, each product split in 16-bit halves (no overflow)."""

    def mul32(v: torch.Tensor, c: int) -> torch.Tensor:
        return (v * (c & 0xFFFF) + (((v * (c >> 16)) & 0xFFFF) << 16)) & 0xFFFFFFFF

    x = x ^ (x >> 16)
    x = mul32(x, 0x7FEB352D)
    x = x ^ (x >> 15)
    x = mul32(x, 0x846CA68B)
    return x ^ (x >> 16)


def test_the_stream_hash_is_lowbias32_on_every_input_it_is_given():
    from aopi_torch.helpers import _lowbias32

    g = torch.Generator().manual_seed(5)
    # a derived key's high half is hashed after an XOR with (hash + 1), which can reach 2^32: inputs to 2^34
    x = torch.cat([torch.randint(0, 2**34, (50_000,), generator=g),
                   torch.tensor([0, 1, 2**16, 2**32 - 1, 2**32, 2**32 + 2**16, 2**33, 2**34 - 1])])
    assert torch.equal(_lowbias32(x), _lowbias32_reference(x))
    assert _lowbias32(x).dtype == torch.int64 and int(_lowbias32(x).max()) < 2**32
