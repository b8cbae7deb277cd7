"""The page's server under a hostile local client: bodies counted on the stream (chunked included), JSON
depth and integer size bounded, odd query values a 4xx, connections capped and slow ones dropped, and no
traceback in the teacher's terminal."""

from __future__ import annotations

import json
import logging
import socket
import time

import httpx
import pytest

from aopi_torch.teachers import make_teacher
from aopi_torch.teachers.live.human import HumanTeacher
from aopi_torch.web import PageServer, create_app, server

TOKEN = "t0k-limits"


@pytest.fixture
def page(monkeypatch):
    monkeypatch.setattr(server, "HEAD_TIMEOUT_S", 1.0)
    monkeypatch.setattr(server, "MAX_CONNECTIONS", 16)
    teacher = HumanTeacher(scripted=make_teacher("scripted", seed=0))
    srv = PageServer(create_app(teacher, token=TOKEN)).start()
    try:
        yield srv
    finally:
        srv.stop()


def _connect(srv) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", srv.port), timeout=10)
    return s


def _status(raw: bytes) -> int:
    return int(raw.split(b" ", 2)[1])


def _read_all(s: socket.socket, limit: float = 10) -> bytes:
    s.settimeout(limit)
    out = b""
    try:
        while chunk := s.recv(65536):
            out += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    return out


def test_a_chunked_body_past_the_limit_is_refused_on_the_stream(page):
    s = _connect(page)
    s.sendall(b"POST /api/advice HTTP/1.1\r\nHost: x\r\nX-AOPI-Token: " + TOKEN.encode()
              + b"\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n")
    chunk = b"[" * 8192
    sent = 0
    try:
        for _ in range(4096):  # up to 32 MiB: the server must stop reading long before
            s.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
            sent += len(chunk)
    except (BrokenPipeError, ConnectionResetError):
        pass
    answer = _read_all(s)
    s.close()
    assert answer and _status(answer) == 413, answer[:200]
    assert sent < 32 * 2**20


@pytest.mark.parametrize(("path", "body", "status"), [
    ("/api/advice", b"[" * 60000, 400),
    ("/api/advice", b"[" * 30000 + b"]" * 30000, 400),
    ("/api/advice", b'{"start": ' + b"9" * 5000 + b"}", 400),
    ("/api/advice", b'{"start": NaN}', 400),
    ("/api/demo?since=%C2%B2", None, 400),
    ("/api/live?since=" + "9" * 5000, None, 400),
])
def test_hostile_values_are_a_4xx_with_one_line(page, caplog, path, body, status):
    headers = {"X-AOPI-Token": TOKEN}
    with caplog.at_level(logging.WARNING):
        url = f"http://127.0.0.1:{page.port}{path}"
        r = httpx.post(url, content=body, headers=headers) if body is not None else httpx.get(url, headers=headers)
    assert r.status_code == status, r.text
    assert "\n" not in r.json()["error"]
    assert "Traceback" not in caplog.text


def test_review_record_ids_that_are_not_ascii_digits_are_a_404(monkeypatch):
    from fastapi.testclient import TestClient

    from aopi_torch.web import ReviewSource

    client = TestClient(create_app(ReviewSource([]), token=TOKEN))
    r = client.get("/api/review/%C2%B2", headers={"X-AOPI-Token": TOKEN})
    assert r.status_code == 404 and "\n" not in r.json()["error"]


def test_a_client_gone_mid_body_leaves_no_traceback(page, caplog, capfd):
    with caplog.at_level(logging.DEBUG):
        for _ in range(5):
            s = _connect(page)
            s.sendall(b"POST /api/advice HTTP/1.1\r\nHost: x\r\nX-AOPI-Token: " + TOKEN.encode()
                      + b"\r\nContent-Length: 1000\r\n\r\n{\"a\": ")
            s.close()
        time.sleep(0.5)
        r = httpx.get(f"http://127.0.0.1:{page.port}/api/state", headers={"X-AOPI-Token": TOKEN})
    assert r.status_code == 200
    assert "Traceback" not in caplog.text and "Traceback" not in capfd.readouterr().err


def test_connections_past_the_cap_are_closed_and_slow_heads_dropped(page):
    idle = [_connect(page) for _ in range(40)]  # 16 are kept; the rest are closed at once
    time.sleep(0.3)
    closed = 0
    for s in idle:
        s.settimeout(0.05)
        try:
            closed += s.recv(1) == b""
        except (TimeoutError, ConnectionResetError):
            closed += 0
    assert closed >= 40 - 16
    slow = _connect(page)
    slow.sendall(b"GET /api/state HTTP/1.1\r\nHost: x\r\n")  # a head never finished (slowloris)
    time.sleep(1.6)  # past the head timeout: every idle and slow connection is dropped
    for s in [*idle, slow]:
        s.settimeout(1)
        try:
            assert s.recv(1) == b""
        except ConnectionResetError:
            pass
        s.close()
    r = httpx.get(f"http://127.0.0.1:{page.port}/api/state", headers={"X-AOPI-Token": TOKEN})
    assert r.status_code == 200 and json.loads(r.text)["mode"] == "teach"



def test_a_body_sent_a_byte_at_a_time_is_dropped_at_the_head_timeout(page):
    s = _connect(page)
    s.sendall(b"POST /api/advice HTTP/1.1\r\nHost: x\r\nX-AOPI-Token: " + TOKEN.encode()
              + b"\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n[")
    t0, dropped = time.monotonic(), False
    while time.monotonic() - t0 < 4.0:  # a byte every 0.1 s: the whole body would take 100 s
        try:
            s.sendall(b" ")
        except OSError:  # reset by the server
            dropped = True
            break
        s.settimeout(0.1)
        try:
            if s.recv(1) == b"":
                dropped = True
                break
        except TimeoutError:
            pass
        except ConnectionResetError:
            dropped = True
            break
    s.close()
    assert dropped, "a trickled body kept its connection past the head timeout (1 s) for 4 s"
    r = httpx.get(f"http://127.0.0.1:{page.port}/api/state", headers={"X-AOPI-Token": TOKEN})
    assert r.status_code == 200

# ------------------------------------------------------------------------------- aopi teach's own options
def test_a_non_loopback_host_needs_allow_remote(tmp_path, capsys, monkeypatch):
    from hostile import SMALL, cli, one_line_error

    from aopi_torch import web
    from aopi_torch.trainer import Trainer

    monkeypatch.setattr(web, "PageServer", lambda *a, **k: (_ for _ in ()).throw(AssertionError("served")))
    monkeypatch.setattr(Trainer, "run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
    for host in ("0.0.0.0", "::"):
        code, err = cli(["teach", "--host", host, "--no-browser", "--out", tmp_path / "d", *SMALL], capsys)
        one_line_error(code, err, f"--host {host}", "--allow-remote")
    assert not (tmp_path / "d").exists()


def test_allow_remote_serves_with_a_warning_about_plain_http(tmp_path, capsys, monkeypatch):
    from hostile import SMALL, cli

    from aopi_torch import web
    from aopi_torch.trainer import Trainer

    def serve(*a, host, **k):
        raise OSError(f"stopped here, serving on {host}")

    monkeypatch.setattr(web, "PageServer", serve)
    monkeypatch.setattr(Trainer, "run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
    code, err = cli(["teach", "--host", "0.0.0.0", "--allow-remote", "--no-browser", "--out", tmp_path / "d", *SMALL],
                    capsys)
    warning = [ln for ln in err.splitlines() if ln.startswith("aopi teach: warning:")]
    assert len(warning) == 1 and "0.0.0.0 over plain HTTP" in warning[0] and "token" in warning[0], err
    assert code == 2 and "serving on 0.0.0.0" in err  # it went on to serve on that host


def test_the_browser_is_opened_without_the_token_on_its_command_line(monkeypatch):
    import stat
    import webbrowser
    from pathlib import Path
    from urllib.parse import unquote, urlparse

    from aopi_torch.cli import teach

    opened = []
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(teach.sys, "platform", "linux")
    monkeypatch.setattr(webbrowser, "open", lambda arg, *a, **k: opened.append(arg) or True)
    url = "http://127.0.0.1:5555/?token=SECRET-token-123"
    teach.open_browser(url)
    assert len(opened) == 1 and "SECRET" not in opened[0] and opened[0].startswith("file://")
    page = Path(unquote(urlparse(opened[0]).path))
    assert url in page.read_text() and stat.S_IMODE(page.stat().st_mode) == 0o600
    page.unlink()


def test_the_session_reader_refuses_numbers_that_are_not_finite(tmp_path):
    from aopi_torch.teachers.recorded.session import read_session

    rec = {"kind": "execution", "run": 1, "time_s": [0.0, 0.1], "pose": [[0, 0, 0], [0.1, 0, 0]],
           "final_pose": [0.1, 0, 0], "goal": [1, 0, 0], "advice": []}
    head = json.dumps({"format": "aopi-session", "version": 1})
    good = tmp_path / "good.jsonl"
    good.write_text(f"{head}\n{json.dumps(rec)}\n")
    assert len(read_session(good)) == 1
    for bad in ("Infinity", "NaN", "-Infinity"):
        f = tmp_path / "bad.jsonl"
        f.write_text(f"{head}\n" + json.dumps(rec).replace('"time_s": [0.0, 0.1]', f'"time_s": [0.0, {bad}]') + "\n")
        with pytest.raises(ValueError, match="bad.jsonl:2: holds NaN or Infinity"):
            read_session(f)


_REC = {"kind": "execution", "run": 1, "exp": 0, "goal_idx": 0, "experiment": "fb-seed0", "teacher": "scripted",
        "time_s": [0.0, 0.1], "pose": [[0, 0, 0], [0.1, 0, 0]], "final_pose": [0.1, 0, 0], "goal": [1, 0, 0],
        "success": False, "advice": []}


@pytest.mark.parametrize(("key", "value"), [
    ("run", "x"), ("run", -1), ("run", True), ("run", 1.5), ("kind", 5), ("kind", "note"), ("teacher", None),
    ("teacher", ["human"]), ("experiment", 3), ("success", "yes"), ("takeover", "7"), ("takeover", -2),
    ("attended", 0),
])
def test_review_list_of_a_wrongly_typed_record_is_one_line_naming_the_file_and_line(tmp_path, capsys, key, value):
    from hostile import cli, one_line_error

    head = json.dumps({"format": "aopi-session", "version": 1})
    lines = [head, json.dumps(_REC), json.dumps({**_REC, key: value}), json.dumps(_REC)]
    (tmp_path / "session.jsonl").write_text("\n".join(lines) + "\n")
    code, err = cli(["review", tmp_path, "--list"], capsys)
    one_line_error(code, err, f"{tmp_path / 'session.jsonl'}:3:", key)


def test_review_list_of_well_typed_records_lists_them(tmp_path, capsys):
    from aopi_torch.cli import main

    head = json.dumps({"format": "aopi-session", "version": 1})
    demo = {k: v for k, v in _REC.items() if k not in ("exp", "goal_idx", "success", "advice", "experiment")}
    lines = [head, json.dumps({**demo, "kind": "demonstration", "run": 0, "index": 0}), json.dumps(_REC),
             json.dumps({**_REC, "success": True, "takeover": 1, "attended": False, "teacher": "human"})]
    (tmp_path / "session.jsonl").write_text("\n".join(lines) + "\n")
    code = main(["review", str(tmp_path), "--list"])
    out, err = capsys.readouterr()
    assert code == 0 and err == "", err
    listed = out.splitlines()
    assert len(listed) == 3 and "demonstration" in listed[0] and "failure, 0 advice" in listed[1], out
    assert "success" in listed[2] and "taken over at step 1" in listed[2] and "unattended" in listed[2], out


def test_review_list_of_a_line_nested_too_deep_is_one_line_not_valid_json(tmp_path, capsys):
    from hostile import cli, one_line_error

    head = json.dumps({"format": "aopi-session", "version": 1})
    (tmp_path / "session.jsonl").write_text(f"{head}\n{'[' * 100_000}\n{json.dumps(_REC)}\n")
    code, err = cli(["review", tmp_path, "--list"], capsys)
    one_line_error(code, err, f"{tmp_path / 'session.jsonl'}:2:", "not valid JSON")


_SERVE_UNDER_256_FDS = """
import os, resource, sys, threading, time
resource.setrlimit(resource.RLIMIT_NOFILE, (256, 256))
from pathlib import Path
import torch
from aopi_torch.io import atomic_write, save_torch
from aopi_torch.teachers import make_teacher
from aopi_torch.teachers.live.human import HumanTeacher
from aopi_torch.web import PageServer, create_app

def open_fds():
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return -1

held = [open(os.devnull) for _ in range(100)]  # what a trainer holds open already: logs, libraries, threads
srv = PageServer(create_app(HumanTeacher(scripted=make_teacher("scripted", seed=0)), token=sys.argv[2])).start()
failed, stop = [], threading.Event()

def checkpoints():  # the trainer: a file written atomically, again and again, while the connections come
    while not stop.is_set():
        try:
            atomic_write(Path(sys.argv[1]) / "loop.json", "{}\\n")
        except OSError as err:
            failed.append(err)
        time.sleep(0.002)

writer = threading.Thread(target=checkpoints)
writer.start()
print("PORT", srv.port, open_fds(), flush=True)
sys.stdin.readline()  # the idle connections are open now
stop.set()
writer.join()
fds = open_fds()
try:  # what a checkpoint does: a new file written beside its target, then renamed over it
    save_torch({"round": 1, "sizes": torch.zeros(4)}, Path(sys.argv[1]) / "state.pt")
    atomic_write(Path(sys.argv[1]) / "checkpoint.json", "{}\\n")
    print("WROTE", fds, failed[:1], flush=True)
except OSError as err:
    print("FAILED", fds, err, flush=True)
sys.stdin.readline()
srv.stop()
"""


@pytest.mark.slow  # hundreds of idle connections to a live session: ~9 s (CI runs it)
def test_idle_connections_past_the_fd_limit_leave_descriptors_for_a_checkpoint_and_the_page(tmp_path):
    import os
    import resource
    import select
    import subprocess
    import sys

    want = 400 + 64  # the parent holds the 400 client ends (the child, under 256, the server's)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < want + 256:
        if hard != resource.RLIM_INFINITY and hard < want + 256:
            pytest.skip(f"the file descriptor limit {hard} is too low for 400 client connections")
        resource.setrlimit(resource.RLIMIT_NOFILE, (want + 256, hard))
    child = subprocess.Popen([sys.executable, "-c", _SERVE_UNDER_256_FDS, str(tmp_path), TOKEN], text=True,
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    clients: list[socket.socket] = []

    def line() -> str:
        assert select.select([child.stdout], [], [], 60)[0], "the child said nothing"
        return child.stdout.readline()

    try:
        port = int(line().split()[1])
        for _ in range(400):  # idle, unauthenticated: they connect and send nothing
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setblocking(False)
            s.connect_ex(("127.0.0.1", port))
            clients.append(s)
        time.sleep(1.0)  # the server accepts them (and closes those past its cap)
        child.stdin.write("go\n")
        child.stdin.flush()
        wrote = line()
        try:
            r = httpx.get(f"http://127.0.0.1:{port}/api/state", headers={"X-AOPI-Token": TOKEN}, timeout=5)
            answered = r.status_code
        except httpx.HTTPError as err:
            answered = repr(err)
        child.stdin.write("\n")
        child.stdin.flush()
        child.wait(20)
        err = child.stderr.read()
    finally:
        for s in clients:
            s.close()
        if child.poll() is None:
            child.kill()
            child.wait()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    assert wrote.startswith("WROTE") and wrote.endswith(" []\n"), wrote + err[-2000:]  # no write failed
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.json", "loop.json", "state.pt"]
    assert answered == 200, answered
    assert "Traceback" not in err and "Too many open files" not in err, err[-2000:]
