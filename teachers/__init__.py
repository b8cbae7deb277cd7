"""Teachers: they demonstrate and advise (scripted, recorded-human, live human)."""

from __future__ import annotations

__all__: list[str] = []
