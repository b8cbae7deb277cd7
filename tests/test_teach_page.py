"""The F3MRP page in real headless Chromium (Playwright, Debian's chromium): a person's session end to end.

(a) two practice rounds: drag a segment on ``ground-path``, pick ``op-smooth_rotational_speed`` + ``param-inc``,
submit — D grows by exactly that segment's corrected points, with provenance; then **No advice** adds nothing;
(b) a demonstration teleoperated by key presses is recorded and joins D; (c) replaying both logs with the
recorded teacher rebuilds the identical Dataset and Σ⁻¹; (d) bad requests get 4xx and the loop goes on.
Screenshots of a selection and of a teleoperated demonstration go to ``docs/screenshots/``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
import torch

from aopi_torch import Dataset
from aopi_torch.dataset import Source
from aopi_torch.operators import POSITIONING
from aopi_torch.teachers import load_demonstrations

from teach_session import CHROMIUM, CHROMIUM_ARGS, SMALL, TeachProcess, aopi

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / "docs" / "screenshots"

if not Path(CHROMIUM).exists() and not os.environ.get("AOPI_REQUIRE_BROWSER"):
    pytest.skip(f"no {CHROMIUM} (apt-get install -y chromium; .ci/run does, and sets AOPI_REQUIRE_BROWSER)",
                allow_module_level=True)
playwright = pytest.importorskip("playwright.sync_api")

OP = "smooth_rotational_speed"
OP_INDEX = [op.name for op in POSITIONING].index(OP)


def vertex_xy(page, i: int) -> tuple[float, float]:
    """Screen position of vertex ``i`` of the ground path."""
    return tuple(page.evaluate(
        """(i) => { const pl = document.querySelector('[data-testid=ground-path]');
                    const p = pl.points.getItem(i).matrixTransform(pl.getScreenCTM()); return [p.x, p.y]; }""", i))


def n_vertices(page, testid: str) -> int:
    return page.evaluate(f"document.querySelector('[data-testid={testid}]').points.numberOfItems")


def wait_status(page, text: str, timeout_s: float = 120) -> None:
    page.wait_for_function("(t) => document.querySelector('[data-testid=status]').textContent.includes(t)", arg=text,
                           timeout=timeout_s * 1000)


@pytest.fixture(scope="module")
def browser():
    with playwright.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def smooth_rotational_inc(action: list[list[float]], start: int, stop: int) -> list[list[float]]:
    """Table 1's op 3 (inc) by hand: ω' = ω + sgn(ω̄)·max(0.5·|ω|̄, 0.3·ω_max), clipped to ±1.5; v unchanged."""
    w = [a[1] for a in action[start:stop]]
    mean, mean_abs = sum(w) / len(w), sum(abs(x) for x in w) / len(w)
    amount = (1.0 if mean >= 0 else -1.0) * max(0.5 * mean_abs, 0.3 * 1.5)
    return [[a[0], max(-1.5, min(1.5, a[1] + amount))] for a in action[start:stop]]


def test_a_person_teaches_through_the_page(browser, tmp_path):
    out = tmp_path / "out"
    teach = TeachProcess("--variant", "fb", "--seed", "3", "--human-demos", "1", *SMALL, "--out", str(out),
                         cwd=tmp_path)
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(teach.url)

        # (b) the first demonstration is driven from the keyboard, drawn live
        page.wait_for_selector("[data-testid=demo-done]", state="visible", timeout=60_000)
        wait_status(page, "demonstration 1 of 2")
        page.keyboard.down("ArrowUp")
        time.sleep(1.6)
        page.keyboard.down("ArrowLeft")
        time.sleep(0.8)
        page.keyboard.up("ArrowLeft")
        time.sleep(0.6)
        page.keyboard.up("ArrowUp")
        time.sleep(0.5)
        assert n_vertices(page, "demo-path") > 60
        page.screenshot(path=str(SHOTS / "teach_teleop.png"))
        page.get_by_test_id("demo-done").click()

        # practice run 1: the execution is drawn, one vertex per position sample, in order
        wait_status(page, "run 1: execution 1 of 1", 120)
        ex = teach.api("execution").json()
        n = ex["trace_length"]
        assert n_vertices(page, "ground-path") == n == len(ex["pose"])
        drawn = page.evaluate("Array.from(document.querySelector('[data-testid=ground-path]').points).map(p => [p.x, p.y])")
        assert [v for p in drawn for v in p] == pytest.approx([v for p in ex["pose"] for v in p[:2]], abs=1e-4)

        # (d) bad requests while it waits: 4xx with a one-line JSON message, and nothing changes
        target = {"run": ex["run"], "exp": 0, "goal_idx": 0}
        good = {"operator": OP, "param": "inc", "start": 1, "stop": 3}
        bad = [
            (teach.api("state", token=None), 401),
            (teach.api("execution", token="not-the-token"), 403),
            (teach.api("advice", {**target, "advice": [good]}, token="not-the-token"), 403),
            (teach.api("advice", {**target, "advice": [{**good, "stop": n + 1}]}), 400),
            (teach.api("advice", {**target, "advice": [{**good, "start": 5, "stop": 5}]}), 400),
            (teach.api("advice", {**target, "advice": [{**good, "start": 9, "stop": 4}]}), 400),
            (teach.api("advice", {**target, "advice": [{**good, "start": -1}]}), 400),
            (teach.api("advice", {**target, "advice": [{**good, "start": 1.5}]}), 400),
            (teach.api("advice", {**target, "advice": [{**good, "operator": "fly"}]}), 400),
            (teach.api("advice", {**target, "advice": [{**good, "param": "sideways"}]}), 400),
            (teach.api("advice", {**target, "advice": [{"operator": OP, "start": 1, "stop": 3}]}), 400),
            (teach.api("advice", {**target, "run": ex["run"] + 1, "advice": [good]}), 409),
            (teach.api("advice", {**target, "advice": "all of it"}), 400),
            (teach.api("advice", raw=b"{not json"), 400),
            (teach.api("advice", raw=b"[1, 2]"), 400),
            (teach.api("advice", raw=b"[" + b"1," * 40_000 + b"1]"), 413),
            (teach.api("teleop", {"v": 0.5, "w": 0.0}), 409),  # no demonstration running
            (teach.api("nothing-here"), 404),
        ]
        assert [r.status_code for r, _ in bad] == [want for _, want in bad]
        for r, _ in bad:
            assert set(r.json()) == {"error"} and "\n" not in r.json()["error"]
        st = teach.state()
        assert st["phase"] == "advice" and st["pending"]["id"] == ex["id"]  # the loop goes on

        # a second tab (or a reload) shows the same pending execution
        other = browser.new_page(viewport={"width": 900, "height": 700})
        other.goto(teach.url)
        wait_status(other, "run 1: execution 1 of 1")
        assert n_vertices(other, "ground-path") == n
        other.close()

        # (a) drag a segment along the path, pick the operator and its parameter, submit
        i0, i1 = n // 4, n // 2
        x0, y0 = vertex_xy(page, i0)
        x1, y1 = vertex_xy(page, i1)
        page.mouse.move(x0, y0)
        page.mouse.down()
        page.mouse.move((x0 + x1) / 2, (y0 + y1) / 2, steps=4)
        page.mouse.move(x1, y1, steps=4)
        page.mouse.up()
        seg = page.get_by_test_id("segment")
        start, stop = int(seg.get_attribute("data-start")), int(seg.get_attribute("data-stop"))
        assert (start, stop) == (i0, i1 + 1)
        assert n_vertices(page, "segment") == stop - start  # highlighted
        page.get_by_test_id(f"op-{OP}").click()
        page.get_by_test_id("param-inc").click()
        page.wait_for_function("document.querySelectorAll('[data-testid=changed-points] circle').length > 0")
        assert page.locator("[data-testid=changed-points] circle").count() == stop - start
        page.screenshot(path=str(SHOTS / "teach_selection.png"))
        page.get_by_test_id("submit").click()

        # practice run 2: the keyboard (9 picks operator 9, space plays at true speed), Add then Undo, No advice
        wait_status(page, "run 2: execution 1 of 1", 120)
        page.locator("body").click(position={"x": 5, "y": 5})
        page.keyboard.press("9")
        assert "selected" in page.get_by_test_id("op-stop_all_motion").get_attribute("class")
        page.keyboard.press(" ")
        page.wait_for_function("Number(document.querySelector('[data-testid=timeline]').value) > 10")
        page.keyboard.press(" ")
        assert "play" in page.get_by_test_id("play").inner_text()
        # playback follows the recorded time stamps: the sample shown is the last one stamped at or before the
        # playback clock (no wall-clock assertion here)
        clock_s = page.evaluate("S.t")
        at = int(page.get_by_test_id("timeline").input_value())
        stamps = teach.api("execution").json()["time_s"]
        assert at == max(i for i, ts in enumerate(stamps) if ts <= clock_s + 1e-9)
        m = n_vertices(page, "ground-path")
        xa, ya = vertex_xy(page, m // 3)
        xb, yb = vertex_xy(page, m // 3 + 10)
        page.mouse.move(xa, ya)
        page.mouse.down()
        page.mouse.move(xb, yb, steps=5)
        page.mouse.up()
        page.get_by_test_id("add-advice").click()
        assert page.locator("[data-testid=advice-list] li").count() == 1
        page.get_by_test_id("undo").click()
        assert page.locator("[data-testid=advice-list] li").count() == 0
        page.get_by_test_id("no-advice").click()
        assert teach.wait_exit(180) == 0, "".join(teach.err)[-3000:]
        wait_status(page, "finished", 10)
    finally:
        teach.kill()

    ds = Dataset.load(out / "dataset")
    L = int(ds.length[0])
    src, run, op, step = (ds.data[k][0, :L] for k in ("source", "run", "operator", "step"))
    demos = load_demonstrations(out / "demos.csv")
    demo_rows = int(demos["valid"].sum())
    # D = both demonstrations + exactly the advised segment's points; run 2 (no advice) added nothing
    assert L == demo_rows + (stop - start)
    corr = src == int(Source.CORRECTION)
    assert int(corr.sum()) == stop - start
    assert (run[corr] == 1).all() and (op[corr] == OP_INDEX).all()
    assert step[corr].tolist() == list(range(start, stop))
    assert not (run == 2).any()
    want = smooth_rotational_inc(ex["action"], start, stop)
    got = ds.data["action"][0, :L][corr]
    assert torch.allclose(got, torch.tensor(want), atol=2e-4)

    # (b) the teleoperated demonstration: the key presses' commands, recorded, and the same rows in D
    n0 = int(demos["valid"][0].sum())
    v_cmd, w_cmd = demos["action"][0, :n0, 0], demos["action"][0, :n0, 1]
    assert float(v_cmd.max()) == pytest.approx(0.6) and float(w_cmd.max()) == pytest.approx(0.8)
    assert float(v_cmd[-1]) == 0.0  # the keys were released before Done
    assert torch.equal(ds.data["action"][0, :n0], demos["action"][0, :n0])
    assert torch.equal(ds.data["observation"][0, :n0], demos["observation"][0, :n0])
    assert (src[:demo_rows] == int(Source.DEMO)).all()

    # the advice log holds exactly the one advice
    records = [json.loads(line) for line in (out / "advice.jsonl").read_text().splitlines()[1:]]
    records = [r for r in records if "end" not in r]  # each advised run ends with a {"end": true} line
    assert [(r["run"], r["operator_name"], r["param_name"], r["start"], r["stop"]) for r in records] == [
        (1, OP, "inc", start, stop)]

    # (c) the recorded teacher replays both logs into the identical Dataset and Σ⁻¹
    r = aopi("train", "--variant", "fb", "--seeds", "3,", *SMALL, "--teacher", "recorded", "--advice-log",
             str(out / "advice.jsonl"), "--demos-file", str(out / "demos.csv"), "--out", str(tmp_path / "replay"),
             cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    again = Dataset.load(tmp_path / "replay" / "dataset")
    assert torch.equal(again.length, ds.length)
    for key in ("observation", "action", "source", "run", "operator", "step"):
        assert torch.equal(again.data[key][0, :L], ds.data[key][0, :L]), key
    a, b = torch.load(out / "regressor.pt"), torch.load(tmp_path / "replay" / "regressor.pt")
    assert torch.equal(a["log_s"], b["log_s"])


def test_review_steps_through_a_finished_run(browser, tmp_path):
    import subprocess
    import sys

    from aopi_torch.teachers.session import read_session

    from teach_session import BASE

    r = aopi("train", "--variant", "fb", "--seeds", "0,", *BASE, "--practice-runs", "2", "--regressor", "knn",
             "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    records = read_session(tmp_path / "run" / "session.jsonl")
    proc = subprocess.Popen([sys.executable, "-m", "aopi_torch.cli", "review", str(tmp_path / "run"), "--no-browser"],
                            stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        line = proc.stdout.readline()
        assert line.startswith("F3MRP review page: ")
        page = browser.new_page(viewport={"width": 1200, "height": 800})
        page.goto(line.split(": ", 1)[1].split()[0])
        wait_status(page, f"record 1 of {len(records)}")
        assert n_vertices(page, "ground-path") == len(records[0]["pose"])
        for i in range(1, len(records)):
            page.get_by_test_id("next").click()
            wait_status(page, f"record {i + 1} of {len(records)}")
            assert n_vertices(page, "ground-path") == len(records[i]["pose"])
            assert page.locator("[data-testid=review-advice] li").count() == len(records[i].get("advice", []))
        assert page.get_by_test_id("submit").is_hidden()  # read-only
    finally:
        proc.kill()
        proc.wait(10)


def test_hg_dagger_takeover_by_key_press(browser, tmp_path):
    teach = TeachProcess("--variant", "hg_dagger", "--seed", "4", "--demos", "2", "--test-goals", "3",
                         "--practice-runs", "1", "--no-tensorboard", "--no-path-figures", "--quiet",
                         "--out", str(tmp_path / "out"), cwd=tmp_path)
    try:
        page = browser.new_page(viewport={"width": 1200, "height": 800})
        page.goto(teach.url)
        page.wait_for_selector("[data-testid=takeover]", state="visible", timeout=120_000)
        time.sleep(0.6)
        page.keyboard.press("t")
        page.wait_for_function("document.querySelector('[data-testid=status]').textContent.includes('taken over')")
        page.keyboard.down("ArrowUp")
        time.sleep(1.0)
        page.keyboard.up("ArrowUp")
        live = teach.api("live?since=0").json()
        assert live["taken"] and n_vertices(page, "demo-path") > 20
        assert teach.wait_exit(120) == 0, "".join(teach.err)[-2000:]
    finally:
        teach.kill()
    ds = Dataset.load(tmp_path / "out" / "dataset")
    L = int(ds.length[0])
    taken = ds.data["source"][0, :L] == int(Source.TAKEOVER)
    assert int(taken.sum()) > 0 and ds.data["step"][0, :L][taken][0] == live["taken_at"]
    assert bool((ds.data["action"][0, :L][taken][:, 0] == 0.6).any())  # the key press drove it
