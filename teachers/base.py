"""The `Teacher` protocol: a teacher demonstrates and advises, batched over executions."""

from __future__ import annotations

import inspect
from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDict

__all__ = ["Teacher", "demonstrate_with_keys"]


@runtime_checkable
class Teacher(Protocol):
    """What the trainer asks of a teacher (scripted, recorded-human, live human).

    - ``advise(rollout [E, B, T], *, run) -> Advice [K]``: advice-operators over segments of the
      executions of practice run ``run``; executions the teacher leaves alone get no row (K may be 0).
      A teacher that holds a ``log`` (an ``AdviceLog``) writes every advice it gives to it.
    - ``demonstrate(goals [E, B, 3]) -> rollout [E, B, T]``: teleoperated demonstrations to those
      goals, with the keys of ``aopi_torch.envs.rollout`` (used by the M-Demo variant). A teacher whose
      ``demonstrate`` also takes ``noise_keys`` (int64, one per leading row, e.g. per seed) draws each
      row's randomness from its own counter-based stream, so the trainer's per-seed results do not
      depend on the other seeds in the batch (see :func:`demonstrate_with_keys`).

    >>> from aopi_torch.teachers import RecordedTeacher
    >>> issubclass(RecordedTeacher, Teacher)
    True
    """

    def advise(self, rollout: TensorDict, *, run: int) -> TensorDict: ...

    def demonstrate(self, goals: torch.Tensor) -> TensorDict: ...


def demonstrate_with_keys(teacher: object, goals: torch.Tensor, noise_keys: torch.Tensor | None) -> TensorDict:
    """``teacher.demonstrate(goals, noise_keys=noise_keys)`` when it takes ``noise_keys``, else
    ``teacher.demonstrate(goals)`` (a teacher without per-row streams: its own randomness)."""
    fn = teacher.demonstrate  # type: ignore[attr-defined]
    if noise_keys is not None:
        try:
            params = inspect.signature(fn).parameters
        except (TypeError, ValueError):
            params = {}
        takes = "noise_keys" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())
        if takes:
            return fn(goals, noise_keys=noise_keys)
    return fn(goals)
