"""The `Teacher` protocol: a teacher demonstrates and advises, batched over executions."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from tensordict import TensorDict

__all__ = ["Teacher"]


@runtime_checkable
class Teacher(Protocol):
    """What the trainer asks of a teacher (scripted, recorded-human, live human).

    - ``advise(rollout [E, B, T], *, run) -> Advice [K]``: advice-operators over segments of the
      executions of practice run ``run``; executions the teacher leaves alone get no row (K may be 0).
      A teacher that holds a ``log`` (an ``AdviceLog``) writes every advice it gives to it.
    - ``demonstrate(goals [E, B, 3]) -> rollout [E, B, T]``: teleoperated demonstrations to those
      goals, with the keys of ``aopi_torch.envs.rollout`` (used by the M-Demo variant).

    >>> from aopi_torch.teachers import RecordedTeacher
    >>> issubclass(RecordedTeacher, Teacher)
    True
    """

    def advise(self, rollout: TensorDict, *, run: int) -> TensorDict: ...

    def demonstrate(self, goals: torch.Tensor) -> TensorDict: ...
