"""Recorded demonstrations on disk: a small CSV format, read into the rollout form.

Format (version 1). Lines starting with ``#`` are comments; the first comment line is
``# aopi-torch demonstrations v1``. Then a header row and one row per recorded control step::

    # aopi-torch demonstrations v1
    demo,time_s,v_cmd,w_cmd,odom_x,odom_y,odom_theta,goal_x,goal_y,goal_theta
    0,0.0,0.5,0.1,0.0,0.0,0.0,2.0,0.5,0.3
    0,0.0333333,0.52,0.12,0.0001,0.0,0.0,2.0,0.5,0.3
    ...
    0,3.3,,,1.98,0.49,0.31,2.0,0.5,0.3

- ``demo``: integer id of the demonstration (rows of one demonstration are contiguous, in time order);
- ``time_s``: time of the row since the demonstration started [s] (the robot samples at 30 Hz);
- ``v_cmd`` [m/s], ``w_cmd`` [rad/s]: the teleoperation command issued at ``time_s``;
- ``odom_x``, ``odom_y`` [m], ``odom_theta`` [rad]: the robot's odometry at ``time_s`` (before the
  command acts), in the frame where the demonstration started at the origin, heading 0;
- ``goal_*``: the demonstration's target pose, the same on every row of a demonstration;
- the last row of each demonstration holds the final odometry and empty commands.

:func:`load_demonstrations` returns the rollout form of :func:`aopi_torch.envs.rollout` (``[N, T]``):
``observation`` is recomputed from odometry and goal; a recording has no ground truth, so ``pose`` is the
odometry; ``velocity`` is differentiated from odometry; ``reward`` is computed from the odometry pose.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import torch
from aopi_torch.envs.features import positioning_features, wrap_angle
from tensordict import TensorDict, TensorDictBase

__all__ = ["COLUMNS", "FORMAT_LINE", "append_demonstrations", "load_demonstrations", "recorded_form",
           "save_demonstrations"]

FORMAT_LINE = "# aopi-torch demonstrations v1"
COLUMNS = [
    "demo",
    "time_s",
    "v_cmd",
    "w_cmd",
    "odom_x",
    "odom_y",
    "odom_theta",
    "goal_x",
    "goal_y",
    "goal_theta",
]
_HEADING_WEIGHT = 0.5  # as SegwayParams.reward_heading_weight_m_per_rad


def _fmt(x: float) -> str:
    return repr(float(x))  # float32 values round-trip exactly through their float64 repr


def save_demonstrations(rollout: TensorDictBase, path: str | Path) -> None:
    """Write the valid steps of a rollout ``[*batch, T]`` (e.g. from ``Demonstrator.demonstrate``) as CSV;
    demonstrations are numbered in the flattened batch order.

    >>> import tempfile, os
    >>> from aopi_torch.teachers import Demonstrator
    >>> td = Demonstrator(seed=0).demonstrate(torch.tensor([[2.0, 0.0, 0.0]]))
    >>> p = os.path.join(tempfile.mkdtemp(), "demo.csv"); save_demonstrations(td, p)
    >>> bool(torch.equal(load_demonstrations(p)["action"][0], td["action"][0]))
    True
    """
    flat = rollout.reshape(-1, rollout.shape[-1])
    valid = flat.get("valid")
    time_s = flat.get("time_s")
    action = flat.get("action")
    odom = flat.get("odom")
    next_odom = flat.get(("next", "odom"))
    goal = flat.get("goal")
    lengths = valid.sum(-1).tolist()
    dt = float(time_s[0, 1] - time_s[0, 0]) if time_s.shape[-1] > 1 else 1.0 / 30.0
    with open(path, "w", newline="") as f:
        f.write(FORMAT_LINE + "\n")
        w = csv.writer(f)
        w.writerow(COLUMNS)
        for n, length in enumerate(lengths):
            g = [_fmt(x) for x in goal[n, 0].tolist()]
            for t in range(length):
                w.writerow([n, _fmt(time_s[n, t]), *map(_fmt, action[n, t].tolist()),
                            *map(_fmt, odom[n, t].tolist()), *g])  # fmt: skip
            if length > 0:
                end_t = float(time_s[n, length - 1]) + dt
                w.writerow([n, _fmt(end_t), "", "", *map(_fmt, next_odom[n, length - 1].tolist()), *g])


def load_demonstrations(path: str | Path) -> TensorDict:
    """Read a demonstration CSV (format in the module docstring) into a rollout TensorDict ``[N, T]``.

    Raises ``ValueError`` on a file that is not in this format.
    """
    with open(path, newline="") as f:
        first = f.readline().rstrip("\r\n")
        if first != FORMAT_LINE:
            raise ValueError(f"{path}: not an aopi-torch demonstration file (first line {first!r})")
        rows = [r for r in csv.reader(line for line in f if not line.startswith("#"))]
    if not rows or rows[0] != COLUMNS:
        raise ValueError(f"{path}: expected header {','.join(COLUMNS)}")
    demos: dict[int, list[list[str]]] = {}
    for r in rows[1:]:
        if r:
            demos.setdefault(int(r[0]), []).append(r)
    n = len(demos)
    if n == 0:
        raise ValueError(f"{path}: no demonstrations")
    t_max = max(len(d) for d in demos.values()) - 1
    if t_max < 1:
        raise ValueError(f"{path}: a demonstration needs at least one command and a final row")
    # padded arrays; padding repeats the final row (action zero), as rollouts do
    odom = torch.zeros(n, t_max + 1, 3)
    action = torch.zeros(n, t_max, 2)
    time_s = torch.zeros(n, t_max + 1)
    goal = torch.zeros(n, 3)
    lengths = torch.zeros(n, dtype=torch.int64)
    for i, (_, rs) in enumerate(sorted(demos.items())):
        vals = [[float(x) if x != "" else math.nan for x in r[1:]] for r in rs]
        arr = torch.tensor(vals, dtype=torch.float64).to(torch.float32)  # [L+1, 9]
        length = arr.shape[0] - 1
        if length < 1 or not bool(torch.isnan(arr[-1, 1:3]).all()) or bool(torch.isnan(arr[:-1, 1:3]).any()):
            raise ValueError(f"{path}: demonstration {rs[0][0]} must end with one row of empty commands")
        lengths[i] = length
        odom[i, : length + 1] = arr[:, 3:6]
        odom[i, length + 1 :] = arr[-1, 3:6]
        action[i, :length] = arr[:-1, 1:3]
        time_s[i, : length + 1] = arr[:, 0]
        dt = float(arr[1, 0] - arr[0, 0])
        time_s[i, length + 1 :] = arr[-1, 0] + dt * torch.arange(1, t_max - length + 1)
        goal[i] = arr[0, 6:9]
    return _rollout_form(odom, action, time_s, goal, lengths)


def _rollout_form(
    odom: torch.Tensor, action: torch.Tensor, time_s: torch.Tensor, goal: torch.Tensor, lengths: torch.Tensor
) -> TensorDict:
    n, t_max = action.shape[:2]
    g = goal.unsqueeze(1).expand(n, t_max + 1, 3)
    # each demonstration's observations on its own contiguous [L+1, 3] rows: vectorised float32 math may
    # round a tensor's tail differently (1 ulp), so a batched call would make a demonstration's rows depend
    # on the other demonstrations in the file; this way a demonstration loads to the same bits whichever
    # file (or in-memory recording, :func:`recorded_form`) holds it
    obs = torch.empty(n, t_max + 1, 3)
    for i, length in enumerate(lengths.tolist()):  # one call per demonstration: I/O, not a hot path
        own = positioning_features(odom[i, : length + 1].contiguous(), g[i, : length + 1].contiguous())
        obs[i, : length + 1] = own
        obs[i, length + 1 :] = own[-1]
    dt = (time_s[:, 1:] - time_s[:, :-1]).clamp_min(1e-6)
    d = odom[:, 1:] - odom[:, :-1]
    th_mid = odom[:, :-1, 2] + 0.5 * wrap_angle(d[..., 2])
    velocity = torch.stack(
        [(d[..., 0] * torch.cos(th_mid) + d[..., 1] * torch.sin(th_mid)) / dt, wrap_angle(d[..., 2]) / dt], -1
    )
    steps = torch.arange(t_max)
    valid = steps.unsqueeze(0) < lengths.unsqueeze(1)
    err = g[:, 1:] - odom[:, 1:]
    reward = -(torch.hypot(err[..., 0], err[..., 1]) + _HEADING_WEIGHT * wrap_angle(err[..., 2]).abs())
    last = (lengths - 1).unsqueeze(1)
    reward = torch.where(valid, reward, torch.gather(reward, 1, last)).unsqueeze(-1)
    done = (steps.unsqueeze(0) >= last).unsqueeze(-1)
    velocity = velocity * valid.unsqueeze(-1)
    return TensorDict(
        {
            "observation": obs[:, :-1],
            "action": action,
            "pose": odom[:, :-1],
            "odom": odom[:, :-1],
            "goal": g[:, :-1].contiguous(),
            "velocity": velocity,
            "time_s": time_s[:, :-1],
            "reward": reward,
            "done": done,
            "terminated": done.clone(),
            "truncated": torch.zeros_like(done),
            "valid": valid,
            "next": {
                "observation": obs[:, 1:],
                "pose": odom[:, 1:],
                "odom": odom[:, 1:],
                "reward": reward,
                "done": done,
                "terminated": done.clone(),
                "truncated": torch.zeros_like(done),
            },
        },
        batch_size=[n, t_max],
    )


def recorded_form(rollout: TensorDictBase) -> TensorDict:
    """What a demonstration rollout ``[*batch, T]`` becomes once recorded: ``load_demonstrations`` of the file
    :func:`save_demonstrations` writes for it, ``[N, T']`` (``N`` = the flattened batch). A teacher that adds
    this form to D (the F3MRP page does) gets bit for bit the rows a replay of its recording adds.

    >>> from aopi_torch.teachers import Demonstrator
    >>> td = Demonstrator(seed=0).demonstrate(torch.tensor([[2.0, 0.0, 0.0]]))
    >>> bool(torch.equal(recorded_form(td)["action"][0], td["action"][0]))
    True
    """
    import tempfile

    with tempfile.TemporaryDirectory(prefix="aopi-demo-") as tmp:
        path = Path(tmp) / "demo.csv"
        save_demonstrations(rollout, path)
        return load_demonstrations(path)


def append_demonstrations(rollout: TensorDictBase, path: str | Path) -> int:
    """Append the demonstrations of ``rollout [*batch, T]`` to the demonstration file ``path`` (created with
    its header when missing or empty), numbered after the ones already there; flushed and fsynced, so a
    crash loses at most the demonstration being written. Returns the id of the first one appended.
    """
    import os
    import tempfile

    path = Path(path)
    first = 0
    if path.exists() and path.stat().st_size > 0:
        with open(path, newline="") as f:
            if f.readline().rstrip("\r\n") != FORMAT_LINE:
                raise ValueError(f"{path}: not an aopi-torch demonstration file; refusing to append to it")
            ids = [line.split(",", 1)[0] for line in f if line[:1].isdigit()]
        first = int(ids[-1]) + 1 if ids else 0
    with tempfile.TemporaryDirectory(prefix="aopi-demo-") as tmp:
        part = Path(tmp) / "part.csv"
        save_demonstrations(rollout, part)
        lines = part.read_text().splitlines(keepends=True)
    body = []
    for line in lines[2:]:  # after the format line and the column header
        demo, rest = line.split(",", 1)
        body.append(f"{int(demo) + first},{rest}")
    new = first == 0 and not (path.exists() and path.stat().st_size > 0)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", newline="") as f:
        f.write("".join(lines[:2] if new else []) + "".join(body))
        f.flush()
        os.fsync(f.fileno())
    return first
