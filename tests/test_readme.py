"""The README's Python examples run as they stand (the trainer, a plugged-in regressor and teacher)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from aopi_torch.regressors import REGRESSORS

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)


def test_the_readme_has_the_four_examples():
    blocks = python_blocks()
    assert len(blocks) == 4
    assert "TensorBoardLogger" in blocks[0] and "torch.optim.Adam" in blocks[1]
    assert "@register" in blocks[2] and "def advise" in blocks[3]


def test_readme_adam_fit_of_the_inverse_bandwidth_reaches_the_default_fit():
    scope: dict = {"__name__": "readme_example"}
    exec(compile(python_blocks()[1], "README.md python block 1", "exec"), scope)  # noqa: S102
    assert scope["ratio"] <= 1.02
    assert scope["reg"].log_inv_bandwidth.grad is not None  # Adam really moved Σ⁻¹ by loo_mse's gradient


@pytest.mark.parametrize("index", [0, 2, 3], ids=["trainer", "regressor", "teacher"])
def test_readme_example_runs(index, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the trainer example writes runs/ into the working directory
    code = python_blocks()[index]
    scope: dict = {"__name__": "readme_example"}
    try:
        exec(compile(code, f"README.md python block {index}", "exec"), scope)  # noqa: S102
    finally:
        if "mean_action" in REGRESSORS:  # registered by the regressor example
            REGRESSORS.remove("mean_action")
    result = scope["result"]
    assert int(result.practice_runs.max()) > 0
    if index == 0:
        assert "Table 2 analogue" in capsys.readouterr().out
        assert len(list((tmp_path / "runs").iterdir())) == 6  # one TensorBoard run per experiment
    if index == 2:  # the mean-action policy predicts D's mean action everywhere
        ds = result.dataset
        n = int(ds.length[0])
        pred = result.regressor.predict(torch.randn(1, 7, 3))
        assert torch.allclose(pred, ds.data["action"][0, :n].mean(0).expand(1, 7, 2), atol=1e-5)
    if index == 3:  # every correction is "stop all motion"
        later = result.dataset.data["run"][0, : int(result.dataset.length[0])] > 0
        assert bool((result.dataset.data["operator"][0, : int(result.dataset.length[0])][later] == 8).all())
