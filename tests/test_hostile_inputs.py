"""What a hostile or clumsy user does ends in a one-line error (exit 2 at the CLI) or a correct result, and a
failed write leaves the earlier files whole: damaged policy folders, a full disk, outputs that cannot be
written, NaN commands, damaged advice logs and demonstration files, missing checkpoints, absurd sizes, two runs
on one checkpoint folder. The readers' fuzz tests are in ``test_fuzz_readers.py``."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from hostile import SMALL, cli, folder_digest, one_line_error, resign, run_limited

from aopi_torch import Dataset
from aopi_torch.config import TrainConfig
from aopi_torch.io import FolderLock, atomic_folder, atomic_write, check_writable, read_json
from aopi_torch.policy_io import load_policy, save_result
from aopi_torch.callbacks import ProgressCallback
from aopi_torch.trainer import Trainer


# ------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A knn policy saved by `aopi train` (fb, 3 practice runs) and the advice log it recorded."""
    root = tmp_path_factory.mktemp("trained")
    code = _main(["train", "--variant", "fb", "--practice-runs", "3", "--out", root / "policy",
                  "--record-advice", root / "advice.jsonl", *SMALL])
    assert code == 0
    return root


@pytest.fixture(scope="module")
def kernel_policy(tmp_path_factory):
    root = tmp_path_factory.mktemp("kernel")
    argv = [a if a != "knn" else "kernel" for a in SMALL]
    assert _main(["train", "--variant", "base", "--out", root / "policy", *argv]) == 0
    return root / "policy"


def _main(argv):
    from aopi_torch.cli import main

    return main([str(a) for a in argv])


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


# ---------------------------------------------------------------- a damaged policy folder
def test_eval_of_a_kernel_policy_whose_lengths_were_edited_is_refused(kernel_policy, tmp_path, capsys):
    # `lengths` set to 10^5 would make the native kernel read past the data (a segfault); the manifest's
    # checksum now refuses the edited file before anything of it is used
    d = _copy(kernel_policy, tmp_path / "p")
    state = torch.load(d / "regressor.pt", weights_only=True)
    state["lengths"] = torch.full_like(state["lengths"], 10**5)
    torch.save(state, d / "regressor.pt")
    code, err = cli(["eval", d], capsys)
    one_line_error(code, err, "regressor.pt: fails its sha256 check against policy.json")


def test_a_re_signed_kernel_state_with_lengths_past_the_data_is_refused(kernel_policy, tmp_path, capsys):
    # the same with the manifest re-signed too: the kernel's load_state_dict checks the lengths
    d = _copy(kernel_policy, tmp_path / "p")
    state = torch.load(d / "regressor.pt", weights_only=True)
    state["lengths"] = torch.full_like(state["lengths"], 10**5)
    torch.save(state, d / "regressor.pt")
    resign(d)
    code, err = cli(["eval", d], capsys)
    one_line_error(code, err, "regressor.pt: state refused by KernelRegressor", "lengths")


def test_the_kernel_state_refuses_an_infinite_config_value(kernel_policy):
    # found by fuzzing: KernelRegressor._configure's int(inf) raised OverflowError past load_state_dict
    from aopi_torch.regressors import make

    state = torch.load(kernel_policy / "regressor.pt", weights_only=True)
    state["config"]["max_iter"] = math.inf
    with pytest.raises(ValueError):
        make("kernel").load_state_dict(state)


@pytest.mark.parametrize("offset", [0.2, 0.5, 0.8, -1])
def test_one_changed_byte_of_regressor_pt_is_refused(kernel_policy, tmp_path, capsys, offset):
    # one byte of the bandwidth changed would give 10 % success instead of 80 %, silently
    d = _copy(kernel_policy, tmp_path / "p")
    raw = bytearray((d / "regressor.pt").read_bytes())
    raw[int(offset * len(raw)) if offset >= 0 else -1] ^= 0x01
    (d / "regressor.pt").write_bytes(bytes(raw))
    code, err = cli(["eval", d], capsys)
    one_line_error(code, err, "regressor.pt: fails its sha256 check")


def test_the_bandwidth_changed_and_re_signed_still_loads_only_what_is_valid(kernel_policy, tmp_path):
    # with the manifest re-signed the file is what the user says it is: a finite bandwidth is a policy
    d = _copy(kernel_policy, tmp_path / "p")
    state = torch.load(d / "regressor.pt", weights_only=True)
    state["log_s"] = state["log_s"] + 0.5
    torch.save(state, d / "regressor.pt")
    with pytest.raises(ValueError, match="fails its sha256"):
        load_policy(d)
    resign(d)
    assert torch.equal(load_policy(d).regressor.state_dict()["log_s"], state["log_s"])


DAMAGE = {
    "regressor.pt empty": ("regressor.pt", b""),
    "regressor.pt random": ("regressor.pt", bytes(range(256)) * 4),
    "regressor.pt pickle": ("regressor.pt", b"\x80\x04\x95\x05\x00\x00\x00\x00\x00\x00\x00\x8c\x01a\x94."),
    "config.json []": ("config.json", b"[]"),
    "config.json unknown key": ("config.json", b'{"seeds": [0], "nope": 1}'),
    "config.json not JSON": ("config.json", b'{"seeds": [0], '),
    "experiments.json without seed": ("experiments.json",
                                      b'[{"name": "fb-seed0", "variant": "fb", "practice_runs": 3}]'),
    "experiments.json seed a float": ("experiments.json",
                                      b'[{"name": "fb-seed0", "variant": "fb", "seed": 0.5, "practice_runs": 3}]'),
    "regressor.json a list": ("regressor.json", b"[1, 2]"),
    "dataset manifest": ("dataset/manifest.json", b'{"format": "aopi-torch.dataset"}'),
}
REFUSED = {
    "regressor.pt empty": "regressor.pt: not a saved state_dict",
    "regressor.pt random": "regressor.pt: not a saved state_dict",
    "regressor.pt pickle": "regressor.pt: not a saved state_dict",
    "config.json []": "config.json (training config): expected a JSON object, got array",
    "config.json unknown key": "config.json: invalid training config (unknown config key(s) ['nope'])",
    "config.json not JSON": "config.json:1: not valid JSON",
    "experiments.json without seed": "experiments.json: experiment 0: lacks seed",
    "experiments.json seed a float": "experiments.json: experiment 0: seed must be an integer >= 0, got 0.5",
    "regressor.json a list": "regressor.json (regressor name): expected a JSON object",
    "dataset manifest": "cannot load Dataset from",
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_a_damaged_policy_folder_is_refused_in_one_line(trained, tmp_path, capsys, case):
    # damaged as is: the checksum refuses; re-signed: the content checks do
    name, data = DAMAGE[case]
    d = _copy(trained / "policy", tmp_path / "p")
    (d / name).write_bytes(data)
    code, err = cli(["eval", d], capsys)
    one_line_error(code, err, f"{name}: fails its sha256 check")
    resign(d)
    code, err = cli(["eval", d], capsys)
    one_line_error(code, err, REFUSED[case])


@pytest.mark.parametrize("edit", ["mask shape", "x NaN", "std zero", "k float", "act missing"])
def test_a_re_signed_knn_state_is_validated_before_use(trained, tmp_path, capsys, edit):
    d = _copy(trained / "policy", tmp_path / "p")
    state = torch.load(d / "regressor.pt", weights_only=True)
    if edit == "mask shape":
        state["mask"] = torch.ones(1, 10**5, dtype=torch.bool)
    elif edit == "x NaN":
        state["x"][0, 0, 0] = math.nan
    elif edit == "std zero":
        state["std"] = torch.zeros_like(state["std"])
    elif edit == "k float":
        state["config"]["k"] = 2.5
    else:
        del state["act"]
    torch.save(state, d / "regressor.pt")
    resign(d)
    code, err = cli(["eval", d], capsys)
    one_line_error(code, err, "regressor.pt: state refused by KNNRegressor")


def test_a_policy_without_its_manifest_is_refused(trained, tmp_path, capsys):
    d = _copy(trained / "policy", tmp_path / "p")
    (d / "policy.json").unlink()
    code, err = cli(["eval", d], capsys)
    one_line_error(code, err, "no policy.json manifest")


def test_a_saved_policy_evaluates(trained, capsys):
    code, _ = cli(["eval", trained / "policy", "--json"], capsys)
    assert code == 0


# ------------------------------------------------------------------- a full disk while writing
# a full disk after 4000 bytes (~12 s) is slow and run by CI; after 200 bytes stays in the default run
@pytest.mark.parametrize("limit", [200, pytest.param(4000, marks=pytest.mark.slow)])
def test_train_out_over_an_earlier_policy_with_the_disk_full_keeps_it(trained, tmp_path, limit):
    # a memory-mapped write would die of a bus error: every write fails cleanly and the old folder is whole
    d = _copy(trained / "policy", tmp_path / "policy")
    before = folder_digest(d)
    proc = run_limited(["train", "--variant", "fb", "--practice-runs", "1", "--out", d, *SMALL],
                       max_file_bytes=limit, cwd=tmp_path)
    err = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(err) == 1 and err[0].startswith("aopi train: error: "), proc.stderr
    assert ("saving the policy failed" in err[0] or "writing failed during the run" in err[0]) \
        and "earlier policy" in err[0] and "intact" in err[0], err[0]
    assert folder_digest(d) == before
    beside = sorted(p.name for p in tmp_path.iterdir())
    assert beside in (["policy"], [".policy.session.jsonl", "policy"]), beside  # no half-written folder
    load_policy(d)


@pytest.mark.slow  # a whole reproduce twice: ~16 s (CI runs it; the train twin below stays in the default run)
def test_reproduce_out_over_earlier_results_with_the_disk_full_keeps_them(tmp_path):
    # the old summary.json must not be replaced by a truncated file
    out = tmp_path / "out"
    args = ["reproduce", "--seeds", "1", "--variants", "base", "--out", out, *SMALL]
    assert _main(args) == 0
    (out / "summary.json").write_text((out / "summary.json").read_text().replace('"seeds"', '"seeds" ', 1))
    before = folder_digest(out)  # a summary that differs from the one the run would write
    proc = run_limited(args, max_file_bytes=100, cwd=tmp_path)
    err = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(err) == 1 and "aopi reproduce: error: writing failed" in err[0], proc.stderr
    assert folder_digest(out) == before
    assert sorted(p.name for p in out.iterdir()) == sorted(before)  # no temporary file left


def test_a_write_that_fails_midway_leaves_the_previous_file_and_folder(tmp_path, monkeypatch):
    f = tmp_path / "summary.json"
    atomic_write(f, "old\n")
    real_fsync = os.fsync

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError):
        atomic_write(f, "new, longer\n" * 100)
    with pytest.raises(OSError):
        with atomic_folder(tmp_path / "policy") as tmp:
            atomic_write(tmp / "x", "1")
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert f.read_text() == "old\n" and sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_save_result_failing_at_any_write_keeps_the_earlier_policy(trained, tmp_path, monkeypatch):
    from aopi_torch import config, dataset, io, policy_io

    cfg = TrainConfig(seeds=[0], variants=["base"], num_demos=3, num_test_goals=4, regressor="knn", max_steps=200)
    result = Trainer(cfg, path_figures=False).run()
    d = _copy(trained / "policy", tmp_path / "policy")
    before = folder_digest(d)
    real = io.atomic_write
    modules = (config, dataset, io, policy_io)

    def patch(fail_at):
        calls = []

        def write(path, data):
            calls.append(Path(path).name)
            if len(calls) == fail_at:
                raise OSError(28, "No space left on device", str(path))
            return real(path, data)

        for m in modules:
            monkeypatch.setattr(m, "atomic_write", write)
        return calls

    calls = patch(0)
    save_result(result, tmp_path / "count", summary={"x": 1})
    assert {"config.json", "experiments.json", "manifest.json", "regressor.pt", "regressor.json", "summary.json",
            "policy.json"} <= set(calls)
    for n in range(1, len(calls) + 1):  # the n-th file of the new folder fails
        patch(n)
        with pytest.raises(OSError):
            save_result(result, d, summary={"x": 1})
        assert folder_digest(d) == before
        assert sorted(p.name for p in tmp_path.iterdir()) == ["count", "policy"]  # no half-written folder
    for m in modules:
        monkeypatch.setattr(m, "atomic_write", real)
    save_result(result, d)
    assert load_policy(d).config == cfg


def test_save_result_refuses_to_swap_away_a_folder_that_is_not_a_policy(tmp_path, capsys):
    (tmp_path / "mine" / "chapters").mkdir(parents=True)
    (tmp_path / "mine" / "chapters" / "thesis.tex").write_text("years of work")
    before = folder_digest(tmp_path / "mine")
    code, err = cli(["train", "--variant", "base", "--out", tmp_path / "mine", *SMALL], capsys)
    one_line_error(code, err, "holds chapters, which is not a policy's; choose a new folder")
    assert folder_digest(tmp_path / "mine") == before


def test_files_beside_a_policy_are_kept_when_it_is_replaced(trained, tmp_path, capsys):
    d = _copy(trained / "policy", tmp_path / "policy")
    (d / "notes.txt").write_text("what I tried")  # e.g. `aopi teach`'s advice log and demonstrations
    code, err = cli(["train", "--variant", "base", "--out", d, *SMALL], capsys)
    assert code == 0, err
    assert (d / "notes.txt").read_text() == "what I tried"
    assert load_policy(d).config.variants == ["base"] and (d / "session.jsonl").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy"]  # the staged session went into the folder


# --------------------------------------------------------------------- outputs that cannot be written
def _unwritable(tmp_path: Path) -> Path:
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        return ro / "x"
    return Path("/proc/aopi-no-such-dir/x")  # root writes anywhere a mode allows; /proc allows no new file


@pytest.fixture
def no_computation(monkeypatch):
    """Fail the test if the training starts: the outputs must be refused before it."""

    def run(*a, **k):
        raise AssertionError("the computation started before the outputs were checked")

    monkeypatch.setattr(Trainer, "run", run)


OUTPUT_CASES = [(c, o, w) for c in ("reproduce", "train") for o in ("--out", "--checkpoint", "--logdir", "--record-advice")
                for w in ("existing file", "unwritable", "/dev/null", "existing folder")
                if not (o == "--record-advice" and c == "reproduce")  # reproduce has no --record-advice
                and not (w == "existing folder" and o != "--record-advice")]  # a folder is what those want


@pytest.mark.parametrize(("command", "option", "where"), OUTPUT_CASES)
def test_outputs_that_cannot_be_written_are_refused_before_the_run(tmp_path, capsys, no_computation, command,
                                                                 option, where):
    target = {"existing file": tmp_path / "f", "unwritable": _unwritable(tmp_path), "/dev/null": Path("/dev/null"),
              "existing folder": tmp_path}[where]
    if where == "existing file":
        target.write_text("mine")
    argv = [command, option, target, *[a for a in SMALL if a != "--no-tensorboard"]]
    if command == "train":
        argv += ["--variant", "base"]
    if option != "--logdir":
        argv.append("--no-tensorboard")
    code, err = cli(argv, capsys)
    if option == "--record-advice" and where == "existing file":  # a file that is not an advice log
        one_line_error(code, err, f"{target}:1: first line is not a JSON header (not an aopi-advice-log file)")
    else:
        line = one_line_error(code, err, option)
        assert any(w in line for w in ("not a folder", "not a regular file", "not writable", "cannot be created"))
    if where == "existing file":
        assert target.read_text() == "mine"


def test_a_read_only_file_system_is_named(tmp_path, monkeypatch):
    import tempfile

    def erofs(*a, **k):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(tempfile, "mkstemp", erofs)
    with pytest.raises(ValueError, match=r"--out .*: not writable \(.*: read-only file system\)"):
        check_writable(tmp_path / "out", kind="folder", what="--out")


# ---------------------------------------------------------------------------- NaN into the env
def test_the_env_refuses_nan_actions_and_clips_infinite_ones():
    from aopi_torch.envs import SegwayEnv, rollout

    env = SegwayEnv(batch_size=[2], seed=0)
    td = env.reset()
    before = {k: v.clone() for k, v in env._state._asdict().items()}
    bad = td.clone().set("action", torch.tensor([[0.5, 0.0], [math.nan, 0.0]]))
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    assert all(torch.equal(v, before[k]) for k, v in env._state._asdict().items())  # nothing spread
    inf = env.step(td.clone().set("action", torch.tensor([[math.inf, -math.inf], [0.5, 0.0]])))
    assert bool(torch.isfinite(inf["next", "pose"]).all())
    env2 = SegwayEnv(batch_size=[2], seed=0)
    td2 = env2.reset()
    hi = env2.step(td2.clone().set("action", torch.tensor([[1.0, -1.5], [0.5, 0.0]])))  # the bounds themselves
    assert torch.equal(inf["next", "pose"], hi["next", "pose"])
    goals = torch.tensor([[2.0, 0.5, 0.0], [1.5, -0.5, 0.3]])
    with pytest.raises(ValueError, match="NaN command at step 0"):
        rollout(env, lambda obs: torch.full((*obs.shape[:-1], 2), math.nan), goals, seed=1)


# -------------------------------------------------------------------------- advice logs
def _replay(trained, log: Path, capsys, runs="3"):
    return cli(["train", "--variant", "fb", "--practice-runs", runs, "--teacher", "recorded", "--advice-log", log,
                "--out", log.parent / "replayed", *SMALL], capsys)


def test_the_recorded_log_replays(trained, tmp_path, capsys):
    code, err = _replay(trained, _copy_log(trained, tmp_path), capsys)
    assert code == 0, err
    replayed = json.loads((tmp_path / "replayed" / "summary.json").read_text())
    assert replayed["policies"] == json.loads((trained / "policy" / "summary.json").read_text())["policies"]


def _copy_log(trained, tmp_path: Path, lines=None) -> Path:
    text = (trained / "advice.jsonl").read_text().splitlines()
    if lines is not None:
        text = lines(text)
    p = tmp_path / "advice.jsonl"
    p.write_text("\n".join(text) + "\n")
    return p


def _advice_lines(text):
    return [i for i, ln in enumerate(text) if i and "end" not in json.loads(ln)]


def _signed(rec):
    from aopi_torch.teachers.recorded.log import record_check

    rec["check"] = record_check(rec)
    return json.dumps(rec)


def _edit_last_record(text, key, value):
    i = _advice_lines(text)[-1]
    rec = json.loads(text[i])
    rec[key] = value
    return [*text[:i], json.dumps(rec), *text[i + 1:]]


LOG_CASES = {
    "last start edited": (lambda t: _edit_last_record(t, "start", json.loads(t[_advice_lines(t)[-1]])["start"] + 1),
                          "the record fails its check"),
    "header only": (lambda t: t[:1], "the log holds no complete practice run, but the run asks for advice on "
                                     "practice run 1"),
    "float start": (lambda t: _edit_last_record(t, "start", 3.0), "start must be an integer >= 0, got 3.0"),
    "string run": (lambda t: _edit_last_record(t, "run", "2"), "run must be an integer >= 0, got '2'"),
    "a run that does not exist": (lambda t: [*t, _signed({**json.loads(t[_advice_lines(t)[-1]]), "run": 9}),
                                             json.dumps({"run": 9, "end": True, "advice": 1})],
                                  "holds advice for practice run 9, but this run has 3 practice runs"),
    "an end that does not count": (lambda t: [*t[:-1], json.dumps({**json.loads(t[-1]), "advice": 99})],
                                   "lines lost or added"),
    "a record deleted": (lambda t: [ln for i, ln in enumerate(t) if i != _advice_lines(t)[0]], "lines lost or added"),
    "runs out of order": (lambda t: [*t, *t[1:]], "runs out of order"),
}


@pytest.mark.parametrize("case", sorted(LOG_CASES))
def test_a_damaged_advice_log_is_refused_in_one_line(trained, tmp_path, capsys, case):
    # each of these would be replayed silently if not checked
    damage, message = LOG_CASES[case]
    code, err = _replay(trained, _copy_log(trained, tmp_path, damage), capsys)
    line = one_line_error(code, err, "advice.jsonl", message)
    if case not in ("header only", "a run that does not exist"):
        assert "advice.jsonl:" in line  # the line is named


def test_recording_a_second_session_onto_an_advice_log_is_refused(trained, tmp_path, capsys, no_computation):
    log = _copy_log(trained, tmp_path)
    before = log.read_bytes()
    code, err = cli(["train", "--variant", "fb", "--record-advice", log, "--out", tmp_path / "o", *SMALL], capsys)
    one_line_error(code, err, "--record-advice", "already holds advice")
    assert log.read_bytes() == before


def test_advice_for_a_run_this_run_does_not_have_is_refused_up_front(trained, tmp_path, capsys, no_computation):
    code, err = _replay(trained, _copy_log(trained, tmp_path), capsys, runs="2")
    one_line_error(code, err, "holds advice for practice run 3, but this run has 2 practice runs")


def test_a_log_cut_to_half_its_runs_says_it_ends_before_the_run(trained, tmp_path, capsys):
    def first_run_only(text):
        out = [text[0]]
        for ln in text[1:]:
            out.append(ln)
            if json.loads(ln).get("end"):
                return out
        raise AssertionError("no run end in the log")

    code, err = _replay(trained, _copy_log(trained, tmp_path, first_run_only), capsys)
    one_line_error(code, err, "the log ends after practice run 1, but the run asks for advice on practice run 2")


def test_a_log_whose_last_line_was_cut_by_a_crash_is_read_with_a_warning(trained, tmp_path, capsys):
    # a crashed run's log "is still readable": its cut last line is dropped with a warning
    from aopi_torch.teachers import AdviceLog, RecordedTeacher
    from aopi_torch.teachers.recorded.log import load_advice_log

    full = (trained / "advice.jsonl").read_bytes()
    log = tmp_path / "advice.jsonl"
    log.write_bytes(full[:-10])  # the crash cut the last line (run 3's end)
    with pytest.warns(UserWarning, match=r"advice.jsonl:\d+: the last line is cut"):
        loaded = load_advice_log(log)
    assert loaded.last_run == 2 and len(loaded.records) == full.count(b'"check"')
    with pytest.warns(UserWarning):
        teacher = RecordedTeacher(log)
    assert teacher.last_run == 2  # run 3 has no end: it is not replayed half
    with pytest.warns(UserWarning, match="dropping its"):
        AdviceLog(log)  # appending after a crash: the partial line goes, new records start on their own line
    assert log.read_bytes() == full[: full.rstrip(b"\n").rfind(b"\n") + 1]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_advice_log(log).last_run == 2


# ------------------------------------------------------------------------ --resume without LATEST
@pytest.mark.slow  # a run, its LATEST removed, resumed: ~8 s (CI runs it)
def test_resume_without_latest_recovers_the_latest_complete_round(tmp_path, capsys):
    ck = tmp_path / "ck"
    args = ["reproduce", "--seeds", "1", "--variants", "fb", "--practice-runs", "fb=3", "--checkpoint", ck,
            "--out", tmp_path / "out", *SMALL]
    assert _main([*args[:-len(SMALL)], "--out", tmp_path / "full", *SMALL]) == 0
    full = (tmp_path / "full" / "summary.json").read_bytes()
    (ck / "LATEST").unlink()  # the run folder stays: round-000003
    # the recovery is said: a warning (pytest captures warnings, so it is checked here, not on stderr; the CLI
    # prints each as one line "aopi: warning: ...", see test below)
    with pytest.warns(UserWarning, match="LATEST is missing"):
        code, err = cli([*args, "--resume"], capsys)
    assert code == 0, err
    assert "LATEST is missing" in err
    assert (tmp_path / "out" / "summary.json").read_bytes() == full


def test_cli_warnings_are_one_line():
    from aopi_torch.cli import _one_line_warning

    assert _one_line_warning(UserWarning("a: b"), UserWarning, "f.py", 3) == "aopi: warning: a: b\n"


def test_resume_without_latest_and_no_complete_round_refuses_and_deletes_nothing(tmp_path, capsys):
    ck = tmp_path / "ck"
    args = ["reproduce", "--seeds", "1", "--variants", "fb", "--practice-runs", "fb=2", "--checkpoint", ck, *SMALL]
    assert _main([*args, "--out", tmp_path / "o1"]) == 0
    (ck / "LATEST").unlink()
    (ck / "round-000002" / "state.pt").write_bytes(b"cut")
    before = folder_digest(ck)
    code, err = cli([*args, "--out", tmp_path / "o2", "--resume"], capsys)
    one_line_error(code, err, "LATEST is missing and none of its 1 round folders is a complete checkpoint")
    assert folder_digest(ck) == before


# ---------------------------------------------------------------------- demonstration CSVs
CSV_HEAD = "# aopi-torch demonstrations v1\ndemo,time_s,v_cmd,w_cmd,odom_x,odom_y,odom_theta,goal_x,goal_y,goal_theta\n"
GOOD = ["0,0.0,0.5,0.1,0.0,0.0,0.0,2.0,0.5,0.3", "0,0.0333,0.5,0.1,0.01,0.0,0.0,2.0,0.5,0.3",
        "0,0.0667,,,0.02,0.0,0.0,2.0,0.5,0.3"]
CSV_CASES = {
    "NaN": (1, "0,0.0333,nan,0.1,0.01,0.0,0.0,2.0,0.5,0.3", ":4: v_cmd is not a finite number"),
    "inf": (1, "0,0.0333,0.5,0.1,inf,0.0,0.0,2.0,0.5,0.3", ":4: odom_x is not a finite number"),
    "1e39": (1, "0,0.0333,0.5,0.1,0.01,1e39,0.0,2.0,0.5,0.3", ":4: odom_y is not a finite number"),
    "time backwards": (1, "0,-0.5,0.5,0.1,0.01,0.0,0.0,2.0,0.5,0.3", ":4: time_s -0.5 does not increase"),
    "goal changes": (1, "0,0.0333,0.5,0.1,0.01,0.0,0.0,2.5,0.5,0.3", ":4: the goal changes within demonstration 0"),
    "command too fast": (1, "0,0.0333,7.0,0.1,0.01,0.0,0.0,2.0,0.5,0.3", ":4: command (7.0, 0.1) outside"),
    "a missing field": (1, "0,0.0333,0.5,0.1,0.01,0.0,2.0,0.5,0.3", ":4: 9 fields, expected 10"),
    "a float demo id": (1, "0.5,0.0333,0.5,0.1,0.01,0.0,0.0,2.0,0.5,0.3", ":4: demo id '0.5' is not an integer"),
    "one command empty": (1, "0,0.0333,,0.1,0.01,0.0,0.0,2.0,0.5,0.3", ":4: v_cmd and w_cmd must be both"),
}


@pytest.mark.parametrize("case", sorted(CSV_CASES))
def test_a_bad_demonstration_csv_is_refused_naming_file_and_line(tmp_path, case):
    from aopi_torch.teachers.recorded.demo_files import load_demonstrations

    i, row, message = CSV_CASES[case]
    rows = list(GOOD)
    rows[i] = row
    p = tmp_path / "demos.csv"
    p.write_text(CSV_HEAD + "\n".join(rows) + "\n")
    with pytest.raises(ValueError) as err:
        load_demonstrations(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}:") and message in msg and "\n" not in msg
    p.write_text(CSV_HEAD + "\n".join(GOOD) + "\n")
    assert load_demonstrations(p)["valid"].sum() == 2  # the same file without the bad row loads


def test_a_demonstration_split_in_two_is_refused(tmp_path):
    from aopi_torch.teachers.recorded.demo_files import load_demonstrations

    other = [r.replace("0,", "1,", 1) for r in GOOD]
    p = tmp_path / "demos.csv"
    p.write_text(CSV_HEAD + "\n".join([GOOD[0], other[0], *GOOD[1:], *other[1:]]) + "\n")
    with pytest.raises(ValueError, match=r"demos.csv:5: demonstration 0 continues after another one began"):
        load_demonstrations(p)


# ---------------------------------------------------------------------- sizes and numbers
@pytest.mark.parametrize("argv, message", [
    (["reproduce", "--seeds", "1099511627776"], "--seeds N needs N <= 10000"),
    (["reproduce", "--seeds", "3,99999999999999999999"], "--seeds must be in [0, 2**63 - 1]"),
    (["reproduce", "--test-goals", "1e8"], "--test-goals takes an integer in [1, 100000], got '1e8'"),
    (["reproduce", "--test-goals", "100000000"], "--test-goals takes an integer in [1, 100000]"),
    (["reproduce", "--max-steps", "-3"], "--max-steps takes an integer"),
    (["reproduce", "--goal-bounds", "1,inf,-3,3,-1,1"], "--goal-bounds takes six finite numbers"),
    (["reproduce", "--goal-bounds", "1,6,-3,3,nan,1"], "--goal-bounds takes six finite numbers"),
    (["reproduce", "--practice-runs", "fb=1000000"], "--practice-runs must be in [0, 100000]"),
    (["reproduce", "--seeds", "10000", "--test-goals", "100000"], "more than this machine's"),
    (["train", "--variant", "fb", "--practice-runs", "-1"], "--practice-runs takes an integer in [0, 100000]"),
    (["eval", "x", "--test-goals", "1e8"], "--test-goals takes an integer"),
    (["eval", "x", "--env-seed", "-1"], "--env-seed takes an integer in [0, 9223372036854775807]"),
    (["fit-demo", "--seed", "1e20"], "--seed takes an integer in [0, 9223372036854775807], got '1e20'"),
    (["fit-demo", "--seed", "100000000000000000000"], "--seed takes an integer in [0, 9223372036854775807]"),
    (["fit-demo", "--noise", "nan"], "--noise takes a finite number"),
    (["fit-demo", "--noise", "inf"], "--noise takes a finite number"),
    (["fit-demo", "--n", "10000000000"], "--n takes an integer in [3, 100000]"),
])
def test_sizes_and_numbers_are_checked_up_front(argv, message, capsys, no_computation):
    code, err = cli(argv, capsys)
    one_line_error(code, err, message)


# -------------------------------------------------------------------- two runs, one --checkpoint
def test_a_second_run_on_a_checkpoint_folder_in_use_is_refused(tmp_path, capsys):
    ck = tmp_path / "ck"
    holder = subprocess.Popen(  # another process holds the folder, as a running `aopi train` does
        [sys.executable, "-c", "import sys, time; from aopi_torch.io import FolderLock; "
         f"lock = FolderLock({str(ck)!r}).acquire(); print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        code, err = cli(["train", "--variant", "base", "--checkpoint", ck, "--out", tmp_path / "o", *SMALL], capsys)
        one_line_error(code, err, "checkpoint folder", "in use by another run", f"pid {holder.pid}")
    finally:
        holder.communicate("")  # the holder exits: the kernel drops its lock
    code, err = cli(["train", "--variant", "base", "--checkpoint", ck, "--out", tmp_path / "o", *SMALL], capsys)
    assert code == 0, err


def test_the_lock_is_held_for_the_run_and_released_after_it(tmp_path):
    ck = tmp_path / "ck"
    cfg = TrainConfig(seeds=[0], variants=["base"], num_demos=3, num_test_goals=4, regressor="knn", max_steps=200)
    seen = []

    def callback(info):
        with pytest.raises(ValueError, match="in use by another run"):
            FolderLock(ck).acquire()
        seen.append(info.phase)

    Trainer(cfg, path_figures=False).run(checkpoint_dir=ck, callbacks=[ProgressCallback(callback)])
    assert seen == ["demo"]
    FolderLock(ck).acquire().release()  # free again


# ------------------------------------------------------------------------ help defaults that parse
def test_the_goal_bounds_help_defaults_parse_to_the_defaults(capsys):
    import re

    from aopi_torch.cli.options import parse_goal_bounds
    from aopi_torch.envs import DEFAULT_GOAL_BOUNDS
    from aopi_torch.envs.goals import COMPACT_GOAL_BOUNDS

    capsys.readouterr()
    with pytest.raises(SystemExit):
        _main(["reproduce", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    entry = text[text.index("workspace the demonstrated goals"):]
    default = re.search(r"\(default ([^;)]+)\)", entry).group(1)
    compact = re.search(r"'compact' = ([^)]+)\)", entry).group(1)
    assert torch.allclose(torch.tensor(parse_goal_bounds(default)), DEFAULT_GOAL_BOUNDS.to(torch.float32),
                          atol=1e-6)
    assert torch.allclose(torch.tensor(parse_goal_bounds(compact)), COMPACT_GOAL_BOUNDS.to(torch.float32), atol=1e-6)


def test_every_option_default_shown_in_help_parses():
    """Every ``(default X`` an option's help shows goes through that option's own type."""
    import argparse
    import re

    from aopi_torch.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    checked = []
    for name, p in sub.choices.items():
        for a in p._actions:
            m = re.search(r"\(default ([^;)]*)", a.help or "")
            if a.type is None or m is None:
                continue
            shown = re.split(r"[,:]?\s", m.group(1).strip())[0]  # "1, the source's" -> "1"; "0: a free one" -> "0"
            a.type(shown)  # raises for a default its own parser refuses
            checked.append((name, a.dest, shown))
    assert len(checked) >= 12, checked
    assert ("reproduce", "goal_bounds", "1,6,-3,3,-pi/2,pi/2") in checked


# ------------------------------------------------------------------------------------- the io helpers
def test_read_json_names_file_and_line(tmp_path):
    p = tmp_path / "m.json"
    for text, message in [("", ":1: not valid JSON"), ('{"a":\n NaN}', "NaN is not allowed"),
                          ("[1e999]", "overflows a float"), ("\xff", "not UTF-8")]:
        p.write_bytes(text.encode("latin-1"))
        with pytest.raises(ValueError, match=message) as err:
            read_json(p)
        assert str(err.value).startswith(str(p)) and "\n" not in str(err.value)
    with pytest.raises(ValueError, match="missing"):
        read_json(tmp_path / "nope.json")
    p.write_text("[1]")
    with pytest.raises(ValueError, match="expected a JSON object, got array"):
        read_json(p, expect=dict)


def test_dataset_save_over_an_earlier_one_failing_midway_keeps_it(tmp_path, monkeypatch):
    from aopi_torch import dataset as dataset_module

    old = Dataset.from_tensors(torch.ones(5, 3), torch.ones(5, 2))
    old.save(tmp_path / "d")
    before = folder_digest(tmp_path / "d")
    new = Dataset.from_tensors(torch.zeros(50, 3), torch.zeros(50, 2))

    def full(path, nbytes):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(dataset_module, "reserve_file", full)
    with pytest.raises(OSError):
        new.save(tmp_path / "d")
    assert folder_digest(tmp_path / "d") == before and sorted(p.name for p in tmp_path.iterdir()) == ["d"]
    assert Dataset.load(tmp_path / "d").length.tolist() == [5]


def test_an_atomic_write_gives_the_mode_a_plain_write_gives(tmp_path):
    plain, atomic = tmp_path / "plain", tmp_path / "atomic"
    plain.write_text("x")
    atomic_write(atomic, "x")
    assert atomic.stat().st_mode == plain.stat().st_mode  # not mkstemp's 0600: results stay readable
    atomic.chmod(0o640)
    atomic_write(atomic, "y")
    assert atomic.stat().st_mode & 0o777 == 0o640  # a replaced file keeps its mode


def test_a_state_file_that_makes_torch_load_assert_is_refused_in_one_line(tmp_path):
    # found by the fuzz test: torch.load raises AssertionError for a persistent id that is not a tuple
    import zipfile

    from aopi_torch.io import load_state_file

    p = tmp_path / "regressor.pt"
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("archive/data.pkl", b"\x80\x02K\x01Q.")  # BININT1 1, BINPERSID
        z.writestr("archive/version", b"3\n")
        z.writestr("archive/byteorder", b"little")
    with pytest.raises(ValueError, match=r"regressor.pt: not a saved state_dict \(AssertionError"):
        load_state_file(p)
