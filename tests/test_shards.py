"""Seeds sharded over ranks (aopi_torch.shards): the gathered summary is the single-process one.

In-process tests run the ranks as threads over a :class:`ThreadGroup` (the same :class:`ShardGroup` protocol
another launcher would implement); the torchrun tests start 2 gloo processes on this machine.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from aopi_torch.config import TrainConfig
from aopi_torch.reproduce import build_summary, reproduce
from aopi_torch.shards import ShardFailed, merge_results, result_payload, run_sharded, shard_seeds
from aopi_torch.trainer import Trainer

BIN = Path(sys.executable).parent
#: a short protocol: 2 seeds, few practice runs, a small test set, knn (whose runs are bit-identical in any batch)
CLI_ARGS = ["--seeds", "2", "--regressor", "knn", "--practice-runs", "fb=3,fb_h=3,m_demo=2", "--test-goals", "6",
            "--eval-every", "2", "--demos", "3", "--max-steps", "240", "--no-path-figures", "--quiet"]
#: seed 1 stops at its plateau after 2 runs, seed 0 after 7: the two shards have different numbers of evaluations
#: (with the scripted demonstrator and the oracle advisor, the teaching these plateaus were found with)
PLATEAU = {"variants": ["base", "fb"], "practice_runs": {"fb": 10}, "num_demos": 3, "num_test_goals": 6,
           "eval_every": 1, "max_steps": 240, "regressor": "knn", "plateau_patience": 2,
           "protocol": "dense", "demonstrator": "scripted", "advisor": "oracle"}


class ThreadGroup:
    """A :class:`~aopi_torch.shards.ShardGroup` of threads in one process (rank ``rank`` of ``world``)."""

    def __init__(self, rank: int, world: int, shared: dict) -> None:
        self.rank, self.world, self._sh = rank, world, shared

    @staticmethod
    def shared(world: int) -> dict:
        return {"barrier": threading.Barrier(world), "slots": [None] * world, "failed": None, "lock": threading.Lock()}

    def all_gather(self, obj):
        sh = self._sh
        sh["slots"][self.rank] = obj
        sh["barrier"].wait(timeout=120)
        out = list(sh["slots"])
        sh["barrier"].wait(timeout=120)
        return out

    def gather(self, obj):
        out = self.all_gather(obj)
        return out if self.rank == 0 else None

    def abort(self, message):
        with self._sh["lock"]:
            self._sh["failed"] = self._sh["failed"] or f"rank {self.rank}: {message}"

    def check(self):
        if self._sh["failed"]:
            raise ShardFailed(f"stopped: {self._sh['failed']}")


def _run_threads(world: int, fn):
    """``fn(group)`` on ``world`` threads; returns each rank's return value or exception, in rank order."""
    shared = ThreadGroup.shared(world)
    out: list = [None] * world

    def body(r):
        try:
            out[r] = fn(ThreadGroup(r, world, shared))
        except BaseException as err:  # noqa: BLE001 - handed back to the test
            out[r] = err

    threads = [threading.Thread(target=body, args=(r,)) for r in range(world)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not any(t.is_alive() for t in threads), "a rank hung"
    return out


def test_shards_cover_every_seed_once_in_order():
    for n in range(0, 12):
        for world in range(1, 6):
            parts = [shard_seeds(list(range(100, 100 + n)), r, world) for r in range(world)]
            assert sum(parts, []) == list(range(100, 100 + n)), (n, world, parts)
            sizes = [len(p) for p in parts]
            assert max(sizes) - min(sizes) <= 1, (n, world, sizes)
    with pytest.raises(ValueError, match="rank 2 of world size 2"):
        shard_seeds([0, 1], 2, 2)


@pytest.mark.slow  # three threaded protocol runs: ~18 s (CI runs it)
def test_merged_threads_equal_one_batch_even_when_a_shard_stops_early():
    # rank 0 holds seed 1 (plateau after 2 runs: 4 evaluations), rank 1 seed 0 (7 runs: 9 evaluations)
    cfg = TrainConfig(seeds=[1, 0], **PLATEAU)
    single, whole = reproduce(cfg, path_figures=False)
    out = _run_threads(2, lambda g: reproduce(cfg, path_figures=False, group=g))
    (summary0, result0), (summary1, result1) = out
    assert summary1 is None and result1 is None  # rank 1 hands its results to rank 0
    assert json.dumps(summary0) == json.dumps(single)
    # not only the summary: every per-experiment tensor is the one batch's, the short shard's columns aligned
    assert result0.experiments == whole.experiments and result0.curve_mask.shape[1] == 9
    for name in ("curve_run", "curve_mask", "practice_runs", "sizes", "added", "operator_counts", "effort"):
        assert torch.equal(getattr(result0, name), getattr(whole, name)), name
    for key in whole.curve:
        assert torch.equal(result0.curve[key], whole.curve[key]), key
        assert torch.equal(result0.final[key], whole.final[key]), key


def test_merge_refuses_a_dropped_or_duplicated_seed():
    cfg = TrainConfig(seeds=[0, 1], variants=["base"], num_demos=2, num_test_goals=3, regressor="knn", max_steps=90)
    parts = [result_payload(Trainer(TrainConfig(**{**cfg.to_dict(), "seeds": [s]}), path_figures=False).run())
             for s in (0, 1)]
    assert build_summary(merge_results(cfg, parts)) == build_summary(Trainer(cfg, path_figures=False).run())
    with pytest.raises(ValueError, match="no shard holds 1 experiment"):
        merge_results(cfg, parts[:1])
    with pytest.raises(ValueError, match="came from two shards"):
        merge_results(cfg, [parts[0], parts[1], parts[1]])


def test_a_failing_rank_stops_the_others_with_its_error():
    cfg = TrainConfig(seeds=[0, 1], variants=["base"], num_demos=2, num_test_goals=3, regressor="knn", max_steps=90)
    rounds = [0, 0]
    failed = threading.Event()

    def train(local, check):
        if local.seeds == [1]:
            failed.set()
            raise ValueError("disk on fire")
        failed.wait(timeout=60)
        for _ in range(1000):  # rounds of a long run; each ends with the check
            rounds[0] += 1
            check()
        return Trainer(local, path_figures=False).run()

    out = _run_threads(2, lambda g: run_sharded(cfg, g, train))
    assert isinstance(out[1], ValueError) and str(out[1]) == "disk on fire"  # the failing rank: its own error
    assert isinstance(out[0], ShardFailed)
    assert str(out[0]) == "rank 1 failed: ValueError: disk on fire"
    assert rounds[0] == 1  # stopped at its first round, not after its whole run


def test_idle_ranks_take_part_and_change_nothing():
    cfg = TrainConfig(seeds=[4], variants=["base", "fb"], practice_runs={"fb": 1}, num_demos=2, num_test_goals=3,
                      regressor="knn", max_steps=90, eval_every=1)
    single, _ = reproduce(cfg, path_figures=False)
    out = _run_threads(3, lambda g: reproduce(cfg, path_figures=False, group=g))
    assert json.dumps(out[0][0]) == json.dumps(single)
    assert out[1] == (None, None) and out[2] == (None, None)


# ------------------------------------------------------------------------------------ torchrun, gloo


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR",
                                                             "MASTER_PORT")}
    env["OMP_NUM_THREADS"] = "1"
    return env


def _torchrun(args, cwd, timeout=240):
    # --standalone: a rendezvous on a free local port, so parallel test runs never collide
    return subprocess.run(_TORCHRUN + args, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)


_TORCHRUN = [str(BIN / "torchrun"), "--standalone", "--nproc-per-node", "2", "-m", "aopi_torch.cli", "reproduce"]


def _single(args, cwd, timeout=240):
    return subprocess.run([str(BIN / "aopi"), "reproduce", *args], cwd=cwd, env=_env(), capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow  # two torchrun processes and a single-process run: ~25 s (the shard protocol's tests above stay in the default run)
def test_torchrun_two_gloo_ranks_write_the_single_process_summary_byte_for_byte(tmp_path):
    one = _single([*CLI_ARGS, "--out", "one", "--logdir", "tb_one"], tmp_path)
    assert one.returncode == 0, one.stderr[-2000:]
    two = _torchrun([*CLI_ARGS, "--out", "two", "--logdir", "tb_two"], tmp_path)
    assert two.returncode == 0, (two.stdout + two.stderr)[-3000:]
    a, b = (tmp_path / "one" / "summary.json").read_bytes(), (tmp_path / "two" / "summary.json").read_bytes()
    assert a == b
    assert sorted(json.loads(b)["seeds"]) == [0, 1]
    # TensorBoard: every experiment's run, from both ranks, under the single-process names
    names = sorted(p.name for p in (tmp_path / "tb_one").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "tb_two").iterdir()) and len(names) == 8
    assert all(any((tmp_path / "tb_two" / n).iterdir()) for n in names)
    assert "rank 1/2" in two.stderr and "8 experiments (2 seeds × 4 policies)" in two.stdout


@pytest.mark.slow  # two torchrun processes: ~11 s
def test_torchrun_a_failing_rank_stops_both_with_its_error(tmp_path):
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "rank-1").write_text("a file where rank 1's checkpoint folder goes\n")
    runs = ["--practice-runs", "40"]
    res = _torchrun([*CLI_ARGS, *runs, "--out", "out", "--no-tensorboard", "--checkpoint", "ckpt"], tmp_path)
    text = res.stdout + res.stderr
    assert res.returncode != 0
    assert "aopi reproduce (rank 0/2): error: rank 1 failed: FileExistsError" in text, text[-3000:]
    assert not (tmp_path / "out" / "summary.json").exists()


def _rank_pid(parent: int, rank: int) -> int | None:
    """The pid of torchrun worker ``rank`` (a child of ``parent`` whose environment says RANK=rank)."""
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            envb = Path(f"/proc/{pid}/environ").read_bytes()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == parent and f"RANK={rank}".encode() in envb.split(b"\0"):
            return int(pid)
    return None


@pytest.mark.slow  # three protocol runs, one of them killed: ~1 min on an idle 2-core machine
def test_torchrun_resume_after_one_rank_is_killed_continues_all(tmp_path):
    runs = ["--practice-runs", "fb=10,fb_h=10,m_demo=8", "--eval-every", "4"]
    args = [*CLI_ARGS, *runs, "--no-tensorboard", "--checkpoint", "ckpt"]
    one = _single([*args[:-2], "--out", "one"], tmp_path)
    assert one.returncode == 0, one.stderr[-2000:]
    proc = subprocess.Popen(_TORCHRUN + [*args, "--out", "two"], cwd=tmp_path, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        latest = tmp_path / "ckpt" / "rank-1" / "LATEST"
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and proc.poll() is None:
            if latest.is_file() and latest.read_text().strip() >= "round-000001":
                break
            time.sleep(0.05)
        pid = _rank_pid(proc.pid, 1)
        assert pid is not None and proc.poll() is None, "the run ended before rank 1 could be killed"
        os.kill(pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode != 0
    assert not (tmp_path / "two" / "summary.json").exists()
    again = _torchrun([*args, "--out", "two", "--resume"], tmp_path)
    assert again.returncode == 0, (again.stdout + again.stderr)[-3000:]
    assert "(rank 1): resuming from ckpt/rank-1 after practice run" in again.stderr
    assert "aopi reproduce (rank 1/2): 4 experiments in" in again.stderr
    assert "(resumed after practice run" in again.stderr  # rank 1's trainer restored its checkpoint
    assert (tmp_path / "one" / "summary.json").read_bytes() == (tmp_path / "two" / "summary.json").read_bytes()
