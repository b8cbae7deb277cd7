"""``aopi teach --robot zenoh`` at the page, with ``aopi sim-robot`` in another process: two teleoperated
demonstrations and two advised executions on the robot, the paths against the in-process simulator, and the
replay of the session through ``--teacher recorded``."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
import torch

pytest.importorskip("zenoh")
pytest.importorskip("rosbags")
playwright = pytest.importorskip("playwright.sync_api")

from aopi_torch import Dataset  # noqa: E402
from aopi_torch.dataset import Source  # noqa: E402

from teach_session import CHROMIUM, CHROMIUM_ARGS, TeachProcess, aopi  # noqa: E402
from test_robot_env import free_port, reference_odometry  # noqa: E402

OP = "smooth_rotational_speed"
COMMON = ["--variant", "fb", "--demos", "2", "--practice-runs", "2", "--test-goals", "1", "--eval-every", "10",
          "--max-steps", "90", "--no-tensorboard", "--no-path-figures", "--quiet"]
SESSION = [*COMMON, "--seed", "3", "--human-demos", "2"]


def _wait_status(page, text, timeout_s=180):
    page.wait_for_function("(t) => document.querySelector('[data-testid=status]').textContent.includes(t)", arg=text,
                           timeout=timeout_s * 1000)


def _vertex(page, i):
    return tuple(page.evaluate(
        """(i) => { const pl = document.querySelector('[data-testid=ground-path]');
                    const p = pl.points.getItem(i).matrixTransform(pl.getScreenCTM()); return [p.x, p.y]; }""", i))


def _drive(page, keys, hold_s):
    for k in keys:
        page.keyboard.down(k)
    time.sleep(hold_s)
    for k in keys:
        page.keyboard.up(k)
    time.sleep(0.4)


def _advise(page, teach):
    n = teach.api("execution").json()["trace_length"]
    i0, i1 = n // 4, n // 2
    (x0, y0), (x1, y1) = _vertex(page, i0), _vertex(page, i1)
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move(x1, y1, steps=6)
    page.mouse.up()
    page.get_by_test_id(f"op-{OP}").click()
    page.get_by_test_id("param-inc").click()
    page.get_by_test_id("submit").click()


@pytest.mark.slow  # two processes, a browser, and every execution at 30 Hz of wall time
def test_teach_on_a_robot_through_the_page_and_replay_it(tmp_path):
    from aopi_torch.envs.segway import SegwayParams
    from aopi_torch.helpers import wrap_angle

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sim = subprocess.Popen([sys.executable, "-m", "aopi_torch.cli", "sim-robot", "--listen", endpoint, "--no-noise",
                            "--duration", "600"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = tmp_path / "out"
    teach = None
    try:
        assert "sim-robot listening on" in sim.stdout.readline()
        teach = TeachProcess(*SESSION, "--out", str(out), "--robot", "zenoh", "--connect", endpoint, cwd=tmp_path,
                             timeout=240)
        with playwright.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(teach.url)
            try:
                for i, keys in enumerate([["ArrowUp"], ["ArrowUp", "ArrowLeft"]]):
                    t0 = time.monotonic()
                    while not ((st := teach.state())["phase"] == "demo" and st["pending"]["index"] == i):
                        assert time.monotonic() - t0 < 180 and teach.proc.poll() is None, st
                        time.sleep(0.1)
                    page.wait_for_selector("[data-testid=demo-start]", state="visible", timeout=30_000)
                    _wait_status(page, f"demonstration {i + 1} of 2")
                    _drive(page, keys, 1.2)  # the first key starts it
                    page.get_by_test_id("demo-done").click()
                    page.get_by_test_id("demo-keep").click()
                for run in (1, 2):
                    teach.wait_phase("advice", 180)
                    _wait_status(page, f"run {run}: execution 1 of 1")
                    _advise(page, teach)
            except Exception as err:
                raise AssertionError(f"{err}; aopi teach said: {''.join(teach.err)[-2000:]}") from None
            assert teach.wait_exit(240) == 0, "".join(teach.err)[-3000:]
            browser.close()
    finally:
        if teach is not None:
            teach.kill()
        sim.kill()
        sim.wait()

    # every execution ran on the robot, each from rest: its odometry is the in-process simulator's for the same
    # commands from rest, within one control period of latency (1.0 m/s and 1.5 rad/s for 1/30 s: 3.4 cm, 0.05 rad) plus the timing jitter
    # of two wall-clock processes on a loaded machine (a tick stepped late or twice: 3.9 cm measured at load 3,
    # 10.2 cm at load 13 with four other jobs on the two cores). How far each execution goes depends on the policy
    # the wall-clock demonstrations taught (one went 0.16 m on a loaded CI machine), so it is the farthest one that
    # goes further than that bound: a robot that did not execute the commands is off by more than it there
    from aopi_torch.robot.executions import RecordedExecutions

    rollouts = RecordedExecutions(out / "executions.pt").rollouts
    assert len(rollouts) == 4  # the evaluation after the demonstrations, 2 practice runs, the final evaluation
    params = SegwayParams()
    travel = []
    for ro in rollouts:
        n = int(ro["valid"][0, 0].sum())
        ref = reference_odometry(ro["action"][0, 0, :n], params)
        got = ro["next", "odom"][0, 0, :n]
        travel.append(float(ref[:, :2].norm(dim=-1).max()))
        assert (got[:, :2] - ref[:, :2]).norm(dim=-1).max() < 0.15
        assert wrap_angle(got[:, 2] - ref[:, 2]).abs().max() < 0.2  # the odometry heading is wrapped, ref's not
    assert max(travel) > 0.25, travel

    ds = Dataset.load(out / "dataset")
    L = int(ds.length[0])
    src = ds.data["source"][0, :L]
    assert int((src == int(Source.CORRECTION)).sum()) > 0 and set(ds.data["run"][0, :L][src == int(Source.CORRECTION)]
                                                                   .tolist()) == {1, 2}

    r = aopi("train", "--seeds", "3,", *COMMON,
             "--teacher", "recorded", "--advice-log", str(out / "advice.jsonl"), "--demos-file", str(out / "demos.csv"),
             "--executions", str(out / "executions.pt"), "--out", str(tmp_path / "replay"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    again = Dataset.load(tmp_path / "replay" / "dataset")
    assert torch.equal(again.length, ds.length)
    for key in ("observation", "action", "source", "run", "operator", "step"):
        assert torch.equal(again.data[key][0, :L], ds.data[key][0, :L]), key
