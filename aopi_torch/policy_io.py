"""Saving a trained batch and loading it back for evaluation (``aopi train --out DIR``, ``aopi eval DIR``).

A run folder holds ``config.json``, ``experiments.json``, ``dataset/`` (Dataset memmap + manifest),
``regressor.pt`` (the regressor's ``state_dict``) and ``regressor.json`` (its registry name and class, so a
run trained with a factory is not silently loaded into the registry's regressor): state and config, never
pickled objects. Loading
rebuilds the regressor from ``config.regressor`` (a registry name) or from a factory the caller passes.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict

from .config import TrainConfig
from .dataset import Dataset
from .metrics import FinalErrors, final_errors

if TYPE_CHECKING:
    from .regressors import Regressor
    from .trainer import TrainResult

__all__ = ["SavedPolicy", "evaluate_policy", "load_policy", "save_result"]

_RUN_FILES = ("config.json", "experiments.json", "dataset", "regressor.pt")


def save_result(result: TrainResult, out_dir: str | Path) -> Path:
    """Write what ``aopi eval`` needs, no pickled objects: ``config.json``, ``experiments.json``,
    ``dataset/`` (Dataset memmap + manifest) and ``regressor.pt`` (the regressor's ``state_dict``).

    :func:`load_policy` rebuilds the regressor from ``config.regressor`` (a registry name); a run whose
    regressor is not registered where it is loaded needs ``load_policy(dir, regressor=factory)``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result.config.save(out / "config.json")
    (out / "experiments.json").write_text(json.dumps(
        [{"name": f"{v}-seed{s}", "variant": v, "seed": s, "practice_runs": int(n)}
         for (v, s), n in zip(result.experiments, result.practice_runs.tolist())], indent=2) + "\n")
    result.dataset.save(out / "dataset")
    torch.save(result.regressor.state_dict(), out / "regressor.pt")
    (out / "regressor.json").write_text(json.dumps({"name": result.config.regressor,
                                                    "class": _class_path(result.regressor)}, indent=2) + "\n")
    return out


def _class_path(obj: Any) -> str:
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


@dataclass
class SavedPolicy:
    """A trained batch loaded back: config, experiment list, Dataset ``[E, ·]`` and fitted regressor."""

    config: TrainConfig
    experiments: list[dict[str, Any]]
    dataset: Dataset
    regressor: Any


def load_policy(run_dir: str | Path, *, regressor: Callable[[], Regressor] | None = None) -> SavedPolicy:
    """Load what :func:`save_result` wrote; a folder that does not hold it is refused with one line.

    regressor: a zero-argument factory for the saved regressor, used instead of the registry (needed when
    ``config.regressor`` is not a registered name here, e.g. a plug-in registered only in the training
    script); its ``load_state_dict`` receives ``regressor.pt``.

    >>> load_policy("/nonexistent")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: /nonexistent: not a saved training run (missing config.json, ...); write one with `aopi train --out DIR`
    """
    from .regressors import REGRESSORS, make

    d = Path(run_dir)
    missing = [n for n in _RUN_FILES if not (d / n).exists()]
    if missing:
        raise ValueError(f"{d}: not a saved training run (missing {', '.join(missing)}); "
                         "write one with `aopi train --out DIR`")
    config = TrainConfig.load(d / "config.json")
    if regressor is None and config.regressor not in REGRESSORS:
        known = ", ".join(sorted(REGRESSORS)) or "none"
        raise ValueError(f"{d}: regressor {config.regressor!r} is not a registered name (registered: {known}); "
                         "register it first, or load with load_policy(run_dir, regressor=<factory>)")
    experiments = json.loads((d / "experiments.json").read_text())
    dataset = Dataset.load(d / "dataset")
    if dataset.num_experiments != len(experiments):
        raise ValueError(f"{d}: dataset has {dataset.num_experiments} experiments, experiments.json "
                         f"lists {len(experiments)}")
    state = torch.load(d / "regressor.pt", weights_only=True)
    reg = regressor() if regressor is not None else make(config.regressor, **config.regressor_kwargs)
    meta = d / "regressor.json"  # absent in runs saved by earlier versions
    if meta.exists():
        trained = json.loads(meta.read_text()).get("class")
        if trained is not None and trained != _class_path(reg):
            raise ValueError(f"{d}: the policy was trained with {trained}, not {_class_path(reg)} "
                             "(a factory passed to the Trainer is not recorded by name); load with "
                             "load_policy(run_dir, regressor=<factory>)")
    reg.load_state_dict(state)
    return SavedPolicy(config, experiments, dataset, reg)


def evaluate_policy(
    regressor: Any,
    goals: torch.Tensor,
    *,
    seed: int = 0,
    env_params: Any = None,
    max_steps: int | None = None,
) -> tuple[FinalErrors, TensorDict]:
    """Roll a batched-fitted regressor out on ``goals [E, N, 3]`` (true-pose scoring).

    Returns ``(FinalErrors [E, N], rollout [E, N, T])``.
    """
    from .envs import SegwayEnv, final_pose, rollout

    kw: dict[str, Any] = {"seed": int(seed)}
    if env_params is not None:
        kw["params"] = env_params
    if max_steps is not None:
        kw["max_steps"] = max_steps
    env = SegwayEnv(batch_size=list(goals.shape[:2]), **kw)

    def policy(obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return regressor.predict(obs)

    ro = rollout(env, policy, goals, max_steps=max_steps)
    return final_errors(final_pose(ro), goals), ro
