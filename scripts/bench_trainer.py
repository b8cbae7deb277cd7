"""The trainer's CPU per experiment at several batch sizes, split into phases, against an older commit.

In one run, on one core, for each size of ``--sizes`` (experiments: ``4k`` is the four variants of section
3.1.2 on ``k`` seeds, any other ``n`` is FB on ``n`` seeds), one fresh process per (code, size) trains the
batch with one :class:`~aopi_torch.trainer.Trainer` (what ``aopi reproduce`` does) — first this tree's code,
and the baseline's (in alternating order; ``--baseline``: a commit, unpacked with ``git archive`` into a temporary folder, or
``--baseline-tree``: a folder holding another checkout), its package put first on ``sys.path`` — and prints:

- the CPU seconds of the run and per experiment, and the ratio baseline / this tree;
- the phases, in CPU seconds, timed by wrapping the functions each phase calls (exclusive time: an
  evaluation's rollout counts as evaluation): ``fit`` (``Trainer._fit``), ``evaluations``
  (``Trainer.evaluate``), ``practice rollouts`` (``Trainer._rollout`` outside an evaluation, and DAgger's
  ``Trainer._interactive_round``), ``demonstrations`` (``Trainer._demonstrate``) and ``rest`` (advice,
  corrections, datasets, the summary);
- the evaluations: calls of ``Trainer.evaluate``, and the executions (experiment × test goal) they rolled out;
- this tree's exact-pruning arithmetic floor (unless ``--no-floor``): a second run of the same batch with the
  kernels counting their pairs (the torch execution loop, whose predictions the counters see; the engine gives
  the same bits), the pairs whose weight is not exactly zero, each at the CPU per visited pair the timed run's
  LOO pass took, and the run's CPU as a multiple of that floor; and the same pairs at the CPU per pair of an
  unpruned LOO pass timed in the same process (every block whole: the arithmetic alone, without the cost of
  visiting fewer, shorter runs of blocks that pruning brings).

The protocol is shortened so a run takes minutes (``--runs``: FB's practice runs, the other variants' scaled as
60 / 59 / 51 and FB-H's demonstration rounds as 23 of 60; ``--test-goals``; ``--eval-every``).
Timings on a shared machine are noisy: the processes pin themselves to one core (``--core``), CPU time is
this process's (other jobs on the core barely move it); compare ratios measured in the same run.

    python scripts/bench_trainer.py                       # sizes 1, 10, 40 against 7c3df33
    python scripts/bench_trainer.py --sizes 4 --runs 6 --test-goals 20
    python scripts/bench_trainer.py --baseline-tree /work/wt/other --sizes 40
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import contextlib
import functools
import json
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

PHASES = ("fit", "evaluations", "practice rollouts", "demonstrations", "rest")
ROOT = Path(__file__).resolve().parent.parent
#: (owner path, attribute, phase): the functions each phase calls, in every version of the trainer since the
#: evaluation became public
PATCHES = (
    ("aopi_torch.trainer:Trainer", "_fit", "fit"),
    ("aopi_torch.trainer:Trainer", "evaluate", "evaluations"),
    ("aopi_torch.trainer:Trainer", "_rollout", "practice rollouts"),
    ("aopi_torch.trainer:Trainer", "_interactive_round", "practice rollouts"),
    ("aopi_torch.trainer:Trainer", "_demonstrate", "demonstrations"),
)


def use_tree(root: str) -> None:
    """Import ``aopi_torch`` (with its ``envs`` and ``teachers``, which the installed package maps elsewhere)
    from the checkout ``root``, before anything else imports it."""
    import importlib.util

    sys.path.insert(0, root)
    import aopi_torch

    if not str(Path(aopi_torch.__file__).resolve()).startswith(str(Path(root).resolve())):
        raise SystemExit(f"bench_trainer: aopi_torch came from {aopi_torch.__file__}, not {root}")
    for sub in ("envs", "teachers"):
        name, where = f"aopi_torch.{sub}", os.path.join(root, sub)
        spec = importlib.util.spec_from_file_location(name, os.path.join(where, "__init__.py"),
                                                      submodule_search_locations=[where])
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        setattr(aopi_torch, sub, mod)
        spec.loader.exec_module(mod)


class PhaseTimer:
    """Exclusive CPU time per phase: a phase entered inside another one is charged to itself only; a
    rollout inside an evaluation or a demonstration stays charged to it."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.eval_executions = 0
        self._stack: list[tuple[str, float]] = []

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        now = time.process_time()
        if self._stack:
            outer, since = self._stack[-1]
            self.seconds[outer] += now - since
        self._stack.append((name, now))
        try:
            yield
        finally:
            name, since = self._stack.pop()
            now = time.process_time()
            self.seconds[name] += now - since
            if self._stack:
                self._stack[-1] = (self._stack[-1][0], now)

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            inside = self._stack[-1][0] if self._stack else None
            if inside == "evaluations" and fn.__name__ == "_rollout":  # the executions an evaluation rolls out
                goals = args[2] if len(args) > 2 else kwargs["goals"]
                self.eval_executions += goals.shape[0] * goals.shape[1]
            if inside in ("evaluations", "demonstrations"):
                return fn(*args, **kwargs)
            self.calls[name] += 1
            with self.phase(name):
                return fn(*args, **kwargs)

        return timed


def child(args: argparse.Namespace) -> None:
    """One measurement (runs in its own process): train the size's batch, print JSON."""
    if args.core >= 0:
        os.sched_setaffinity(0, {args.core})
    use_tree(args.tree)
    import importlib

    import torch

    torch.set_num_threads(1)
    from aopi_torch.config import TrainConfig

    timer = PhaseTimer()
    for owner, attr, name in PATCHES:
        mod, cls = owner.split(":")
        obj = getattr(importlib.import_module(mod), cls)
        if not hasattr(obj, attr):  # a renamed function would silently drop out of the breakdown
            raise SystemExit(f"bench_trainer: cannot time {cls}.{attr} in {args.tree}: renamed? update PATCHES")
        setattr(obj, attr, timer.wrap(name, getattr(obj, attr)))
    from aopi_torch.trainer import Trainer

    kernel = {"loo_s": 0.0}
    fit_mod = importlib.import_module("aopi_torch.regressors.kernel.fit")
    if hasattr(fit_mod, "_active_sums"):  # the LOO pass's CPU (each call's whole batch goes to the backend)
        inner = fit_mod._active_sums

        def timed_sums(*a: Any, **kw: Any) -> Any:
            t = time.process_time()
            try:
                return inner(*a, **kw)
            finally:
                kernel["loo_s"] += time.process_time() - t

        fit_mod._active_sums = timed_sums
    cfg = TrainConfig(**json.loads(args.config))
    counted: dict[str, Any] = {}
    with contextlib.ExitStack() as stack:
        if args.count:  # the kernels count their pairs (a second pass: this run's CPU is not the measurement)
            from aopi_torch.regressors.kernel.backends import counters

            counted = stack.enter_context(counters.count_pairs())
        t0 = time.process_time()
        with timer.phase("rest"):
            result = Trainer(cfg, path_figures=False).run()
        cpu = time.process_time() - t0
    pairs = {k: {"visited": c.visited, "needed": c.needed, "queries": c.queries} for k, c in counted.items()}
    print(json.dumps({"cpu_s": cpu, "phases": dict(timer.seconds), "evaluations": timer.calls["evaluations"],
                      "eval_executions": timer.eval_executions, "loo_kernel_s": kernel["loo_s"], "pairs": pairs,
                      "final_success": [float(x) for x in result.final["success_rate"]],
                      "dense_ns_per_pair": None if args.count else dense_ns_per_pair()}))


def dense_ns_per_pair() -> float | None:
    """The LOO pass's CPU per pair where nothing is pruned (float32 with the Hessian, one Σ⁻¹: the fit's pass), on
    4096 centres and 1024 rows with every weight above the cut: its arithmetic, per-block costs spread over whole
    blocks. None for a tree whose kernels have no loss_sums."""
    import torch
    from aopi_torch.regressors.kernel import backends

    try:
        from aopi_torch.regressors.kernel.index import spatial_layout
        from aopi_torch.regressors.kernel.layout import layout_key
    except ImportError:
        return None
    kern = backends.get("auto")
    if not hasattr(kern, "loss_sums"):
        return None
    g = torch.Generator().manual_seed(0)
    n, m = 4096, 1024
    x, y = torch.rand(1, n, 3, generator=g), torch.randn(1, n, 2, generator=g)
    s = torch.full((1, 1, 3), 1e-3)  # every logit above -0.003: no pair is pruned
    lay = spatial_layout(x, y, torch.tensor([n]), layout_key(s))
    sq = lay.rank.gather(1, torch.arange(m)[None])
    kern.loss_sums(sq, lay.xt, lay.yt, torch.tensor([n]), s)
    reps, t = 5, time.process_time()
    for _ in range(reps):
        kern.loss_sums(sq, lay.xt, lay.yt, torch.tensor([n]), s)
    return (time.process_time() - t) / (reps * m * (n - 1)) * 1e9


def config_for(n: int, args: argparse.Namespace) -> dict[str, Any]:
    """The TrainConfig of ``n`` experiments: the four variants on n / 4 seeds, or FB on n seeds."""
    four = n % 4 == 0
    seeds = list(range(n // 4 if four else n))
    r = args.runs
    runs = {"fb": r, "fb_h": max(1, round(r * 59 / 60)), "m_demo": max(1, round(r * 51 / 60))}
    return {"seeds": seeds, "variants": ["base", "fb", "fb_h", "m_demo"] if four else ["fb"],
            "practice_runs": runs if four else {"fb": r}, "fb_h_demo_runs": max(1, round(r * 23 / 60)),
            "num_test_goals": args.test_goals, "eval_every": args.eval_every}


def measure(tree: str, cfg: dict[str, Any], args: argparse.Namespace, *, count: bool = False) -> dict[str, Any]:
    cmd = [sys.executable, __file__, "--child", "--tree", tree, "--config", json.dumps(cfg), "--core", str(args.core)]
    env = {**os.environ, "PYTHONPATH": tree}
    if count:  # the torch loop: its predictions go through the backend's counters (the engine's give the same bits)
        cmd.append("--count")
        env["AOPI_TORCH_ENGINE"] = "0"
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
    if res.returncode != 0:
        raise SystemExit(f"bench_trainer: the run in {tree} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def floor(timed: dict[str, Any], counted: dict[str, Any]) -> dict[str, float]:
    """The run's exact-pruning arithmetic floor: the pairs whose weight is not zero (both kinds, counted in the
    torch-loop run, the same computation), each at the CPU per visited pair the timed run's LOO pass took."""
    p = counted["pairs"]
    if not p or not p["loo"]["visited"] or not timed.get("loo_kernel_s"):
        raise SystemExit("bench_trainer: the counting run counted no LOO pairs (a tree without counters?)")
    per_pair = timed["loo_kernel_s"] / p["loo"]["visited"]
    needed = p["loo"]["needed"] + p["predict"]["needed"]
    over = lambda k: p[k]["visited"] / p[k]["needed"] if p[k]["needed"] else float("nan")  # noqa: E731
    dense = timed.get("dense_ns_per_pair")
    return {"floor_s": needed * per_pair, "ns_per_pair": per_pair * 1e9, "loo_over": over("loo"),
            "predict_over": over("predict"), "dense_floor_s": None if dense is None else needed * dense * 1e-9,
            "dense_ns": dense}


def baseline_tree(args: argparse.Namespace, tmp: str) -> str:
    if args.baseline_tree is not None:
        return str(Path(args.baseline_tree).resolve())
    where = os.path.join(tmp, f"baseline-{args.baseline}")
    os.makedirs(where)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", args.baseline], capture_output=True, check=False)
    if archive.returncode != 0:
        raise SystemExit(f"bench_trainer: git archive {args.baseline} failed: {archive.stderr.decode()[-500:]}")
    subprocess.run(["tar", "-x", "-C", where], input=archive.stdout, check=True)
    return where


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,10,40", help="experiments per batch, comma-separated (default 1,10,40)")
    ap.add_argument("--runs", type=int, default=12, help="FB's practice runs (default 12; the protocol's 60)")
    ap.add_argument("--test-goals", type=int, default=40, help="test goals (default 40; the protocol's 100)")
    ap.add_argument("--eval-every", type=int, default=4, help="evaluate every so many runs (default 4)")
    ap.add_argument("--baseline", default="7c3df33", help="the commit to compare with (default 7c3df33)")
    ap.add_argument("--baseline-tree", default=None, help="a checkout to compare with instead of --baseline")
    ap.add_argument("--no-baseline", action="store_true", help="this tree only")
    ap.add_argument("--core", type=int, default=0, help="the one CPU core to run on (-1: do not pin)")
    ap.add_argument("--no-floor", action="store_true", help="skip the counting run of the exact-pruning floor")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--count", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--tree", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--config", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args)
        return
    sizes = [int(s) for s in args.sizes.split(",")]
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"load average {load}; core {args.core}; CPU seconds of this process (user + system); "
          f"FB {args.runs} practice runs, {args.test_goals} test goals, evaluated every {args.eval_every}")
    with tempfile.TemporaryDirectory() as tmp:
        base = None if args.no_baseline else baseline_tree(args, tmp)
        label = "baseline" if base is None else (args.baseline if args.baseline_tree is None else base)
        rows = []
        for n in sizes:
            cfg = config_for(n, args)
            # the order alternates between sizes, so neither code always runs first (warm caches, load)
            if base is not None and len(rows) % 2 == 1:
                theirs, ours = measure(base, cfg, args), measure(str(ROOT), cfg, args)
            else:
                ours = measure(str(ROOT), cfg, args)
                theirs = None if base is None else measure(base, cfg, args)
            if not args.no_floor:
                ours["floor"] = floor(ours, measure(str(ROOT), cfg, args, count=True))
            rows.append((n, cfg, ours, theirs))
            what = f"{len(cfg['variants'])} variant(s) × {len(cfg['seeds'])} seed(s)"
            line = f"{n:>3} experiments ({what}): {ours['cpu_s']:.1f} s, {ours['cpu_s'] / n:.2f} s per experiment"
            if theirs is not None:
                line += (f"; {label}: {theirs['cpu_s']:.1f} s, {theirs['cpu_s'] / n:.2f} s per experiment; "
                         f"{theirs['cpu_s'] / ours['cpu_s']:.2f}x less CPU")
                if ours["final_success"] != theirs["final_success"]:
                    line += "  (final success rates DIFFER from the baseline's)"
            print(line, flush=True)
            if "floor" in ours:
                f = ours["floor"]
                print(f"    exact-pruning floor: {f['floor_s']:.1f} CPU s (every needed pair at the LOO pass's "
                      f"{f['ns_per_pair']:.1f} ns per visited pair); the run is {ours['cpu_s'] / f['floor_s']:.1f}x its "
                      f"floor; visited / needed pairs: LOO {f['loo_over']:.2f}, prediction {f['predict_over']:.2f}; "
                      f"LOO pass {ours['loo_kernel_s']:.1f} s", flush=True)
                if f["dense_floor_s"]:
                    print(f"    at the unpruned LOO pass's {f['dense_ns']:.1f} ns per pair (its arithmetic, no per-visit "
                          f"cost): floor {f['dense_floor_s']:.1f} CPU s, the run is {ours['cpu_s'] / f['dense_floor_s']:.1f}x "
                          f"it", flush=True)
    print()
    head = f"{'phase (CPU s)':<22}" + "".join(f"{f'{n} exp':>10}" + ("" if t is None else f"{'base':>9}{'ratio':>7}")
                                              for n, _, _, t in rows)
    print(head)
    for name in (*PHASES, "total"):
        line = f"{name:<22}"
        for _, _, ours, theirs in rows:
            a = ours["cpu_s"] if name == "total" else ours["phases"].get(name, 0.0)
            line += f"{a:>10.2f}"
            if theirs is not None:
                b = theirs["cpu_s"] if name == "total" else theirs["phases"].get(name, 0.0)
                line += f"{b:>9.2f}{b / a if a > 0 else float('nan'):>7.2f}"
        print(line)
    for key, name in (("evaluations", "evaluation calls"), ("eval_executions", "executions evaluated")):
        line = f"{name:<22}"
        for _, _, ours, theirs in rows:
            line += f"{ours[key]:>10}" + ("" if theirs is None else f"{theirs[key]:>9}{'':>7}")
        print(line)
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
