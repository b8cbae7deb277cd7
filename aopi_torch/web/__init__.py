"""The F3MRP teacher page: a FastAPI app over a :class:`~aopi_torch.teachers.HumanTeacher` (``aopi teach``) or a
finished session (``aopi review``), plain HTML / JS / SVG shipped in ``static/``, served by uvicorn in a thread.
The JSON API is documented in :mod:`aopi_torch.web.app`."""

from __future__ import annotations

from .app import ReviewSource, create_app
from .server import PageServer

__all__ = ["PageServer", "ReviewSource", "create_app"]
