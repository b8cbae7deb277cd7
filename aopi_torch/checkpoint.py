"""Checkpoints of a running :class:`~aopi_torch.trainer.Trainer`: an exact resume after a kill.

``Trainer.run(checkpoint_dir=DIR, checkpoint_every=k)`` writes a checkpoint after the demonstration phase and
after every ``k``-th practice round (and the last one); ``Trainer.run(checkpoint_dir=DIR, resume=True)`` restores
the latest one and continues with the next round, so the result — curves, final scores, Dataset rows, sizes,
advice counts, ``summary.json`` — is bit-identical to an uninterrupted run's. A checkpoint holds state and
config, no pickled objects::

    DIR/LATEST                      name of the current checkpoint folder (replaced atomically)
    DIR/round-000012/checkpoint.json  format, version, config, setup fingerprint, round, files' sha256
    DIR/round-000012/dataset/       Dataset.save of D
    DIR/round-000012/regressor.pt   the regressor's state_dict (its warm start and generator included)
    DIR/round-000012/state.pt       the loop state (:class:`RunState`) and every generator's state:
                                    the practice and evaluation environments', the teacher's (``rng_state()``)

A checkpoint is written into ``DIR/tmp-round-…``, renamed to ``DIR/round-…``, and only then does ``LATEST``
name it (``os.replace``); older folders are removed afterwards. A kill at any moment therefore leaves
``LATEST`` naming a complete checkpoint, or no ``LATEST`` at all (nothing to resume: a fresh start).

A teacher is checkpointable when it has ``rng_state() -> dict`` and ``set_rng_state(dict)`` (the scripted,
recorded and combined teachers do). An advice log the teacher appends to is cut back, on resume, to its
length at the checkpoint (the rounds after it are advised, and logged, again).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from .dataset import Dataset

if TYPE_CHECKING:
    from .trainer import Trainer

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "Checkpointer", "RunState", "latest_round"]

FORMAT_NAME = "aopi-torch.checkpoint"
FORMAT_VERSION = 1
_LATEST = "LATEST"
_MANIFEST = "checkpoint.json"
_FILES = ("regressor.pt", "state.pt")


@dataclass
class RunState:
    """Everything :meth:`Trainer.run` carries from one round to the next. Tensors are ``[E, ...]``.

    round: the last finished round (0: the demonstration phase); sizes ``[E, R+1]``, added
    ``[E, R+1, n_src]``, operator_counts ``[E, R+1, n_ops]`` (as in ``TrainResult``); curve / curve_mask /
    curve_run: one entry per evaluation so far; done_runs, stopped, since_best, best: the practice-run and
    plateau bookkeeping; env_rng: generator states of the environments (filled on save and restore);
    seconds: compute time of earlier sessions.
    """

    round: int
    sizes: torch.Tensor
    added: torch.Tensor
    operator_counts: torch.Tensor
    done_runs: torch.Tensor
    stopped: torch.Tensor
    since_best: torch.Tensor
    best: torch.Tensor
    curve: list[dict[str, torch.Tensor]] = field(default_factory=list)
    curve_mask: list[torch.Tensor] = field(default_factory=list)
    curve_run: list[torch.Tensor] = field(default_factory=list)
    env_rng: dict[str, torch.Tensor] = field(default_factory=dict)
    seconds: float = 0.0
    #: ``[E, R+1, K]`` teacher-effort counters (``aopi_torch.interactive.EFFORT_KEYS``)
    effort: torch.Tensor | None = None

    @classmethod
    def start(cls, E: int, rounds: int, n_src: int, n_ops: int) -> RunState:
        """The state before the demonstration phase (``rounds = R + 1`` columns).

        >>> RunState.start(2, 4, 3, 9).added.shape
        torch.Size([2, 4, 3])
        """
        from .interactive import EFFORT_KEYS

        z = lambda *shape: torch.zeros(*shape, dtype=torch.int64)
        return cls(0, z(E, rounds), z(E, rounds, n_src), z(E, rounds, n_ops), z(E),
                   torch.zeros(E, dtype=torch.bool), z(E), torch.zeros(E), effort=z(E, rounds, len(EFFORT_KEYS)))

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _goal_digest(trainer: Trainer) -> str:
    h = hashlib.sha256()
    for t in (trainer.goal_sets.demo, trainer.goal_sets.practice, trainer.goal_sets.test):
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().to(torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def _setup(trainer: Trainer) -> dict[str, Any]:
    """What a resume must share with the run beyond the config: who teaches, what fits, on which goals."""
    return {
        "experiments": [list(x) for x in trainer.experiments],
        "regressor": type(trainer.regressor).__qualname__,
        "teacher": type(trainer.teacher).__qualname__,
        "operators": [getattr(op, "name", str(i)) for i, op in enumerate(trainer.operators)],
        "goal_sets": _goal_digest(trainer),
        "env_params": repr(trainer.env_params),
        # the scripted advisor's scoring knobs: a resume under other defaults would advise differently
        "teacher_settings": json.loads(json.dumps(trainer.teacher.state(), default=str))
        if callable(getattr(trainer.teacher, "state", None)) else None,
    }


def _advice_log(teacher: Any) -> Path | None:
    path = getattr(getattr(teacher, "log", None), "path", None)
    return None if path is None else Path(path)


def latest_round(checkpoint_dir: str | os.PathLike[str]) -> int | None:
    """The round of the latest checkpoint in ``checkpoint_dir`` (None: none there); reads only the manifest.

    >>> latest_round("/nonexistent") is None
    True
    """
    d = Path(checkpoint_dir)
    if not (d / _LATEST).is_file():
        return None
    try:
        return int(json.loads((d / (d / _LATEST).read_text().strip() / _MANIFEST).read_text())["round"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


class Checkpointer:
    """Writes and restores the checkpoints of one :class:`Trainer` in ``checkpoint_dir``.

    every: a checkpoint after every ``every``-th practice round (and after the demonstrations and the last
    round). The teacher must have ``rng_state()`` / ``set_rng_state()``; otherwise a ``TypeError`` says so
    before anything runs.
    """

    def __init__(self, checkpoint_dir: str | os.PathLike[str], trainer: Trainer, *, every: int = 1) -> None:
        if int(every) < 1:
            raise ValueError(f"checkpoint_every must be >= 1, got {every}")
        teacher = trainer.teacher
        if not (callable(getattr(teacher, "rng_state", None)) and callable(getattr(teacher, "set_rng_state", None))):
            raise TypeError(f"cannot checkpoint: teacher {type(teacher).__name__} has no rng_state() / "
                             "set_rng_state(), so its random stream could not be resumed")
        teacher.rng_state()  # fails now, not after the first round, when a part of it cannot say
        self.dir = Path(checkpoint_dir)
        self.every = int(every)
        self.trainer = trainer

    def due(self, round_: int, last: int) -> bool:
        """Whether round ``round_`` (0 = demonstrations) of ``last`` ends with a checkpoint."""
        return round_ == 0 or round_ == last or round_ % self.every == 0

    # ------------------------------------------------------------------------------------ save
    def save(self, state: RunState, envs: dict[str, Any]) -> Path:
        """Write ``state`` plus the trainer's Dataset, regressor and generators; returns the new folder."""
        tr = self.trainer
        name = f"round-{state.round:06d}"
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.dir / f"tmp-{name}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        state.env_rng = {k: env.rng.get_state() for k, env in envs.items() if env is not None}
        tr.dataset.save(tmp / "dataset")
        torch.save(tr.regressor.state_dict(), tmp / "regressor.pt")
        torch.save({"run": state.to_dict(), "teacher_rng": tr.teacher.rng_state()}, tmp / "state.pt")
        log = _advice_log(tr.teacher)
        manifest = {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "round": state.round,
            "config": tr.config.to_dict(), "setup": _setup(tr), "capacity": tr.dataset.capacity,
            "advice_log": None if log is None else {"path": str(log), "bytes": log.stat().st_size},
            "files": {f: _sha256(tmp / f) for f in _FILES},
        }
        (tmp / _MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
        final = self.dir / name
        if final.exists():  # a checkpoint of this round from an earlier session, not the one LATEST names
            shutil.rmtree(final)
        os.replace(tmp, final)
        pointer = self.dir / (_LATEST + ".tmp")
        pointer.write_text(name + "\n")
        os.replace(pointer, self.dir / _LATEST)  # the switch: atomic
        for old in self.dir.iterdir():  # earlier checkpoints and leftovers of killed writes
            if old.is_dir() and old.name != name and old.name.startswith(("round-", "tmp-round-")):
                shutil.rmtree(old, ignore_errors=True)
        return final

    # --------------------------------------------------------------------------------- restore
    def restore(self) -> RunState | None:
        """Load the latest checkpoint into the trainer (Dataset, regressor, teacher generators, advice log)
        and return its loop state; None when there is none. A checkpoint of another config or setup, and a
        partial or corrupt one, are refused with a one-line ``ValueError``."""
        tr = self.trainer
        if not (self.dir / _LATEST).is_file():
            return None
        pointed = (self.dir / _LATEST).read_text().strip()
        d = self.dir / pointed

        def refuse(problem: str) -> ValueError:
            return ValueError(f"cannot resume from {d}: {problem}; delete {self.dir} to start over")

        if not pointed.startswith("round-") or not (d / _MANIFEST).is_file():
            raise refuse(f"partial or corrupt checkpoint (no {_MANIFEST})")
        try:
            manifest = json.loads((d / _MANIFEST).read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise refuse(f"corrupt {_MANIFEST} ({type(err).__name__})") from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
            raise refuse(f"not an {FORMAT_NAME} checkpoint")
        if manifest.get("version") != FORMAT_VERSION:
            raise refuse(f"format version {manifest.get('version')!r}, this aopi-torch reads {FORMAT_VERSION}")
        ours = tr.config.to_dict()
        theirs = manifest.get("config", {})
        diff = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
        if diff:
            raise ValueError(f"cannot resume from {d}: it was written by a different config (differs in "
                             f"{', '.join(diff)}); resume with the same settings or start without resume")
        for f in _FILES:
            if not (d / f).is_file():
                raise refuse(f"partial checkpoint ({f} is missing)")
            if _sha256(d / f) != manifest.get("files", {}).get(f):
                raise refuse(f"corrupt checkpoint ({f} fails its sha256 check)")
        try:
            dataset = Dataset.load(d / "dataset")
        except ValueError as err:
            raise refuse(f"corrupt checkpoint dataset ({str(err).split(': ', 1)[-1]})") from None
        # the capacity the run had (capacity decides when D next doubles), so D is the same in every way
        exact = Dataset(dataset.num_experiments, capacity=int(manifest["capacity"]), obs_dim=dataset.obs_dim,
                        act_dim=dataset.act_dim)
        exact.data[:, : dataset.max_length] = dataset.data[:, : dataset.max_length]
        exact.length = dataset.length
        dataset = exact
        state = torch.load(d / "state.pt", weights_only=True)
        tr.dataset = dataset
        tr.regressor = tr._make_regressor()
        setup, want = _setup(tr), manifest.get("setup", {})
        diff = sorted(k for k in set(setup) | set(want) if setup.get(k) != want.get(k))
        if diff:
            raise ValueError(f"cannot resume from {d}: it was written with a different "
                             f"{', '.join(diff)}; resume with the same setup or start without resume")
        try:
            tr.regressor.load_state_dict(torch.load(d / "regressor.pt", weights_only=True))
        except (ValueError, KeyError, RuntimeError) as err:
            raise refuse(f"regressor state refused ({type(err).__name__}: {err})") from None
        log = _advice_log(tr.teacher)
        if log is not None and manifest.get("advice_log") is not None:
            n = int(manifest["advice_log"]["bytes"])
            size = log.stat().st_size if log.exists() else -1
            if size < n:
                raise refuse(f"advice log {log} is shorter ({size} bytes) than at the checkpoint ({n})")
            os.truncate(log, n)  # the rounds after the checkpoint are advised (and logged) again
        tr.teacher.set_rng_state(state["teacher_rng"])
        return RunState(**state["run"])
