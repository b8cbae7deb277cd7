"""Dataset D: vectorised masked append, doubling capacity, views, save / load and its refusals."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

from aopi_torch import Dataset, Source


def rows(e: int, m: int, *, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(e, m, 3, generator=gen), torch.randn(e, m, 2, generator=gen)


def filled(seed: int = 0) -> Dataset:
    ds = Dataset(3, capacity=2)
    obs, act = rows(3, 5, seed=seed)
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 0, 1, 0, 0], [0, 0, 0, 0, 0]], dtype=torch.bool)
    ds.append(obs, act, mask=mask, source=Source.DEMO)
    obs2, act2 = rows(3, 4, seed=seed + 1)
    ds.append(
        obs2, act2, source=Source.CORRECTION, run=torch.tensor([[1], [2], [3]]).expand(3, 4), operator=4
    )
    return ds


# ---------------------------------------------------------------------- append
def test_append_writes_masked_rows_in_order_after_length() -> None:
    ds = Dataset(2, capacity=8)
    obs, act = rows(2, 4, seed=1)
    mask = torch.tensor([[True, False, True, True], [False, True, False, False]])
    ds.append(obs, act, mask=mask, source=Source.DEMO, step=torch.arange(4).expand(2, 4))
    assert ds.length.tolist() == [3, 1]
    assert torch.equal(ds.data["observation"][0, :3], obs[0, [0, 2, 3]])
    assert torch.equal(ds.data["action"][1, :1], act[1, [1]])
    assert ds.data["step"][0, :3].tolist() == [0, 2, 3]
    obs2, act2 = rows(2, 2, seed=2)
    ds.append(obs2, act2, source=Source.MORE_DEMO, run=5)
    assert ds.length.tolist() == [5, 3]
    assert torch.equal(ds.data["observation"][0, 3:5], obs2[0])
    assert torch.equal(ds.data["observation"][1, 1:3], obs2[1])
    assert ds.data["source"][1, :3].tolist() == [0, 2, 2]
    assert ds.data["run"][1, :3].tolist() == [0, 5, 5]
    assert ds.data["operator"][0, :5].tolist() == [-1] * 5
    assert ds.data["step"][1, :3].tolist() == [1, 0, 1]  # step=None stores the column index


def test_capacity_doubles_and_keeps_rows() -> None:
    ds = Dataset(2, capacity=3)
    seen = []
    all_obs = []
    for i in range(6):
        obs, act = rows(2, 2, seed=10 + i)
        all_obs.append(obs)
        ds.append(obs, act, source=Source.DEMO)
        seen.append(ds.capacity)
    assert seen == [3, 6, 6, 12, 12, 12]
    assert ds.length.tolist() == [12, 12]
    assert torch.equal(ds.observation, torch.cat(all_obs, dim=1))


def test_append_one_big_block_grows_to_the_next_power_of_two_multiple() -> None:
    ds = Dataset(1, capacity=4)
    ds.append(*rows(1, 37, seed=3), source=Source.DEMO)
    assert ds.capacity == 64 and ds.length.tolist() == [37]


def test_views_masks_and_counts() -> None:
    ds = filled()
    assert ds.length.tolist() == [9, 6, 4]
    assert ds.view().batch_size == torch.Size([3, 9])
    assert ds.observation.shape == (3, 9, 3) and ds.action.shape == (3, 9, 2)
    assert ds.mask().sum(1).tolist() == [9, 6, 4]
    assert ds.counts_by_source().tolist() == [[5, 4, 0, 0, 0], [2, 4, 0, 0, 0], [0, 4, 0, 0, 0]]
    assert ds.data["run"][2, :4].tolist() == [3, 3, 3, 3]
    assert ds.data["operator"][1, :6].tolist() == [-1, -1, 4, 4, 4, 4]
    # padding is zero and stays out of the mask
    assert torch.equal(ds.observation[2, 4:], torch.zeros(5, 3))
    # the views share storage with the data
    ds.observation[0, 0, 0] = 123.0
    assert ds.data["observation"][0, 0, 0] == 123.0


def test_experiment_copy() -> None:
    ds = filled()
    one = ds.experiment(1)
    assert one.num_experiments == 1 and one.length.tolist() == [6]
    assert torch.equal(one.observation[0], ds.observation[1, :6])
    one.observation[0, 0, 0] = -9.0
    assert ds.observation[1, 0, 0] != -9.0
    assert ds.experiment(-1).length.tolist() == [4]
    with pytest.raises(IndexError):
        ds.experiment(3)


def test_from_tensors() -> None:
    obs, act = rows(2, 6, seed=4)
    ds = Dataset.from_tensors(obs, act, torch.tensor([6, 2]))
    assert ds.length.tolist() == [6, 2]
    assert torch.equal(ds.observation[1, :2], obs[1, :2])
    flat = Dataset.from_tensors(obs[0], act[0], source=Source.CORRECTION)
    assert flat.num_experiments == 1 and flat.counts_by_source().tolist() == [[0, 6, 0, 0, 0]]
    with pytest.raises(ValueError):
        Dataset.from_tensors(obs, act, torch.tensor([7, 2]))


@pytest.mark.parametrize(
    "kw",
    [
        {"source": 7},
        {"source": Source.DEMO, "operator": -2},
        {"source": Source.DEMO, "run": -1},
        {"source": 0.5},
        {"source": torch.zeros(3, 2, dtype=torch.int64)},
        {"source": Source.DEMO, "mask": torch.ones(2, 3)},
    ],
)
def test_append_rejects_bad_fields(kw: dict) -> None:
    ds = Dataset(2, capacity=4)
    with pytest.raises(ValueError):
        ds.append(*rows(2, 3, seed=5), **kw)
    assert ds.length.tolist() == [0, 0]


def test_append_rejects_bad_shapes_and_nan() -> None:
    ds = Dataset(2, capacity=4)
    obs, act = rows(2, 3, seed=6)
    with pytest.raises(ValueError):
        ds.append(obs[:1], act[:1], source=0)
    with pytest.raises(ValueError):
        ds.append(obs, act[:, :2], source=0)
    with pytest.raises(ValueError):
        ds.append(obs[..., :2], act, source=0)
    obs[1, 2, 0] = float("nan")
    with pytest.raises(ValueError):
        ds.append(obs, act, source=0)
    # a NaN in a masked-out row is never stored, so it is fine
    ds.append(obs, act, source=0, mask=torch.tensor([[True, True, True], [True, True, False]]))
    assert ds.length.tolist() == [3, 2]


# ---------------------------------------------------------------------- save / load
def test_save_load_round_trip(tmp_path: Path) -> None:
    ds = filled(seed=7)
    ds.save(tmp_path / "d")
    back = Dataset.load(tmp_path / "d")
    assert back.length.tolist() == ds.length.tolist()
    assert back.capacity >= ds.max_length
    for key in ds.data.keys():  # noqa: SIM118 - iterating a TensorDict walks its batch dim
        assert torch.equal(back.view()[key], ds.view()[key]), key
    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert manifest["format"] == "aopi-torch.dataset" and manifest["version"] == 1
    assert manifest["keys"]["observation"]["shape"] == [3, 9, 3]  # only the valid prefix, not capacity 16
    # the loaded dataset is an ordinary in-memory one: it keeps growing
    back.append(*rows(3, 20, seed=8), source=Source.MORE_DEMO)
    assert back.length.tolist() == [29, 26, 24]
    assert torch.equal(back.observation[:, :4], ds.observation[:, :4])
    # overwrite an existing save
    back.save(tmp_path / "d")
    assert Dataset.load(tmp_path / "d").length.tolist() == [29, 26, 24]


def test_save_load_empty(tmp_path: Path) -> None:
    Dataset(2, capacity=5).save(tmp_path / "e")
    back = Dataset.load(tmp_path / "e")
    assert back.length.tolist() == [0, 0] and back.capacity >= 1
    back.append(*rows(2, 1, seed=9), source=0)
    assert back.length.tolist() == [1, 1]


def test_save_refuses_a_foreign_directory(tmp_path: Path) -> None:
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="without manifest.json"):
        filled().save(tmp_path / "x")
    assert (tmp_path / "x" / "notes.txt").read_text() == "keep me"


def _edit_manifest(path: Path, fn) -> None:
    m = json.loads((path / "manifest.json").read_text())
    fn(m)
    (path / "manifest.json").write_text(json.dumps(m))


def _break(case: str, path: Path) -> None:
    data = path / "data"
    if case == "missing_manifest":
        (path / "manifest.json").unlink()
    elif case == "garbled_manifest":
        (path / "manifest.json").write_text('{"format": "aopi-torch.dat')
    elif case == "wrong_format":
        _edit_manifest(path, lambda m: m.update(format="something-else"))
    elif case == "wrong_version":
        _edit_manifest(path, lambda m: m.update(version=99))
    elif case == "length_over_capacity":
        _edit_manifest(path, lambda m: m.update(lengths=[9, 6, 10]))
    elif case == "lengths_count":
        _edit_manifest(path, lambda m: m.update(lengths=[9, 6]))
    elif case == "shape_mismatch":
        _edit_manifest(path, lambda m: m["keys"]["observation"].update(shape=[3, 9, 4]))
    elif case == "dtype_mismatch":
        _edit_manifest(path, lambda m: m["keys"]["source"].update(dtype="float32"))
    elif case == "missing_key":
        _edit_manifest(path, lambda m: m["keys"].pop("step"))
    elif case == "truncated_file":
        f = data / "observation.memmap"
        os.truncate(f, f.stat().st_size - 8)
    elif case == "missing_file":
        (data / "action.memmap").unlink()
    elif case == "flipped_byte":
        f = data / "action.memmap"
        raw = bytearray(f.read_bytes())
        raw[5] ^= 0xFF
        f.write_bytes(bytes(raw))
    elif case == "memmap_meta_mismatch":
        meta = json.loads((data / "meta.json").read_text())
        meta["observation"]["shape"] = [3, 3, 9]
        (data / "meta.json").write_text(json.dumps(meta))
    else:
        raise AssertionError(case)


CASES = {
    "missing_manifest": "no manifest.json",
    "garbled_manifest": "unreadable manifest.json",
    "wrong_format": "format is 'something-else'",
    "wrong_version": "version 99",
    "length_over_capacity": "length > stored capacity",
    "lengths_count": "2 lengths for E=3",
    "shape_mismatch": "'observation' has shape",
    "dtype_mismatch": "'source' has dtype",
    "missing_key": "keys",
    "truncated_file": "truncated",
    "missing_file": "action.memmap for key 'action' is missing",
    "flipped_byte": "sha256",
    "memmap_meta_mismatch": "memmap key 'observation'",
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_load_refuses_damaged_files(tmp_path: Path, case: str) -> None:
    path = tmp_path / "d"
    filled(seed=11).save(path)
    _break(case, path)
    with pytest.raises(ValueError) as info:
        Dataset.load(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg
    assert CASES[case] in msg


def test_load_of_a_plain_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "not_a_dataset.pt"
    f.write_bytes(b"\x00" * 16)
    with pytest.raises(ValueError, match="no manifest.json"):
        Dataset.load(f)
