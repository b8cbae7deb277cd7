"""Proposed advice on the F3MRP page in real headless Chromium: one Enter accepts a proposal, an edit records what
changed, and both equal the same advice composed by hand — the same advice log, the same D; the page's input
events per advice are the Keystroke-Level Model's action counts (``aopi_torch.effort.page_actions``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

from aopi_torch import Dataset
from aopi_torch.effort import KLM_ACTIONS, page_actions
from aopi_torch.operators import POSITIONING
from aopi_torch.teachers.simulated.proposers import ACCEPTED, EDITED, NO_PROPOSAL
from aopi_torch.teachers.recorded.session import read_session

from teach_session import CHROMIUM, TeachProcess

if not Path(CHROMIUM).exists() and not os.environ.get("AOPI_REQUIRE_BROWSER"):
    pytest.skip(f"no {CHROMIUM} (apt-get install -y chromium)", allow_module_level=True)
playwright = pytest.importorskip("playwright.sync_api")

ARGS = ["--variant", "fb", "--seed", "3", "--demos", "2", "--test-goals", "3", "--eval-every", "2", "--practice-runs",
        "2", "--regressor", "knn", "--no-tensorboard", "--no-path-figures", "--quiet"]
#: counts the page's input events: keys pressed (K) and mouse buttons pressed or released (B)
COUNT_EVENTS = """() => { window.__ev = {K: 0, B: 0};
  if (!window.__counting) { window.__counting = true;
    window.addEventListener("keydown", () => window.__ev.K++, true);
    window.addEventListener("pointerdown", () => window.__ev.B++, true);
    window.addEventListener("pointerup", () => window.__ev.B++, true); } }"""
TAKES_PARAM = {op.name: bool(op.params) for op in POSITIONING}


def vertex_xy(page, i: int) -> tuple[float, float]:
    return tuple(page.evaluate(
        """(i) => { const pl = document.querySelector('[data-testid=ground-path]');
                    const p = pl.points.getItem(i).matrixTransform(pl.getScreenCTM()); return [p.x, p.y]; }""", i))


def drag(page, i0: int, i1: int) -> tuple[int, int]:
    """Drag along the ground path from vertex i0 to vertex i1; the selected ``[start, stop)``."""
    x0, y0 = vertex_xy(page, i0)
    x1, y1 = vertex_xy(page, i1)
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move(x1, y1, steps=6)
    page.mouse.up()
    seg = page.get_by_test_id("segment")
    return int(seg.get_attribute("data-start")), int(seg.get_attribute("data-stop"))


def wait_run(page, run: int) -> None:
    page.wait_for_function("(t) => document.querySelector('[data-testid=status]').textContent.includes(t)",
                           arg=f"run {run}: execution 1 of 1", timeout=180_000)


def events(page) -> dict[str, int]:
    return page.evaluate("() => window.__ev")


def klm(outcome: int, *, n: int = 1, param: bool, changed=(False, False, False)) -> dict[str, int]:
    got = page_actions(torch.tensor([outcome]), torch.tensor([n]), torch.tensor([int(param)]), torch.tensor([changed]))
    a = dict(zip(KLM_ACTIONS, got[0].tolist()))
    return {"K": a["K"], "B": a["B"]}


def advice_records(path: Path) -> list[dict]:
    lines = [json.loads(line) for line in path.read_text().splitlines()[1:]]
    return [r for r in lines if "end" not in r]


@pytest.mark.slow  # two sessions in the page: ~23 s (CI's page step runs it)
def test_a_proposal_is_accepted_by_one_enter_and_equals_composing_it_by_hand(browser, tmp_path):
    # session A: the page proposes; run 1 is accepted with Enter, run 2's segment is dragged anew, then Enter
    teach = TeachProcess(*ARGS, "--propose", "path", "--out", str(tmp_path / "a"), cwd=tmp_path)
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(teach.url)
        wait_run(page, 1)
        first = teach.api("execution").json()
        prop1 = first["proposal"]
        assert prop1 is not None, "seed 3's first practice execution has a proposal"
        sel = page.get_by_test_id("segment")
        assert (int(sel.get_attribute("data-start")), int(sel.get_attribute("data-stop"))) == (prop1["start"],
                                                                                            prop1["stop"])
        assert "selected" in page.get_by_test_id(f"op-{prop1['operator']}").get_attribute("class")
        page.wait_for_function("document.querySelectorAll('[data-testid=changed-points] circle').length > 0")
        assert "proposed:" in page.get_by_test_id("proposal").inner_text()
        page.evaluate(COUNT_EVENTS)
        page.keyboard.press("Enter")
        wait_run(page, 2)
        assert events(page) == klm(ACCEPTED, param=TAKES_PARAM[prop1["operator"]])
        prop2 = teach.api("execution").json()["proposal"]
        assert prop2 is not None
        n = teach.api("execution").json()["trace_length"]
        page.evaluate(COUNT_EVENTS)
        seg2 = drag(page, n // 4, n // 2)
        assert seg2 != (prop2["start"], prop2["stop"])
        page.keyboard.press("Enter")
        page.wait_for_function("document.querySelector('[data-testid=panel-assist]').textContent.includes('edited 1')",
                               timeout=60_000)
        assert events(page) == klm(EDITED, param=TAKES_PARAM[prop2["operator"]], changed=(True, False, False))
        assert "accepted 1" in page.get_by_test_id("panel-assist").inner_text()
        assert teach.wait_exit(180) == 0, "".join(teach.err)[-3000:]
    finally:
        teach.kill()

    # session B: no proposals; the same two advice composed by hand (drag, operator, parameter, Enter)
    teach = TeachProcess(*ARGS, "--out", str(tmp_path / "b"), cwd=tmp_path)
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(teach.url)
        for run, (start, stop, prop) in ((1, (prop1["start"], prop1["stop"], prop1)),
                                         (2, (*seg2, prop2))):
            wait_run(page, run)
            assert "proposal" not in teach.api("execution").json()  # a page without a proposer
            assert page.get_by_test_id("proposal").inner_text() == ""
            page.evaluate(COUNT_EVENTS)
            assert drag(page, start, stop - 1) == (start, stop)
            page.get_by_test_id(f"op-{prop['operator']}").click()
            if prop["param"]:
                page.get_by_test_id(f"param-{prop['param']}").click()
            page.keyboard.press("Enter")
            page.wait_for_function("(r) => !document.querySelector('[data-testid=status]').textContent"
                                   ".includes(`run ${r}: execution 1 of 1 is waiting`)", arg=run, timeout=60_000)
            assert events(page) == klm(NO_PROPOSAL, param=bool(prop["param"]))
        assert teach.wait_exit(180) == 0, "".join(teach.err)[-3000:]
    finally:
        teach.kill()

    a, b = tmp_path / "a", tmp_path / "b"
    assert advice_records(a / "advice.jsonl") == advice_records(b / "advice.jsonl")
    da, db = Dataset.load(a / "dataset"), Dataset.load(b / "dataset")
    assert torch.equal(da.length, db.length)
    L = int(da.length[0])
    for key in ("observation", "action", "source", "run", "operator", "step"):
        assert torch.equal(da.data[key][0, :L], db.data[key][0, :L]), key
    # what the person did, per execution, in the session record and the advice log's run ends
    execs = [r for r in read_session(a / "session.jsonl") if r["kind"] == "execution"]
    assert [(r["assist"]["outcome"], r["assist"]["changed"]) for r in execs] == [("accepted", []),
                                                                                 ("edited", ["segment"])]
    assert execs[1]["assist"]["proposal"] == prop2 and execs[1]["advice"][0]["start"] == seg2[0]
    ends = [json.loads(line) for line in (a / "advice.jsonl").read_text().splitlines()[1:]]
    assert [n["outcome"] for e in ends if e.get("end") for n in e["assist"]] == ["accepted", "edited"]
    assert all("assist" not in r for r in read_session(b / "session.jsonl"))
