"""Every command an ``aopi teach`` refusal or interruption suggests runs as printed: a busy port, a session
stopped before its first checkpoint, a checkpoint with no session record beside it. Each case makes the
situation for real (a bound socket, a SIGINT during the demonstrations, a checkpoint written by ``aopi train``),
checks that nothing was changed, then starts the suggested command and waits for it to serve its page."""

from __future__ import annotations

import hashlib
import signal
import socket
from pathlib import Path

import pytest
from teach_session import BASE, SMALL, TeachProcess, aopi, suggested


def _teach_argv(argv: list[str]) -> list[str]:
    """A suggested ``teach ...`` argv as :class:`TeachProcess` takes it (it adds ``teach --no-browser``)."""
    assert argv[0] == "teach", argv
    return [a for a in argv[1:] if a != "--no-browser"]


def _serves(argv: list[str], cwd: Path) -> TeachProcess:
    teach = TeachProcess(*_teach_argv(argv), cwd=cwd)
    assert teach.state()["mode"] == "teach"
    return teach


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.slow  # two teach processes: ~13 s (CI runs it)
def test_a_busy_port_suggests_a_free_one_that_serves(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = aopi("teach", "--no-browser", *SMALL, "--out", "sess", "--port", str(port), cwd=tmp_path, timeout=120)
        assert r.returncode != 0
        assert f"cannot serve the page on 127.0.0.1:{port}" in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        argv = suggested(r.stderr)
        assert argv[argv.index("--port") + 1] == "0"
        teach = _serves(argv, tmp_path)  # the port is still taken: the suggestion does not need it
        try:
            assert f":{port}/" not in teach.url
        finally:
            teach.kill()


@pytest.mark.slow  # two sessions, one interrupted: ~20 s
def test_a_session_stopped_before_its_first_checkpoint_suggests_a_new_one_that_serves(tmp_path):
    teach = TeachProcess(*SMALL, "--human-demos", "1", "--out", "sess", cwd=tmp_path)
    try:
        teach.wait_phase("demo")
        teach.proc.send_signal(signal.SIGINT)
        assert teach.wait_exit(60) == 130
    finally:
        teach.kill()
    err = "".join(teach.err)
    assert "stopped before its first checkpoint" in err, err
    before = _digest(tmp_path / "sess")
    # resuming it is refused with the same advice, and nothing in the folder changes
    again = aopi("teach", "--no-browser", *SMALL, "--human-demos", "1", "--out", "sess", "--resume", cwd=tmp_path,
                 timeout=120)
    assert again.returncode != 0 and "holds no checkpoint of" in again.stderr, again.stderr
    assert _digest(tmp_path / "sess") == before
    for argv in (suggested(err), suggested(again.stderr)):
        assert argv[argv.index("--out") + 1] == "sess-2" and "--resume" not in argv
    fresh = _serves(suggested(err), tmp_path)
    try:
        assert fresh.wait_phase("demo")["phase"] == "demo"
    finally:
        fresh.kill()
    assert _digest(tmp_path / "sess") == before


@pytest.mark.slow  # a training run, then a session: ~20 s
def test_a_checkpoint_with_no_session_record_suggests_a_new_session_that_serves(tmp_path):
    trained = aopi("train", *BASE, "--variant", "fb", "--practice-runs", "1", "--checkpoint", "ckpt", "--out", "trained",
                   cwd=tmp_path, timeout=300)
    assert trained.returncode == 0, trained.stderr
    before = _digest(tmp_path / "ckpt")
    r = aopi("teach", "--no-browser", *SMALL, "--out", "sess", "--checkpoint", "ckpt", "--resume", cwd=tmp_path,
             timeout=120)
    assert r.returncode != 0
    assert "holds a checkpoint, but sess holds no session record of it" in r.stderr, r.stderr
    assert _digest(tmp_path / "ckpt") == before
    argv = suggested(r.stderr)
    assert "--resume" not in argv and "--checkpoint" not in argv and argv[argv.index("--out") + 1] == "sess-2"
    teach = _serves(argv, tmp_path)
    teach.kill()
    assert _digest(tmp_path / "ckpt") == before
