"""NumPy reference versions of the Segway dynamics, for benchmarks and cross-checks.

Two ways a user without this package would write the same model (:func:`aopi_torch.envs.segway_step`):

- :class:`SegwayNumpyEnv`: one robot, plain Python floats and :mod:`math`, a ``gymnasium.Env``
  (wrap many in ``gymnasium.vector.SyncVectorEnv``);
- :class:`SegwayNumpyBatch`: a hand-batched version over NumPy arrays ``[B, ...]``.

Both follow the torch model equation for equation (rate limit, lag, non-minimum-phase output, noise,
odometry gains and slip, midpoint integration, positioning features, stop / time-limit logic); with
the noise switched off they reproduce it to float precision (``tests/test_env.py``).
"""

from __future__ import annotations

import math

import numpy as np

from .goals import DEFAULT_GOAL_BOUNDS
from .segway import DEFAULT_PARAMS, SegwayConstants, SegwayParams

__all__ = ["SegwayNumpyBatch", "SegwayNumpyEnv", "wrap_angle_np"]

_TWO_PI = 2 * math.pi


def wrap_angle_np(a: np.ndarray) -> np.ndarray:
    """Wrap to (-π, π], as :func:`aopi_torch.envs.wrap_angle`."""
    w = np.remainder(a + math.pi, _TWO_PI) - math.pi
    return np.where(w <= -math.pi, w + _TWO_PI, w)


def _wrap(a: float) -> float:
    w = (a + math.pi) % _TWO_PI - math.pi
    return w + _TWO_PI if w <= -math.pi else w


class _Consts:
    """Plain-float constants from :class:`SegwayConstants`."""

    def __init__(self, p: SegwayParams) -> None:
        c = SegwayConstants.from_params(p)
        self.p = p
        self.dt = c.dt_s
        self.low, self.high = c.act_low.numpy(), c.act_high.numpy()
        self.rate = c.rate.numpy()
        self.lag, self.nmp = c.lag.numpy(), c.nmp.numpy()
        self.noise0, self.noise1 = c.noise0.numpy(), c.noise1.numpy()
        self.slip_var_t = c.slip_var_t.numpy()
        self.stop = c.stop_thresh.numpy()
        self.moving, self.stopped_steps, self.hw = c.moving_speed_mps, c.stopped_steps, c.heading_weight


def _odom_gain(p: SegwayParams, n: np.ndarray) -> np.ndarray:
    """[..., 2, 2] from [..., 3] standard normals (left, right wheel diameters; wheelbase)."""
    gl = 1.0 / (1.0 + p.wheel_diameter_error_std * n[..., 0])
    gr = 1.0 / (1.0 + p.wheel_diameter_error_std * n[..., 1])
    lt = p.wheel_separation_m * (1.0 + p.wheelbase_error_std * n[..., 2])
    l0 = p.wheel_separation_m
    mean, half = (gl + gr) / 2, (gr - gl) / 2
    return np.stack([np.stack([mean, half * lt / 2], -1), np.stack([2 * half / l0, mean * lt / l0], -1)], -2)


try:  # gymnasium is a test dependency; the batched version does not need it
    import gymnasium as gym

    _GymBase = gym.Env
except ImportError:  # pragma: no cover
    gym = None
    _GymBase = object


class SegwayNumpyEnv(_GymBase):
    """One Segway robot in plain Python floats, a ``gymnasium.Env``; observation (3,), action (2,).

    >>> env = SegwayNumpyEnv(seed=0)
    >>> obs, _ = env.reset(seed=0)
    >>> obs.shape
    (3,)
    """

    def __init__(
        self, *, params: SegwayParams = DEFAULT_PARAMS, max_steps: int = 450, seed: int | None = None
    ):
        self.c = _Consts(params)
        self.max_steps = max_steps
        self.rng = np.random.default_rng(seed)
        bounds = DEFAULT_GOAL_BOUNDS.numpy()
        self.goal_low, self.goal_high = bounds[:, 0], bounds[:, 1]
        if gym is not None:
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
            self.action_space = gym.spaces.Box(self.c.low, self.c.high, (2,), np.float32)

    def _obs(self) -> np.ndarray:
        x, y, th = self.odom
        gx, gy, gth = self.goal
        dx, dy = gx - x, gy - y
        return np.array([dx * dx + dy * dy, _wrap(math.atan2(dy, dx) - th), _wrap(gth - th)], np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        p = self.c.p
        if options is not None and "goal" in options:
            self.goal = [float(g) for g in options["goal"]]
        else:
            self.goal = [float(g) for g in self.rng.uniform(self.goal_low, self.goal_high)]
        n = self.rng.standard_normal(6)
        std = (p.start_pos_std_m, p.start_pos_std_m, p.start_heading_std_rad)
        self.pose = [float(n[i] * std[i]) for i in range(3)]
        self.odom = [0.0, 0.0, 0.0]
        self.gain = _odom_gain(p, n[3:]).tolist()
        self.ref = [0.0, 0.0]
        self.body = [0.0, 0.0]
        self.still, self.moved, self.steps = 0.0, False, 0
        return self._obs(), {}

    def step(self, action):
        c = self.c
        n = self.rng.standard_normal(4)
        vel = [0.0, 0.0]
        for i in range(2):
            a = min(max(float(action[i]), float(c.low[i])), float(c.high[i]))
            rate = float(c.rate[i])
            ref = self.ref[i] + min(max(a - self.ref[i], -rate), rate)
            body = self.body[i] + float(c.lag[i]) * (ref - self.body[i])
            v = body + float(c.nmp[i]) * (ref - body)
            vel[i] = v + n[i] * (float(c.noise0[i]) + float(c.noise1[i]) * abs(ref))
            self.ref[i], self.body[i] = ref, body
        v, w = vel
        g = self.gain
        s = c.slip_var_t
        vo = g[0][0] * v + g[0][1] * w + n[2] * math.sqrt(abs(v) * s[0, 0] + abs(w) * s[1, 0])
        wo = g[1][0] * v + g[1][1] * w + n[3] * math.sqrt(abs(v) * s[0, 1] + abs(w) * s[1, 1])
        dt = c.dt
        for pose, (sv, sw) in ((self.pose, (v, w)), (self.odom, (vo, wo))):
            mid = pose[2] + 0.5 * dt * sw
            pose[0] += sv * dt * math.cos(mid)
            pose[1] += sv * dt * math.sin(mid)
            pose[2] = _wrap(pose[2] + sw * dt)
        self.still = self.still + 1.0 if (abs(v) < c.stop[0] and abs(w) < c.stop[1]) else 0.0
        self.moved = self.moved or abs(v) > c.moving
        self.steps += 1
        terminated = self.moved and self.still >= c.stopped_steps
        truncated = self.steps >= self.max_steps
        ex, ey = self.goal[0] - self.pose[0], self.goal[1] - self.pose[1]
        reward = -(math.hypot(ex, ey) + c.hw * abs(_wrap(self.goal[2] - self.pose[2])))
        return self._obs(), reward, terminated, truncated, {}


class SegwayNumpyBatch:
    """The Segway model hand-batched over NumPy arrays ``[B, ...]`` (float32).

    >>> sim = SegwayNumpyBatch(4, seed=0)
    >>> obs = sim.reset(np.tile(np.float32([2.0, 0.0, 0.0]), (4, 1)))
    >>> obs, reward, terminated, truncated = sim.step(np.zeros((4, 2), np.float32))
    >>> obs.shape, reward.shape
    ((4, 3), (4,))
    """

    def __init__(self, batch: int, *, params: SegwayParams = DEFAULT_PARAMS, max_steps: int = 450, seed=None):
        self.c = _Consts(params)
        self.batch = batch
        self.max_steps = max_steps
        self.rng = np.random.default_rng(seed)

    def reset(self, goal: np.ndarray) -> np.ndarray:
        p, b = self.c.p, self.batch
        n = self.rng.standard_normal((b, 6), dtype=np.float32)
        std = np.float32([p.start_pos_std_m, p.start_pos_std_m, p.start_heading_std_rad])
        self.poses = np.zeros((b, 2, 3), np.float32)
        self.poses[:, 0] = n[:, :3] * std
        self.gain = _odom_gain(p, n[:, 3:]).astype(np.float32)
        self.ref = np.zeros((b, 2), np.float32)
        self.body = np.zeros((b, 2), np.float32)
        self.still = np.zeros(b, np.float32)
        self.moved = np.zeros(b, bool)
        self.steps = np.zeros(b, np.int64)
        self.goal = np.asarray(goal, np.float32)
        return self._features(self.poses[:, 1])

    def _features(self, pose: np.ndarray) -> np.ndarray:
        d = self.goal[:, :2] - pose[:, :2]
        ang = wrap_angle_np(
            np.stack([np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2], self.goal[:, 2] - pose[:, 2]], -1)
        )
        return np.concatenate([(d * d).sum(-1, keepdims=True), ang], -1)

    def step(self, action: np.ndarray):
        c = self.c
        n = self.rng.standard_normal((self.batch, 4), dtype=np.float32)
        a = np.clip(action, c.low, c.high)
        ref = self.ref + np.clip(a - self.ref, -c.rate, c.rate)
        body = self.body + c.lag * (ref - self.body)
        vel = body + c.nmp * (ref - body)
        vel = vel + n[:, :2] * (c.noise0 + c.noise1 * np.abs(ref))
        vel_abs = np.abs(vel)
        vel_odom = (self.gain * vel[:, None, :]).sum(-1) + n[:, 2:] * np.sqrt(vel_abs @ c.slip_var_t)
        vels = np.stack([vel, vel_odom], 1)  # [B, 2, 2]
        dt = c.dt
        theta = self.poses[:, :, 2]
        mid = theta + (0.5 * dt) * vels[:, :, 1]
        ds = vels[:, :, 0] * dt
        poses = np.empty_like(self.poses)
        poses[:, :, 0] = self.poses[:, :, 0] + ds * np.cos(mid)
        poses[:, :, 1] = self.poses[:, :, 1] + ds * np.sin(mid)
        poses[:, :, 2] = wrap_angle_np(theta + dt * vels[:, :, 1])
        self.poses, self.ref, self.body, self.vel = poses, ref, body, vel
        self.still = np.where((vel_abs < c.stop).all(-1), self.still + 1.0, 0.0).astype(np.float32)
        self.moved |= vel_abs[:, 0] > c.moving
        self.steps += 1
        terminated = self.moved & (self.still >= c.stopped_steps)
        truncated = self.steps >= self.max_steps
        err = self.goal - poses[:, 0]
        reward = -(np.hypot(err[:, 0], err[:, 1]) + c.hw * np.abs(wrap_angle_np(err[:, 2])))
        return self._features(poses[:, 1]), reward, terminated, truncated
