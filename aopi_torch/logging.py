"""The one thin logger of the library: TensorBoard, one run folder per experiment.

Library code never prints; it hands numbers to a :class:`TensorBoardLogger`. Values arrive batched over the
experiments (``[E]``) and are written to ``logdir/<run_name>/`` of each experiment, so TensorBoard shows
each seed × variant as its own run. ``TensorBoardLogger(None, names)`` is the silent logger (no files).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

__all__ = ["TensorBoardLogger"]


def _hparam_value(v: Any) -> Any:
    if isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, torch.Tensor) and v.numel() == 1:
        return v.item()
    return str(v)


class TensorBoardLogger:
    """Wraps one ``torch.utils.tensorboard.SummaryWriter`` per experiment.

    logdir: root folder (``None``: log nothing); run_names: ``[E]`` folder names, one per experiment.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     log = TensorBoardLogger(d, ["seed0-fb", "seed0-base"])
    ...     log.scalars("data/size", torch.tensor([910.0, 900.0]), step=1)
    ...     log.close()
    ...     sorted(os.listdir(d))
    ['seed0-base', 'seed0-fb']
    """

    def __init__(self, logdir: str | os.PathLike | None, run_names: Sequence[str], *, flush_secs: int = 30):
        self.run_names = list(run_names)
        if len(set(self.run_names)) != len(self.run_names):
            raise ValueError("run names must be distinct")
        self.logdir = None if logdir is None else Path(logdir)
        self._writers: list[Any] = []
        if self.logdir is not None:
            from torch.utils.tensorboard import SummaryWriter

            self._writers = [
                SummaryWriter(log_dir=str(self.logdir / name), flush_secs=flush_secs) for name in self.run_names
            ]

    @property
    def enabled(self) -> bool:
        return bool(self._writers)

    @property
    def run_dirs(self) -> list[Path]:
        """The run folder of each experiment (empty when disabled)."""
        return [self.logdir / n for n in self.run_names] if self.logdir is not None else []

    def _steps(self, step: int | torch.Tensor | Sequence[int]) -> list[int]:
        if isinstance(step, int):
            return [step] * len(self._writers)
        steps = [int(s) for s in torch.as_tensor(step).flatten().tolist()]
        if len(steps) != len(self._writers):
            raise ValueError(f"got {len(steps)} steps for {len(self._writers)} experiments")
        return steps

    def scalars(
        self, tag: str, values: torch.Tensor | Sequence[float], step: int | torch.Tensor, *, mask: Any = None
    ) -> None:
        """Write ``values[e]`` under ``tag`` in experiment ``e``'s run at ``step`` (an int, or ``[E]`` one
        per experiment); ``mask [E]`` bool skips experiments."""
        if not self._writers:
            return
        vals = torch.as_tensor(values, dtype=torch.float64).flatten().tolist()
        if len(vals) != len(self._writers):
            raise ValueError(f"{tag}: got {len(vals)} values for {len(self._writers)} experiments")
        keep = [True] * len(vals) if mask is None else [bool(m) for m in torch.as_tensor(mask).flatten()]
        for w, v, k, st in zip(self._writers, vals, keep, self._steps(step)):
            if k:
                w.add_scalar(tag, v, global_step=st)

    def scalar_dict(self, values: Mapping[str, torch.Tensor], step: int, *, mask: Any = None) -> None:
        """:meth:`scalars` for each ``tag → [E]`` entry."""
        for tag, v in values.items():
            self.scalars(tag, v, step, mask=mask)

    def figure(self, tag: str, figures: Mapping[int, Figure], step: int | torch.Tensor) -> None:
        """Write ``figures[e]`` (a matplotlib figure; closed afterwards) into experiment ``e``'s run."""
        steps = self._steps(step) if self._writers else []
        for e, fig in figures.items():
            if self._writers:
                self._writers[e].add_figure(tag, fig, global_step=steps[e], close=True)
            else:
                import matplotlib.pyplot as plt

                plt.close(fig)

    def images(self, tag: str, images: torch.Tensor, step: int | torch.Tensor, *, mask: Any = None) -> None:
        """Write ``images[e]`` (``uint8 [E, 3, H, W]``) into experiment ``e``'s run; ``mask [E]`` skips."""
        if not self._writers:
            return
        keep = [True] * len(self._writers) if mask is None else [bool(m) for m in torch.as_tensor(mask).flatten()]
        for e, (w, st) in enumerate(zip(self._writers, self._steps(step))):
            if keep[e]:
                w.add_image(tag, images[e], global_step=st, dataformats="CHW")

    def hparams(self, hparams: Sequence[Mapping[str, Any]], metrics: Sequence[Mapping[str, float]]) -> None:
        """Write the HPARAMS plugin entry of each experiment into its own run folder (one event file)."""
        if not self._writers:
            return
        from torch.utils.tensorboard.summary import hparams as hp_summary

        for w, hp, met in zip(self._writers, hparams, metrics):
            hp = {k: _hparam_value(v) for k, v in hp.items()}
            met = {k: float(v) for k, v in met.items()}
            exp, ssi, sei = hp_summary(hp, met)
            fw = w._get_file_writer()
            fw.add_summary(exp)
            fw.add_summary(ssi)
            fw.add_summary(sei)
            for k, v in met.items():
                w.add_scalar(k, v)

    def purge_from(self, step: int) -> None:
        """Tell TensorBoard to discard what earlier sessions logged at ``step`` and later (a resumed run
        logs those steps again): the ``SessionLog.START`` event ``SummaryWriter(purge_step=...)`` writes."""
        if not self._writers:
            return
        from tensorboard.compat.proto.event_pb2 import Event, SessionLog

        for w in self._writers:
            w._get_file_writer().add_event(Event(step=int(step), session_log=SessionLog(status=SessionLog.START)))

    def flush(self) -> None:
        for w in self._writers:
            w.flush()

    def close(self) -> None:
        for w in self._writers:
            w.close()
        self._writers = []

    def __enter__(self) -> TensorBoardLogger:  # noqa: PYI034
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
