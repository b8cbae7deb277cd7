"""Fast batched rollouts of the Segway positioning task.

:func:`rollout` runs any policy for a batch of goals ``[*batch, 3]`` until every episode is done and
returns a TensorDict ``[*batch, T]``. It calls the same pure dynamics function as
:class:`~aopi_torch.envs.SegwayEnv` (:func:`~aopi_torch.envs.segway.segway_step`) in a plain loop,
writing into preallocated time-major buffers, so it avoids torchrl's per-step overhead (tens of µs
per ``env.step`` whatever the batch size), while ``env.rollout(...)`` keeps working on the same model.

Per step ``t`` the rollout holds: ``observation`` (from odometry, before acting), ``action`` (the
command executed at t, clipped to the bounds), ``pose`` (true), ``odom`` (believed), ``goal``,
``velocity`` (true speeds over step t), ``time_s`` (t·dt), ``reward``, ``done`` / ``terminated`` /
``truncated`` (after step t), ``valid`` (step t happened), and ``("next", "pose" | "odom" |
"observation")`` after the step. ``valid`` is a prefix mask: after an episode ends its padding holds the
final pose, odometry and observation, zero action, and repeats the last reward and done flags.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .features import positioning_features
from .segway import (
    DEFAULT_PARAMS,
    INIT_NOISE_DIM,
    NOISE_DIM,
    SegwayConstants,
    SegwayEnv,
    SegwayParams,
    SegwayState,
    initial_state,
    segway_step,
)

__all__ = ["Policy", "final_pose", "rollout", "rollout_from_state", "single_thread"]

Policy = Callable[[torch.Tensor], torch.Tensor]
#: ``act_fn(observation [*batch, 3], state, t) -> action [*batch, 2]``: a controller that may read the
#: simulator state (the true pose), as a human watching the robot does.
StateFeedback = Callable[[torch.Tensor, SegwayState, int], torch.Tensor]


@contextmanager
def single_thread() -> Iterator[None]:
    """Run the enclosed torch code on one intra-op thread (best for these small per-step kernels,
    and robust when another process holds a core); the previous setting is restored."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _as_callable(policy: Policy | TensorDictModuleBase) -> Policy:
    if isinstance(policy, TensorDictModuleBase):

        def call(obs: torch.Tensor) -> torch.Tensor:
            td = TensorDict({"observation": obs}, batch_size=obs.shape[:-1])
            return policy(td).get("action")

        return call
    return policy


def rollout_from_state(
    act_fn: StateFeedback,
    goals: torch.Tensor,
    *,
    params: SegwayParams | SegwayConstants = DEFAULT_PARAMS,
    max_steps: int = 450,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Roll out a state-feedback controller for goals ``[*batch, 3]``; returns ``[*batch, T]``.

    The core of :func:`rollout` (which wraps an observation policy); a scripted demonstrator uses it
    directly to act on the true pose. ``T`` is the number of steps until all episodes were done
    (at most ``max_steps``).

    >>> goals = torch.tensor([[2.0, 0.5, 0.0], [1.5, -0.5, 0.3]])
    >>> td = rollout_from_state(lambda obs, s, t: torch.tensor([0.5, 0.0]).expand(2, 2), goals,
    ...                         max_steps=30, generator=torch.Generator().manual_seed(0))
    >>> td.batch_size, bool(td["valid"].all())
    (torch.Size([2, 30]), True)
    """
    c = params if isinstance(params, SegwayConstants) else SegwayConstants.from_params(params)
    if generator is None:
        generator = torch.Generator()
        generator.seed()
    goals = torch.as_tensor(goals, dtype=torch.float32)
    batch = goals.shape[:-1]
    t_max = int(max_steps)
    with torch.no_grad(), single_thread():
        state = initial_state(goals, torch.randn((*batch, INIT_NOISE_DIM), generator=generator), c)
        obs = positioning_features(state.odom, goals)
        poses_buf = torch.empty((t_max + 1, *batch, 2, 3))
        obs_buf = torch.empty((t_max + 1, *batch, 3))
        act_buf = torch.empty((t_max, *batch, 2))
        vel_buf = torch.empty((t_max, *batch, 2))
        rew_buf = torch.empty((t_max, *batch))
        term_buf = torch.empty((t_max, *batch), dtype=torch.bool)
        trunc_buf = torch.empty((t_max, *batch), dtype=torch.bool)
        noise = torch.empty((*batch, NOISE_DIM))
        poses_buf[0] = state.poses
        obs_buf[0] = obs
        alive = torch.ones(batch, dtype=torch.bool)
        n = 0
        for t in range(t_max):
            action = torch.clamp(act_fn(obs, state, t), c.act_low, c.act_high)
            act_buf[t] = action
            noise.normal_(generator=generator)
            state, obs, reward, term, trunc = segway_step(state, action, noise, c, t_max)
            poses_buf[t + 1] = state.poses
            obs_buf[t + 1] = obs
            vel_buf[t] = state.vel
            rew_buf[t] = reward
            term_buf[t] = term
            trunc_buf[t] = trunc
            n = t + 1
            alive &= ~(term | trunc)
            if not bool(alive.any()):
                break
        return _assemble(
            poses_buf[: n + 1], obs_buf[: n + 1], act_buf[:n], vel_buf[:n], rew_buf[:n],
            term_buf[:n], trunc_buf[:n], goals, c.dt_s, batch,
        )  # fmt: skip


def _assemble(
    poses: torch.Tensor,
    obs: torch.Tensor,
    act: torch.Tensor,
    vel: torch.Tensor,
    rew: torch.Tensor,
    term: torch.Tensor,
    trunc: torch.Tensor,
    goals: torch.Tensor,
    dt_s: float,
    batch: torch.Size,
) -> TensorDict:
    """Time-major buffers ``[n(+1), *batch, ...]`` -> batch-major TensorDict ``[*batch, n]``, padding
    after each episode's end filled with its final values (one gather per buffer)."""
    n = act.shape[0]
    nb = batch.numel()
    done = term | trunc  # [n, *batch]
    flat = lambda x: x.reshape(x.shape[0], nb, *x.shape[1 + len(batch) :])
    done_f = flat(done)
    # episode length: index of the first done step + 1 (n when never done)
    first_done = torch.where(done_f.any(0), done_f.to(torch.uint8).argmax(0), n - 1)  # [nb]
    length = first_done + 1
    steps = torch.arange(n + 1)
    idx_ext = torch.minimum(steps.unsqueeze(0), length.unsqueeze(1))  # [nb, n+1]: t, frozen after end
    idx_cur = torch.minimum(steps[:n].unsqueeze(0), first_done.unsqueeze(1))  # [nb, n]
    b = torch.arange(nb).unsqueeze(1)
    valid = steps[:n].unsqueeze(0) < length.unsqueeze(1)  # [nb, n]
    poses_e = flat(poses)[idx_ext, b]  # [nb, n+1, 2, 3]
    obs_e = flat(obs)[idx_ext, b]  # [nb, n+1, 3]
    action = flat(act)[idx_cur, b] * valid.unsqueeze(-1)
    out_shape = (*batch, n)
    unflat = lambda x: x.reshape(*out_shape, *x.shape[2:])
    reward = unflat(flat(rew)[idx_cur, b].unsqueeze(-1))
    done_o = unflat(done_f[idx_cur, b].unsqueeze(-1))
    term_o = unflat(flat(term)[idx_cur, b].unsqueeze(-1))
    trunc_o = unflat(flat(trunc)[idx_cur, b].unsqueeze(-1))
    poses_e = poses_e.reshape(*batch, n + 1, 2, 3)
    obs_e = obs_e.reshape(*batch, n + 1, 3)
    td = TensorDict(
        {
            "observation": obs_e[..., :n, :],
            "action": unflat(action),
            "pose": poses_e[..., :n, 0, :],
            "odom": poses_e[..., :n, 1, :],
            "goal": goals.unsqueeze(-2).expand(*out_shape, 3).contiguous(),
            "velocity": unflat(flat(vel)[idx_cur, b]),
            "time_s": (steps[:n].to(torch.float32) * dt_s).expand(*out_shape).contiguous(),
            "reward": reward,
            "done": done_o,
            "terminated": term_o,
            "truncated": trunc_o,
            "valid": unflat(valid),
            "next": {
                "observation": obs_e[..., 1:, :],
                "pose": poses_e[..., 1:, 0, :],
                "odom": poses_e[..., 1:, 1, :],
                "reward": reward,
                "done": done_o,
                "terminated": term_o,
                "truncated": trunc_o,
            },
        },
        batch_size=out_shape,
    )
    return td


def rollout(
    env: SegwayEnv | SegwayParams | SegwayConstants,
    policy: Policy | TensorDictModuleBase,
    goals: torch.Tensor,
    *,
    max_steps: int | None = None,
    generator: torch.Generator | None = None,
    seed: int | None = None,
) -> TensorDict:
    """Fast rollout of ``policy`` toward goals ``[*batch, 3]`` until all episodes are done.

    ``policy``: callable ``observation [*batch, 3] -> action [*batch, 2]`` or a TensorDictModule reading
    ``"observation"`` and writing ``"action"``. ``env`` supplies the model (its params and
    ``max_steps``); its own state is not touched and its batch size need not match ``goals``.
    Randomness: ``seed`` (a fresh generator), else ``generator``, else the env's generator. Returns a
    TensorDict ``[*batch, T]`` with the keys listed in the module docstring; ``T`` ≤ ``max_steps``.

    >>> env = SegwayEnv(batch_size=[2], seed=0)
    >>> goals = torch.tensor([[2.0, 0.5, 0.0], [1.5, -0.5, 0.3]])
    >>> td = rollout(env, lambda obs: torch.stack([0.5 * obs[..., 0].sqrt(), obs[..., 1]], -1), goals, seed=1)
    >>> td["pose"].shape[:2], td["valid"].dtype
    (torch.Size([2, 224]), torch.bool)
    """
    if isinstance(env, SegwayEnv):
        consts, default_steps, env_rng = env.consts, env.max_steps, env.rng
    else:
        consts = env if isinstance(env, SegwayConstants) else SegwayConstants.from_params(env)
        default_steps, env_rng = 450, None
    if seed is not None:
        generator = torch.Generator().manual_seed(seed)
    elif generator is None:
        generator = env_rng
    call = _as_callable(policy)
    return rollout_from_state(
        lambda obs, state, t: call(obs),
        goals,
        params=consts,
        max_steps=default_steps if max_steps is None else max_steps,
        generator=generator,
    )


def final_pose(rollout: TensorDictBase) -> torch.Tensor:
    """The true pose after the last valid step of each episode: ``[*batch, T]`` rollout -> ``[*batch, 3]``.

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"valid": torch.tensor([[True, True, False]]),
    ...                  ("next", "pose"): torch.arange(9.0).reshape(1, 3, 3)}, [1, 3])
    >>> final_pose(td).tolist()
    [[3.0, 4.0, 5.0]]
    """
    valid = rollout.get("valid")
    last = (valid.sum(-1) - 1).clamp_min(0)  # [*batch]
    nxt = rollout.get(("next", "pose"))
    return torch.gather(nxt, -2, last[..., None, None].expand(*last.shape, 1, 3)).squeeze(-2)
