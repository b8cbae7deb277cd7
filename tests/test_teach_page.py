"""The F3MRP page in real headless Chromium (Playwright, Debian's chromium): a person's session end to end.

(a) two practice rounds: drag a segment on ``ground-path``, pick ``op-smooth_rotational_speed`` + ``param-inc``,
submit — D grows by exactly that segment's corrected points, with provenance; then **No advice** adds nothing;
(b) a demonstration teleoperated by key presses is recorded and joins D; (c) replaying both logs with the
recorded teacher rebuilds the identical Dataset and Σ⁻¹; (d) bad requests get 4xx and the loop goes on.
Screenshots of a selection and of a teleoperated demonstration go to ``$AOPI_SCREENSHOTS_DIR`` when it is set
(``AOPI_SCREENSHOTS_DIR=docs/screenshots`` refreshes the docs' pictures), otherwise to a temporary folder.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import pytest
import torch

from aopi_torch import Dataset
from aopi_torch.dataset import Source
from aopi_torch.operators import POSITIONING
from aopi_torch.teachers import load_demonstrations

from teach_session import BASE, CHROMIUM, SMALL, TeachProcess, aopi, suggested

ROOT = Path(__file__).resolve().parents[1]
SHOTS = Path(os.environ.get("AOPI_SCREENSHOTS_DIR") or tempfile.mkdtemp(prefix="aopi-screenshots-"))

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


def smooth_rotational_inc(action: list[list[float]], start: int, stop: int) -> list[list[float]]:
    """Table 1's op 3 (inc) by hand: ω' = ω + sgn(ω̄)·max(0.5·|ω|̄, 0.3·ω_max), clipped to ±1.5; v unchanged."""
    w = [a[1] for a in action[start:stop]]
    mean, mean_abs = sum(w) / len(w), sum(abs(x) for x in w) / len(w)
    amount = (1.0 if mean >= 0 else -1.0) * max(0.5 * mean_abs, 0.3 * 1.5)
    return [[a[0], max(-1.5, min(1.5, a[1] + amount))] for a in action[start:stop]]


@pytest.mark.slow  # a whole teaching session in the page: ~23 s (CI's page step runs it)
def test_a_person_teaches_through_the_page(browser, tmp_path):
    out = tmp_path / "out"
    teach = TeachProcess("--variant", "fb", "--seed", "3", "--human-demos", "1", *SMALL, "--out", str(out),
                         cwd=tmp_path)
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(teach.url)

        # (b) the first demonstration is driven from the keyboard, drawn live
        page.wait_for_selector("[data-testid=demo-start]", state="visible", timeout=60_000)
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
        page.get_by_test_id("demo-keep").click()

        # practice run 1: the execution is drawn, one vertex per position sample, in order
        wait_status(page, "run 1: execution 1 of 1", 300)
        ex = teach.api("execution").json()
        n = ex["trace_length"]
        assert n_vertices(page, "ground-path") == n == len(ex["pose"])
        drawn = page.evaluate("Array.from(document.querySelector('[data-testid=ground-path]').points).map(p => [p.x, p.y])")
        assert [v for p in drawn for v in p] == pytest.approx([v for p in ex["pose"] for v in p[:2]], abs=1e-4)
        # the result line says whether the execution ran into its step cap
        assert ("time cap" in page.get_by_test_id("result").inner_text()) == (n >= ex["max_steps"] == 450)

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
        # the preview draws the corrected ω on its strip: one vertex per corrected sample, Table 1's values
        cor = page.evaluate("Array.from(document.querySelector('[data-testid=strip-w-corrected]').points)"
                            ".map(p => [p.x, -p.y])")
        assert [round(c[0]) for c in cor] == list(range(start, stop))
        want_w = [a[1] for a in smooth_rotational_inc(ex["action"], start, stop)]
        assert [c[1] for c in cor] == pytest.approx(want_w, abs=2e-4)
        page.screenshot(path=str(SHOTS / "teach_selection.png"))
        page.get_by_test_id("submit").click()

        # practice run 2: the keyboard (9 picks operator 9, space plays at true speed), Add then Undo, No advice
        wait_status(page, "run 2: execution 1 of 1", 300)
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
    # ... with the command `aopi teach` printed for it, as printed
    import shlex

    said = "".join(teach.lines)
    replay = shlex.split(said.split("replay with: ", 1)[1].split("; review with:", 1)[0])
    assert replay[:2] == ["aopi", "train"]
    r = aopi(*replay[1:], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    again = Dataset.load(Path(str(out) + "-replay") / "dataset")
    assert torch.equal(again.length, ds.length)
    for key in ("observation", "action", "source", "run", "operator", "step"):
        assert torch.equal(again.data[key][0, :L], ds.data[key][0, :L]), key
    a, b = torch.load(out / "regressor.pt"), torch.load(Path(str(out) + "-replay") / "regressor.pt")
    assert torch.equal(a["log_s"], b["log_s"])


@pytest.mark.slow  # trains a run, then steps through it in the page: ~16 s (CI's page step runs it)
def test_review_steps_through_a_finished_run(browser, tmp_path):
    import subprocess
    import sys

    from aopi_torch.teachers.recorded.session import read_session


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


@pytest.mark.slow  # two live HG-DAgger rounds at wall-clock rate: ~40 s
def test_hg_dagger_waits_for_the_page_takeover_by_key_press_and_unattended_runs(browser, tmp_path):
    """A live execution does not run before a page is connected; T takes over (the remaining time shown) and the
    key presses drive it; a run the person lets run unattended goes on without a page and is recorded so."""
    out = tmp_path / "out"
    teach = TeachProcess("--variant", "hg_dagger", "--seed", "4", "--demos", "2", "--test-goals", "3",
                         "--practice-runs", "2", "--no-tensorboard", "--no-path-figures", "--quiet",
                         "--out", str(out), cwd=tmp_path)
    try:
        t0 = time.monotonic()
        while (r := teach.api("live?since=0")).status_code != 200:  # /api/live does not make a page connected
            assert time.monotonic() - t0 < 120 and teach.proc.poll() is None
            time.sleep(0.1)
        time.sleep(2.0)
        live = teach.api("live?since=0").json()
        assert live["waiting"] and live["n"] == 0 and live["run"] == 1  # nobody watches: nothing runs
        page = browser.new_page(viewport={"width": 1200, "height": 800})
        page.goto(teach.url)
        page.wait_for_selector("[data-testid=takeover]", state="visible", timeout=60_000)
        wait_status(page, "the learner drives")
        time.sleep(0.6)
        page.keyboard.press("t")
        page.wait_for_function("document.querySelector('[data-testid=status]').textContent.includes('taken over')")
        page.keyboard.down("ArrowUp")  # at once: a robot left at rest ends the execution
        assert "s left of 15 s" in page.get_by_test_id("live-remaining").inner_text()
        time.sleep(1.0)
        page.screenshot(path=str(SHOTS / "teach_takeover.png"))
        page.keyboard.up("ArrowUp")
        live = teach.api("live?since=0").json()
        assert live["taken"] and n_vertices(page, "demo-path") > 20
        # run 2: the person lets it run unattended and closes the tab; it goes on
        page.wait_for_function("document.querySelector('[data-testid=status]').textContent.includes('run 2:')",
                               timeout=120_000)
        page.keyboard.press("u")
        page.wait_for_function("document.querySelector('[data-testid=unattended]').getAttribute('aria-pressed') === 'true'")
        page.close()
        assert teach.wait_exit(120) == 0, "".join(teach.err)[-2000:]
    finally:
        teach.kill()
    ds = Dataset.load(out / "dataset")
    L = int(ds.length[0])
    taken = ds.data["source"][0, :L] == int(Source.TAKEOVER)
    assert int(taken.sum()) > 0 and ds.data["step"][0, :L][taken][0] == live["taken_at"]
    assert bool((ds.data["action"][0, :L][taken][:, 0] == 0.6).any())  # the key press drove it
    assert set(ds.data["run"][0, :L][taken].tolist()) == {1}  # nothing of the unattended run joined D
    from aopi_torch.teachers.recorded.session import read_session

    runs = [r for r in read_session(out / "session.jsonl") if r["kind"] == "execution"]
    assert [(r["run"], r["teacher"], r["attended"], r["takeover"]) for r in runs] == [
        (1, "human (HG-DAgger)", True, live["taken_at"]), (2, "unattended (HG-DAgger)", False, None)]
    effort = json.loads((out / "summary.json").read_text())["policies"]["hg_dagger"]["teacher_effort"]
    assert effort["shown"]["mean"] == 1  # the unattended execution does not count as shown (nor approved)
    listing = aopi("review", str(out), "--list", cwd=tmp_path).stdout.splitlines()
    assert f"taken over at step {live['taken_at']}" in listing[-2] and listing[-1].endswith("unattended")
    # the replay command it printed rebuilds the same D from the session record's takeovers
    import shlex

    said = "".join(teach.lines)
    replay = shlex.split(said.split("replay with: ", 1)[1].split("; review with:", 1)[0])
    assert replay[:2] == ["aopi", "train"] and "--takeovers" in replay
    r = aopi(*replay[1:], cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    again = Dataset.load(Path(str(out) + "-replay") / "dataset")
    assert torch.equal(again.length, ds.length)
    for key in ("observation", "action", "source", "run", "operator", "step"):
        assert torch.equal(again.data[key][0, :L], ds.data[key][0, :L]), key

def drag(page, i0: int, i1: int) -> None:
    x0, y0 = vertex_xy(page, i0)
    x1, y1 = vertex_xy(page, i1)
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move(x1, y1, steps=6)
    page.mouse.up()


@pytest.mark.slow  # three teleoperated demonstrations at wall-clock rate: ~30 s
def test_demonstrations_wait_for_the_page_and_are_kept_redone_or_discarded(browser, tmp_path):
    """Nothing is driven before the page starts it; a short demonstration is flagged and redone; a discarded
    one leaves every record byte-identical; under the source's protocol a second advice is refused (409, on
    the page) and D grows by the first one's points only; the replay rebuilds the same D."""
    out = tmp_path / "out"
    teach = TeachProcess("--variant", "fb", "--seed", "6", "--human-demos", "2", *BASE, "--practice-runs", "1",
                         "--demo-time-limit", "20", "--out", str(out), cwd=tmp_path)
    try:
        teach.wait_phase("demo")
        time.sleep(3.0)  # nobody there yet: nothing may run
        d = teach.api("demo?since=0").json()
        assert (d["stage"], d["n"], d["limit_s"]) == ("ready", 0, 20.0)
        assert not (out / "demos.csv").exists() or (out / "demos.csv").stat().st_size == 0
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(teach.url)
        wait_status(page, "press Start (S) or a drive key")
        assert page.get_by_test_id("demo-countdown").inner_text().startswith("20.0 s")
        assert teach.api("demo?since=0").json()["n"] == 0
        # attempt 1: the first drive key starts it; ended at once, it is flagged as very short: redo
        page.keyboard.down("ArrowUp")
        page.wait_for_function("document.querySelector('[data-testid=demo-stage]').textContent.startsWith('driving')")
        page.keyboard.up("ArrowUp")
        page.keyboard.press("d")
        page.wait_for_selector("[data-testid=demo-keep]", state="visible")
        assert "very short" in page.get_by_test_id("demo-warning").inner_text()
        page.screenshot(path=str(SHOTS / "teach_demo_verdict.png"))
        page.keyboard.press("r")
        wait_status(page, "attempt 2")
        assert teach.api("demo?since=0").json()["n"] == 0  # the redo waits for its start again
        page.keyboard.press("s")  # Start by key
        page.keyboard.down("ArrowUp")
        time.sleep(1.5)
        page.keyboard.up("ArrowUp")
        page.keyboard.press("d")
        page.wait_for_selector("[data-testid=demo-keep]", state="visible")
        assert page.get_by_test_id("demo-warning").inner_text() == ""
        kept_n = teach.api("demo?since=0").json()["n"]
        page.keyboard.press("k")
        # demonstration 2 waits; the records as the first one left them
        wait_status(page, "demonstration 2 of 2")
        before = {f: (out / f).read_bytes() for f in ("demos.csv", "session.jsonl", "advice.jsonl")}
        page.keyboard.down("ArrowLeft")
        time.sleep(0.8)
        page.keyboard.up("ArrowLeft")
        page.get_by_test_id("demo-done").click()
        page.get_by_test_id("demo-discard").click()

        # the practice execution, under the source's protocol: one advice, a second Add disabled with a reason
        wait_status(page, "run 1: execution 1 of 1", 300)
        assert {f: (out / f).read_bytes() for f in before} == before  # the discarded one left no trace
        ex = teach.api("execution").json()
        assert ex["max_advice"] == 1
        n = ex["trace_length"]
        drag(page, n // 4, n // 2)
        seg = page.get_by_test_id("segment")
        start, stop = int(seg.get_attribute("data-start")), int(seg.get_attribute("data-stop"))
        page.get_by_test_id(f"op-{OP}").click()
        page.get_by_test_id("param-inc").click()
        page.get_by_test_id("add-advice").click()
        assert page.get_by_test_id("add-advice").is_disabled()
        assert "one advice per execution" in page.get_by_test_id("advice-limit").inner_text()
        # a second one as a draft: Submit sends two, the server refuses with 409 and the page says so
        drag(page, 3 * n // 5, 4 * n // 5)
        page.get_by_test_id("op-stop_all_motion").click()
        page.get_by_test_id("submit").click()
        wait_status(page, "refused: this session takes at most 1 advice")
        r = teach.api("advice", {"run": ex["run"], "exp": 0, "goal_idx": 0, "advice": [
            {"operator": OP, "param": "inc", "start": start, "stop": stop},
            {"operator": "stop_all_motion", "start": 1, "stop": 5}]})
        assert r.status_code == 409 and "at most 1 advice" in r.json()["error"]
        assert teach.state()["phase"] == "advice"
        page.get_by_test_id("undo").click()  # drops the draft, keeps the added advice
        page.get_by_test_id("submit").click()
        assert teach.wait_exit(180) == 0, "".join(teach.err)[-3000:]
    finally:
        teach.kill()

    demos = load_demonstrations(out / "demos.csv")
    assert demos.batch_size[0] == 1 and int(demos["valid"].sum()) == kept_n  # the kept attempt only
    ds = Dataset.load(out / "dataset")
    L = int(ds.length[0])
    src = ds.data["source"][0, :L]
    assert L == kept_n + (stop - start) and int((src == int(Source.CORRECTION)).sum()) == stop - start
    from aopi_torch.teachers.recorded.session import read_session

    records = read_session(out / "session.jsonl")
    assert [(x["kind"], x["teacher"], len(x.get("advice", []))) for x in records] == [
        ("demonstration", "human", 0), ("execution", "human", 1)]
    assert records[-1]["advice"][0] == {"operator": OP, "param": "inc", "start": start, "stop": stop}
    listing = aopi("review", str(out), "--list", cwd=tmp_path)
    assert listing.returncode == 0 and "1 advice" in listing.stdout.splitlines()[-1]
    r = aopi("train", "--variant", "fb", "--seeds", "6,", *BASE, "--practice-runs", "1", "--teacher",
             "recorded", "--advice-log", str(out / "advice.jsonl"), "--demos-file", str(out / "demos.csv"),
             "--out", str(tmp_path / "replay"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    again = Dataset.load(tmp_path / "replay" / "dataset")
    assert torch.equal(again.length, ds.length)
    for key in ("observation", "action", "source", "run", "operator", "step"):
        assert torch.equal(again.data[key][0, :L], ds.data[key][0, :L]), key


def curve_points(page) -> list[tuple[int, bool]]:
    return [(int(c.get_attribute("data-run")), c.get_attribute("data-advised") == "true")
            for c in page.locator("[data-testid=curve-point]").all()]


@pytest.mark.slow  # a resumed session in a second process: ~50 s on an idle 2-core machine
def test_teach_resume_keeps_the_tab_and_its_curve_and_refuses_another_checkpoint(browser, tmp_path):
    """The session in OUT is never destroyed by following (or mistyping) a command: ``--resume`` with a checkpoint
    folder that does not hold it is refused, files untouched; each command an error suggests runs as printed. The
    page's curve has a point per evaluation (advised runs marked), says how much each submit added to D, and
    goes on after Ctrl-C and a resume on the same address, in the same tab (no reload), with its whole curve."""
    import os
    import signal
    import stat

    from aopi_torch.teachers.recorded.session import read_session

    out = tmp_path / "out"
    args = ["--variant", "fb", "--seed", "7", *BASE, "--practice-runs", "2", "--out", str(out)]
    teach = TeachProcess(*args, cwd=tmp_path)  # no --checkpoint: the session checkpoints into OUT
    url = teach.url
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    try:
        page.goto(url)
        page.evaluate("window.sameTab = true")  # gone if the tab reloads
        wait_status(page, "run 1: execution 1 of 1", 300)
        assert curve_points(page) == [(0, False)]
        n = teach.api("execution").json()["trace_length"]
        drag(page, n // 3, n // 3 + 9)
        page.get_by_test_id("op-stop_all_motion").click()
        page.get_by_test_id("submit").click()
        wait_status(page, "run 2: execution 1 of 1", 300)
        assert page.get_by_test_id("last-added").inner_text().startswith("run 1: D +10 points")
        assert curve_points(page) == [(0, False), (1, True)]
        teach.proc.send_signal(signal.SIGINT)
        assert teach.wait_exit(60) == 130
        page.wait_for_selector("[data-testid=connection]", state="visible", timeout=20_000)
        assert "--resume" in page.get_by_test_id("connection").inner_text()
        assert page.get_by_test_id("submit").is_disabled() and page.get_by_test_id("no-advice").is_disabled()
    finally:
        teach.kill()
    hint = "".join(teach.err)
    assert stat.S_IMODE(os.stat(out / "teach.json").st_mode) == 0o600
    kept = {f: (out / f).read_bytes() for f in ("demos.csv", "session.jsonl", "advice.jsonl")}

    again = aopi("teach", "--no-browser", *args, cwd=tmp_path)  # the same command again
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1
    wrong = aopi("teach", "--no-browser", *args, "--checkpoint", str(tmp_path / "new-ckpt"), "--resume",
                 cwd=tmp_path)  # the data-loss sequence: a new checkpoint folder with --resume
    assert wrong.returncode == 2 and str(tmp_path / "new-ckpt") in wrong.stderr and str(out) in wrong.stderr
    assert {f: (out / f).read_bytes() for f in kept} == kept
    assert not (tmp_path / "new-ckpt").exists()

    # each suggested command resumes it: the Ctrl-C hint (= the "holds a session" one) and the wrong checkpoint's
    assert suggested(hint) == suggested(again.stderr)  # the same command: run once
    cmds = [suggested(again.stderr), suggested(wrong.stderr)]
    for i, cmd in enumerate(cmds):
        assert cmd[0] == "teach"
        teach = TeachProcess(*cmd[1:], "--no-browser", cwd=tmp_path)
        try:
            assert teach.url == url  # the open tab's address still works
            # the open tab goes on by itself: controls back, the pending execution, the whole curve
            page.wait_for_selector("[data-testid=connection]", state="hidden", timeout=60_000)
            wait_status(page, "run 2: execution 1 of 1", 300)
            assert page.evaluate("window.sameTab === true")
            assert curve_points(page) == [(0, False), (1, True)]
            if i == 0:
                page.screenshot(path=str(SHOTS / "teach_resumed_curve.png"))
            if i < len(cmds) - 1:
                teach.proc.send_signal(signal.SIGINT)
                assert teach.wait_exit(60) == 130
                page.wait_for_selector("[data-testid=connection]", state="visible", timeout=20_000)
            else:
                page.get_by_test_id("no-advice").click()
                assert teach.wait_exit(120) == 0, "".join(teach.err)[-2000:]
                wait_status(page, "finished", 20)
                assert "Table 2" in page.get_by_test_id("table2").inner_text()
                assert curve_points(page)[:3] == [(0, False), (1, True), (2, False)]
        finally:
            teach.kill()
    records = read_session(out / "session.jsonl")
    assert [(r["kind"], r["run"]) for r in records][-2:] == [("execution", 1), ("execution", 2)]

    # a finished session: the same command is refused; both suggested commands run
    done = aopi("teach", "--no-browser", *args, "--resume", cwd=tmp_path)
    assert done.returncode == 2 and "finished" in done.stderr
    review = done.stderr.split("review it with: ", 1)[1].split(", or ")[0]
    import shlex

    r = aopi(*shlex.split(review)[1:], cwd=tmp_path)
    assert r.returncode == 0 and len(r.stdout.splitlines()) == len(records)
    fresh = suggested(done.stderr.split(", or ", 1)[1])
    teach = TeachProcess(*fresh[1:], "--no-browser", cwd=tmp_path)
    try:
        assert teach.wait_phase("advice")["pending"]["run"] == 1 and teach.url != url
    finally:
        teach.kill()


def strip_xy(page, testid: str, i: int) -> tuple[float, float]:
    """Screen position of sample ``i`` on the zero line of a command strip."""
    return tuple(page.evaluate(
        """([id, i]) => { const s = document.querySelector(`[data-testid=${id}]`);
                          const p = new DOMPoint(i, 0).matrixTransform(s.getScreenCTM()); return [p.x, p.y]; }""",
        [testid, i]))


def test_a_brush_on_the_rotation_strip_selects_a_rotation_in_place(browser, tmp_path):
    """55 samples of turning on the spot are one dot of the ground path; on the ω(t) strip they are a plateau,
    and a brush over it selects exactly those samples, on the strips and on the path; heading ticks fan out
    there."""
    import subprocess
    import sys

    dt = 1 / 30
    pose, action = [], []
    x = th = 0.0
    for i in range(200):
        v, w = (0.0, 1.0) if 100 <= i < 155 else (0.5, 0.0)
        pose.append([round(x, 5), 0.0, round(th, 5)])
        action.append([v, w])
        x += v * dt
        th += w * dt
    rec = {"kind": "execution", "run": 1, "exp": 0, "goal_idx": 0, "teacher": "scripted", "experiment": "fb-seed0",
           "dt_s": dt, "time_s": [round(i * dt, 5) for i in range(200)], "pose": pose, "action": action,
           "final_pose": [x, 0.0, th], "goal": [4.0, 0.0, 2.0], "success": False, "pos_error_m": 0.5,
           "heading_error_rad": 0.2, "advice": []}
    run = tmp_path / "run"
    run.mkdir()
    (run / "session.jsonl").write_text('{"format":"aopi-session","version":1}\n' + json.dumps(rec) + "\n")
    proc = subprocess.Popen([sys.executable, "-m", "aopi_torch.cli", "review", str(run), "--no-browser"],
                            stdout=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        line = proc.stdout.readline()
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(line.split(": ", 1)[1].split()[0])
        wait_status(page, "record 1 of 1")
        ticks = page.eval_on_selector_all("[data-testid=heading-ticks] line", "ts => ts.map(t => +t.dataset.sample)")
        assert sum(100 <= t < 155 for t in ticks) >= 5  # one tick per 0.15 rad of the 1.8 rad turned in place
        x0, y0 = strip_xy(page, "strip-w", 100)
        x1, y1 = strip_xy(page, "strip-w", 154)
        page.mouse.move(x0, y0)
        page.mouse.down()
        page.mouse.move((x0 + x1) / 2, y0, steps=5)
        page.mouse.move(x1, y1, steps=5)
        page.mouse.up()
        seg = page.get_by_test_id("segment")
        assert (seg.get_attribute("data-start"), seg.get_attribute("data-stop")) == ("100", "155")
        assert n_vertices(page, "segment") == 55
        for strip in ("strip-v", "strip-w"):
            sel = page.get_by_test_id(f"{strip}-selection")
            assert (sel.get_attribute("data-start"), sel.get_attribute("data-stop")) == ("100", "155")
        assert "samples 100–154 (55 of 200)" in page.get_by_test_id("selection").text_content()
        page.screenshot(path=str(SHOTS / "teach_strips.png"))
    finally:
        proc.kill()
        proc.wait(10)
