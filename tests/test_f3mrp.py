"""F3MRP: segment → prediction-trace steps by time stamps, corrected rows with provenance."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from aopi_torch import Dataset, Source
from aopi_torch.f3mrp import (
    corrections,
    empty_advice,
    make_advice,
    operator_context,
    segment_mask,
    validate_advice,
)
from aopi_torch.operators import POSITIONING, apply_operators

DT = 1.0 / 30.0


def synthetic_rollout(E: int = 2, B: int = 3, T: int = 12, *, lengths=None, seed: int = 0) -> TensorDict:
    """A rollout [E, B, T] with the contract keys; execution (e, b) is valid for lengths[e][b] steps."""
    g = torch.Generator().manual_seed(seed)
    if lengths is None:
        lengths = torch.full((E, B), T)
    lengths = torch.as_tensor(lengths)
    t = torch.arange(T)
    valid = t < lengths[..., None]
    pose = torch.cumsum(torch.rand(E, B, T + 1, 3, generator=g) * 0.05, dim=2)
    odom = pose + 0.01 * torch.randn(E, B, T + 1, 3, generator=g)
    goal = (torch.rand(E, B, 3, generator=g) * 2)[:, :, None].expand(E, B, T, 3)
    act = torch.stack([torch.rand(E, B, T, generator=g) * 0.8,
                       torch.rand(E, B, T, generator=g) - 0.5], -1)
    from aopi_torch.envs import positioning_features

    obs = positioning_features(odom[:, :, :T], goal)
    td = TensorDict({
        "observation": obs, "action": act, "pose": pose[:, :, :T], "odom": odom[:, :, :T], "goal": goal.clone(),
        "time_s": (t * DT).to(torch.float32).expand(E, B, T).clone(), "valid": valid,
        "done": t == lengths[..., None] - 1, "velocity": torch.zeros(E, B, T, 2),
        "reward": torch.zeros(E, B, T, 1),
        "next": TensorDict({"pose": pose[:, :, 1:], "odom": odom[:, :, 1:],
                            "observation": positioning_features(odom[:, :, 1:], goal)}, batch_size=[E, B, T]),
    }, batch_size=[E, B, T])
    return td


def steps(mask_row: torch.Tensor) -> list[int]:
    return mask_row.nonzero().squeeze(-1).tolist()


def test_segment_maps_to_exactly_its_steps_on_the_same_trace():
    ro = synthetic_rollout(lengths=[[12, 7, 5], [12, 12, 3]])
    adv = make_advice(exp=[0, 0, 1, 0], goal_idx=[0, 1, 2, 2], operator=1,
                      start=[2, 4, 0, 0], stop=[6, 12, 12, 12])
    m = segment_mask(ro, adv)
    assert steps(m[0]) == [2, 3, 4, 5]
    assert steps(m[1]) == [4, 5, 6]  # stops at the end of the valid steps (length 7)
    assert steps(m[2]) == [0, 1, 2]  # the whole execution
    assert steps(m[3]) == [0, 1, 2, 3, 4]


def test_segment_on_a_10hz_position_trace():
    ro = synthetic_rollout(T=30)
    tau = torch.arange(10) / 10.0  # samples at 0.0, 0.1, ..., 0.9 s
    adv = make_advice(exp=0, goal_idx=0, operator=1, start=[1, 4, 9], stop=[3, 5, 10])
    m = segment_mask(ro, adv, position_time=tau)
    assert steps(m[0]) == list(range(3, 9))  # [0.1, 0.3) s → steps 3..8
    assert steps(m[1]) == [12, 13, 14]
    assert steps(m[2]) == list(range(27, 30))  # the last sample runs to the end of the execution


def test_segment_on_a_60hz_position_trace():
    ro = synthetic_rollout(T=10)
    tau = (torch.arange(20) / 60.0).expand(2, 3, 20)  # per-execution stamps [E, B, P]
    adv = make_advice(exp=1, goal_idx=2, operator=1, start=[3, 1, 4], stop=[6, 2, 8])
    m = segment_mask(ro, adv, position_time=tau)
    assert steps(m[0]) == [1, 2]  # [3/60, 6/60) s overlaps steps [1/30, 2/30) and [2/30, 3/30)
    assert steps(m[1]) == [0]  # one sample between two steps maps to the step running then
    assert steps(m[2]) == [2, 3]


def test_validation_refuses_bad_advice():
    kw = {"num_experiments": 2, "num_goals": 3, "trace_length": 12}
    validate_advice(make_advice(exp=1, goal_idx=2, operator=3, param=1, start=0, stop=12), **kw)
    validate_advice(empty_advice(), **kw)
    cases = [
        ({"exp": 2, "goal_idx": 0, "operator": 1, "start": 0, "stop": 1}, "exp=2"),
        ({"exp": 0, "goal_idx": -1, "operator": 1, "start": 0, "stop": 1}, "goal_idx=-1"),
        ({"exp": 0, "goal_idx": 0, "operator": 9, "start": 0, "stop": 1}, "operator=9"),
        ({"exp": 0, "goal_idx": 0, "operator": 1, "param": 1, "start": 0, "stop": 1}, "param=1"),
        ({"exp": 0, "goal_idx": 0, "operator": 1, "start": 4, "stop": 4}, "start=4"),
        ({"exp": 0, "goal_idx": 0, "operator": 1, "start": 0, "stop": 13}, "stop=13"),
    ]
    for fields, msg in cases:
        with pytest.raises(ValueError, match=msg):
            validate_advice(make_advice(**fields), **kw)
    with pytest.raises(ValueError, match="has 2 entries, expected 1 or 3"):
        make_advice(exp=[0, 1], goal_idx=[0, 1, 2], operator=1, start=0, stop=1)


def test_only_segment_points_join_the_dataset_with_provenance():
    ro = synthetic_rollout(lengths=[[12, 7, 5], [12, 12, 3]])
    # exp 0 gets two overlapping advice on the same execution, exp 1 one advice
    adv = make_advice(exp=[0, 1, 0], goal_idx=[1, 0, 1], operator=[8, 5, 3], param=[0, 1, 0],
                      start=[2, 9, 3], stop=[5, 12, 12])
    rows = corrections(ro, adv, run=7)
    assert rows["source"] == Source.CORRECTION and rows["run"] == 7
    assert rows["observation"].shape == (2, 24, 3) and rows["mask"].shape == (2, 24)
    ds = Dataset(2, capacity=4)
    ds.append(**rows)
    assert ds.length.tolist() == [3 + 4, 3]  # exp 0: steps 2-4, then 3-6 (valid length 7); exp 1: 9-11
    view = ds.view()
    assert view["step"][0, :7].tolist() == [2, 3, 4, 3, 4, 5, 6]
    assert view["operator"][0, :7].tolist() == [8, 8, 8, 3, 3, 3, 3]
    assert view["step"][1, :3].tolist() == [9, 10, 11] and view["operator"][1, :3].tolist() == [5] * 3
    assert bool((view["source"][0, :7] == Source.CORRECTION).all()) and bool((view["run"][1, :3] == 7).all())
    # values: stop-all-motion zeros; smooth-rotational-dec keeps v, turns less by max(0.5·|ω|̄, 0.3·ω_max)
    # against the segment's direction (bounds from SegwayParams: ω_max = 1.5); obs unchanged
    a01 = ro["action"][0, 1]
    torch.testing.assert_close(view["action"][0, :3], torch.zeros(3, 2))
    torch.testing.assert_close(view["action"][0, 3:7, 0], a01[3:7, 0])
    w = a01[3:7, 1]
    amount = torch.maximum(0.5 * w.abs().mean(), torch.tensor(0.3 * 1.5))
    torch.testing.assert_close(view["action"][0, 3:7, 1], (w - torch.sign(w.mean()) * amount).clamp(-1.5, 1.5))
    torch.testing.assert_close(view["observation"][0, 3:7], ro["observation"][0, 1, 3:7])
    v = ro["action"][1, 0, 9:12, 0]  # smooth translational inc: + max(0.25·|v|̄, 0.2·v_max)
    torch.testing.assert_close(view["action"][1, :3, 0], (v + torch.clamp(0.25 * v.abs().mean(), min=0.2)).clamp(max=1.0))


def test_corrections_equal_the_operators_on_the_gathered_points():
    ro = synthetic_rollout(E=1, B=4, T=15, seed=3)
    adv = make_advice(exp=0, goal_idx=[0, 1, 2, 3], operator=[0, 6, 7, 2], param=[0, 1, 1, 0],
                      start=[0, 5, 2, 14], stop=[15, 10, 6, 15])
    rows = corrections(ro, adv, run=0, bounds=[[-1.0, 1.0], [-1.0, 1.0]])
    m = segment_mask(ro, adv)
    ctx = operator_context(ro, adv["exp"], adv["goal_idx"], m, adv["param"], bounds=[[-1.0, 1.0], [-1.0, 1.0]])
    obs, act = apply_operators(POSITIONING, adv["operator"], ctx)
    torch.testing.assert_close(rows["observation"].reshape(4, 15, 3)[m], obs[m])
    torch.testing.assert_close(rows["action"].reshape(4, 15, 2)[m], act[m])
    assert rows["mask"].sum().item() == 15 + 5 + 4 + 1


def test_no_advice_gives_no_rows():
    ro = synthetic_rollout()
    rows = corrections(ro, empty_advice(), run=1)
    ds = Dataset(2)
    ds.append(**rows)
    assert ds.length.tolist() == [0, 0]
