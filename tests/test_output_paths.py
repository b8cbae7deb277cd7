"""Output paths of ``aopi train`` / ``teach`` / ``reproduce``: checked as a set before any work, symlinks
followed (never replaced), locked for the whole run, replaced as one unit, and a failing TensorBoard log a
warning, not a lost policy."""

from __future__ import annotations

import errno
import json
import os
import shlex
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from hostile import SMALL, cli, folder_digest, one_line_error

from aopi_torch.policy_io import load_policy
from aopi_torch.trainer import Trainer

BASE = ["train", "--variant", "base", *SMALL]


@pytest.fixture
def no_computation(monkeypatch):
    def run(*a, **k):
        raise AssertionError("the computation started before the outputs were checked")

    monkeypatch.setattr(Trainer, "run", run)


@pytest.mark.parametrize(("option", "where"), [
    ("--checkpoint", "out/ck"), ("--checkpoint", "out"), ("--logdir", "out/runs"), ("--logdir", "out"),
    ("--checkpoint", "link/ck"),  # a symlink to --out
])
def test_train_refuses_a_checkpoint_or_logdir_inside_out_before_the_run(tmp_path, capsys, no_computation, option,
                                                                        where):
    (tmp_path / "link").symlink_to(tmp_path / "out", target_is_directory=True)
    argv = [a for a in BASE if a != "--no-tensorboard"] + ["--out", tmp_path / "out", option, tmp_path / where]
    if option != "--logdir":
        argv.append("--no-tensorboard")
    code, err = cli(argv, capsys)
    one_line_error(code, err, option, "--out")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("option", ["--checkpoint", "--logdir"])
def test_teach_refuses_a_checkpoint_or_logdir_inside_out_before_serving(tmp_path, capsys, no_computation, monkeypatch,
                                                                         option):
    from aopi_torch import web

    def serve(*a, **k):
        raise AssertionError("the page was served before the outputs were checked")

    monkeypatch.setattr(web, "PageServer", serve)
    argv = ["teach", "--out", tmp_path / "d", option, tmp_path / "d" / "inner", "--no-browser", *SMALL]
    if option == "--logdir":
        argv.remove("--no-tensorboard")
    code, err = cli(argv, capsys)
    one_line_error(code, err, option, "inside --out")
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("option", ["--checkpoint", "--logdir"])
def test_teach_tries_checkpoint_and_logdir_before_serving(tmp_path, capsys, no_computation, monkeypatch, option):
    from aopi_torch import web

    monkeypatch.setattr(web, "PageServer", lambda *a, **k: (_ for _ in ()).throw(AssertionError("served")))
    (tmp_path / "f").write_text("mine")
    argv = ["teach", "--out", tmp_path / "d", option, tmp_path / "f", "--no-browser", *SMALL]
    if option == "--logdir":
        argv.remove("--no-tensorboard")
    code, err = cli(argv, capsys)
    one_line_error(code, err, option, "not a folder")
    assert not (tmp_path / "d").exists() and (tmp_path / "f").read_text() == "mine"


@pytest.mark.parametrize("option", ["--out", "--record-advice"])
def test_a_second_run_on_the_same_output_is_refused_while_the_first_runs(tmp_path, capsys, monkeypatch, option):
    from aopi_torch.cli import main

    real = Trainer.run
    second: list[int] = []

    def run(self, **kw):  # while the first run works, a second one with the same output starts
        if second:
            return real(self, **kw)
        second.append(0)
        other = ["--out", tmp_path / "other"] if option == "--record-advice" else ["--out", tmp_path / "pol"]
        other += ["--record-advice", tmp_path / ("advice.jsonl" if option == "--record-advice" else "b.jsonl")]
        second[0] = main([str(a) for a in ["train", "--variant", "fb", "--practice-runs", "1", *SMALL, *other]])
        return real(self, **kw)

    monkeypatch.setattr(Trainer, "run", run)
    code, err = cli(["train", "--variant", "fb", "--practice-runs", "1", "--out", tmp_path / "pol",
                     "--record-advice", tmp_path / "advice.jsonl", *SMALL], capsys)
    assert code == 0 and second == [2], err
    assert f"aopi train: error: {option}" in err and "in use by another run" in err
    load_policy(tmp_path / "pol")
    assert not (tmp_path / "other").exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # locks gone


def test_symlinked_out_and_advice_log_are_followed_not_replaced(tmp_path, capsys):
    (tmp_path / "real-pol").mkdir()
    (tmp_path / "pol").symlink_to(tmp_path / "real-pol", target_is_directory=True)
    (tmp_path / "logs").mkdir()
    (tmp_path / "advice.jsonl").symlink_to(tmp_path / "logs" / "advice.jsonl")
    code, err = cli(["train", "--variant", "fb", "--practice-runs", "1", "--out", tmp_path / "pol",
                     "--record-advice", tmp_path / "advice.jsonl", *SMALL], capsys)
    assert code == 0, err
    assert (tmp_path / "pol").is_symlink() and (tmp_path / "advice.jsonl").is_symlink()
    load_policy(tmp_path / "real-pol")
    assert (tmp_path / "logs" / "advice.jsonl").read_text().count("\n") > 1


def test_reproduce_out_replaced_as_one_unit_when_a_figure_fails(tmp_path, capsys, monkeypatch):
    from matplotlib.figure import Figure

    out = tmp_path / "out"
    out.mkdir()
    for name in ("summary.json", "fig4_final_errors.png", "fig5_intermediate_errors.png",
                 "fig6_dataset_growth.png", "fig7_success_vs_effort.png", "notes.txt"):
        (out / name).write_text(f"earlier {name}")
    before = folder_digest(out)
    real, calls = Figure.savefig, []

    def savefig(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:  # the disk fills up at the second figure
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *a, **k)

    monkeypatch.setattr(Figure, "savefig", savefig)
    code, err = cli(["reproduce", "--seeds", "1", "--variants", "base", "--out", out, *SMALL], capsys)
    one_line_error(code, err, "writing failed", "intact")
    assert folder_digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    monkeypatch.setattr(Figure, "savefig", real)
    code, err = cli(["reproduce", "--seeds", "1", "--variants", "base", "--out", out, *SMALL], capsys)
    assert code == 0, err
    assert (out / "notes.txt").read_text() == "earlier notes.txt"
    assert json.loads((out / "summary.json").read_text())["seeds"] == [0]


def test_a_failing_tensorboard_log_is_a_warning_and_the_policy_is_saved(tmp_path, capsys, monkeypatch):
    from torch.utils.tensorboard import SummaryWriter

    def full(self, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(SummaryWriter, "add_scalar", full)
    argv = ["train", "--variant", "fb", "--practice-runs", "1", "--out", tmp_path / "pol",
            "--logdir", tmp_path / "runs", *[a for a in SMALL if a != "--no-tensorboard"]]
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        code, err = cli(argv, capsys)
    assert code == 0 and "Traceback" not in err, err
    warn = [str(w.message) for w in seen if "TensorBoard" in str(w.message)]
    assert len(warn) == 1 and "stopped (No space left on device)" in warn[0] and "\n" not in warn[0], warn
    load_policy(tmp_path / "pol")


_FULL_IN_WRITER_THREAD = """
import errno, os, sys, threading
from tensorboard.summary.writer import record_writer

def full(self, data):  # the event file's disk write, called in TensorBoard's own writer thread
    with open(os.environ["FAILED_IN"], "a") as f:
        f.write(type(threading.current_thread()).__name__ + "\\n")
    raise OSError(errno.ENOSPC, "No space left on device")

record_writer.RecordWriter.write = full
from aopi_torch.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow  # a train run with TensorBoard: ~11 s (CI runs it)
def test_a_tensorboard_writer_thread_that_fails_is_one_warning_line_and_the_policy_is_saved(tmp_path):
    # a child process: the real stderr, and Python's own thread excepthook (pytest replaces it in-process)
    argv = ["train", "--variant", "fb", "--practice-runs", "1", "--out", tmp_path / "pol",
            "--logdir", tmp_path / "runs", *[a for a in SMALL if a != "--no-tensorboard"]]
    env = {**os.environ, "FAILED_IN": str(tmp_path / "failed-in"), "PYTHONWARNINGS": ""}
    proc = subprocess.run([sys.executable, "-c", _FULL_IN_WRITER_THREAD, *map(str, argv)], capture_output=True,
                          text=True, env=env, timeout=120)
    assert "_AsyncWriterThread" in (tmp_path / "failed-in").read_text()  # the failure was in TensorBoard's thread
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "Exception in thread" not in proc.stderr, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("aopi: warning: TensorBoard logging to ") and "stopped (No space left" in lines[0]
    load_policy(tmp_path / "pol")


def test_eval_names_the_policy_an_interrupted_swap_left_beside(tmp_path, capsys):
    code, err = cli([*BASE, "--out", tmp_path / "pol"], capsys)
    assert code == 0, err
    os.replace(tmp_path / "pol", tmp_path / ".pol.old-1234abcd")  # killed between the two renames of the swap
    code, err = cli(["eval", tmp_path / "pol", "--test-goals", "3"], capsys)
    line = one_line_error(code, err, "not a saved training run", ".pol.old-1234abcd", "mv ")
    assert "Traceback" not in err and line
    os.replace(tmp_path / ".pol.old-1234abcd", tmp_path / "pol")
    code, err = cli(["eval", tmp_path / "pol", "--test-goals", "3"], capsys)
    assert code == 0, err


def test_train_saving_into_an_empty_out_does_not_claim_an_earlier_policy(tmp_path, capsys, monkeypatch):
    from aopi_torch import policy_io

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "pol"))

    monkeypatch.setattr(policy_io, "atomic_folder", full)
    code, err = cli([*BASE, "--out", tmp_path / "pol"], capsys)
    line = one_line_error(code, err, "saving the policy failed")
    assert "earlier policy" not in line and "nothing was written" in line
    assert not Path(tmp_path / "pol").exists()


class _Page:
    """``web.PageServer`` without a server: a thread answers every execution waiting for advice with no advice,
    as a person pressing No advice would (``create_app`` is patched to hand the teacher over as the app)."""

    def __init__(self, teacher, *, host="127.0.0.1", port=0):
        import threading

        from aopi_torch.teachers.live.advice_items import Refused

        self.teacher, self.port, self._stop, self._refused = teacher, port or 1, threading.Event(), Refused
        self._thread = threading.Thread(target=self._answer, daemon=True)

    def start(self):
        self._thread.start()
        return self

    def url(self, token):
        return f"http://127.0.0.1:{self.port}/?token={token}"

    def stop(self):
        self._stop.set()
        self._thread.join(5)

    def _answer(self):  # (names it needs are bound in __init__: a thread that fails here would hang the run)
        Refused = self._refused
        while not self._stop.wait(0.01):
            snap = self.teacher.snapshot()
            p = snap["pending"]
            if snap["phase"] == "advice" and p:
                try:
                    self.teacher.submit({"run": p["run"], "exp": p["exp"], "goal_idx": p["goal_idx"], "advice": []})
                except Refused:
                    pass


@pytest.fixture
def scripted_page(monkeypatch):
    from aopi_torch import web

    monkeypatch.setattr(web, "create_app", lambda teacher, **k: teacher)
    monkeypatch.setattr(web, "PageServer", _Page)


def test_teach_on_a_full_disk_ends_in_one_line_and_resumes(tmp_path, capsys, monkeypatch, scripted_page):
    from aopi_torch import checkpoint

    real_save, real_write, saves = checkpoint.Checkpointer.save, checkpoint.atomic_write, []

    def save(self, state):
        saves.append(int(state["run"]["round"]))
        return real_save(self, state)

    def write(path, *a, **k):  # the disk fills up while the second checkpoint (practice run 1) is written
        if len(saves) >= 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_write(path, *a, **k)

    monkeypatch.setattr(checkpoint.Checkpointer, "save", save)
    monkeypatch.setattr(checkpoint, "atomic_write", write)
    out = tmp_path / "d"
    argv = ["teach", "--variant", "fb", "--practice-runs", "2", "--out", out, "--no-browser",
            *SMALL]
    code, err = cli(argv, capsys)
    line = one_line_error(code, err, "No space left on device", str(out), "checkpoints written before are intact",
                          "--resume")
    assert "delete" not in line and "rm " not in line
    assert checkpoint.latest_round(out / "checkpoint") == 0  # the checkpoint before the full disk is kept
    assert (out / "teach.json").is_file() and (out / "demos.csv").stat().st_size > 0
    assert not (out / "policy.json").exists()
    monkeypatch.setattr(checkpoint, "atomic_write", real_write)  # space again: the command the error gave
    resume = shlex.split(line.split("with: ", 1)[1])
    assert resume[:2] == ["aopi", "teach"] and "--resume" in resume
    code, err = cli(resume[1:], capsys)
    assert code == 0, err
    load_policy(out)


@pytest.mark.parametrize("checkpoint", ["in --out", "beside"])
def test_teach_resume_hint_with_another_checkpoint_is_refused_and_changes_nothing(tmp_path, capsys, monkeypatch,
                                                                                  scripted_page, checkpoint):
    from aopi_torch import checkpoint as ck
    from aopi_torch import web

    real = ck.Checkpointer.save

    def save(self, state):  # Ctrl-C right after the checkpoint of practice run 1
        folder = real(self, state)
        if int(state["run"]["round"]) == 1:
            raise KeyboardInterrupt
        return folder

    monkeypatch.setattr(ck.Checkpointer, "save", save)
    out = tmp_path / "d"
    argv = ["teach", "--variant", "fb", "--practice-runs", "2", "--out", out, "--no-browser", *SMALL]
    if checkpoint == "beside":
        argv += ["--checkpoint", tmp_path / "ck"]
    code, err = cli(argv, capsys)
    assert code == 130 and "continue with: " in err, err
    monkeypatch.setattr(ck.Checkpointer, "save", real)
    files = {name: (out / name).read_bytes() for name in ("demos.csv", "session.jsonl", "advice.jsonl")}
    assert all(data.count(b"\n") > 1 for data in files.values()), files
    before, hint = folder_digest(tmp_path), shlex.split(err.split("continue with: ", 1)[1].rstrip(")\n"))
    assert hint[:2] == ["aopi", "teach"] and hint[-1] == "--resume"

    monkeypatch.setattr(web, "PageServer", lambda *a, **k: (_ for _ in ()).throw(AssertionError("served")))
    code, err = cli([*hint[1:], "--checkpoint", tmp_path / "new-ckpt"], capsys)  # the hint, another checkpoint
    line = one_line_error(code, err, "--checkpoint", "does not hold the session", "nothing was changed")
    assert folder_digest(tmp_path) == before and not (tmp_path / "new-ckpt").exists()
    assert {name: (out / name).read_bytes() for name in files} == files

    monkeypatch.setattr(web, "PageServer", _Page)  # what the refusal says to run resumes the session
    code, err = cli(shlex.split(line.split("resume it with: ", 1)[1])[1:], capsys)
    assert code == 0, err
    load_policy(out)
    assert (out / "demos.csv").read_bytes() == files["demos.csv"]
