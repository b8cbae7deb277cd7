"""The execution engine: whole executions of a kernel policy in one compiled loop.

:func:`fused_rollout` runs a batch of executions ``[E, B]`` of the policies a
:class:`~aopi_torch.regressors.base.FusedPolicy` regressor exports (a
:class:`~aopi_torch.regressors.kernel.model.KernelPolicy`) until every episode has ended, and returns the
TensorDict :func:`~aopi_torch.envs.rollout` returns — the same bits: per step the kernel library's own
prediction (``aopi_nw_predict_boxed``, from the centres' boxes built once per rollout), the clip,
:func:`~aopi_torch.envs.segway.segway_step`, :func:`~aopi_torch.envs.features.positioning_features` and the
termination run in C++ (``engine.cpp``
beside this module, built like the kernel and with its flags), operation for operation; the counter-based
noise is drawn by :class:`~aopi_torch.helpers.CounterNoise` itself, 32 steps at a time as the torch loop
draws it, and the record is assembled by the torch loop's own code. ``SegwayEnv`` and ``envs.rollout`` stay
the reference it is tested against (``tests/test_engine.py``).

:func:`executor_for` is what the trainer asks: the engine bound to a regressor's policies, or ``None`` (a
regressor without the capability, the torch backend, no compiler, or ``AOPI_TORCH_ENGINE=0``), and the
torch loop runs.

Environment: ``AOPI_TORCH_ENGINE=0`` turns the engine off (every execution takes the torch loop);
``AOPI_TORCH_NATIVE=0`` and ``AOPI_TORCH_NATIVE_ISA`` act on it as on the kernel.
"""

from __future__ import annotations

import ctypes
import functools
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict

from aopi_torch.helpers import CounterNoise
from aopi_torch.regressors.base import FusedPolicy
from aopi_torch.regressors.kernel.backends import native
from aopi_torch.regressors.kernel.layout import BLOCK, GROUP, check_layout
from aopi_torch.regressors.kernel.model import KernelPolicy

from .features import positioning_features
from .rollout import _NOISE_CHUNK, _assemble, rollout, single_thread
from .segway import INIT_NOISE_DIM, NOISE_DIM, SegwayConstants, SegwayEnv, SegwayParams, SegwayState, initial_state

__all__ = ["ENGINE_ENV", "constants", "enabled", "executor_for", "fused_rollout", "fused_step", "library"]

ENGINE_ENV = "AOPI_TORCH_ENGINE"
SOURCE_PATH = Path(__file__).with_name("engine.cpp")
_Q_BOUND = 1e7  # the regressor clamps query coordinates to ±10 · MAX_ABS_INPUT


def enabled() -> bool:
    """Whether executions may take the engine (``$AOPI_TORCH_ENGINE`` is not ``0``)."""
    return os.environ.get(ENGINE_ENV, "1").strip() != "0"


@functools.cache
def _load(isa: str) -> ctypes.CDLL | None:
    path = native.library_path(isa, SOURCE_PATH, prefix="aopi_engine")
    lib = native._load_verified(path, isa, SOURCE_PATH, ("aopi_engine_run", "aopi_engine_constants", "aopi_engine_step",
                                                                  "aopi_engine_sin", "aopi_engine_atan2"))
    if lib is None:
        return None
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    lib.aopi_engine_run.argtypes = [ptr, ptr, ptr, i64, i64, i64, i64, i64, i64, *[ptr] * 14, i64, i64, i64, *[ptr] * 8]
    lib.aopi_engine_run.restype = i64
    lib.aopi_engine_constants.restype = ctypes.c_int
    lib.aopi_engine_step.argtypes = [ptr, i64, *[ptr] * 13]
    lib.aopi_engine_step.restype = None
    lib.aopi_engine_sin.argtypes = [i64, ptr, ptr]
    lib.aopi_engine_sin.restype = None
    lib.aopi_engine_atan2.argtypes = [i64, ptr, ptr, ptr]
    lib.aopi_engine_atan2.restype = None
    return lib


def library() -> ctypes.CDLL | None:
    """The compiled engine for ``$AOPI_TORCH_NATIVE_ISA`` (built on first use), or None when it or the native
    kernel is unavailable."""
    kernel = native.library()
    return None if kernel is None else _load(native.isa_level())


def _numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def _implementation(name: str) -> str:
    """The engine implementation ``name`` stands for here (``auto``: C++ where it builds, else numba)."""
    if name not in ("auto", "native", "numba"):
        raise ValueError(f"implementation must be 'auto', 'native' or 'numba', got {name!r}")
    if name in ("auto", "native") and library() is not None:
        return "native"
    if name in ("auto", "numba") and _numba_available():
        return "numba"
    raise RuntimeError(f"the execution engine ({name}) is unavailable: no working C++ compiler or "
                       "AOPI_TORCH_NATIVE=0, and no numba" if name == "auto" else f"the {name} execution engine is unavailable")


def constants(c: SegwayConstants) -> torch.Tensor:
    """The float32 constants ``engine.cpp`` reads (its enum ``K``), from the tensors ``segway_step`` uses;
    Python floats rounded to float32 as an ATen float32 op rounds them."""
    f32 = lambda v: torch.tensor([v], dtype=torch.float32)  # noqa: E731
    parts = [c.act_low, c.act_high, c.rate, c.neg_rate, c.lag, c.nmp, c.noise0, c.noise1, c.slip_var_t.reshape(4),
             c.stop_thresh, c.phase, c.mid_mask, c.one.reshape(1), c.zero.reshape(1), c.moving_t.reshape(1),
             c.stopped_steps_t.reshape(1), f32(c.dt_s), f32(0.5 * c.dt_s), f32(math.pi), f32(2 * math.pi),
             f32(-math.pi), f32(_Q_BOUND)]
    return torch.cat([p.to(torch.float32).reshape(-1) for p in parts]).contiguous()


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def fused_rollout(
    policy: KernelPolicy,
    env: SegwayEnv | SegwayParams | SegwayConstants,
    goals: torch.Tensor,
    *,
    noise: CounterNoise,
    max_steps: int | None = None,
    implementation: Literal["auto", "native", "numba"] = "auto",
) -> TensorDict:
    """Execute ``policy``'s ``E`` experiments toward goals ``[E, B, 3]`` until every episode has ended.

    ``noise``: counter-based streams whose keys are leading dims of ``goals`` (as :func:`~aopi_torch.envs.rollout`'s
    ``noise``). Returns the TensorDict ``[E, B, T]`` that ``rollout(env, policy's predict, goals, noise=noise,
    policy_live=True)`` returns, bit for bit. ``implementation``: the C++ engine (``native``), its numba twin
    (``numba``, :mod:`.engine_numba`: the same bits) or ``auto`` (C++ where it builds, else numba);
    ``RuntimeError`` when the one asked for is unavailable.
    """
    impl = _implementation(implementation)
    if isinstance(env, SegwayEnv):
        c, default_steps = env.consts, env.max_steps
    else:
        c, default_steps = (env if isinstance(env, SegwayConstants) else SegwayConstants.from_params(env)), 450
    t_max = default_steps if max_steps is None else int(max_steps)
    goals = torch.as_tensor(goals, dtype=torch.float32)
    if goals.dim() != 3 or goals.shape[-1] != 3 or goals.shape[0] != policy.xt.shape[0]:
        raise ValueError(f"fused_rollout: goals must be [E={policy.xt.shape[0]}, B, 3], got {tuple(goals.shape)}")
    check_layout(policy.xt, policy.yt, policy.lengths, policy.s)
    for name in ("xt", "yt", "s", "ymean"):
        t = getattr(policy, name)
        if t.dtype != torch.float32 or not t.is_contiguous():
            raise ValueError(f"fused_rollout: policy.{name} must be contiguous float32")
    if policy.lengths.dtype != torch.int64 or not policy.lengths.is_contiguous():
        raise ValueError("fused_rollout: policy.lengths must be contiguous int64")
    if t_max < 1:
        raise ValueError(f"fused_rollout: max_steps must be >= 1, got {t_max}")
    e, b = goals.shape[:2]
    batch, r = goals.shape[:-1], e * b
    n_c = policy.xt.shape[-1]
    k = constants(c)
    with torch.no_grad(), single_thread(), torch.inference_mode():
        poses_buf = torch.empty((t_max + 1, *batch, 2, 3))
        obs_buf = torch.empty((t_max + 1, *batch, 3))
        act_buf = torch.empty((t_max, *batch, 2))
        vel_buf = torch.empty((t_max, *batch, 2))
        term_buf = torch.empty((t_max, *batch), dtype=torch.bool)
        goals = goals.contiguous()
        state = initial_state(goals, noise.normal(-1, (*batch, INIT_NOISE_DIM)), c)
        poses_buf[0] = state.poses
        positioning_features(state.odom, goals, out=obs_buf[0])
        ref, body = torch.zeros(r, 2), torch.zeros(r, 2)
        gain = state.odom_gain.reshape(r, 4).contiguous()
        still = torch.zeros(r)
        moved, ended = torch.zeros(r, dtype=torch.uint8), torch.zeros(r, dtype=torch.uint8)
        state_t = (ref, body, gain, goals, still, moved, ended)
        bufs_t = (poses_buf, obs_buf, act_buf, vel_buf, term_buf)
        if impl == "native":
            lib, kernel = library(), native.library()
            assert lib is not None and kernel is not None
            predict = ctypes.cast(kernel.aopi_nw_predict_boxed, ctypes.c_void_p).value
            # the centres' boxes, built once for the whole rollout (the policy does not change during it)
            nbmax = -(-n_c // BLOCK)
            ngmax = -(-nbmax // GROUP)
            boxes, gboxes = torch.empty(e, nbmax, 6), torch.empty(e, ngmax, 6)
            kernel.aopi_nw_boxes(e, n_c, _ptr(policy.xt), _ptr(policy.lengths), _ptr(boxes), _ptr(gboxes))
            scratch = (torch.empty(b, 3), torch.empty(b, 2), torch.empty(b, dtype=torch.int64))
            fixed = (predict, _ptr(boxes), _ptr(gboxes), nbmax * 6, ngmax * 6, e, b, n_c, policy.s.shape[1],
                     *map(_ptr, (policy.xt, policy.yt, policy.lengths, policy.s, policy.ymean, k, *state_t)))
            bufs = tuple(map(_ptr, (*bufs_t, *scratch)))

            def run_chunk(chunk: torch.Tensor, t0: int, steps: int) -> int:
                return int(lib.aopi_engine_run(*fixed, chunk.data_ptr(), _NOISE_CHUNK, t0, steps, *bufs))
        else:
            from . import engine_numba

            xt, lens = policy.xt.numpy(), policy.lengths.numpy()
            fixed_nb = (xt, policy.yt.numpy(), lens, policy.s.numpy(), *engine_numba.boxes(xt, lens),
                        policy.ymean.numpy(), k.numpy(), ref.numpy(), body.numpy(), gain.numpy(),
                        goals.reshape(r, 3).numpy(), still.numpy(), moved.numpy(), ended.numpy())
            views = (poses_buf.view(t_max + 1, r, 6).numpy(), obs_buf.view(t_max + 1, r, 3).numpy(),
                     act_buf.view(t_max, r, 2).numpy(), vel_buf.view(t_max, r, 2).numpy(),
                     term_buf.view(t_max, r).view(torch.uint8).numpy())

            def run_chunk(chunk: torch.Tensor, t0: int, steps: int) -> int:
                return engine_numba.run(*fixed_nb, chunk.view(r, _NOISE_CHUNK, NOISE_DIM).numpy(), t0, steps, *views, b)

        n = 0
        for t0 in range(0, t_max, _NOISE_CHUNK):
            chunk = noise.normal(t0 // _NOISE_CHUNK, (*batch, _NOISE_CHUNK, NOISE_DIM))  # [E, B, C, 4]: row-major
            steps = min(_NOISE_CHUNK, t_max - t0)
            done = run_chunk(chunk, t0, steps)
            if done < 0:
                raise ValueError(f"fused_rollout: an execution's observation is not finite at step {-done - 1}")
            n = t0 + done
            if done < steps or bool(ended.all()):
                break
        return _assemble(poses_buf[: n + 1], obs_buf[: n + 1], act_buf[:n], vel_buf[:n], term_buf[:n], goals, c,
                         batch, time_limit=n == t_max)


def fused_step(state: SegwayState, action: torch.Tensor, noise: torch.Tensor,
               c: SegwayConstants) -> tuple[SegwayState, torch.Tensor, torch.Tensor]:
    """:func:`~aopi_torch.envs.segway.segway_step` (``clip=True``) computed by the engine's C++ step: the same
    arguments, the same results bit for bit. Batch ``[R]`` (flat). For the one-step comparison with the torch step.
    """
    lib = library()
    if lib is None:
        raise RuntimeError("the execution engine is unavailable (no working C++ compiler, or AOPI_TORCH_NATIVE=0)")
    r = action.shape[0]
    f = lambda t, n: t.detach().to(torch.float32).reshape(r, n).clone()  # noqa: E731
    ref, body, still = f(state.ref, 2), f(state.body, 2), f(state.still, 1).reshape(r)
    gain, goal, poses_in = f(state.odom_gain, 4), f(state.goal, 3), f(state.poses, 6)
    moved = state.moved.reshape(r).to(torch.uint8).clone()
    act, nz = f(action, 2), f(noise, NOISE_DIM)
    poses, vel, obs, term = torch.empty(r, 2, 3), torch.empty(r, 2), torch.empty(r, 3), torch.empty(r, dtype=torch.bool)
    k = constants(c)
    lib.aopi_engine_step(k.data_ptr(), r, *map(_ptr, (act, nz, ref, body, gain, goal, still, moved, poses_in, poses,
                         vel, obs, term)))
    new = SegwayState(poses, ref, body, vel, state.odom_gain, state.goal, still, moved.to(torch.bool))
    return new, obs, term


def executor_for(regressor: Any, experiments: torch.Tensor | None = None) -> Callable[..., TensorDict] | None:
    """The engine bound to ``regressor``'s policies of ``experiments [E']`` (None: all), with the signature of
    :func:`~aopi_torch.envs.rollout` (``run(env, policy, goals, *, max_steps, noise, policy_live)``; ``policy``
    is ignored: the regressor's own policies run; without ``noise`` the torch loop runs), or None when
    executions must take the torch loop (see the module doc).

    >>> executor_for(object()) is None
    True
    """
    if not enabled() or not isinstance(regressor, FusedPolicy):
        return None
    pol = regressor.fused_policy(experiments)
    if pol is None or (library() is None and not _numba_available()):
        return None

    def run(env: Any, policy: Any, goals: torch.Tensor, *, max_steps: int | None = None,
            noise: CounterNoise | None = None, policy_live: bool = False) -> TensorDict:
        if noise is None:  # a generator's normals have no compiled twin
            return rollout(env, policy, goals, max_steps=max_steps, policy_live=policy_live)
        return fused_rollout(pol, env, goals, noise=noise, max_steps=max_steps)

    return run
