"""KernelRegressor as a differentiable module on every backend (gradcheck, float32 against float64,
an Adam fit of Σ⁻¹), the backends' agreement on real demonstrations, and robustness: what load_state_dict
refuses, what the compiled kernels refuse, finite outputs for extreme finite inputs."""

from __future__ import annotations

import pytest
import torch

from aopi_torch.regressors import KernelRegressor
from aopi_torch.regressors.kernel import autograd as autograd
from aopi_torch.regressors.kernel import backends as backends
from aopi_torch.regressors.kernel.backends import native as native_mod
from aopi_torch.regressors.kernel.backends import numba_jit as numba_mod
from aopi_torch.regressors.kernel.index import spatial_layout
from aopi_torch.regressors.kernel.layout import layout_key
from aopi_torch.regressors.synthetic import positioning_like_data

COMPILED = ["native", "numba"]


def _data(n: int, seed: int, e: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    return positioning_like_data(n, num_experiments=e, generator=torch.Generator().manual_seed(seed))


def _demonstrations(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The 9 scripted demonstrations the trainer starts a seed from (valid rows of obs [N, 3], act [N, 2])."""
    from aopi_torch.envs.goals import sample_goals
    from aopi_torch.envs.segway import SegwayParams
    from aopi_torch.teachers.simulated.demonstrator import Demonstrator

    goals = sample_goals((1, 9), generator=torch.Generator().manual_seed(seed))
    ro = Demonstrator(seed=seed, robot=SegwayParams()).demonstrate(goals)
    valid = ro["valid"].reshape(-1)
    return ro["observation"].reshape(valid.shape[0], -1)[valid], ro["action"].reshape(valid.shape[0], -1)[valid]


def test_default_backend_is_compiled_and_falls_back_to_numba_without_a_compiler(monkeypatch) -> None:
    assert backends.resolve("auto") == "native"  # g++ exists on the dev machine and in CI
    monkeypatch.setitem(backends._AVAILABLE, "native", False)
    assert backends.resolve("auto") == "numba"
    with pytest.raises(RuntimeError, match="C\\+\\+ compiler"):
        backends.resolve("native")


# ---------------------------------------------------------------------- autograd
def _fitted(per_output: bool, dtype: torch.dtype, backend: str = "auto", n: int = 40) -> KernelRegressor:
    obs, act = _data(n, seed=30)
    reg = KernelRegressor(per_output=per_output, backend=backend)  # type: ignore[arg-type]
    reg.fit(obs.to(dtype), act.to(dtype))
    return reg


@pytest.mark.parametrize("per_output", [False, True])
def test_gradcheck_predict_and_loo_mse_on_the_default_backend(per_output: bool) -> None:
    reg = _fitted(per_output, torch.float64)
    kern = reg._kernels()
    assert kern.name == "native"
    obs, act = _data(40, seed=30)
    log_s = reg.log_inv_bandwidth.detach().clone().requires_grad_(True)
    q = _data(6, seed=31)[0].double().requires_grad_(True)
    _, lay = reg._predict_centres()  # centred, sorted centres in float64

    def pred(q: torch.Tensor, log_s: torch.Tensor) -> torch.Tensor:
        return autograd.predict(q[None], log_s, lay.xt, lay.yt, reg._len, kern)

    assert torch.autograd.gradcheck(pred, (q, log_s), eps=1e-6, atol=1e-6, rtol=1e-5)
    x, y = obs.double()[None], act.double()[None]
    loo_lay = spatial_layout(x, y - y.mean(1, keepdim=True), torch.tensor([40]), layout_key(log_s.exp()), torch.float64)

    def loo(log_s: torch.Tensor) -> torch.Tensor:
        return autograd.loo_mse(log_s, loo_lay.rank, loo_lay.xt, loo_lay.yt, torch.tensor([40]), kern)

    assert torch.autograd.gradcheck(loo, (log_s,), eps=1e-6, atol=1e-7, rtol=1e-5)
    # the module's own loo_mse is that function, on the same data
    with torch.no_grad():
        reg.log_inv_bandwidth.copy_(log_s)
    torch.testing.assert_close(reg.loo_mse(obs.double(), act.double()), loo(log_s)[0].detach())


# one Σ⁻¹ per output (~7 s) is slow and run by CI; one shared Σ⁻¹ stays in the default run
@pytest.mark.parametrize("per_output", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_float32_gradients_match_the_float64_torch_path(per_output: bool) -> None:
    obs, act = _data(300, seed=32)
    q = _data(20, seed=33)[0]
    grads = {}
    for backend, dt in (("auto", torch.float32), ("numba", torch.float32), ("torch", torch.float64)):
        reg = KernelRegressor(per_output=per_output, backend=backend)  # type: ignore[arg-type]
        reg.fit(obs, act)  # float32 fit: the same Σ⁻¹ to float32 rounding whichever backend
        if dt == torch.float64:
            state = reg.state_dict()
            state.update(log_s=state["log_s"].double(), obs=state["obs"].double(), act=state["act"].double())
            reg.load_state_dict(state)
        with torch.no_grad():  # away from the optimum, where the LOO gradient is not ~0
            reg.log_inv_bandwidth.add_(torch.tensor([0.3, -0.2, 0.5], dtype=dt))
        qq = q.detach().clone().to(dt).requires_grad_(True)
        out = reg.predict(qq)
        (out * torch.tensor([1.0, -2.0], dtype=dt)).sum().backward()
        gq, gs_pred = qq.grad.clone(), reg.log_inv_bandwidth.grad.clone()
        reg.log_inv_bandwidth.grad = None
        mse = reg.loo_mse(obs.to(dt), act.to(dt))
        (mse * torch.tensor([1.0, 3.0], dtype=dt)).sum().backward()
        grads[backend] = (out.detach(), gq, gs_pred, mse.detach(), reg.log_inv_bandwidth.grad.clone())
    ref = [t.double() for t in grads["torch"]]
    for backend in ("auto", "numba"):
        for got, want in zip(grads[backend], ref):
            torch.testing.assert_close(got.double(), want, atol=2e-4 * float(want.abs().max()), rtol=1e-3)
    assert ref[2].abs().max() > 1e-3 and ref[4].abs().max() > 1e-4 * ref[3].max()  # real slopes


def test_adam_on_loo_mse_from_unit_inverse_bandwidth_reaches_the_default_fit() -> None:
    obs, act = _data(400, seed=34)
    best = KernelRegressor(per_output=True)
    target = best.fit(obs, act).fit_error
    reg = KernelRegressor(per_output=True, max_iter=0)
    reg.fit(obs, act)
    with torch.no_grad():
        reg.log_inv_bandwidth.zero_()  # Σ⁻¹ = 1
    opt = torch.optim.Adam(reg.parameters(), lr=0.1)
    for _ in range(300):
        opt.zero_grad()
        reg.loo_mse(obs, act).mean().backward()
        opt.step()
    got = reg.loocv_mse(obs, act)
    assert got <= 1.02 * target, (got, target)
    start = KernelRegressor(per_output=True, max_iter=0)
    start.fit(obs, act)
    with torch.no_grad():
        start.log_inv_bandwidth.zero_()
    assert start.loocv_mse(obs, act) > 1.5 * target  # Σ⁻¹ = 1 is far from the optimum: Adam did the work


# ---------------------------------------------------------------------- one optimum
def _same_optimum(seeds: tuple[int, ...], per_output: bool, names: tuple[str, ...]) -> None:
    for seed in seeds:
        obs, act = _demonstrations(seed)
        assert obs.shape[0] > 1400  # ~1 500-1 900 points, as in a reproduction's demonstration phase
        fits = {}
        for backend in names:
            reg = KernelRegressor(per_output=per_output, backend=backend)  # type: ignore[arg-type]
            report = reg.fit(obs, act)
            assert report.extra["backend"] == backend and report.extra["converged"]
            fits[backend] = (reg.inv_bandwidth, report.fit_error)
        s_ref, mse_ref = fits[names[0]]
        for backend in names[1:]:
            s, mse = fits[backend]
            if {backend, names[0]} == {"native", "numba"}:  # one numerical contract: the same bits
                assert torch.equal(s, s_ref) and mse == mse_ref, (seed, backend)
            torch.testing.assert_close(s, s_ref, atol=0.0, rtol=1e-3, msg=f"seed {seed} {backend} Σ⁻¹")
            assert mse == pytest.approx(mse_ref, rel=1e-5), (seed, backend)


# one Σ⁻¹ per output (~10 s) is slow and run by CI; one shared Σ⁻¹ stays in the default run
@pytest.mark.parametrize("per_output", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_compiled_backends_fit_the_same_optimum_on_demonstrations(per_output: bool) -> None:
    _same_optimum((0, 4), per_output, ("native", "numba"))


@pytest.mark.slow  # the dense torch backend runs the cold fit's thirteen starts: minutes on two cores
def test_every_backend_fits_the_same_optimum_on_demonstrations() -> None:
    _same_optimum((0, 3), False, ("native", "numba", "torch"))


@pytest.mark.slow
@pytest.mark.parametrize("per_output", [False, True])
def test_every_backend_fits_the_same_optimum_on_five_seeds(per_output: bool) -> None:
    _same_optimum((0, 1, 2, 3, 4), per_output, ("native", "numba", "torch"))


# ---------------------------------------------------------------------- one ulp
ULP_RTOL = 1e-3  # the stated tolerance: a one-ulp change of the observations moves Σ⁻¹ by less than this


def _one_ulp(obs: torch.Tensor, seed: int) -> torch.Tensor:
    """Every observation moved by one ulp, up or down at random."""
    up = torch.rand(obs.shape, generator=torch.Generator().manual_seed(seed)) < 0.5
    return torch.where(up, torch.nextafter(obs, torch.tensor(float("inf"))), torch.nextafter(obs, torch.tensor(-float("inf"))))


def _ulp_robust(backend: str, per_output: bool) -> None:
    for seed in (0, 4):
        obs, act = _demonstrations(seed)
        ref = KernelRegressor(per_output=per_output, backend=backend)  # type: ignore[arg-type]
        ref.fit(obs, act)
        for trial in range(2):
            moved = _one_ulp(obs, 100 * seed + trial)
            assert bool((moved != obs).all())
            reg = KernelRegressor(per_output=per_output, backend=backend)  # type: ignore[arg-type]
            reg.fit(moved, act)
            torch.testing.assert_close(reg.inv_bandwidth, ref.inv_bandwidth, atol=0.0, rtol=ULP_RTOL,
                                       msg=f"seed {seed}, trial {trial}: Σ⁻¹ moved by more than {ULP_RTOL}")


# numba (the native build's bits, ~36 s) is slow and run by CI; native stays in the default run
@pytest.mark.parametrize("backend", ["native", pytest.param("numba", marks=pytest.mark.slow)])
@pytest.mark.parametrize("per_output", [False, True])
def test_a_one_ulp_change_of_the_demonstrations_barely_moves_the_fit(backend: str, per_output: bool) -> None:
    _ulp_robust(backend, per_output)


@pytest.mark.slow
@pytest.mark.parametrize("per_output", [False, True])
def test_a_one_ulp_change_of_the_demonstrations_barely_moves_the_torch_fit(per_output: bool) -> None:
    _ulp_robust("torch", per_output)


# ---------------------------------------------------------------------- robustness
def _state(per_output: bool = False) -> dict:
    obs, act = _data(50, seed=35, e=2)
    reg = KernelRegressor(per_output=per_output)
    reg.fit(obs, act, lengths=torch.tensor([50, 30]))
    return reg.state_dict()


@pytest.mark.parametrize(
    "change",
    [
        {"lengths": torch.tensor([50, 51])},  # beyond N
        {"lengths": torch.tensor([-1, 3])},
        {"lengths": torch.tensor([50.0, 30.0])},
        {"lengths": torch.tensor([50, 30, 2])},
        {"log_s": torch.zeros(2, 2, 3)},  # per_output=False holds P = 1
        {"log_s": torch.full((2, 1, 3), float("nan"))},
        {"obs": torch.zeros(2, 50, 2)},
        {"act": torch.zeros(2, 49, 2)},
        {"obs": torch.full((2, 50, 3), float("inf"))},
        {"obs": torch.full((2, 50, 3), 1e30)},
        {"obs": torch.zeros(2, 50, 3, dtype=torch.float64)},  # act is float32
        {"batched": False},  # two experiments
        {"config": {"per_output": False}},
        {"loo_draws": -1},
    ],
)
def test_load_state_dict_refuses_malformed_states_with_one_line(change: dict) -> None:
    state = {**_state(), **change}
    reg = KernelRegressor()
    good = _state()
    reg.load_state_dict(good)
    before = reg.predict(_data(3, seed=36, e=2)[0])
    with pytest.raises(ValueError) as err:
        reg.load_state_dict(state)
    assert "\n" not in str(err.value)
    torch.testing.assert_close(reg.predict(_data(3, seed=36, e=2)[0]), before)  # left as it was


def test_padding_beyond_lengths_may_hold_anything_in_a_loaded_state() -> None:
    state = _state()
    state["obs"] = state["obs"].clone()
    state["obs"][1, 30:] = float("nan")  # padding of experiment 1
    reg = KernelRegressor()
    reg.load_state_dict(state)
    assert torch.isfinite(reg.predict(_data(3, seed=36, e=2)[0])).all()


@pytest.mark.parametrize("backend", COMPILED)
def test_compiled_kernels_refuse_indices_outside_their_tensors(backend: str) -> None:
    mod = native_mod if backend == "native" else numba_mod
    kern = backends.get(backend)
    obs, act = _data(20, seed=37, e=1)
    xt, yt = obs.transpose(1, 2).contiguous(), act.transpose(1, 2).contiguous()
    s = torch.ones(1, 1, 3)
    n = torch.tensor([20])
    bad_calls = [
        lambda: kern.loo(torch.tensor([[0, 20]]), xt, yt, n, s),  # row 20 of 20
        lambda: kern.loo(torch.tensor([[0, 5]]), xt, yt, torch.tensor([4]), s),  # row 5 of 4 valid
        lambda: kern.loo(torch.tensor([[-2]]), xt, yt, n, s),
        lambda: kern.loo(torch.tensor([[0]]), xt, yt, torch.tensor([21]), s),  # lengths > N
        lambda: kern.predict(torch.zeros(1, 2, 3), xt, yt, torch.tensor([21]), s),
        lambda: kern.predict(torch.zeros(2, 2, 3), xt, yt, n, s),  # E mismatch
        lambda: kern.predict(torch.zeros(1, 2, 3), xt, yt[:, :, :5], n, s),
        lambda: kern.predict(torch.zeros(1, 2, 3), xt, yt, n, torch.ones(1, 3, 3)),
        lambda: kern.loo(torch.tensor([[0]]), xt, yt, n, s, active=torch.ones(2, 1, dtype=torch.bool)),
        lambda: kern.loss_sums(torch.tensor([[0, 99]]), xt, yt, n, s),
    ]
    for call in bad_calls:
        with pytest.raises(ValueError):
            call()
    assert mod is not None


@pytest.mark.parametrize("backend", ["native", "numba", "torch"])
def test_extreme_finite_inputs_give_finite_outputs_or_a_clear_refusal(backend: str) -> None:
    gen = torch.Generator().manual_seed(38)
    cases = [
        (torch.rand(60, 3, generator=gen) * 2e6 - 1e6, torch.rand(60, 2, generator=gen) * 2e6 - 1e6),  # the full range
        (1e6 - torch.rand(60, 3, generator=gen) * 1e-1, torch.rand(60, 2, generator=gen)),  # tiny spread, far out
        (torch.rand(60, 3, generator=gen) * 1e-30, torch.rand(60, 2, generator=gen) * 1e-30),  # subnormal-ish
        (torch.zeros(60, 3), torch.rand(60, 2, generator=gen)),  # every row the same point
    ]
    far = torch.tensor([[3e38, -3e38, 1.0], [0.0, 0.0, 0.0], [-1e20, 5.0, 1e38]])
    for obs, act in cases:
        reg = KernelRegressor(per_output=True, backend=backend)  # type: ignore[arg-type]
        report = reg.fit(obs, act)
        assert torch.isfinite(torch.tensor(report.fit_error)) and torch.isfinite(reg.inv_bandwidth).all()
        q = far.clone().requires_grad_(True)
        out = reg.predict(q)
        out.sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(q.grad).all()
        assert torch.isfinite(reg.log_inv_bandwidth.grad).all()
        assert torch.isfinite(reg.loo_mse(obs, act)).all()
    with pytest.raises(ValueError, match="1e\\+06"):
        KernelRegressor(backend=backend).fit(torch.full((10, 3), 2e6), torch.zeros(10, 2))  # type: ignore[arg-type]
