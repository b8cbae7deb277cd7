"""The human-like teleoperator's demonstrations: the same bits as the code they replace, the same row alone and in
any batch of keys (what lets the trainer give many practice runs' demonstrations in one call), and the trainer's
demonstrations given ahead equal to those given run by run."""

from __future__ import annotations

import hashlib

import pytest
import torch

from aopi_torch import TrainConfig, Trainer
from aopi_torch.experiments import make_goal_sets
from aopi_torch.teachers.base import DemonstratesAhead
from aopi_torch.teachers.combined import make_teacher
from aopi_torch.teachers.simulated.teleoperator import HumanLikeTeleoperator

KEYS = ("observation", "action", "valid", "pose")


def _digest(td: object) -> str:
    h = hashlib.sha256()
    for k in KEYS:
        h.update(td[k].contiguous().view(torch.uint8).numpy().tobytes())  # type: ignore[index]
    return h.hexdigest()[:16]


def test_demonstrations_keep_the_bits_of_the_per_step_recurrences_they_replace() -> None:
    # digests of the code before the perception errors and the tremor shared one 5-lane recurrence (its
    # teleoperator run on today's Segway step, whose sin and square root are the portable ones)
    goals = make_goal_sets([0, 1, 2], num_demos=9, num_practice=4, num_test=2).demo
    demo = HumanLikeTeleoperator(seed=0)
    keyed = demo.demonstrate(goals, noise_keys=torch.tensor([101, 202, 303]))
    assert tuple(keyed.batch_size) == (3, 9, 318) and _digest(keyed) == "fa5b1bf1d7119eef"
    drawn = demo.demonstrate(goals)  # from the generator (no keys)
    assert tuple(drawn.batch_size) == (3, 9, 450) and _digest(drawn) == "93f00dc78e1e7d88"


def test_a_keyed_demonstration_is_the_same_alone_and_in_a_batch_of_runs() -> None:
    goals = make_goal_sets([0, 1], num_demos=2, num_practice=3, num_test=2).practice  # [2, 3, 3]
    keys = torch.tensor([[11, 12, 13], [21, 22, 23]])
    demo = HumanLikeTeleoperator(seed=0)
    assert isinstance(demo, DemonstratesAhead) and demo.demonstrates_by_key()
    together = demo.demonstrate(goals[:, :, None], noise_keys=keys)  # [S=2, runs=3, B=1, T]
    for k in range(3):
        alone = demo.demonstrate(goals[:, k : k + 1], noise_keys=keys[:, k])  # [2, 1, T_k]
        t = alone.batch_size[-1]
        valid = alone["valid"].to(torch.bool)
        assert torch.equal(together["valid"][:, k, :, :t], alone["valid"])
        assert not bool(together["valid"][:, k, :, t:].any())
        for key in ("observation", "action", "pose"):
            assert torch.equal(together[key][:, k, :, :t][valid], alone[key][valid]), key


def test_the_default_teacher_demonstrates_ahead_and_a_recorded_one_does_not() -> None:
    teacher = make_teacher("scripted", seed=0)
    assert isinstance(teacher, DemonstratesAhead) and teacher.demonstrates_by_key()
    oracle = make_teacher("scripted", seed=0, advisor="oracle")
    assert isinstance(oracle, DemonstratesAhead) and oracle.demonstrates_by_key()
    from aopi_torch.teachers import RecordedTeacher

    assert not issubclass(RecordedTeacher, DemonstratesAhead)


class _RunByRun:
    """The default teacher without the capability: the trainer asks for each run's demonstrations at that run."""

    def __init__(self, inner: object) -> None:
        self.inner = inner

    def advise(self, rollout, *, run):  # type: ignore[no-untyped-def]
        return self.inner.advise(rollout, run=run)  # type: ignore[attr-defined]

    def demonstrate(self, goals, *, noise_keys=None):  # type: ignore[no-untyped-def]
        assert goals.dim() == 3
        return self.inner.demonstrate(goals, noise_keys=noise_keys)  # type: ignore[attr-defined]

    def rng_state(self):  # type: ignore[no-untyped-def]
        return self.inner.rng_state()  # type: ignore[attr-defined]

    def set_rng_state(self, state):  # type: ignore[no-untyped-def]
        self.inner.set_rng_state(state)  # type: ignore[attr-defined]


@pytest.mark.slow  # two M-Demo runs: ~12 s (CI runs it)
def test_demonstrations_given_ahead_build_the_datasets_of_demonstrations_given_run_by_run() -> None:
    cfg = TrainConfig(seeds=[0, 1], variants=["m_demo", "fb_h"], practice_runs={"m_demo": 5, "fb_h": 4},
                      fb_h_demo_runs=3, num_demos=2, num_test_goals=2, eval_every=100, regressor="knn")
    calls: list[tuple[int, ...]] = []
    ahead = Trainer(cfg, path_figures=False)
    inner = ahead.teacher.demonstrate

    def counted(goals, *, noise_keys=None):  # type: ignore[no-untyped-def]
        calls.append(tuple(goals.shape[:-1]))
        return inner(goals, noise_keys=noise_keys)

    ahead.teacher.demonstrate = counted  # type: ignore[method-assign]
    a = ahead.run()
    assert calls == [(2, 2), (2, 5, 1)]  # the demonstration phase, then runs 1-5 in one call
    b = Trainer(cfg, teacher=_RunByRun(Trainer(cfg, path_figures=False).teacher), path_figures=False).run()
    assert torch.equal(a.dataset.length, b.dataset.length)
    for key in a.dataset.data.keys():
        for e in range(len(a.dataset.length)):
            n = int(a.dataset.length[e])
            assert torch.equal(a.dataset.data[key][e, :n], b.dataset.data[key][e, :n]), key
    assert torch.equal(a.effort, b.effort)
