"""aopi-torch: A-OPI and F3MRP — policies learned from demonstration, refined by corrective advice."""

from __future__ import annotations

__version__ = "0.1.0"

from .dataset import Dataset, Source  # noqa: E402
from .config import TrainConfig  # noqa: E402
from .trainer import Trainer  # noqa: E402

__all__ = ["__version__", "Dataset", "Source", "TrainConfig", "Trainer"]
