"""Checkpoint paths: a resume touches only the files of the run that resumes (the resolved paths the
checkpoint recorded, holding what it saw), an edited ``checkpoint.json`` is refused, a save removes only its
own ``round-NNNNNN`` folders, and the session record beside ``--out`` does not gate a resume."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hostile import SMALL, cli, one_line_error

from aopi_torch import checkpoint
from aopi_torch.callbacks import AdviceLogCallback, ProgressCallback
from aopi_torch.checkpoint import latest_round
from aopi_torch.config import TrainConfig
from aopi_torch.helpers import mix_seeds
from aopi_torch.teachers import make_teacher
from aopi_torch.trainer import Trainer

CFG = {"num_demos": 3, "num_test_goals": 4, "eval_every": 2, "regressor": "knn", "max_steps": 200}


def _killer(k: int):
    def callback(info):
        if info.phase in ("demo", "practice") and info.run == k:
            raise KeyboardInterrupt

    return callback


def _teacher():
    return make_teacher("scripted", seed=mix_seeds([0], salt=2))


def _logs(log: Path):
    return [AdviceLogCallback(log)]


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """A run recording advice to ``advice.jsonl``, killed after practice run 1 (checkpoint at round 1)."""
    root = tmp_path_factory.mktemp("killed")
    cfg = TrainConfig(seeds=[0], variants=["fb"], practice_runs={"fb": 3}, **CFG)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, teacher=_teacher(), path_figures=False).run(
            checkpoint_dir=root / "ck", callbacks=[ProgressCallback(_killer(2)), *_logs(root / "advice.jsonl")])
    assert latest_round(root / "ck") == 2
    return cfg, root


def _fresh(killed, tmp_path):
    import shutil

    cfg, root = killed
    shutil.copytree(root / "ck", tmp_path / "ck")
    shutil.copy2(root / "advice.jsonl", tmp_path / "advice.jsonl")
    path, manifest = _manifest(tmp_path)  # as if the run had been here
    manifest["appended"]["advice log"]["path"] = str((tmp_path / "advice.jsonl").resolve())
    _write(path, manifest, sign=True)
    return cfg, tmp_path


def _resume(cfg, d: Path, log: Path):
    return Trainer(cfg, teacher=_teacher(), path_figures=False).run(checkpoint_dir=d / "ck", resume=True,
                                                                    callbacks=_logs(log))


def _manifest(d: Path) -> tuple[Path, dict]:
    path = d / "ck" / "round-000002" / "checkpoint.json"
    return path, json.loads(path.read_text())


def _write(path: Path, manifest: dict, *, sign: bool) -> None:
    if sign:
        manifest["sha256"] = checkpoint._manifest_digest(manifest)
    path.write_text(json.dumps(manifest))


def _someone_elses(path: Path, n: int = 1023) -> bytes:
    """An advice log of another run (whole lines, about ``n`` bytes)."""
    text = json.dumps({"format": "aopi-advice-log", "version": 1}) + "\n"
    while len(text) < n:
        text += json.dumps({"run": len(text) % 7, "end": True, "advice": 0}) + "\n"
    path.write_text(text)
    return text.encode()


def test_the_checkpoint_records_resolved_paths_and_copies(killed):
    _, root = killed
    _, manifest = _manifest(root)
    entry = manifest["appended"]["advice log"]
    assert entry["path"] == str((root / "advice.jsonl").resolve())
    log = root / "advice.jsonl"
    copy = (root / "ck" / "round-000002" / entry["copy"]).read_bytes()
    assert entry["bytes"] == len(copy) and log.read_bytes().startswith(copy)
    assert manifest["sha256"] == checkpoint._manifest_digest(manifest)


def test_an_edited_manifest_naming_another_file_is_refused_and_that_file_kept(killed, tmp_path):
    cfg, d = _fresh(killed, tmp_path)
    victim = tmp_path / "victim.jsonl"
    data = _someone_elses(victim)
    path, manifest = _manifest(d)
    manifest["appended"]["advice log"].update(path=str(victim), bytes=3)
    for sign, message in ((False, "checkpoint.json fails its sha256 check"), (True, "this run to")):
        _write(path, manifest, sign=sign)
        with pytest.raises(ValueError, match=message) as err:
            _resume(cfg, d, d / "advice.jsonl")
        assert "\n" not in str(err.value)
        assert victim.read_bytes() == data
    # the run's own log named, but it holds someone else's bytes: refused, untouched
    manifest["appended"]["advice log"] = _manifest(killed[1])[1]["appended"]["advice log"]
    manifest["appended"]["advice log"]["path"] = str((d / "advice.jsonl").resolve())
    _write(path, manifest, sign=True)
    theirs = _someone_elses(d / "advice.jsonl", 2000)
    with pytest.raises(ValueError, match="does not hold what the checkpointed run wrote"):
        _resume(cfg, d, d / "advice.jsonl")
    assert (d / "advice.jsonl").read_bytes() == theirs


@pytest.mark.parametrize(("key", "value", "message"), [
    ("bytes", "abc", "bytes must be an integer >= 0"),
    ("bytes", -5, "bytes must be an integer >= 0"),
    ("path", "advice.jsonl", "path must be an absolute path"),
    ("path", None, "path must be an absolute path"),
    (None, "advice.jsonl", "must be an object"),
    (None, ["a"], "must be an object"),
    (None, None, "must be an object"),
])
def test_a_re_signed_manifest_with_wrongly_typed_entries_is_refused_in_one_line(killed, tmp_path, key, value,
                                                                                message):
    cfg, d = _fresh(killed, tmp_path)
    before = (d / "advice.jsonl").read_bytes()
    path, manifest = _manifest(d)
    if key is None:
        manifest["appended"]["advice log"] = value
    else:
        manifest["appended"]["advice log"][key] = value
    _write(path, manifest, sign=True)
    with pytest.raises(ValueError, match=message) as err:
        _resume(cfg, d, d / "advice.jsonl")
    assert "\n" not in str(err.value) and str(path.name) in str(err.value)
    assert (d / "advice.jsonl").read_bytes() == before


def test_resume_with_another_advice_log_is_refused(killed, tmp_path):
    cfg, d = _fresh(killed, tmp_path)
    with pytest.raises(ValueError, match="wrote its advice log to .*advice.jsonl, this run to .*other.jsonl"):
        _resume(cfg, d, d / "other.jsonl")
    with pytest.raises(ValueError, match="wrote a advice log .* this run writes none"):
        Trainer(cfg, path_figures=False).run(checkpoint_dir=d / "ck", resume=True)


def test_resume_restores_a_missing_advice_log_from_the_checkpoint(killed, tmp_path):
    cfg, d = _fresh(killed, tmp_path)
    full = d / "advice.jsonl"
    whole = full.read_bytes()
    full.unlink()
    _resume(cfg, d, full)
    reference = killed[1] / "reference.jsonl"
    if not reference.exists():
        Trainer(cfg, teacher=_teacher(), path_figures=False).run(callbacks=_logs(reference))
    assert full.read_bytes() == reference.read_bytes()
    assert reference.read_bytes()[: len(whole)] == whole


def test_a_save_removes_only_its_own_round_folders(tmp_path):
    mine = tmp_path / "ck" / "round-xyz"
    for name in ("round-xyz", "round-1", "round-0000001", "tmp-round-abc", "old-round-12"):
        (tmp_path / "ck" / name).mkdir(parents=True)
        (tmp_path / "ck" / name / "notes.txt").write_text("mine")
    cfg = TrainConfig(seeds=[0], variants=["base"], **CFG)
    Trainer(cfg, path_figures=False).run(checkpoint_dir=tmp_path / "ck")
    left = sorted(p.name for p in (tmp_path / "ck").iterdir())
    assert left == sorted(["LATEST", "LOCK", "round-000000", "round-xyz", "round-1", "round-0000001",
                           "tmp-round-abc", "old-round-12"])
    assert (mine / "notes.txt").read_text() == "mine"


# ------------------------------------------------------------------------------------------ at the CLI
def test_resume_after_the_final_save_does_not_need_the_session_record_beside_out(tmp_path, capsys):
    argv = ["train", "--variant", "fb", "--practice-runs", "1", "--checkpoint", tmp_path / "ck",
            "--out", tmp_path / "pol", *SMALL]
    code, err = cli(argv, capsys)
    assert code == 0, err
    first = (tmp_path / "pol" / "session.jsonl").read_bytes()
    assert not (tmp_path / ".pol.session.jsonl").exists()  # it went into the policy folder
    code, err = cli([*argv, "--resume"], capsys)
    assert code == 0 and "delete" not in err, err
    assert (tmp_path / "pol" / "session.jsonl").read_bytes() == first


def test_resume_after_a_mid_run_kill_does_not_need_the_session_record_beside_out(tmp_path, capsys, monkeypatch):
    from aopi_torch.cli import main
    from aopi_torch.teachers.recorded.session import read_session

    real = checkpoint.Checkpointer.save

    def save(self, state):  # killed (Ctrl-C) right after the checkpoint of practice run 1
        folder = real(self, state)
        if int(state["run"]["round"]) == 1:
            raise KeyboardInterrupt
        return folder

    monkeypatch.setattr(checkpoint.Checkpointer, "save", save)
    argv = ["train", "--variant", "fb", "--practice-runs", "3", "--checkpoint", tmp_path / "ck",
            "--out", tmp_path / "pol", *SMALL]
    with pytest.raises(KeyboardInterrupt):
        main([str(a) for a in argv])
    monkeypatch.setattr(checkpoint.Checkpointer, "save", real)
    hidden = tmp_path / ".pol.session.jsonl"
    assert latest_round(tmp_path / "ck") == 1 and hidden.is_file()
    before = read_session(hidden)
    assert {r["run"] for r in before} == {0, 1}, before
    hidden.unlink()  # the hidden record beside --out is gone (cleaned up by hand, another disk, ...)
    code, err = cli([*argv, "--resume"], capsys)
    assert code == 0 and "delete" not in err, err
    after = read_session(tmp_path / "pol" / "session.jsonl")
    assert after[: len(before)] == before  # the record of runs 0 and 1 came back from the checkpoint
    assert {r["run"] for r in after} == {0, 1, 2, 3}
    assert not hidden.exists()


def _wait_for_round(ck: Path, proc: subprocess.Popen, k: int, timeout: float = 240) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if (latest_round(ck) or 0) >= k:
            return
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before round {k}: {proc.stderr.read()}")
        time.sleep(0.1)
    raise AssertionError("no checkpoint in time")


@pytest.mark.slow  # a run killed and resumed in a second process: ~10 s (CI runs it)
def test_resume_from_another_folder_after_kill_9_leaves_that_folders_advice_log(tmp_path, capsys, monkeypatch):
    a, b = tmp_path / "project-a", tmp_path / "project-b"
    a.mkdir()
    b.mkdir()
    ck = tmp_path / "ck"
    argv = ["train", "--variant", "fb", "--practice-runs", "3", "--checkpoint", str(ck),
            "--record-advice", "advice.jsonl", "--out", str(tmp_path / "pol"), *SMALL]
    proc = subprocess.Popen([sys.executable, "-m", "aopi_torch.cli", *argv], cwd=a, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONHASHSEED": "0"})
    try:
        _wait_for_round(ck, proc, 1)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    theirs = _someone_elses(b / "advice.jsonl")  # another project's advice log under the same relative name
    digest = hashlib.sha256(theirs).hexdigest()
    monkeypatch.chdir(b)
    code, err = cli([*argv, "--resume"], capsys)
    err = "\n".join(ln for ln in err.splitlines() if "resuming from" not in ln)
    one_line_error(code, err, "wrote its advice log to", str(a.resolve() / "advice.jsonl"))
    assert hashlib.sha256((b / "advice.jsonl").read_bytes()).hexdigest() == digest
    assert sorted(p.name for p in b.iterdir()) == ["advice.jsonl"]
    # from its own folder the same command resumes and finishes, its advice log whole
    monkeypatch.chdir(a)
    code, err = cli([*argv, "--resume"], capsys)
    assert code == 0 and "resuming from" in err, err


@pytest.mark.parametrize("edit", ["sizes 7x7", "round past the end", "stopped 2-d"])
def test_a_re_signed_loop_state_of_the_wrong_shape_is_refused(killed, tmp_path, edit):
    import torch

    from aopi_torch.io import save_torch, sha256_file

    cfg, d = _fresh(killed, tmp_path)
    folder = d / "ck" / "round-000002"
    state = torch.load(folder / "state.pt", weights_only=True)
    if edit == "sizes 7x7":
        state["run"]["sizes"] = torch.zeros(7, 7, dtype=torch.int64)
    elif edit == "round past the end":
        state["run"]["round"] = 99
    else:
        state["run"]["stopped"] = state["run"]["stopped"][:, None]
    save_torch(state, folder / "state.pt")
    path, manifest = _manifest(d)
    manifest["files"]["state.pt"] = sha256_file(folder / "state.pt")
    _write(path, manifest, sign=True)
    with pytest.raises(ValueError, match="corrupt checkpoint \\(state.pt: ") as err:
        _resume(cfg, d, d / "advice.jsonl")
    assert "\n" not in str(err.value)
