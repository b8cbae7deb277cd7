"""The kernel regressor's on-disk caches are checked before they are loaded: a cut or foreign native
library is rebuilt (or skipped) and never mapped, a numba kernel with a damaged cache file is compiled anew."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from aopi_torch.regressors.kernel.backends import native as native


@pytest.fixture(scope="module")
def built():
    lib = native.library()
    if lib is None:
        pytest.skip("no native kernel on this machine")
    return Path(lib._name)


def _cache(tmp_path: Path, built: Path) -> Path:
    d = tmp_path / "cache"
    d.mkdir()
    return d / built.name


def test_a_cut_library_in_the_cache_is_never_loaded(built, tmp_path):
    target = _cache(tmp_path, built)
    target.write_bytes(built.read_bytes()[: len(built.read_bytes()) // 3])  # a build cut short (disk full, kill)
    code = "from aopi_torch.regressors.kernel.backends import native as k; print('LIB', k.library() is not None)"
    env = {**os.environ, "AOPI_TORCH_CACHE": str(target.parent), "CXX": "/bin/false"}  # and it cannot be rebuilt
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode != -signal.SIGBUS, "the cut library was mapped: bus error"
    assert proc.returncode == 0 and "LIB False" in proc.stdout, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr


def test_a_cut_or_foreign_library_is_rebuilt(built, tmp_path, monkeypatch):
    target = _cache(tmp_path, built)
    builds = []

    def build(out, isa="native"):
        builds.append(out)
        shutil.copy2(built, out)
        return True

    monkeypatch.setattr(native, "_build", build)
    foreign = Path(shutil.which("true") or "/bin/true")
    for damaged in (built.read_bytes()[:1000], foreign.read_bytes()):
        target.unlink(missing_ok=True)  # a new file (the loaded one stays mapped as it is)
        target.write_bytes(damaged)
        lib = native._load_verified(target, native.isa_level())
        assert lib is not None and target.read_bytes() == built.read_bytes()
        assert (target.parent / (target.name + ".sha256")).read_text().split()[0] == \
            __import__("hashlib").sha256(built.read_bytes()).hexdigest()
    assert len(builds) == 2
    assert native._load_verified(target, native.isa_level()) is not None and len(builds) == 2  # verified: loaded, not rebuilt


def test_a_foreign_library_with_a_forged_stamp_is_skipped_in_one_warning(built, tmp_path, caplog):
    import hashlib

    target = _cache(tmp_path, built)
    libm = next((p for p in ("/lib/x86_64-linux-gnu/libm.so.6", "/usr/lib/x86_64-linux-gnu/libm.so.6",
                             "/lib64/libm.so.6") if Path(p).is_file()), None)
    if libm is None:
        pytest.skip("no libm to play the foreign library")
    shutil.copy2(libm, target)
    (target.parent / (target.name + ".sha256")).write_text(hashlib.sha256(target.read_bytes()).hexdigest())
    assert native._load_verified(target, native.isa_level()) is None
    assert "native kernel unavailable" in caplog.text and "\n" not in caplog.text.strip()


def test_a_damaged_numba_cache_is_removed_before_use(tmp_path):
    code = """
import sys
from pathlib import Path
sys.modules.pop("aopi_torch.regressors.kernel.backends.numba_jit", None)
import numba
# garbage where numba keeps the kernels' cache index and data, then a fresh import of the module
from aopi_torch.regressors.kernel.backends import numba_jit as m
files = []
for disp in vars(m).values():
    cf = getattr(getattr(disp, "_cache", None), "_cache_file", None)
    if cf is not None:
        Path(cf._index_path).parent.mkdir(parents=True, exist_ok=True)
        Path(cf._index_path).write_bytes(b"\\x80\\x04garbage")
        files.append(cf._index_path)
print("FILES", len(files))
m._verify_cache()
print("LEFT", sum(Path(f).exists() for f in files))
"""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    n = int(proc.stdout.split("FILES ")[1].split()[0])
    assert n >= 2 and "LEFT 0" in proc.stdout, proc.stdout
    assert "numba cache of the kernel regressor is damaged" in proc.stderr


_NUMBA_FIT = """
import hashlib, json, os, sys
from pathlib import Path
import torch
from numba.core.caching import _CacheLocator
from aopi_torch.regressors.kernel import KernelRegressor
from aopi_torch.regressors.kernel.backends import numba_jit as m
from aopi_torch.regressors.synthetic import positioning_like_data
index = [d._cache._cache_file._index_path for d in vars(m).values() if hasattr(getattr(d, "_cache", None), "_cache_file")]
print("DIR", json.dumps([str(Path(index[0]).parent), _CacheLocator.get_suitable_cache_subpath(m.__file__)]))
obs, act = positioning_like_data(40, generator=torch.Generator().manual_seed(0))
reg = KernelRegressor(backend="numba", max_iter=3, num_threads=1)
reg.fit(obs, act)
bits = reg.log_inv_bandwidth.detach().numpy().tobytes() + reg.predict(obs[:8]).detach().numpy().tobytes()
print("BITS", hashlib.sha256(bits).hexdigest())
"""


def _numba_fit(env: dict[str, str]) -> tuple[str, list[str], subprocess.CompletedProcess[str]]:
    proc = subprocess.run([sys.executable, "-c", _NUMBA_FIT], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    where = json.loads(proc.stdout.split("DIR ", 1)[1].splitlines()[0])
    return proc.stdout.split("BITS ")[1].split()[0], where, proc


@pytest.mark.slow  # fresh numba compiles in child processes: ~11 s (CI runs it)
def test_a_numba_cache_with_damaged_index_and_data_files_still_fits_the_same_bits(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["AOPI_TORCH_NATIVE"] = "0"
    if "NUMBA_CACHE_DIR" in os.environ:  # the run's own cache, warm when other tests compiled the kernels
        env["NUMBA_CACHE_DIR"] = os.environ["NUMBA_CACHE_DIR"]
    clean, (cache_dir, subpath), _ = _numba_fit(env)
    # a copy of that clean cache, then one kernel's index and another kernel's data files garbled
    damaged = tmp_path / "numba" / subpath
    damaged.mkdir(parents=True)
    for f in Path(cache_dir).glob("numba_jit.*"):
        shutil.copy2(f, damaged / f.name)
    index = sorted(damaged.glob("numba_jit._sum_tasks-*.nbi"))
    data = sorted(damaged.glob("numba_jit._boxes-*.nbc"))
    assert index and data, sorted(p.name for p in damaged.iterdir())
    for f in index:  # (a cache that lived through edits of the module may hold stale indexes too)
        f.write_bytes(b"\x80\x04garbage")
    for f in data:
        f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])
    kept = {f.name: f.read_bytes() for f in damaged.glob("numba_jit._predict_kernel-*")}
    again, _, proc = _numba_fit({**env, "NUMBA_CACHE_DIR": str(tmp_path / "numba")})
    assert again == clean
    damaged_kernels = re.search(r"numba cache of the kernel regressor is damaged \((\d+) of ", proc.stderr)
    assert damaged_kernels and int(damaged_kernels.group(1)) >= 2 and "Traceback" not in proc.stderr, proc.stderr
    assert any(f.read_bytes() != b"\x80\x04garbage" for f in index)  # compiled and cached anew
    assert kept and {f.name: f.read_bytes() for f in damaged.glob("numba_jit._predict_kernel-*")} == kept
