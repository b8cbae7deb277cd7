from __future__ import annotations

import argparse
import json

import pytest
import torch

from aopi_torch import Dataset
from aopi_torch.cli import main
from aopi_torch.cli.reproduce import parse_goal_bounds, parse_practice_runs, parse_seeds

SMALL = ["--demos", "3", "--test-goals", "5", "--eval-every", "2", "--regressor", "knn", "--max-steps", "240",
         "--quiet", "--no-path-figures"]


@pytest.mark.parametrize("command", [[], ["reproduce"], ["train"], ["eval"], ["teach"], ["review"]])
def test_help_on_every_command(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: aopi")
    if command == ["reproduce"]:
        assert "--seeds" in out and "--out" in out and "--logdir" in out
    if command == ["teach"]:
        for flag in ("--variant", "--seed", "--human-demos", "--record-demos", "--record-advice", "--host", "--port",
                     "--no-browser", "--practice-runs", "--demos", "--test-goals", "--eval-every", "--goal-bounds",
                     "--regressor", "--no-tensorboard", "--out", "--checkpoint", "--resume"):
            assert flag in out, flag
    if command == ["train"]:
        assert "--variant" in out and "--advice-log" in out and "--record-advice" in out and "--regressor" in out


def test_seed_and_practice_run_parsing():
    assert parse_seeds("5") == [0, 1, 2, 3, 4]
    assert parse_seeds("3,7,11") == [3, 7, 11]
    assert parse_seeds("7,") == [7]
    assert parse_seeds("0-9") == list(range(10)) and parse_seeds("100-199,7") == [*range(100, 200), 7]
    assert parse_seeds("5-5") == [5]
    for bad in ("9-3", "1-2-3", "a-b", "-3", "0-4,2", "0-99999", ","):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_seeds(bad)
    assert parse_practice_runs("fb=60,fb_h=59,m_demo=51") == {"fb": 60, "fb_h": 59, "m_demo": 51}
    assert parse_goal_bounds("1,6,-3,3,-1,1") == [[1.0, 6.0], [-3.0, 3.0], [-1.0, 1.0]]
    assert parse_goal_bounds("compact")[0] == [1.0, 3.5] and parse_goal_bounds("default") is None


@pytest.mark.parametrize(
    "argv, message",
    [
        (["reproduce", "--seeds", "abc"], "--seeds takes a count"),
        (["reproduce", "--seeds", "0"], "N >= 1"),
        (["reproduce", "--seeds", "3,3"], "distinct"),
        (["reproduce", "--practice-runs", "fx=3"], "unknown variant"),
        (["reproduce", "--test-goals", "0"], "--test-goals takes an integer in [1, 100000]"),
        (["reproduce", "--goal-bounds", "1,6,3,-3,0,1"], "lo < hi"),
        (["reproduce", "--goal-bounds", "1,2,3"], "--goal-bounds takes"),
        (["train", "--variant", "nope"], "invalid choice"),
    ],
)
def test_bad_arguments_are_refused_by_the_parser(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["reproduce", "--variants", "fb,foo"], "unknown variant"),
        (["reproduce", "--regressor", "nope"], "unknown regressor 'nope'"),
        (["train", "--variant", "fb", "--teacher", "recorded"], "needs --advice-log"),
        (["train", "--variant", "fb", "--teacher", "recorded", "--advice-log", "/nonexistent.jsonl"], "does not exist"),
        (["eval", "/nonexistent-dir"], "not a saved training run"),
    ],
)
def test_bad_input_gives_a_clear_error(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_reproduce_cli_is_reproducible_and_writes_everything(tmp_path, capsys):
    argv = ["reproduce", "--seeds", "2", "--practice-runs", "fb=2,fb_h=1,m_demo=1", *SMALL, "--no-tensorboard"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert "Table 2 analogue" in out and "M-Demo" in out and "FB-H" in out
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    a = (tmp_path / "a" / "summary.json").read_bytes()
    assert a == (tmp_path / "b" / "summary.json").read_bytes()
    summary = json.loads(a)
    assert summary["seeds"] == [0, 1]
    # the seeds are independent learners: their datasets differ
    sizes = summary["policies"]["fb"]["dataset_size"]["per_seed"]
    assert sizes[0] != sizes[1]
    assert {n: p["practice_runs"] for n, p in summary["policies"].items()} == {"base": 0, "fb": 2, "fb_h": 1, "m_demo": 1}
    for fig in ("fig4_final_errors.png", "fig5_intermediate_errors.png", "fig6_dataset_growth.png"):
        assert (tmp_path / "a" / fig).stat().st_size > 1000


def test_train_record_replay_and_eval(tmp_path, capsys):
    log = tmp_path / "advice.jsonl"
    common = ["train", "--variant", "fb", "--practice-runs", "2", *SMALL, "--logdir", str(tmp_path / "runs")]
    assert main([*common, "--out", str(tmp_path / "scripted"), "--record-advice", str(log)]) == 0
    assert len(log.read_text().splitlines()) > 1  # header + advice
    assert (tmp_path / "runs" / "fb-seed0").is_dir()
    # replaying the recorded advice reproduces the same dataset, row for row
    assert main([*common, "--out", str(tmp_path / "replayed"), "--teacher", "recorded", "--advice-log", str(log)]) == 0
    a = Dataset.load(tmp_path / "scripted" / "dataset")
    b = Dataset.load(tmp_path / "replayed" / "dataset")
    assert torch.equal(a.length, b.length)
    assert torch.equal(a.view()["action"], b.view()["action"])
    capsys.readouterr()
    assert main(["eval", str(tmp_path / "scripted"), "--test-goals", "4", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == ["fb-seed0"]
    assert rows[0]["dataset_size"] == int(a.length[0])
    assert 0.0 <= rows[0]["success_rate"] <= 1.0
