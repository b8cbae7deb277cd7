"""Argument checks shared by the sub-commands: bounded sizes, finite numbers, angles, outputs tried first.

Every check either returns the parsed value or raises ``argparse.ArgumentTypeError`` / ``ValueError`` with
one line; the ``aopi`` parser prints it as ``aopi CMD: error: ...`` and exits with status 2, before any
computation starts.
"""

from __future__ import annotations

import argparse
import math
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["MAX_SEED", "angle", "check_memory", "check_outputs", "count", "finite_float", "seed_value"]

#: seeds are 63-bit (``mix_seeds`` and ``torch.Generator.manual_seed`` take them whole)
MAX_SEED = (1 << 63) - 1


def count(name: str, *, lo: int = 1, hi: int) -> Callable[[str], int]:
    """An argparse type: an integer in ``[lo, hi]`` (``hi`` keeps a typo from asking for terabytes).

    >>> count("--demos", hi=10)("3"), count("--runs", lo=0, hi=10)("0")
    (3, 0)
    >>> count("--demos", hi=10)("1e8")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: --demos takes an integer in [1, 10], got '1e8'
    """

    def parse(text: str) -> int:
        try:
            n = int(text.strip())
        except ValueError:
            n = None
        if n is None or not lo <= n <= hi:
            raise argparse.ArgumentTypeError(f"{name} takes an integer in [{lo}, {hi}], got {text[:40]!r}")
        return n

    parse.__name__ = name  # argparse names the type in its own messages
    return parse


def seed_value(name: str) -> Callable[[str], int]:
    """An argparse type: a seed, an integer in ``[0, 2**63 - 1]``."""
    return count(name, lo=0, hi=MAX_SEED)


def finite_float(name: str, *, lo: float = -math.inf, hi: float = math.inf) -> Callable[[str], float]:
    """An argparse type: a finite number in ``[lo, hi]`` (``nan`` and ``inf`` are refused).

    >>> finite_float("--noise", lo=0.0)("nan")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: --noise takes a finite number in [0.0, inf], got 'nan'
    """

    def parse(text: str) -> float:
        try:
            x = float(text.strip())
        except ValueError:
            x = math.nan
        if not (math.isfinite(x) and lo <= x <= hi):
            raise argparse.ArgumentTypeError(f"{name} takes a finite number in [{lo}, {hi}], got {text[:40]!r}")
        return x

    parse.__name__ = name
    return parse


_ANGLE = re.compile(r"^([+-]?)(?:(\d+(?:\.\d*)?|\.\d+)\*?)?pi(?:/(\d+(?:\.\d*)?))?$")


def angle(text: str) -> float:
    """A number, or a multiple of pi: ``1.57``, ``pi``, ``-pi/2``, ``3pi/4``, ``0.5*pi`` (radians).

    >>> angle("-pi/2") == -math.pi / 2, angle("3pi/4") == 3 * math.pi / 4, angle("0.25")
    (True, True, 0.25)
    """
    t = text.strip().lower()
    m = _ANGLE.match(t)
    if m:
        sign, factor, div = m.groups()
        x = (-1.0 if sign == "-" else 1.0) * float(factor or 1.0) * math.pi / float(div or 1.0)
    else:
        x = float(t)  # ValueError for anything else
    if not math.isfinite(x):
        raise ValueError(f"not a finite number: {text!r}")
    return x


def check_outputs(outputs: list[tuple[str, Any, str]]) -> None:
    """Try every output location before the computation: ``(option, path or None, "file" | "folder")``.
    Raises a one-line ``ValueError`` for the first one that cannot be written."""
    from ..io import check_writable

    for option, path, kind in outputs:
        if path is not None:
            check_writable(path, kind=kind, what=option)


def _physical_memory() -> int | None:
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


#: bytes a rollout keeps per execution and time step (its keys, float32 and bool, with the copies made
#: while it is assembled), a generous round figure
_BYTES_PER_STEP = 512


def check_memory(config: Any, *, default_max_steps: int = 450) -> None:
    """Refuse a configuration whose largest rollout (experiments × goals rolled out at once × time steps)
    cannot fit in this machine's memory, before it is tried (a ``MemoryError`` hours in helps nobody)."""
    total = _physical_memory()
    if total is None:
        return
    steps = config.max_steps or default_max_steps
    goals = max(config.num_test_goals, config.goals_per_round, config.num_demos)
    need = config.num_experiments * goals * steps * _BYTES_PER_STEP
    if need > total:
        raise ValueError(f"{config.num_experiments} experiments × {goals} goals × {steps} steps would need about "
                         f"{need / 2**30:.0f} GiB for one rollout, more than this machine's "
                         f"{total / 2**30:.0f} GiB; use fewer seeds, goals or steps")


def resolved(path: str | None) -> Path | None:
    return None if path is None else Path(path).resolve()
