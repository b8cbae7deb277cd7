"""The batched kernel fit: many experiments in one Newton computation, each on its own.

- fitting E experiments together gives, bit for bit, what E separate fits give (cold with its prefit and
  restarts, warm with the float64 polish, warm on sampled LOO rows where the Newton decrement stops it,
  per-output Σ⁻¹, an unchanged experiment that is not re-fitted);
- experiments whose Newton problems have stopped leave the batch: the backend is asked for exactly the
  rows the separate fits ask for, not for the whole batch at every evaluation of the slowest one;
- experiments that hold the same rows and start are fitted once: a batch with copies gives the bits of the batch
  without them, and the backend is asked for the rows of the distinct experiments only; copies that differ in
  one bit of one row (or of the start, or in the sign of a zero) are fitted on their own;
- predict's layouts after a fit are rebuilt only for the experiments that fit changed (copies share one), and are
  the tensors a fresh build of every experiment's gives;
- a Newton step rebuilds the k-d layout only of the experiments whose layout key moved, once per distinct
  (rows, key): the restarts of a cold fit share their experiment's layouts;
- the warm Newton decrement is the constant docs/scaling.md gives with its tuning evidence.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from aopi_torch.regressors import KernelRegressor
from aopi_torch.regressors.kernel import fit as kfit
from aopi_torch.regressors.synthetic import positioning_like_data

E = 4
N_FIRST = torch.tensor([300, 560, 610, 420])
# the second fit: experiment 1 unchanged (not re-fitted), the others grown by different amounts
N_SECOND = N_FIRST + torch.tensor([40, 0, 90, 180])


def _data(seed: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    return positioning_like_data(int(N_SECOND.max()) + 10, num_experiments=E,
                                 generator=torch.Generator().manual_seed(seed))


class _Recorder:
    """Wraps a backend's ``loss_sums``: per call, the experiments and the valid query rows it was handed."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: list[tuple[int, int]] = []
        original = KernelRegressor._kernels

        def kernels(reg: KernelRegressor) -> Any:
            kern = original(reg)
            inner = kern.loss_sums

            def loss_sums(qidx: torch.Tensor, *args: Any, **kwargs: Any) -> torch.Tensor:
                self.calls.append((int(qidx.shape[0]), int((qidx >= 0).sum())))
                return inner(qidx, *args, **kwargs)

            return kern._replace(loss_sums=loss_sums)

        monkeypatch.setattr(KernelRegressor, "_kernels", kernels)

    def take(self) -> tuple[int, int]:
        """(experiment-evaluations, row-evaluations) since the last take."""
        exps, rows = sum(c[0] for c in self.calls), sum(c[1] for c in self.calls)
        self.calls.clear()
        return exps, rows


def _two_fits(obs: torch.Tensor, act: torch.Tensor, first: torch.Tensor, second: torch.Tensor,
              **kw: Any) -> tuple[KernelRegressor, list[Any]]:
    reg = KernelRegressor(**kw)
    reports = [reg.fit(obs, act, lengths=first), reg.fit(obs, act, lengths=second)]
    return reg, reports


CONFIGS = {
    "shared": {},  # cold: prefit (n > 512) and restarts; warm: float64 polish
    "per_output": {"per_output": True},
    # more rows than max_loo_queries: a sampled LOO, never polished, so the warm fit stops at the decrement
    "sampled": {"max_loo_queries": 200},
}


@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_batched_fits_equal_separate_fits_bit_for_bit(config: str) -> None:
    kw = CONFIGS[config]
    obs, act = _data()
    reg, reports = _two_fits(obs, act, N_FIRST, N_SECOND, **kw)
    assert reports[1].extra["refitted"].tolist() == [True, False, True, True]
    for e in range(E):
        # each experiment alone, with only its own rows (no padding)
        k1, k2 = int(N_FIRST[e]), int(N_SECOND[e])
        one, rep1 = _two_fits(obs[e : e + 1, :k2], act[e : e + 1, :k2], N_FIRST[e : e + 1], N_SECOND[e : e + 1],
                              **kw)
        assert torch.equal(reg.log_inv_bandwidth[e], one.log_inv_bandwidth[0]), (config, e)
        for both, alone in zip(reports, rep1):
            assert torch.equal(both.fit_error[e], alone.fit_error[0]), (config, e)
        assert k1 <= k2


@pytest.mark.parametrize("config", sorted(CONFIGS))
def test_converged_experiments_leave_the_batch(config: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The backend is asked, summed over all calls, for exactly the rows the separate fits ask for: an
    experiment whose problems have all stopped (or that is not re-fitted) is not handed to it again."""
    kw = CONFIGS[config]
    obs, act = _data()
    rec = _Recorder(monkeypatch)
    reg = KernelRegressor(**kw)
    reg.fit(obs, act, lengths=N_FIRST)
    rec.take()
    reg.fit(obs, act, lengths=N_SECOND)
    batch_exps, batch_rows = rec.take()
    alone_exps, alone_rows, per_exp = 0, 0, []
    for e in range(E):
        one = KernelRegressor(**kw)
        k = int(N_SECOND[e])
        one.fit(obs[e : e + 1, :k], act[e : e + 1, :k], lengths=N_FIRST[e : e + 1])
        rec.take()
        one.fit(obs[e : e + 1, :k], act[e : e + 1, :k], lengths=N_SECOND[e : e + 1])
        exps, rows = rec.take()
        alone_exps, alone_rows = alone_exps + exps, alone_rows + rows
        per_exp.append(exps)
    # the experiments need different numbers of evaluations (else the batch would cost the same anyway),
    # and the unchanged one none
    assert per_exp[1] == 0 and len(set(per_exp)) >= 3, per_exp
    assert (batch_exps, batch_rows) == (alone_exps, alone_rows)



def test_warm_decrement_is_the_documented_constant() -> None:
    doc = (Path(__file__).resolve().parents[1] / "docs" / "scaling.md").read_text(encoding="utf-8")
    assert f"_WARM_DECREMENT = {kfit._WARM_DECREMENT:g}" in doc


def _copies(obs: torch.Tensor, act: torch.Tensor, order: list[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return obs[order].clone(), act[order].clone(), N_FIRST[order].clone()


@pytest.mark.parametrize("config", ["shared", "sampled"])
def test_copies_of_an_experiment_are_fitted_once(config: str, monkeypatch: pytest.MonkeyPatch) -> None:
    kw = CONFIGS[config]
    obs, act = _data()
    rec = _Recorder(monkeypatch)
    distinct = KernelRegressor(**kw)
    rep_d = distinct.fit(obs[[0, 2]], act[[0, 2]], lengths=N_FIRST[[0, 2]])
    want = rec.take()
    o, a, n = _copies(obs, act, [0, 2, 0, 0, 2])
    reg = KernelRegressor(**kw)
    rep = reg.fit(o, a, lengths=n)
    assert rec.take() == want  # the copies cost nothing
    for e, src in enumerate([0, 1, 0, 0, 1]):
        assert torch.equal(reg.log_inv_bandwidth[e], distinct.log_inv_bandwidth[src]), (config, e)
        assert torch.equal(rep.fit_error[e], rep_d.fit_error[src])
    # a later fit where one copy grew and the others did not: the grown one alone is fitted again
    n2 = n.clone()
    n2[3] += 40
    rep2 = reg.fit(o, a, lengths=n2)
    assert rep2.extra["refitted"].tolist() == [False, False, False, True, False]


def test_copies_that_differ_in_one_bit_are_fitted_apart(monkeypatch: pytest.MonkeyPatch) -> None:
    obs, act = _data()
    rec = _Recorder(monkeypatch)
    for change in ("obs", "act", "zero"):
        o, a, n = _copies(obs, act, [0, 0])
        if change == "obs":
            o[1, 7, 2] = torch.nextafter(o[1, 7, 2], torch.tensor(1e9))
        elif change == "act":
            a[1, int(n[1]) - 1, 0] = torch.nextafter(a[1, int(n[1]) - 1, 0], torch.tensor(-1e9))
        else:
            o[0, 3, 1], o[1, 3, 1] = 0.0, -0.0
        alone = []
        for e in range(2):
            reg = KernelRegressor()
            reg.fit(o[e : e + 1], a[e : e + 1], lengths=n[e : e + 1])
            alone.append((reg, rec.take()))
        reg = KernelRegressor()
        reg.fit(o, a, lengths=n)
        assert rec.take() == tuple(map(sum, zip(alone[0][1], alone[1][1]))), change  # both fitted
        for e in range(2):
            assert torch.equal(reg.log_inv_bandwidth[e], alone[e][0].log_inv_bandwidth[0]), change


def test_a_newton_step_reorders_only_the_experiments_whose_key_moved(monkeypatch: pytest.MonkeyPatch) -> None:
    from aopi_torch.regressors.kernel import index

    calls: list[int] = []
    inner = index.kd_order

    def counted(x: torch.Tensor, lengths: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
        calls.append(int(x.shape[0]))
        return inner(x, lengths, scale)

    monkeypatch.setattr(index, "kd_order", counted)
    rec = _Recorder(monkeypatch)
    obs, act = _data()
    reg = KernelRegressor()
    reg.fit(obs, act, lengths=N_FIRST)  # cold: prefit, first phase, polish, 13 restarts per experiment
    handed, _ = rec.take()
    # every experiment handed to the backend needs its layout; rebuilding the batch's at each new key costs more
    # orders than that (516 against 408 here), keeping each experiment's and sharing them among its restarts
    # under half (143)
    assert 2 * sum(calls) < handed, (sum(calls), handed)
    alone = KernelRegressor()
    alone.fit(obs[:1], act[:1], lengths=N_FIRST[:1])
    assert torch.equal(reg.log_inv_bandwidth[0], alone.log_inv_bandwidth[0])


@pytest.mark.parametrize("config", ["shared", "per_output"])
def test_predict_layouts_carried_over_a_fit_are_those_built_afresh(config: str) -> None:
    from aopi_torch.regressors.kernel.weights import centred_layout

    kw = CONFIGS[config]
    obs, act = _data()
    o, a, n = _copies(obs, act, [0, 1, 0, 2, 3])
    reg = KernelRegressor(**kw)
    q = obs[[0, 1, 0, 2, 3], :64] + 0.05
    reg.fit(o, a, lengths=n)
    first = reg.predict(q)
    for grow in ([0, 0, 40, 90, 0], [0, 0, 0, 0, 0], [25, 0, 0, 0, 60]):  # the copy of 0 grows, then nothing
        n = n + torch.tensor(grow)
        rep = reg.fit(o, a, lengths=n)
        assert rep.extra["refitted"].tolist() == [g > 0 for g in grow]
        got = reg.predict(q)
        ymean, lay = reg._predict_centres()
        want_mean, want = centred_layout(reg._x, reg._y, reg._len, reg.log_inv_bandwidth)
        assert torch.equal(ymean, want_mean)
        for name, g, w in zip(lay._fields, lay, want):
            assert torch.equal(g, w), (config, grow, name)
        fresh = KernelRegressor(**kw)
        fresh.load_state_dict(reg.state_dict())
        assert torch.equal(got, fresh.predict(q)), (config, grow)
    assert not torch.equal(first, got)
