"""Goal sets of the positioning task: practice and test goals ``(x_g, y_g, θ_g)``.

Goals are drawn uniformly within per-coordinate bounds, by default :data:`DEFAULT_GOAL_BOUNDS`
(the bounds the scripted demonstrations are drawn in), or the bounds of a demonstration set
(:func:`bounds_from_rollout`), as in section 3.1.2 of the source: "a practice set consisting of
(x_g, y_g, θ_g) goals, drawn uniformly within the bounds of the demonstration dataset".

Coordinates are in the robot's odometry frame: the robot starts at the origin, heading 0 (+x).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

__all__ = [
    "COMPACT_GOAL_BOUNDS",
    "DEFAULT_GOAL_BOUNDS",
    "GoalSet",
    "GoalSetExhausted",
    "bounds_from_rollout",
    "practice_and_test_sets",
    "sample_goals",
]

#: Default goal bounds ``[3, 2]`` (rows x, y, θ; columns low, high): goals 1-6 m ahead, up to 3 m to
#: either side, target headings within ±90° — a positioning task of "a few metres" reached with
#: smoothly coupled turning (section 3.1.1, Fig. 3): the goal lies ahead and the robot never has to
#: turn around. The source states no workspace. In the smaller :data:`COMPACT_GOAL_BOUNDS` the policy
#: derived from 9 simulated demonstrations already succeeds on ~83 % of test goals (the source's
#: Base: 32 %), leaving little for feedback to improve; in these bounds it succeeds on ~55 %. The
#: price: a demonstration takes ~6 s (~180 points at 30 Hz, ~1650 for 9) where the source's took
#: ~3.3 s (900 points for 9).
DEFAULT_GOAL_BOUNDS = torch.tensor([[1.0, 6.0], [-3.0, 3.0], [-math.pi / 2, math.pi / 2]])
#: The smaller workspace of earlier releases (1-3.5 m ahead, ±1.5 m to the side): ~130-point
#: demonstrations, a strong Base policy (~83 %). ``TrainConfig(goal_bounds=COMPACT_GOAL_BOUNDS.tolist())``.
COMPACT_GOAL_BOUNDS = torch.tensor([[1.0, 3.5], [-1.5, 1.5], [-math.pi / 2, math.pi / 2]])


class GoalSetExhausted(RuntimeError):
    """Raised when :meth:`GoalSet.draw` is asked for more goals than remain."""


def _check_bounds(bounds: torch.Tensor) -> torch.Tensor:
    bounds = torch.as_tensor(bounds, dtype=torch.float32)
    if bounds.shape != (3, 2) or not bool((bounds[:, 0] <= bounds[:, 1]).all()):
        raise ValueError(f"goal bounds must be [3, 2] (low <= high per row), got {tuple(bounds.shape)}")
    return bounds


def sample_goals(
    shape: tuple[int, ...] | list[int] | torch.Size,
    *,
    bounds: torch.Tensor = DEFAULT_GOAL_BOUNDS,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Goals drawn uniformly within ``bounds`` ``[3, 2]``. Returns ``[*shape, 3]``.

    >>> g = sample_goals((4,), generator=torch.Generator().manual_seed(0))
    >>> g.shape, bool((g[:, 0] >= 1.0).all())
    (torch.Size([4, 3]), True)
    """
    bounds = _check_bounds(bounds)
    u = torch.rand((*shape, 3), generator=generator)
    return bounds[:, 0] + u * (bounds[:, 1] - bounds[:, 0])


def bounds_from_rollout(rollout: TensorDictBase) -> torch.Tensor:
    """Per-coordinate bounds ``[3, 2]`` of the goals of a (demonstration) rollout ``[*batch, T]``.

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"goal": torch.tensor([[[1.0, -1.0, 0.5]], [[2.0, 1.0, -0.5]]])}, [2, 1])
    >>> bounds_from_rollout(td).tolist()
    [[1.0, 2.0], [-1.0, 1.0], [-0.5, 0.5]]
    """
    goals = rollout.get("goal").reshape(-1, 3)
    return torch.stack([goals.min(0).values, goals.max(0).values], dim=-1)


class GoalSet:
    """A fixed set of goals handed out without replacement, in a seeded random order.

    goals: ``[n, 3]`` (one set, shared by all experiments) or ``[E, n, 3]`` (one set per experiment).
    With ``num_experiments=E`` a shared set is handed to each experiment in its own random order, so
    :meth:`draw` returns ``[E, k, 3]``; otherwise ``[k, 3]``.

    >>> gs = GoalSet.uniform(10, seed=0, num_experiments=2)
    >>> gs.draw(3).shape, gs.remaining
    (torch.Size([2, 3, 3]), 7)
    """

    def __init__(
        self,
        goals: torch.Tensor,
        *,
        num_experiments: int | None = None,
        shuffle: bool = True,
        seed: int | None = None,
    ) -> None:
        goals = torch.as_tensor(goals, dtype=torch.float32)
        if goals.ndim not in (2, 3) or goals.shape[-1] != 3:
            raise ValueError(f"goals must be [n, 3] or [E, n, 3], got {tuple(goals.shape)}")
        self._batched = goals.ndim == 3 or num_experiments is not None
        if goals.ndim == 2 and num_experiments is not None:
            goals = goals.expand(num_experiments, *goals.shape)
        elif goals.ndim == 3 and num_experiments is not None and goals.shape[0] != num_experiments:
            raise ValueError(f"goals have E={goals.shape[0]}, num_experiments={num_experiments}")
        self.goals = goals if goals.ndim == 3 else goals.unsqueeze(0)  # [E', n, 3]
        e, n = self.goals.shape[:2]
        gen = torch.Generator()
        gen.manual_seed(seed) if seed is not None else gen.seed()
        if shuffle:
            self.order = torch.argsort(torch.rand(e, n, generator=gen), dim=-1)  # [E', n]
        else:
            self.order = torch.arange(n).expand(e, n)
        self._next = 0

    @classmethod
    def uniform(
        cls,
        n: int,
        *,
        bounds: torch.Tensor = DEFAULT_GOAL_BOUNDS,
        seed: int | None = None,
        num_experiments: int | None = None,
        shared: bool = True,
    ) -> GoalSet:
        """``n`` goals drawn uniformly within ``bounds``; with ``shared=False`` and ``num_experiments=E``
        each experiment gets its own independently drawn set.

        >>> GoalSet.uniform(5, seed=1).draw(5).shape
        torch.Size([5, 3])
        """
        gen = torch.Generator()
        gen.manual_seed(seed) if seed is not None else gen.seed()
        shape = (n,) if shared or num_experiments is None else (num_experiments, n)
        goals = sample_goals(shape, bounds=bounds, generator=gen)
        order_seed = int(torch.randint(0, 2**62, (), generator=gen))
        return cls(goals, num_experiments=num_experiments, seed=order_seed)

    def __len__(self) -> int:
        return self.goals.shape[1]

    @property
    def remaining(self) -> int:
        """Number of goals not handed out yet."""
        return len(self) - self._next

    def draw(self, k: int = 1) -> torch.Tensor:
        """The next ``k`` goals: ``[k, 3]`` or ``[E, k, 3]``; raises :class:`GoalSetExhausted`."""
        if k > self.remaining:
            raise GoalSetExhausted(f"asked for {k} goals, {self.remaining} of {len(self)} remain")
        idx = self.order[:, self._next : self._next + k]  # [E', k]
        self._next += k
        out = torch.gather(self.goals, 1, idx.unsqueeze(-1).expand(*idx.shape, 3))
        return out if self._batched else out[0]

    def all(self) -> torch.Tensor:
        """Every goal in set order (for test-set evaluation): ``[n, 3]`` or ``[E, n, 3]``."""
        return self.goals if self._batched else self.goals[0]

    def reset(self) -> None:
        """Hand out the goals again from the start of the same order."""
        self._next = 0


def practice_and_test_sets(
    n_practice: int,
    n_test: int,
    *,
    bounds: torch.Tensor = DEFAULT_GOAL_BOUNDS,
    seed: int = 0,
    num_experiments: int | None = None,
) -> tuple[GoalSet, GoalSet]:
    """Independent practice and test sets within the same bounds (the test set is shared by all
    experiments and unshuffled; the practice set is handed to each experiment in its own order).

    >>> practice, test = practice_and_test_sets(20, 10, seed=0, num_experiments=3)
    >>> practice.draw(2).shape, test.all().shape
    (torch.Size([3, 2, 3]), torch.Size([10, 3]))
    """
    gen = torch.Generator().manual_seed(seed)
    s1, s2 = (int(s) for s in torch.randint(0, 2**62, (2,), generator=gen))
    practice = GoalSet.uniform(n_practice, bounds=bounds, seed=s1, num_experiments=num_experiments)
    test_goals = sample_goals((n_test,), bounds=bounds, generator=torch.Generator().manual_seed(s2))
    return practice, GoalSet(test_goals, shuffle=False)
