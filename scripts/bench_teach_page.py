"""How fast the F3MRP page answers a person: page load, Submit → next execution on screen, teleop latency.

    python scripts/bench_teach_page.py [--sizes 2000 10000] [--rounds 3] [--teleop-samples 40]

For each target dataset size D it runs ``aopi teach`` (fb, kernel regressor, enough scripted demonstrations to
reach ~D points, no evaluation between rounds) and drives the page in headless Chromium (Debian's
``/usr/bin/chromium``):

- *page load*: ``page.goto`` until the pending execution's ground path is drawn;
- *Submit → next execution*: click **Submit** (one advice) until the next execution's path is on screen — the
  corrected points join D, the policy is re-derived (the kernel fit), the next practice execution is rolled
  out, sent and drawn. Median over ``--rounds``;
- *teleop command-to-step*: in an M-Demo session, the time from POSTing a new ``(v, ω)`` until the first
  simulator step that executed it is visible in ``/api/demo`` (HTTP round trips included; the simulator steps
  at 30 Hz, so up to 33 ms of it is waiting for the next control period). Median and 95th percentile.

Prints one table; nothing is asserted (a measurement, not a test).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from teach_session import CHROMIUM, CHROMIUM_ARGS, TeachProcess  # noqa: E402

POINTS_PER_DEMO = 180  # ≈ points per scripted demonstration in the default workspace


def drawn_id(page) -> str:
    return page.evaluate("document.querySelector('[data-testid=status]').textContent")


def wait_run(page, run: int, timeout_s: float = 300) -> None:
    page.wait_for_function(
        "(r) => document.querySelector('[data-testid=status]').textContent.startsWith('run ' + r + ': execution')"
        " && document.querySelector('[data-testid=ground-path]').points.numberOfItems > 1",
        arg=run, timeout=timeout_s * 1000)


def bench_advice(browser, size: int, rounds: int, tmp: Path) -> dict[str, float]:
    demos = max(2, round(size / POINTS_PER_DEMO))
    teach = TeachProcess("--variant", "fb", "--seed", "0", "--demos", str(demos), "--practice-runs", str(rounds + 1),
                         "--test-goals", "5", "--eval-every", "1000", "--no-tensorboard", "--no-path-figures",
                         "--quiet", "--out", str(tmp / f"d{size}"), cwd=tmp, timeout=600)
    try:
        teach.wait_phase("advice", timeout=600)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        t0 = time.perf_counter()
        page.goto(teach.url)
        wait_run(page, 1)
        load_s = time.perf_counter() - t0
        d0 = teach.state()["status"].get("dataset_size")
        times = []
        for r in range(1, rounds + 1):
            ex = teach.api("execution").json()
            n = ex["trace_length"]
            page.evaluate("(seg) => { S.seg = seg; S.op = 'smooth_translational_speed'; S.param = 'dec'; drawSelection(); }",
                          [n // 4, n // 2])
            t0 = time.perf_counter()
            page.get_by_test_id("submit").click()
            wait_run(page, r + 1)
            times.append(time.perf_counter() - t0)
        page.get_by_test_id("no-advice").click()
        teach.wait_exit(300)
        return {"D": d0, "load_s": load_s, "submit_s": statistics.median(times), "submit_max_s": max(times)}
    finally:
        teach.kill()


def bench_teleop(samples: int, tmp: Path) -> dict[str, float]:
    teach = TeachProcess("--variant", "m_demo", "--seed", "0", "--demos", "2", "--practice-runs", "1",
                         "--test-goals", "5", "--no-tensorboard", "--no-path-figures", "--quiet",
                         "--out", str(tmp / "teleop"), cwd=tmp, timeout=300)
    try:
        teach.wait_phase("demo", timeout=300)
        lat = []
        for k in range(samples):
            v = 0.3 + 0.01 * (k % 20)  # a new command each time
            n0 = teach.api("demo?since=0").json()["n"]
            t0 = time.perf_counter()
            teach.api("teleop", {"v": v, "w": 0.0})
            while True:
                d = teach.api(f"demo?since={n0}").json()
                if any(abs(s[4] - v) < 1e-6 for s in d["samples"]):
                    lat.append(time.perf_counter() - t0)
                    break
                if time.perf_counter() - t0 > 2:
                    break
            time.sleep(0.02)
        teach.api("demo/done", {})
        teach.wait_exit(300)
        lat.sort()
        return {"median_ms": 1000 * statistics.median(lat), "p95_ms": 1000 * lat[int(0.95 * (len(lat) - 1))],
                "n": len(lat)}
    finally:
        teach.kill()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[2000, 10000], help="target dataset sizes D")
    ap.add_argument("--rounds", type=int, default=3, help="Submits timed per size (median)")
    ap.add_argument("--teleop-samples", type=int, default=40)
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as d, sync_playwright() as p:
        tmp = Path(d)
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        rows = [bench_advice(browser, s, args.rounds, tmp) for s in args.sizes]
        browser.close()
        tele = bench_teleop(args.teleop_samples, tmp)
    print(f"{'D (points)':>11} | {'page load':>10} | {'Submit -> next execution on screen (median, max)':>48}")
    for r in rows:
        print(f"{r['D']:>11} | {r['load_s']:>8.2f} s | {r['submit_s']:>38.2f} s, {r['submit_max_s']:.2f} s")
    print(f"teleop command-to-step latency: median {tele['median_ms']:.0f} ms, p95 {tele['p95_ms']:.0f} ms "
          f"({tele['n']} commands; the simulator steps every 33 ms)")


if __name__ == "__main__":
    main()
