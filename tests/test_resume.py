"""Exact resume: a run killed after round k and resumed in a fresh Trainer equals the uninterrupted run."""

from __future__ import annotations

import json
import os
import time

import pytest
import torch

from aopi_torch.checkpoint import latest_round
from aopi_torch.callbacks import AdviceLogCallback, ProgressCallback
from aopi_torch.config import TrainConfig
from aopi_torch.logging import TensorBoardLogger
from aopi_torch.reproduce import build_summary
from aopi_torch.experiments import experiment_names
from aopi_torch.helpers import mix_seeds
from aopi_torch.teachers import make_teacher
from aopi_torch.trainer import Trainer

SMALL = {"num_demos": 3, "num_test_goals": 6, "eval_every": 2, "regressor": "knn", "max_steps": 240}
KERNEL = {"regressor": "kernel", "regressor_kwargs": {"max_loo_queries": 64}}  # sampled LOO: uses its generator


def _killer(k: int):
    """A callback that 'kills' the run (KeyboardInterrupt) once round k is done (0 = demonstrations)."""

    def callback(info):
        if info.phase in ("demo", "practice") and info.run == k:
            raise KeyboardInterrupt

    return callback


def _tensors(state):
    return {k: v for k, v in state.items() if isinstance(v, torch.Tensor)}


def assert_same(a, b) -> None:
    for k in a.final:
        assert torch.equal(a.final[k], b.final[k]), k
        assert torch.equal(a.curve[k], b.curve[k]), k
    for name in ("curve_mask", "curve_run", "practice_runs", "sizes", "added", "operator_counts"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert torch.equal(a.dataset.length, b.dataset.length)
    assert a.dataset.capacity == b.dataset.capacity
    va, vb = a.dataset.view(), b.dataset.view()
    for key in ("observation", "action", "source", "run", "operator", "step"):
        assert torch.equal(va[key], vb[key]), key
    sa, sb = _tensors(a.regressor.state_dict()), _tensors(b.regressor.state_dict())
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert json.dumps(build_summary(a)) == json.dumps(build_summary(b))


def _kill_and_resume(cfg, tmp_path, k, *, every=1, teacher=None, log=None):
    ckpt = tmp_path / "ckpt"
    logs = (lambda: []) if log is None else (lambda: [AdviceLogCallback(log)])
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, teacher=teacher and teacher(), path_figures=False).run(
            checkpoint_dir=ckpt, checkpoint_every=every, callbacks=[ProgressCallback(_killer(k)), *logs()])
    assert latest_round(ckpt) == k - k % every
    seen = []
    resumed = Trainer(cfg, teacher=teacher and teacher(), path_figures=False).run(
        checkpoint_dir=ckpt, checkpoint_every=every, resume=True, callbacks=[ProgressCallback(seen.append), *logs()])
    assert seen[0].phase == "resume" and seen[0].run == k - k % every
    assert [i.run for i in seen if i.phase == "practice"] == list(range(seen[0].run + 1, cfg.max_runs + 1))[
        : len([i for i in seen if i.phase == "practice"])]
    return resumed


@pytest.mark.parametrize(
    ("regressor", "variants", "runs", "k", "every"),
    [
        # the knn cases (~28 s) are slow and run by CI; the kernel cases stay in the default run
        pytest.param("knn", ["base", "fb", "m_demo"], {"fb": 4, "m_demo": 3}, 2, 1, marks=pytest.mark.slow),
        # resumed before fb_h's switch, crosses it after the resume
        pytest.param("knn", ["fb_h"], {"fb_h": 4}, 1, 1, marks=pytest.mark.slow),
        ("kernel", ["fb", "fb_h"], {"fb": 4, "fb_h": 4}, 3, 2),  # round 3 is redone from round 2's checkpoint
        ("kernel", ["base", "m_demo"], {"m_demo": 2}, 0, 1),  # killed right after the demonstrations
    ],
)
def test_killed_and_resumed_run_equals_uninterrupted(tmp_path, regressor, variants, runs, k, every):
    extra = KERNEL if regressor == "kernel" else {}
    cfg = TrainConfig(seeds=[0, 1], variants=variants, practice_runs=runs, fb_h_demo_runs=2, **{**SMALL, **extra})
    full = Trainer(cfg, path_figures=False).run()
    assert_same(_kill_and_resume(cfg, tmp_path, k, every=every), full)


@pytest.mark.slow  # two runs of two variants evaluated every round: ~15 s (CI runs it)
def test_resume_with_plateau_patience(tmp_path):
    cfg = TrainConfig(seeds=[0, 1], variants=["fb", "m_demo"], practice_runs={"fb": 6, "m_demo": 6},
                      plateau_patience=1, **{**SMALL, "eval_every": 1})
    full = Trainer(cfg, path_figures=False).run()
    assert bool((full.practice_runs < 6).any())  # the plateau rule stopped someone early
    k = int(full.practice_runs.min())  # killed after an experiment stopped: its stop must survive the resume
    assert_same(_kill_and_resume(cfg, tmp_path, k), full)


@pytest.mark.slow  # four runs: ~17 s (CI runs it)
def test_resume_restores_the_advice_log_and_recorded_teacher(tmp_path):
    cfg = TrainConfig(seeds=[0], variants=["fb"], practice_runs={"fb": 3}, **SMALL)
    seed = mix_seeds(cfg.seeds, salt=2)
    log_full, log_cut = tmp_path / "full.jsonl", tmp_path / "cut.jsonl"
    full = Trainer(cfg, teacher=make_teacher("scripted", seed=seed), path_figures=False).run(
        callbacks=[AdviceLogCallback(log_full)])
    resumed = _kill_and_resume(cfg, tmp_path, 1, every=2, teacher=lambda: make_teacher("scripted", seed=seed),
                               log=log_cut)
    assert_same(resumed, full)
    assert log_cut.read_text() == log_full.read_text()  # the rounds after the checkpoint are logged once
    # the recorded teacher (replay of that log) resumes too
    rec = lambda: make_teacher("recorded", seed=seed, advice_log=str(log_full))
    replay = Trainer(cfg, teacher=rec(), path_figures=False).run()
    assert_same(_kill_and_resume(cfg, tmp_path / "rec", 1, teacher=rec), replay)


def test_resume_without_a_checkpoint_starts_fresh(tmp_path):
    cfg = TrainConfig(seeds=[0], variants=["fb"], practice_runs={"fb": 2}, **SMALL)
    seen = []
    got = Trainer(cfg, path_figures=False).run(checkpoint_dir=tmp_path / "none", resume=True,
                                               callbacks=[ProgressCallback(seen.append)])
    assert seen[0].phase == "demo"
    assert latest_round(tmp_path / "none") == 2
    assert_same(got, Trainer(cfg, path_figures=False).run())


def test_a_different_config_is_refused(tmp_path):
    cfg = TrainConfig(seeds=[0], variants=["fb"], practice_runs={"fb": 2}, **SMALL)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, path_figures=False).run(checkpoint_dir=tmp_path, callbacks=[ProgressCallback(_killer(1))])
    other = TrainConfig(seeds=[0], variants=["fb"], practice_runs={"fb": 2}, **{**SMALL, "eval_every": 1})
    with pytest.raises(ValueError, match=r"different config \(differs in eval_every\)") as err:
        Trainer(other, path_figures=False).run(checkpoint_dir=tmp_path, resume=True)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="different regressor"):  # same config, another regressor plugged in
        from aopi_torch.regressors import make

        Trainer(cfg, regressor=lambda: make("kernel"), path_figures=False).run(checkpoint_dir=tmp_path, resume=True)


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda d: (d / "state.pt").write_bytes((d / "state.pt").read_bytes()[:100]), "state.pt fails its sha256"),
        (lambda d: os.remove(d / "regressor.pt"), "regressor.pt is missing"),
        (lambda d: os.remove(d / "checkpoint.json"), "no checkpoint.json"),
        (lambda d: (d / "checkpoint.json").write_text("{"), "corrupt checkpoint.json"),
        (lambda d: (d / "dataset" / "manifest.json").unlink(), "corrupt checkpoint dataset"),
        (lambda d: ((d.parent / "LATEST").write_text("elsewhere\n"), os.remove(d / "state.pt")),
         "none of its 1 round folders is a complete checkpoint"),
    ],
)
def test_a_corrupt_or_partial_checkpoint_is_refused(tmp_path, damage, message):
    cfg = TrainConfig(seeds=[0], variants=["m_demo"], practice_runs={"m_demo": 2}, **SMALL)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, path_figures=False).run(checkpoint_dir=tmp_path, callbacks=[ProgressCallback(_killer(1))])
    damage(tmp_path / "round-000001")
    with pytest.raises(ValueError, match=message) as err:
        Trainer(cfg, path_figures=False).run(checkpoint_dir=tmp_path, resume=True)
    assert "\n" not in str(err.value) and "delete" in str(err.value)


def test_a_kill_while_writing_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    from aopi_torch import checkpoint

    cfg = TrainConfig(seeds=[0], variants=["m_demo"], practice_runs={"m_demo": 3}, **SMALL)
    full = Trainer(cfg, path_figures=False).run()
    real = checkpoint.os.replace

    def killed_replace(src, dst):  # the write of round 2 dies just before its folder is renamed into place
        if "tmp-round-000002" in str(src):
            raise KeyboardInterrupt
        return real(src, dst)

    monkeypatch.setattr(checkpoint.os, "replace", killed_replace)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, path_figures=False).run(checkpoint_dir=tmp_path)
    monkeypatch.setattr(checkpoint.os, "replace", real)
    assert latest_round(tmp_path) == 1 and (tmp_path / "tmp-round-000002").is_dir()
    assert_same(Trainer(cfg, path_figures=False).run(checkpoint_dir=tmp_path, resume=True), full)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["LATEST", "LOCK", "round-000003"]


def test_tensorboard_keeps_one_point_per_step_after_a_resume(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = TrainConfig(seeds=[0], variants=["m_demo"], practice_runs={"m_demo": 4}, **SMALL)
    names = experiment_names(cfg.variants, cfg.seeds)
    for k, kw in ((3, {}), (None, {"resume": True})):  # killed after round 3, checkpoint at round 2
        if kw:  # a resume comes later than the kill: TensorBoard reads a run's event files in name order, and a
            time.sleep(1.1)  # name is the second it was opened in, then (within that second) a counter as text
        with TensorBoardLogger(tmp_path / "tb", names) as log:
            try:
                Trainer(cfg, logger=log, path_figures=False).run(
                    checkpoint_dir=tmp_path / "ckpt", checkpoint_every=2, **kw,
                    callbacks=[] if k is None else [ProgressCallback(_killer(k))])
            except KeyboardInterrupt:
                pass
    acc = EventAccumulator(str(tmp_path / "tb" / names[0]))
    acc.Reload()
    assert [e.step for e in acc.Scalars("data/size")] == [0, 1, 2, 3, 4]


CLI_SMALL = ["--demos", "3", "--test-goals", "5", "--eval-every", "2", "--regressor", "knn", "--max-steps", "240",
             "--quiet", "--no-path-figures", "--no-tensorboard"]


# `reproduce` (four variants, ~25 s) is slow and run by CI; `train` stays in the default run
@pytest.mark.parametrize("command", [pytest.param("reproduce", marks=pytest.mark.slow), "train"])
def test_cli_resume_writes_the_same_summary(tmp_path, monkeypatch, capsys, command):
    import importlib

    from aopi_torch.cli import main

    module = importlib.import_module(f"aopi_torch.cli.{command}")
    argv = (["reproduce", "--seeds", "2", "--variants", "base,fb,fb_h", "--practice-runs", "fb=3,fb_h=3"]
            if command == "reproduce" else ["train", "--variant", "fb", "--practice-runs", "3"]) + CLI_SMALL
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    real = module.progress_callback

    def killing_progress(config, *, quiet):
        callback, close = real(config, quiet=quiet)
        return (lambda info: (callback(info), _killer(2)(info))), close

    monkeypatch.setattr(module, "progress_callback", killing_progress)
    ck = ["--checkpoint", str(tmp_path / "ckpt"), "--out", str(tmp_path / "b")]
    with pytest.raises(KeyboardInterrupt):
        main([*argv, *ck])
    monkeypatch.setattr(module, "progress_callback", real)
    capsys.readouterr()
    assert main([*argv, *ck, "--resume"]) == 0
    assert "resuming from" in capsys.readouterr().err
    assert (tmp_path / "a" / "summary.json").read_bytes() == (tmp_path / "b" / "summary.json").read_bytes()
    # another config is refused with one line, exit status 2
    assert main([*argv, "--eval-every", "1", *ck, "--resume"]) == 2
    assert "different config (differs in eval_every)" in capsys.readouterr().err


def test_cli_help_and_resume_without_checkpoint(capsys):
    from aopi_torch.cli import main

    for command in ("reproduce", "train"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        out = capsys.readouterr().out
        assert "--checkpoint DIR" in out and "--resume" in out and "--checkpoint-every K" in out
    assert main(["reproduce", "--resume", *CLI_SMALL]) == 2
    assert "--resume needs --checkpoint DIR" in capsys.readouterr().err
