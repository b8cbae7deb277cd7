"""The A-OPI trainer (Algorithm 1 of the source), batched over experiments and goals.

One :class:`Trainer` runs ``E = len(variants) × len(seeds)`` independent learners in one computation: the
Dataset is ``[E, capacity]``, the regressor is fitted batched over E (each experiment its own Σ⁻¹), and every
rollout is ``[E, B]`` — ``B`` practice goals per round (``B = 1`` is the source's protocol) or ``N`` test
goals at an evaluation. There is no Python loop over experiments or goals.

**Variants in one batch.** Experiment ``e`` runs practice rounds ``1 … R_e`` (``R = 0`` for ``base``; 60 / 59
/ 51 for ``fb`` / ``fb_h`` / ``m_demo`` by default). Each round, a mask decides per experiment what the
teacher gives:

- *feedback* (``fb``; ``fb_h`` after its first ``fb_h_demo_runs`` rounds): the learner executes the practice
  goal, the teacher advises (advice-operators over segments), F3MRP turns the advice into corrected points
  (``Source.CORRECTION``); only the experiments that get feedback are rolled out and shown to the teacher;
- *more demonstration* (``m_demo``; ``fb_h`` for its first rounds): the teacher demonstrates the practice
  goal and the whole demonstration joins D (``Source.MORE_DEMO``; the learner's own execution would add
  nothing, so it is skipped);
- nothing, once ``R_e`` rounds are done (or the test score has plateaued, ``plateau_patience``): the
  experiment stops adding data and drops out of the intermediate evaluations.

Intermediate policies are evaluated on the test set (``[E, N]`` in one rollout) after the demonstrations and
every ``eval_every`` rounds; after the last round one batched evaluation scores every experiment's final
policy (Table 2, Fig. 4), each after its own number of practice runs. A finished experiment's D is frozen;
when others change, the batched fit is called on all of them, and the kernel regressor re-fits only the
experiments whose D changed (the others keep their Σ⁻¹ exactly; another regressor may re-derive them).
Rollouts ask the regressor only about the experiments rolled out and the executions still running.

Within a seed, all variants share the demonstration set, the practice goals (in the same order) and the test
set; the demonstrations of a practice goal are given once per seed and shared by ``m_demo`` and ``fb_h``.
So ``base`` is exactly every variant's starting policy, and ``fb_h``'s dataset after its demonstration
rounds *is* ``m_demo``'s dataset after that many runs — the source's "seeded with an intermediate version of
M-Demo (after 23 practice runs)".

Random streams are per seed (the map: :mod:`aopi_torch.helpers`): demonstrations are keyed by the run they
are given at, practice executions by the run, evaluations by the experiment's runs done. So the variants of a
seed share their noise (common random numbers: every variant's run-0 score is Base's), and a seed's
demonstrations, Base and the kernel's fits do not depend on the other seeds in the batch. With the knn
regressor a seed's whole run is bit-identical alone and in any batch; with the kernel regressor the closed
loop can amplify last-bit differences, so its feedback runs agree in distribution, not bit for bit. A batch is
reproducible as a whole and resumable bit for bit after a kill (:mod:`aopi_torch.checkpoint`).

Work whose result is already known is skipped, changing no number: an evaluation rolls out only the policies
not scored before on the same test set and noise key (Base after run 0, every variant of a seed at run 0,
FB-H while it is M-Demo; :meth:`Trainer.evaluate`), and a teacher whose demonstrations are a function of each
goal and noise key gives the coming runs' demonstrations in one call (:meth:`Trainer._practice_demonstration`).

The loop itself is Algorithm 1; evaluation, plateau stop, checkpoints, TensorBoard and progress are
callbacks (:mod:`aopi_torch.callbacks`).
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict

from .callbacks import (Callback, CallbackList, CheckpointEvery, EvaluateEvery, PlateauStop, TensorBoardCallback)
from .checkpoint import Checkpointer, ConfigMismatch
from .config import TrainConfig, upgrade_config
from .dataset import Dataset, Source
from .experiments import GoalSets, experiment_names, make_goal_sets
from .helpers import CounterNoise, Salt, Stream, mix_key, mix_seeds
from .effort import page_effort
from .interactive import EFFORT_INDEX, EFFORT_KEYS, count_demos, expert_rollout, labelled_rows, linear_beta
from .logging import TensorBoardLogger
from .operators import POSITIONING
from .regressors.base import SubsetPredictor, predict_experiments, predict_live
from .envs.scoring import FinalErrors, final_errors
from .envs.segway import SegwayParams
from .f3mrp import corrections, first_advice_per_execution
from .results import SCORE_KEYS, RoundInfo, RunState, TrainResult
from .teachers.base import AdvisesWith, DemonstratesAhead, ReportsAssist, Resumable, TeacherSettings
from .teachers.combined import make_teacher
from .variants import variant as variant_entry

__all__ = ["RoundInfo", "TrainResult", "Trainer"]

_EFF = EFFORT_INDEX  # column of each effort counter
#: the most demonstrations (seeds × runs × goals) given in one call ahead of their runs
DEMO_ROWS_AHEAD = 1024
#: the most executions (experiments × test goals) an evaluation rolls out in one call (its records: ~2.4 kB per
#: execution and step, ~10 MB an experiment of 100 goals)
_EVAL_EXECUTIONS = 4000


class Trainer:
    """A-OPI (Algorithm 1) for every (variant, seed) of ``config`` at once.

    Args:
        config: the experiment batch (:class:`~aopi_torch.config.TrainConfig`).
        teacher: a :class:`~aopi_torch.teachers.Teacher` (``advise(rollout, *, run)``,
            ``demonstrate(goals, *, noise_keys)``); default: the scripted teacher seeded from the config's seeds.
        regressor: a registry name (``"kernel"``, ``"knn"``, ``"mlp"``, or your own) or a zero-argument
            factory returning a :class:`~aopi_torch.regressors.Regressor`; default ``config.regressor`` with
            ``config.regressor_kwargs``.
        logger: a :class:`TensorBoardLogger` with one run per experiment (default: silent).
        goal_sets: per-seed goals (default: :func:`make_goal_sets` from the config).
        env_params: ``SegwayParams`` for the simulator (default: the env's defaults).
        path_figures: log a ground-path figure of the test set per experiment at each evaluation.
        operators: the advice-operators advice indexes (default: the teacher's, else ``POSITIONING``).
        expert: DAgger's and HG-DAgger's expert, with ``ideal_action(pose [..., 3], goal) -> action``
            (default: the scripted demonstrator's noise-free control law).
        supervisor: a live HG-DAgger teacher (e.g. :class:`~aopi_torch.teachers.HumanTeacher`) with
            ``supervise(t, pose, goal, learner_action) -> (takeover, command)``, instead of the expert and its gate,
            and ``last_attended() -> bool`` (whether anyone watched the execution just run: an unattended one does
            not count as shown or watched in the effort counters).
        executor: runs the executions (evaluations and practice) instead of the simulator, with the signature of
            :func:`aopi_torch.envs.rollout` (a live robot: :class:`aopi_torch.robot.executions.RobotRollout`).

    >>> cfg = TrainConfig(seeds=[0], variants=["base", "fb"], practice_runs={"fb": 2}, num_demos=2,
    ...                   num_test_goals=3, eval_every=1, regressor="knn", max_steps=90)
    >>> result = Trainer(cfg, path_figures=False).run()
    >>> result.final["success_rate"].shape, result.curve_run.tolist()
    (torch.Size([2]), [[0, 0, 0], [0, 1, 2]])
    """

    def __init__(
        self,
        config: TrainConfig,
        *,
        teacher: Any = None,
        regressor: str | Callable[[], Any] | None = None,
        logger: TensorBoardLogger | None = None,
        goal_sets: GoalSets | None = None,
        env_params: Any = None,
        path_figures: bool = True,
        operators: Sequence[Any] | None = None,
        expert: Any = None,
        supervisor: Any = None,
        executor: Callable[..., TensorDict] | None = None,
    ) -> None:
        self.config, self.supervisor, self.executor = config, supervisor, executor
        self.experiments = [(v, s) for v in config.variants for s in config.seeds]
        self.E, self.S = E, S = len(self.experiments), len(config.seeds)
        self.seed_index = torch.tensor([config.seeds.index(s) for _, s in self.experiments], dtype=torch.int64)
        self.variant = [v for v, _ in self.experiments]
        #: ``[E]`` practice runs each experiment is to do; ``max_runs`` = R, the most of any
        self.runs = torch.tensor([config.runs_for(v) for v in self.variant], dtype=torch.int64)
        self.max_runs = int(self.runs.max()) if E else 0
        self.env_params = env_params
        #: the control period [s]
        self.dt_s = (SegwayParams() if env_params is None else env_params).dt_s
        self.teacher = teacher if teacher is not None else make_teacher(
            config.teacher, seed=mix_seeds(config.seeds, salt=Salt.TEACHER), env_params=env_params,
            demonstrator=config.demonstrator, advisor=config.advisor, protocol=config.protocol,
            propose=config.propose,
        )
        regressor = config.regressor if regressor is None else regressor
        if isinstance(regressor, str):
            from .regressors import make

            name, kw = regressor, dict(config.regressor_kwargs)
            self.make_regressor: Callable[[], Any] = lambda: make(name, **kw)
        elif callable(regressor):
            self.make_regressor = regressor
        else:
            raise TypeError(f"regressor must be a registry name or a factory, got {type(regressor).__name__}")
        self.logger = logger if logger is not None else TensorBoardLogger(None, experiment_names(
            config.variants, config.seeds))
        if len(self.logger.run_names) != E:
            raise ValueError(f"logger has {len(self.logger.run_names)} runs for {E} experiments")
        B = config.goals_per_round
        self.goal_sets = goal_sets if goal_sets is not None else make_goal_sets(
            config.seeds, num_demos=config.num_demos, num_practice=max(config.max_runs, 1) * B,
            num_test=config.num_test_goals, goal_bounds=config.goal_bounds,
        )
        if self.goal_sets.practice.shape[1] < config.max_runs * B:
            raise ValueError(
                f"practice set holds {self.goal_sets.practice.shape[1]} goals; {config.max_runs} runs × {B} "
                "goals need more (goals are drawn without replacement)"
            )
        if self.goal_sets.demo.shape[0] != S:
            raise ValueError(f"goal sets are for {self.goal_sets.demo.shape[0]} seeds, config has {S}")
        self.path_figures = path_figures
        if operators is None and isinstance(self.teacher, AdvisesWith):
            operators = self.teacher.operators  # may be None: then the trainer's
        self.operators = tuple(POSITIONING if operators is None else operators)
        if expert is None and any(variant_entry(v).needs_expert for v in self.variant):
            from .teachers.simulated.demonstrator import Demonstrator

            expert = Demonstrator(seed=0, **({} if env_params is None else {"robot": env_params}))
        self.expert = expert
        self.dataset: Dataset | None = None
        self.regressor: Any = None
        self.state: RunState | None = None
        #: the final evaluation's :class:`RoundInfo` (``phase="final"``) once a run with practice has ended
        self.final_info: RoundInfo | None = None
        self._callbacks = CallbackList([])
        self._t_start = time.perf_counter()
        self._envs: dict[str, Any] = {}
        #: per experiment, an identity of its current policy (None: the regressor's state does not say)
        self._policy_ids: list[bytes] | None = None
        #: (policy identity, test set, evaluation noise key) -> that policy's errors on that test set
        self._scored: dict[tuple[bytes, int, int], tuple[torch.Tensor, ...]] = {}
        #: (first run, demonstrations [S, runs, B, T]) given ahead (:meth:`_practice_demonstration`)
        self._demos_ahead: tuple[int, TensorDict] | None = None

    # ------------------------------------------------------------------------------------------ run
    def run(
        self, *, checkpoint_dir: str | os.PathLike[str] | None = None, checkpoint_every: int = 1,
        resume: bool = False, callbacks: Sequence[Callback] = (),
    ) -> TrainResult:
        """Algorithm 1: the demonstration phase, then practice rounds; returns a :class:`TrainResult`.

        checkpoint_dir: write a checkpoint there after the demonstrations, every ``checkpoint_every``
        practice rounds and the last one (:mod:`aopi_torch.checkpoint`; without ``resume`` an old one is
        replaced). resume: continue from the checkpoint in ``checkpoint_dir`` when there is one (else start
        fresh); the result is bit-identical to an uninterrupted run's. A resumed run logs only the rounds after
        the checkpoint (a :class:`~aopi_torch.callbacks.ProgressCallback` hears of it once, with
        ``phase="resume"``, ``run`` = rounds restored). The run holds ``checkpoint_dir/LOCK`` while it works: a
        second run on the same folder is refused. callbacks: more :class:`~aopi_torch.callbacks.Callback`
        objects, called after the standard ones (e.g. ``ProgressCallback(fn)``: ``fn`` gets every
        :class:`RoundInfo`; ``AdviceLogCallback(path)``: the advice log).
        """
        self._t_start = time.perf_counter()
        if resume and checkpoint_dir is None:
            raise ValueError("resume=True needs a checkpoint_dir")
        user = CallbackList(list(callbacks))
        ckpt = None if checkpoint_dir is None else Checkpointer(checkpoint_dir, every=checkpoint_every,
                                                                teacher=self.teacher, appended=user.appended_files())
        cbs = CallbackList([
            EvaluateEvery(self.config.eval_every), PlateauStop(self.config.plateau_patience),
            *([CheckpointEvery(ckpt)] if ckpt is not None else []),
            TensorBoardCallback(self.logger, path_figures=self.path_figures),
            *user.callbacks,
        ])
        self._callbacks = cbs
        with cbs.holding():
            resumed = ckpt is not None and resume and ckpt.restore(self)  # self.load_state_dict(checkpoint)
            if not resumed:
                info = self.demonstration_phase()  # Algorithm 1, lines 1-2
                cbs.on_round_end(self, info)  # evaluation at run 0, checkpoint, progress
            cbs.on_run_start(self, resumed)
            for r in range(self.state.round + 1, self.max_runs + 1):
                active = (self.runs >= r) & ~self.state.stopped
                if not bool(active.any()):
                    break
                info = self.practice_round(r, active)  # lines 3-19
                cbs.on_round_end(self, info)
            result = self.finish()  # the final policies, each after its own number of practice runs
            cbs.on_run_end(self, result)
        return result

    # ------------------------------------------------------------------------------- the algorithm
    def demonstration_phase(self) -> RoundInfo:
        """Lines 1-2: each seed's demonstrations (shared by its variants) form D; derive the first policies."""
        cfg, E = self.config, self.E
        R, B = self.max_runs, cfg.goals_per_round
        self.dataset = Dataset(E, capacity=160 * (cfg.num_demos + R * B))  # ~150 steps an execution; doubles
        self.regressor = self.make_regressor()
        self._policy_ids, self._scored, self._demos_ahead = None, {}, None
        self.state = st = RunState.start(E, R + 1, len(Source), len(self.operators), len(EFFORT_KEYS))
        everyone = torch.ones(E, dtype=torch.bool)
        demo = self._demonstrate(self.goal_sets.demo, 0)
        self._append_demos(demo, everyone, source=Source.DEMO, run=0)
        mse, fit_scalars = self._fit()
        st.sizes[:, 0] = self.dataset.length
        st.added[:, 0] = self.dataset.counts_by_source()
        count_demos(st.effort[:, 0], demo, everyone, self.seed_index)
        return RoundInfo(0, everyone, self.dataset.length.clone(), st.added[:, 0].sum(-1), mse, phase="demo",
                         fit_scalars=fit_scalars, seconds=time.perf_counter() - self._t_start)

    def practice_round(self, r: int, active: torch.Tensor) -> RoundInfo:
        """Lines 3-19 for the experiments ``active [E]``: execute the practice goal and take the teacher's
        advice (F3MRP corrections), or DAgger / HG-DAgger labels, or a demonstration (M-Demo); re-derive."""
        t_round, cfg, st = time.perf_counter(), self.config, self.state
        mode = [variant_entry(x).mode_at(r, demo_runs=cfg.fb_h_demo_runs) for x in self.variant]  # per experiment
        fb_mode = active & torch.tensor([m == "feedback" for m in mode])
        demo_mode = active & torch.tensor([m == "more_demo" for m in mode])
        interactive = active & torch.tensor([m in ("dagger", "takeover") for m in mode])
        before = self.dataset.counts_by_source()
        B = cfg.goals_per_round
        goals_s = self.goal_sets.practice[:, (r - 1) * B : r * B]  # [S, B, 3], without replacement
        if bool(fb_mode.any()):
            self._feedback_round(goals_s, fb_mode.nonzero().flatten(), r)
        if bool(interactive.any()):
            sub = interactive.nonzero().flatten()
            dagger = torch.tensor([mode[int(e)] == "dagger" for e in sub], dtype=torch.bool)
            self._interactive_round(goals_s[self.seed_index[sub]], sub, r, dagger)
        if bool(demo_mode.any()):  # M-Demo: the teacher demonstrates the practice goal; all of it joins D
            demo = self._practice_demonstration(r)
            self._append_demos(demo, demo_mode, source=Source.MORE_DEMO, run=r)
            count_demos(st.effort[:, r], demo, demo_mode, self.seed_index)
        st.done_runs += active.to(torch.int64)
        st.added[:, r] = self.dataset.counts_by_source() - before
        st.sizes[:, r] = self.dataset.length
        mse, fit_scalars = self._fit() if bool(st.added[:, r].sum() > 0) else (None, {})  # line 19: re-derive
        st.round = r
        return RoundInfo(r, active, self.dataset.length.clone(), st.added[:, r].sum(-1), mse,
                         fit_scalars=fit_scalars, seconds=time.perf_counter() - t_round)

    def finish(self) -> TrainResult:
        """The final evaluation (Table 2, Fig. 4) and the :class:`TrainResult`: every experiment's policy is
        frozen after its last round, so one batched evaluation scores each after its own practice runs."""
        st, E = self.state, self.E
        st.sizes[:, st.round + 1 :] = st.sizes[:, st.round : st.round + 1]  # rounds not run keep their size
        self.final_info = None
        if self.max_runs > 0:
            t_final = time.perf_counter()
            info = RoundInfo(st.round, torch.ones(E, dtype=torch.bool), self.dataset.length.clone(),
                             torch.zeros(E, dtype=torch.int64), None, phase="final")
            self.evaluate(info, who=info.active)
            info.seconds = time.perf_counter() - t_final
            self.final_info = info
        curve = {k: torch.stack([c[k] for c in st.curve], dim=1) for k in SCORE_KEYS}
        return TrainResult(
            config=self.config, experiments=list(self.experiments), curve_run=torch.stack(st.curve_run, dim=1),
            curve=curve, curve_mask=torch.stack(st.curve_mask, dim=1), final={k: v[:, -1].clone() for k, v in
            curve.items()}, practice_runs=st.done_runs, sizes=st.sizes, added=st.added,
            operator_counts=st.operator_counts, dataset=self.dataset, regressor=self.regressor,
            seconds=st.seconds + time.perf_counter() - self._t_start, effort=st.effort, dt_s=self.dt_s,
        )

    def evaluate(self, info: RoundInfo, *, who: torch.Tensor) -> dict[str, torch.Tensor]:
        """Score every current policy on its seed's test goals ``[E, N, 3]`` and record a curve point (``who``:
        the experiments this point scores); fills ``info.scores`` / ``success_rate`` and calls the callbacks'
        ``on_evaluation``. An experiment's noise is keyed by its seed and runs done, so a policy scored
        twice (a finished experiment) gets the same score.

        A policy scored before on the same test set with the same noise key is not rolled out again: its
        errors are reused (Base at every evaluation; every variant of a seed at run 0; FB-H while it equals
        M-Demo). Two policies count as the same only when the regressor's whole state of the experiment is
        bit for bit the same (:meth:`_note_fit`) and the regressor declares that its experiments do not
        interact (:class:`~aopi_torch.regressors.SubsetPredictor`); with an executor (a live robot), or a
        callback that reads the evaluation rollout, every experiment is rolled out as before."""
        from .envs import final_pose

        st = self.state
        goals = self.goal_sets.test[self.seed_index]
        keys = self._keys(Stream.EVAL, st.done_runs)
        env = self._env("eval", goals.shape[1])
        ids = self._policy_ids
        if ids is None or self.executor is not None or self._callbacks.reads_evaluation_rollout:
            ro = self._rollout(env, goals, noise_keys=keys)
            errors = final_errors(final_pose(ro), goals)
        else:
            ro, errors = None, self._errors_reusing(env, goals, keys, ids)
        scores = errors.mean(-1)
        scores["dataset_size"] = self.dataset.length.to(torch.float32)
        st.curve.append({k: v.clone() for k, v in scores.items()})
        st.curve_mask.append(who.clone())
        st.curve_run.append(st.done_runs.clone())
        info.evaluated, info.scores, info.success_rate = True, scores, scores["success_rate"]
        self._callbacks.on_evaluation(self, info, errors, ro, goals)
        return scores

    def _errors_reusing(self, env: Any, goals: torch.Tensor, keys: torch.Tensor, ids: list[bytes]) -> FinalErrors:
        """The test-set errors ``[E, N]`` of every experiment, rolling out only the policies not scored before
        on their test set and noise key (each distinct one once)."""
        from .envs import final_pose

        cache, seeds = self._scored, self.seed_index.tolist()
        wanted = [(ids[e], seeds[e], k) for e, k in enumerate(keys.tolist())]
        fresh: dict[tuple[bytes, int, int], int] = {}
        for e, key in enumerate(wanted):
            if key not in cache and key not in fresh:
                fresh[key] = e
        todo = list(fresh.items())
        # in slices of at most _EVAL_EXECUTIONS executions, so an evaluation's records stay a bounded size
        # whatever the batch (each execution is computed on its own: the same errors in any slicing)
        per = max(1, _EVAL_EXECUTIONS // max(1, goals.shape[1]))
        for lo in range(0, len(todo), per):
            part = todo[lo : lo + per]
            sub = torch.tensor([e for _, e in part], dtype=torch.int64)
            ro = self._rollout(env, goals[sub], experiments=sub, noise_keys=keys[sub])
            err = final_errors(final_pose(ro), goals[sub])
            del ro
            for i, (key, _) in enumerate(part):
                cache[key] = (err.pos_error_m[i].clone(), err.heading_error_rad[i].clone(), err.success[i].clone())
        rows = [cache[key] for key in wanted]
        return FinalErrors(*(torch.stack([r[j] for r in rows]) for j in range(3)))

    def stop(self, experiments: torch.Tensor) -> None:
        """Stop the experiments ``experiments [E]`` (bool): they practise no more (the plateau stop)."""
        self.state.stopped |= experiments

    # ---------------------------------------------------------------------------------- state
    def setup(self) -> dict[str, Any]:
        """What a resume must share with the run beyond the config: who teaches, what fits, on which goals."""
        import json

        settings = self.teacher.settings() if isinstance(self.teacher, TeacherSettings) else None
        return {
            "experiments": [list(x) for x in self.experiments],
            "regressor": type(self.regressor).__qualname__,
            "teacher": type(self.teacher).__qualname__,
            "operators": [op.name for op in self.operators],
            "goal_sets": self.goal_sets.digest(),
            "env_params": repr(self.env_params),
            # e.g. the scripted advisor's scoring knobs: a resume under other defaults would advise differently
            "teacher_settings": None if settings is None else json.loads(json.dumps(settings, default=str)),
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything an exact resume needs: ``config``, ``setup``, ``run`` (the :class:`RunState` as a dict),
        ``dataset`` (the :class:`Dataset`), ``regressor`` (its ``state_dict``), ``teacher_rng`` and
        ``advice_log`` (the advice log's file and its size, or None: no :class:`~aopi_torch.callbacks.
        AdviceLogCallback`)."""
        if not isinstance(self.teacher, Resumable):
            raise TypeError(f"cannot checkpoint: teacher {type(self.teacher).__name__} has no rng_state() / "
                            "set_rng_state(), so its random stream could not be resumed")
        run = self.state.to_dict()
        run["seconds"] = self.state.seconds + time.perf_counter() - self._t_start
        log = self._callbacks.appended_files().get("advice log")
        return {"config": self.config.to_file_dict(), "setup": self.setup(), "run": run, "dataset": self.dataset,
                "regressor": self.regressor.state_dict(), "teacher_rng": self.teacher.rng_state(),
                "advice_log": None if log is None else {"path": str(log), "bytes": log.stat().st_size}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from ``state`` (from :meth:`state_dict`); a state of another config or setup is refused
        with a one-line :class:`~aopi_torch.checkpoint.ConfigMismatch` (a ``ValueError``) before anything
        changes."""
        try:
            theirs = upgrade_config(state.get("config", {}))
        except ValueError as err:
            raise ConfigMismatch(f"{err}; resume with the same settings or start without resume") from None
        ours = self.config.to_dict()
        diff = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
        if diff:
            raise ConfigMismatch(f"it was written by a different config (differs in {', '.join(diff)}); resume with "
                             "the same settings or start without resume")
        regressor = self.make_regressor()
        self.regressor, before = regressor, self.regressor
        setup, want = self.setup(), state.get("setup", {})
        diff = sorted(k for k in set(setup) | set(want) if setup.get(k) != want.get(k))
        if diff:
            self.regressor = before
            raise ConfigMismatch(f"it was written with a different {', '.join(diff)}; resume with the same setup or "
                             "start without resume")
        try:
            regressor.load_state_dict(state["regressor"])
        except (ValueError, KeyError, RuntimeError, TypeError, IndexError) as err:
            self.regressor = before
            raise ValueError(f"regressor state refused ({type(err).__name__}: {err})") from None
        try:
            run_state = RunState(**state["run"])
        except TypeError as err:
            self.regressor = before
            raise ValueError(f"loop state refused ({err})") from None
        self.dataset, self.state = state["dataset"], run_state
        self._policy_ids, self._scored, self._demos_ahead = None, {}, None
        self._note_fit()
        self._t_start = time.perf_counter()
        self.teacher.set_rng_state(state["teacher_rng"])

    # -------------------------------------------------------------------------------- the pieces
    def _env(self, purpose: str, goals_per_row: int) -> Any:
        """The simulator of a rollout ``[E, goals_per_row]`` (its generator unused: rollouts draw counter noise)."""
        key = f"{purpose}-{goals_per_row}"
        if key not in self._envs:
            from .envs import SegwayEnv

            salt = Salt.PRACTICE_ENV if purpose == "practice" else Salt.EVAL_ENV
            kw: dict[str, Any] = {"seed": mix_seeds(self.config.seeds, salt=salt)}
            if self.env_params is not None:
                kw["params"] = self.env_params
            if self.config.max_steps is not None:
                kw["max_steps"] = self.config.max_steps
            self._envs[key] = SegwayEnv(batch_size=[self.E, goals_per_row], **kw)
        return self._envs[key]

    def _keys(self, stream: Stream, counts: torch.Tensor | int, rows: str = "experiments") -> torch.Tensor:
        """Counter-noise keys ``mix_key(seed, stream, count)``, one per experiment (``counts [E]`` or an int) or
        per seed (``rows="seeds"``): an experiment's noise does not depend on the rest of the batch."""
        seeds = self.config.seeds if rows == "seeds" else [s for _, s in self.experiments]
        c = [int(counts)] * len(seeds) if isinstance(counts, int) else [int(x) for x in counts.tolist()]
        return torch.tensor([mix_key(s, int(stream), n) for s, n in zip(seeds, c)], dtype=torch.int64)

    def _demonstrate(self, goals: torch.Tensor, run: int, runs: int = 1) -> TensorDict:
        """The teacher's demonstrations of per-seed ``goals [S, B, 3]`` at ``run`` (per-seed noise streams), or of
        ``goals [S, runs, B, 3]`` at runs ``run … run + runs - 1`` in one call (``[S, runs, B, T]``)."""
        if runs == 1 and goals.dim() == 3:
            return self.teacher.demonstrate(goals, noise_keys=self._keys(Stream.DEMO, run, rows="seeds"))
        keys = torch.stack([self._keys(Stream.DEMO, run + k, rows="seeds") for k in range(runs)], dim=1)
        return self.teacher.demonstrate(goals, noise_keys=keys)

    def _practice_demonstration(self, r: int) -> TensorDict:
        """Practice run ``r``'s demonstrations ``[S, B, T]`` of each seed's practice goals. A teacher that
        demonstrates by key (:class:`~aopi_torch.teachers.base.DemonstratesAhead`) gives the demonstrations of
        the coming runs that some experiment is to get in one call (up to :data:`DEMO_ROWS_AHEAD` executions):
        each row is what it would be alone, so only the number of calls changes."""
        B = self.config.goals_per_round
        if not (isinstance(self.teacher, DemonstratesAhead) and self.teacher.demonstrates_by_key()):
            return self._demonstrate(self.goal_sets.practice[:, (r - 1) * B : r * B], r)
        ahead = self._demos_ahead
        if ahead is None or not ahead[0] <= r < ahead[0] + ahead[1].batch_size[1]:
            cfg = self.config
            wanted = {q for q in range(r, self.max_runs + 1) for e, v in enumerate(self.variant)
                      if q <= int(self.runs[e]) and variant_entry(v).mode_at(q, demo_runs=cfg.fb_h_demo_runs) == "more_demo"}
            k = 1
            while r + k in wanted and (k + 1) * self.S * B <= DEMO_ROWS_AHEAD:
                k += 1
            goals = self.goal_sets.practice[:, (r - 1) * B : (r - 1 + k) * B].reshape(self.S, k, B, 3)
            ahead = self._demos_ahead = (r, self._demonstrate(goals, r, runs=k))
        demo = ahead[1][:, r - ahead[0]]
        steps = int(demo["valid"].sum(-1).max())  # the longest of this run's demonstrations
        return demo[..., : max(steps, 1)]

    def _rollout(self, env: Any, goals: torch.Tensor, experiments: torch.Tensor | None = None,
                 noise_keys: torch.Tensor | None = None) -> TensorDict:
        """Execute the current policies on ``goals [E, B, 3]``, or only experiments ``experiments [E']`` on
        ``goals [E', B, 3]`` (then the rollout is ``[E', B, T]`` and ends when *those* are done)."""
        from .envs import rollout
        from .envs.engine import executor_for

        reg, E, subset = self.regressor, self.E, isinstance(self.regressor, SubsetPredictor)

        def policy(obs: torch.Tensor, live: torch.Tensor) -> torch.Tensor:
            # speed: the regressor is asked only about the experiments rolled out and the executions not yet
            # ended (the others' actions are discarded): the same actions, a fraction of the kernel sums
            with torch.no_grad():
                return predict_live(reg, obs, live, experiments, E, subset=subset)

        noise = None if noise_keys is None else CounterNoise(noise_keys)
        run = (executor_for(reg, experiments) or rollout) if self.executor is None else self.executor
        return run(env, policy, goals, max_steps=self.config.max_steps, noise=noise, policy_live=True)

    def _fit(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        report = self.regressor.fit(self.dataset)
        self._note_fit(report.extra.get("refitted"))
        mse = torch.as_tensor(report.fit_error, dtype=torch.float32).reshape(-1).expand(self.E)
        name = "loocv_mse" if report.criterion == "loo_mse" else report.criterion  # the TensorBoard tag fit/NAME
        return mse, {name: mse, **report.scalars}

    def _note_fit(self, refitted: Any = None) -> None:
        """Update each experiment's policy identity after a fit (or a restore): a digest of the regressor's state
        of that experiment (:func:`experiment_digests`). An experiment the regressor reports it did not re-fit
        (``FitReport.extra["refitted"] [E]`` False: the kernel regressor keeps its data and Σ⁻¹ bit for bit)
        keeps its identity. None for a regressor whose experiments may interact or whose state is not all per
        experiment: then nothing is reused."""
        if not isinstance(self.regressor, SubsetPredictor):
            self._policy_ids = None
            return
        keep = None
        if self._policy_ids is not None and isinstance(refitted, torch.Tensor) and refitted.dtype == torch.bool \
                and tuple(refitted.shape) == (self.E,):
            keep = (~refitted).tolist()
        redo = [e for e in range(self.E) if keep is None or not keep[e]]
        fresh = experiment_digests(self.regressor.state_dict(), self.E, redo) if redo else {}
        if fresh is None:
            self._policy_ids = None
            return
        old = self._policy_ids
        self._policy_ids = [fresh[e] if e in fresh else old[e] for e in range(self.E)]  # type: ignore[index]

    def _feedback_round(self, goals_s: torch.Tensor, sub: torch.Tensor, r: int) -> None:
        """Execute (lines 4-9) the experiments ``sub [E']`` that get feedback, take the teacher's advice (line
        10) and add F3MRP's corrected points (lines 11-18, ``Source.CORRECTION``)."""
        st, E, B, n_ops = self.state, self.E, self.config.goals_per_round, len(self.operators)
        ro = self._rollout(self._env("practice", B), goals_s[self.seed_index[sub]], experiments=sub,
                           noise_keys=self._keys(Stream.PRACTICE, r)[sub])
        advice = self.teacher.advise(ro, run=r)  # exp indexes into sub
        self._callbacks.on_advice(self, ro, advice, r)  # the advice log
        if self.config.protocol == "source":  # Algorithm 1, line 10: one segment, one operator per execution
            advice = first_advice_per_execution(advice)
        if advice.batch_size[0] > 0:
            rows = corrections(ro, advice, run=r, operators=self.operators)  # [E', M]
            full: dict[str, Any] = {}
            for key, v in rows.items():
                if isinstance(v, torch.Tensor):
                    t = torch.full((E, *v.shape[1:]), -1 if key == "operator" else 0, dtype=v.dtype)
                    t[sub] = v
                    full[key] = t
                else:
                    full[key] = v
            self.dataset.append(**full)
            exp = sub[advice["exp"]]
            st.operator_counts[:, r] = torch.bincount(exp * n_ops + advice["operator"],
                                                      minlength=E * n_ops).reshape(E, n_ops)
            st.effort[:, r, _EFF["advice"]] = st.operator_counts[:, r].sum(-1)
            st.effort[:, r, _EFF["points_labelled"]] += full["mask"].sum(-1)
        st.effort[sub, r, _EFF["shown"]] += B
        st.effort[sub, r, _EFF["watched_steps"]] += ro["valid"].sum((-1, -2))
        # what the person did at the page (accepted / edited / refused a proposal, or composed) and its KLM actions
        assist = self.teacher.last_assist if isinstance(self.teacher, ReportsAssist) else None
        st.effort[sub, r, _EFF["proposed"]:] += page_effort(advice, assist, len(sub), B, self.operators)

    def _interactive_round(self, goals: torch.Tensor, sub: torch.Tensor, run: int, dagger: torch.Tensor) -> None:
        """One DAgger / HG-DAgger practice round for experiments ``sub [E']`` on ``goals [E', B, 3]``: the
        learner executes with the expert mixed in (DAgger, β) or taking over (HG-DAgger); the expert's labels
        of every visited state (DAgger) or the takeover steps (HG-DAgger) join D."""
        reg, E, effort = self.regressor, self.E, self.state.effort
        env = self._env("practice", goals.shape[1])

        def learner(obs: torch.Tensor) -> torch.Tensor:
            return predict_experiments(reg, obs, sub, E)

        beta = torch.where(dagger, linear_beta(run), 0.0)
        ro, expert_act, drove = expert_rollout(
            env.consts, learner, self.expert.ideal_action, goals, beta=beta, gate=~dagger,
            keys=self._keys(Stream.PRACTICE, run)[sub], max_steps=self.config.max_steps or env.max_steps,
            supervisor=None if bool(dagger.any()) else self.supervisor,
        )
        valid = ro["valid"].to(torch.bool)
        obs, act, keep = labelled_rows(ro, expert_act, drove, dagger=dagger, consts=env.consts)
        B, T = valid.shape[1:]
        obs_f, act_f = obs.new_zeros(E, B * T, obs.shape[-1]), act.new_zeros(E, B * T, 2)
        mask_f = torch.zeros(E, B * T, dtype=torch.bool)
        obs_f[sub], act_f[sub], mask_f[sub] = obs, act, keep
        step = torch.arange(T).repeat(B).expand(E, B * T)
        for source, rows in ((Source.EXPERT_LABEL, dagger), (Source.TAKEOVER, ~dagger)):
            who = torch.zeros(E, dtype=torch.bool)
            who[sub[rows]] = True
            if bool(who.any()):
                self.dataset.append(obs_f, act_f, mask=mask_f & who[:, None], source=int(source), run=run, step=step)
        # a live execution nobody watched (the person let it run unattended) was neither shown nor approved
        seen = self.supervisor is None or bool(dagger.any()) or self.supervisor.last_attended()
        effort[sub, run, _EFF["shown"]] += B if seen else 0
        effort[sub, run, _EFF["watched_steps"]] += valid.sum((-1, -2)) if seen else 0
        effort[sub, run, _EFF["points_labelled"]] += keep.sum(-1)
        effort[sub, run, _EFF["takeovers"]] += (drove.any(-1) & ~dagger[:, None]).sum(-1)
        effort[sub, run, _EFF["takeover_steps"]] += (drove & ~dagger[:, None, None]).sum((-1, -2))

    def _append_demos(self, demo: TensorDict, who: torch.Tensor, *, source: Source, run: int) -> None:
        """Append per-seed demonstrations ``[S, B, T]`` to the experiments ``who [E]`` (bool) of each seed."""
        S, B, T = demo.batch_size
        si = self.seed_index
        valid = demo["valid"].to(torch.bool).reshape(S, B * T)[si]
        self.dataset.append(demo["observation"].reshape(S, B * T, -1)[si], demo["action"].reshape(S, B * T, -1)[si],
                            mask=valid & who[:, None], source=int(source), run=run,
                            step=torch.arange(T).repeat(B).expand(S, B * T)[si])


def experiment_digests(state: dict[str, Any], num_experiments: int, experiments: Sequence[int]) -> dict[int, bytes] | None:
    """A digest of each experiment's part of a regressor ``state`` (its ``state_dict()``): every tensor's row
    ``e`` (with its dtype and shape) and every other value (shared by all experiments), walked in a fixed order.
    Two experiments with equal digests hold bit-identical state, so (their experiments not interacting) give
    the same predictions. None when some tensor does not lead with the experiments' dim: then the state
    cannot be split by experiment.

    >>> a = experiment_digests({"w": torch.tensor([[1.0], [1.0], [2.0]]), "k": 3}, 3, [0, 1, 2])
    >>> a[0] == a[1], a[0] == a[2]
    (True, False)
    """
    shared = hashlib.blake2b(digest_size=16)
    per = {e: hashlib.blake2b(digest_size=16) for e in experiments}

    def walk(path: str, value: Any) -> bool:
        if isinstance(value, torch.Tensor):
            if value.dim() == 0 or value.shape[0] != num_experiments:
                return False
            head = f"{path}:{value.dtype}:{tuple(value.shape[1:])}".encode()
            for e, h in per.items():
                h.update(head)
                h.update(value[e].detach().contiguous().cpu().reshape(-1).view(torch.uint8).numpy().tobytes())
            return True
        if isinstance(value, dict):
            return all(walk(f"{path}/{k!s}", value[k]) for k in sorted(value, key=str))
        if isinstance(value, (list, tuple)):
            shared.update(f"{path}:{type(value).__name__}{len(value)}".encode())
            return all(walk(f"{path}/{i}", v) for i, v in enumerate(value))
        shared.update(f"{path}={value!r};".encode())
        return True

    if not walk("", state):
        return None
    common = shared.digest()
    return {e: h.digest() + common for e, h in per.items()}
