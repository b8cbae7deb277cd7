"""The trainer's reuse of evaluation scores: a policy scored before on the same test set and noise key is not
rolled out again, and what it reuses is exactly what a fresh evaluation gives."""

from __future__ import annotations

import pytest

import torch

from aopi_torch import TrainConfig, Trainer
from aopi_torch.callbacks import Callback, CallbackList
from aopi_torch.dataset import Source
from aopi_torch.results import RoundInfo


def _config(**kw: object) -> TrainConfig:
    base = dict(seeds=[0, 1], variants=["base", "fb", "fb_h", "m_demo"], practice_runs={"fb": 3, "fb_h": 3, "m_demo": 3},
                fb_h_demo_runs=2, num_demos=2, num_test_goals=4, eval_every=1, max_steps=90)
    base.update(kw)
    return TrainConfig(**base)  # type: ignore[arg-type]


class _Reads(Callback):
    """A callback that reads the evaluation rollout: the trainer must then roll out every experiment."""

    def __init__(self) -> None:
        self.rollouts: list[object] = []

    def on_evaluation(self, trainer, info, errors, rollout, goals):  # type: ignore[no-untyped-def]
        self.rollouts.append(rollout)


def _count_rollout_rows(trainer: Trainer) -> list[int]:
    """Wrap the trainer's rollouts: the experiments each one executes."""
    rows: list[int] = []
    inner = trainer._rollout

    def counted(env, goals, experiments=None, noise_keys=None):  # type: ignore[no-untyped-def]
        rows.append(goals.shape[0])
        return inner(env, goals, experiments=experiments, noise_keys=noise_keys)

    trainer._rollout = counted  # type: ignore[method-assign]
    return rows


def _evaluate(trainer: Trainer, *, reuse: bool) -> dict[str, torch.Tensor]:
    trainer._callbacks = CallbackList([] if reuse else [_Reads()])
    info = RoundInfo(trainer.state.round, torch.ones(trainer.E, dtype=torch.bool), trainer.dataset.length.clone(),
                     torch.zeros(trainer.E, dtype=torch.int64), None)
    return trainer.evaluate(info, who=info.active)


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_run_that_reuses_scores_gives_the_curve_of_one_that_rolls_out_everything() -> None:
    reused = Trainer(_config(), path_figures=False).run()
    reader = _Reads()
    fresh = Trainer(_config(), path_figures=False).run(callbacks=[reader])
    assert all(ro is not None for ro in reader.rollouts)
    for k in reused.curve:
        assert torch.equal(reused.curve[k], fresh.curve[k]), k
    assert torch.equal(reused.curve_mask, fresh.curve_mask) and torch.equal(reused.curve_run, fresh.curve_run)


@pytest.mark.slow  # a trainer run (.ci/run runs it)
def test_run_zero_rolls_out_each_seed_once_and_a_repeat_rolls_out_nothing() -> None:
    trainer = Trainer(_config(), path_figures=False)
    trainer.demonstration_phase()
    rows = _count_rollout_rows(trainer)
    first = _evaluate(trainer, reuse=True)
    assert rows == [2]  # 8 experiments, 2 seeds: every variant starts from its seed's Base policy
    again = _evaluate(trainer, reuse=True)
    assert rows == [2] and _same(first, again)
    assert _same(first, _evaluate(trainer, reuse=False)) and rows[-1] == 8


def test_a_reused_score_is_never_stale_after_the_noise_or_the_policy_changes() -> None:
    trainer = Trainer(_config(), path_figures=False)
    trainer.demonstration_phase()
    before = _evaluate(trainer, reuse=True)
    # the same policies under another evaluation noise stream (runs done are part of the noise key)
    trainer.state.done_runs[1::2] += 1
    after = _evaluate(trainer, reuse=True)
    assert _same(after, _evaluate(trainer, reuse=False))
    moved = ~torch.isclose(before["pos_error_m"], after["pos_error_m"], rtol=0, atol=0)
    assert bool(moved[1::2].all()) and not bool(moved[0::2].any())
    # a new policy for experiment 3 only: its D grows, it is re-fitted
    ds = trainer.dataset
    obs, act = ds.data["observation"][:, :40].clone(), ds.data["action"][:, :40].clone() * 0.5
    who = torch.zeros(trainer.E, 40, dtype=torch.bool)
    who[3] = True
    ds.append(obs, act, mask=who, source=int(Source.CORRECTION), run=1)
    trainer._fit()
    changed = _evaluate(trainer, reuse=True)
    assert _same(changed, _evaluate(trainer, reuse=False))
    assert not torch.equal(changed["pos_error_m"][3], after["pos_error_m"][3])
    others = torch.arange(trainer.E) != 3
    assert torch.equal(changed["pos_error_m"][others], after["pos_error_m"][others])


@pytest.mark.slow  # a trainer run (.ci/run runs it)
def test_a_callback_that_reads_the_rollout_gets_every_experiment_rolled_out() -> None:
    reader = _Reads()
    cfg = _config(seeds=[0], variants=["base", "fb"], practice_runs={"fb": 1})
    Trainer(cfg, path_figures=False).run(callbacks=[reader])
    assert reader.rollouts and all(ro is not None and ro.batch_size[0] == 2 for ro in reader.rollouts)


def test_an_evaluation_rolled_out_in_slices_gives_the_scores_of_one_call(monkeypatch: pytest.MonkeyPatch) -> None:
    import aopi_torch.trainer as trainer_mod

    trainer = Trainer(_config(seeds=[0, 1, 2]), path_figures=False)
    trainer.demonstration_phase()
    whole = _evaluate(trainer, reuse=True)
    trainer._scored.clear()
    # slices of one experiment's test goals: twelve experiments, with copies, rolled out one at a time
    monkeypatch.setattr(trainer_mod, "_EVAL_EXECUTIONS", 4)
    rows = _count_rollout_rows(trainer)
    sliced = _evaluate(trainer, reuse=True)
    assert len(rows) > 1 and max(rows) == 1, rows
    assert _same(whole, sliced)
