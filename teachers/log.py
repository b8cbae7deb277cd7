"""The JSONL advice log: every teacher writes what it gives; `RecordedTeacher` replays it.

Line 1 is a header ``{"format": "aopi-advice-log", "version": 1}``; every further line is one advice::

    {"run": 3, "exp": 0, "goal_idx": 2, "start": 40, "stop": 95,
     "operator": 5, "operator_name": "smooth_translational_speed", "param": 1, "param_name": "inc",
     "fingerprint": "9f2c…"}

``fingerprint`` identifies the execution the advice was given on: the first 16 hex digits of the
sha256 of its float32 ``observation``, ``action`` and ``pose`` bytes over its valid steps. Records are
appended and flushed one by one, so a log written by a crashed run is still readable.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from aopi_torch.operators import POSITIONING, Operator

__all__ = ["LOG_FORMAT", "LOG_VERSION", "AdviceLog", "execution_fingerprint", "read_advice_log"]

LOG_FORMAT = "aopi-advice-log"
LOG_VERSION = 1
FINGERPRINT_HEX = 16
RECORD_KEYS = ("run", "exp", "goal_idx", "start", "stop", "operator", "param", "fingerprint")


def execution_fingerprint(rollout: TensorDict, exp: int, goal_idx: int) -> str:
    """Hex fingerprint of execution ``(exp, goal_idx)`` of a rollout ``[E, B, T]``.

    sha256 over the float32 bytes of ``observation``, ``action`` and ``pose`` at its valid steps.

    >>> ro = TensorDict({"observation": torch.zeros(1, 1, 4, 3), "action": torch.zeros(1, 1, 4, 2),
    ...                  "pose": torch.zeros(1, 1, 4, 3), "valid": torch.ones(1, 1, 4, dtype=torch.bool)},
    ...                 batch_size=[1, 1, 4])
    >>> len(execution_fingerprint(ro, 0, 0))
    16
    """
    valid = rollout["valid"][exp, goal_idx].to(torch.bool)
    h = hashlib.sha256()
    for key in ("observation", "action", "pose"):
        x = rollout[key][exp, goal_idx][valid].to(torch.float32).contiguous()
        h.update(key.encode())
        h.update(x.numpy().tobytes())
    return h.hexdigest()[:FINGERPRINT_HEX]


class AdviceLog:
    """Append-only JSONL advice log at ``path`` (header written when the file is new or empty).

    >>> import tempfile, os
    >>> from aopi_torch.f3mrp import make_advice
    >>> ro = TensorDict({"observation": torch.zeros(1, 1, 4, 3), "action": torch.zeros(1, 1, 4, 2),
    ...                  "pose": torch.zeros(1, 1, 4, 3), "valid": torch.ones(1, 1, 4, dtype=torch.bool)},
    ...                 batch_size=[1, 1, 4])
    >>> path = os.path.join(tempfile.mkdtemp(), "advice.jsonl")
    >>> AdviceLog(path).write(ro, make_advice(exp=0, goal_idx=0, operator=5, param=1, start=0, stop=4), run=0)
    >>> [r["param_name"] for r in read_advice_log(path)]
    ['inc']
    """

    def __init__(self, path: str | Path, *, operators: Sequence[Operator] = POSITIONING) -> None:
        self.path = Path(path)
        self.operators = tuple(operators)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.path.exists() or self.path.stat().st_size == 0:
            self._append({"format": LOG_FORMAT, "version": LOG_VERSION})
        else:
            _check_header(self.path)

    def _append(self, record: dict[str, Any]) -> None:
        with self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(record, sort_keys=False) + "\n")
            f.flush()

    def write(self, rollout: TensorDict, advice: TensorDict, *, run: int) -> None:
        """Append one record per advice row (in order), each flushed to disk."""
        prints: dict[tuple[int, int], str] = {}
        cols = {k: advice[k].tolist() for k in ("exp", "goal_idx", "operator", "param", "start", "stop")}
        for i in range(advice.batch_size[0]):  # one JSON line per advice: I/O, not a hot path
            e, b, op, p = cols["exp"][i], cols["goal_idx"][i], cols["operator"][i], cols["param"][i]
            if (e, b) not in prints:
                prints[(e, b)] = execution_fingerprint(rollout, e, b)
            operator = self.operators[op]
            self._append({
                "run": int(run), "exp": e, "goal_idx": b, "start": cols["start"][i], "stop": cols["stop"][i],
                "operator": op, "operator_name": operator.name, "param": p, "param_name": operator.param_name(p),
                "fingerprint": prints[(e, b)],
            })


def _check_header(path: Path) -> None:
    with path.open(encoding="utf-8") as f:
        first = f.readline()
    try:
        header = json.loads(first)
    except json.JSONDecodeError:
        raise ValueError(f"{path}: first line is not a JSON header") from None
    if not isinstance(header, dict) or header.get("format") != LOG_FORMAT:
        raise ValueError(f"{path}: not an {LOG_FORMAT} file (header {first.strip()!r})")
    if header.get("version") != LOG_VERSION:
        raise ValueError(f"{path}: {LOG_FORMAT} version {header.get('version')!r}, expected {LOG_VERSION}")


def read_advice_log(path: str | Path) -> Iterator[dict[str, Any]]:
    """The advice records of a log (header checked, blank lines skipped)."""
    path = Path(path)
    _check_header(path)
    with path.open(encoding="utf-8") as f:
        next(f)
        for lineno, line in enumerate(f, start=2):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                raise ValueError(f"{path}:{lineno}: not valid JSON") from None
            missing = [k for k in RECORD_KEYS if k not in rec]
            if missing:
                raise ValueError(f"{path}:{lineno}: advice record lacks {missing}")
            yield rec
