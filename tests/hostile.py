"""Helpers of the hostile-input tests: run the CLI and read its one-line error, re-sign a damaged policy
folder, hash a folder to show it is intact, run a command in a child process with a file-size limit (a
real ``write`` failing mid-file, as on a full disk)."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from aopi_torch.cli import main
from aopi_torch.io import sha256_file

SMALL = ["--demos", "3", "--test-goals", "5", "--eval-every", "2", "--regressor", "knn", "--max-steps", "240",
         "--quiet", "--no-path-figures", "--no-tensorboard"]


def cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``aopi ARGV`` in this process: ``(exit status, stderr)``; a parser error's SystemExit is its status."""
    capsys.readouterr()
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


def one_line_error(code: int, err: str, *needles: str) -> str:
    """Assert exit status 2 and exactly one stderr line ``aopi …: error: …`` holding every needle."""
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("aopi: warning:")]
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith("aopi") and ": error: " in lines[0] and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def folder_digest(path: Path) -> dict[str, str]:
    """Every file under ``path`` (relative name -> sha256), to show a folder is byte for byte intact."""
    return {str(p.relative_to(path)): sha256_file(p) for p in sorted(path.rglob("*")) if p.is_file()}


def resign(policy: Path) -> None:
    """Rewrite ``policy.json`` to match the files as they are now: a damaged file then reaches the
    content checks behind the checksum."""
    manifest = json.loads((policy / "policy.json").read_text())
    manifest["files"] = {name: sha256_file(policy / name) for name in manifest["files"]}
    (policy / "policy.json").write_text(json.dumps(manifest))


def run_limited(argv: list[str], *, max_file_bytes: int, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``python -m aopi_torch.cli ARGV`` in a child whose files cannot grow past ``max_file_bytes``
    (RLIMIT_FSIZE, SIGXFSZ ignored): every write past it fails with EFBIG, as writes on a full disk fail."""
    code = ("import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
            f"resource.setrlimit(resource.RLIMIT_FSIZE, ({max_file_bytes}, {max_file_bytes})); "
            "from aopi_torch.cli import main; sys.exit(main(sys.argv[1:]))")
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    return subprocess.run([sys.executable, "-c", code, *map(str, argv)], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=300)


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()
