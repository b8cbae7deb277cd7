"""Teachers: they demonstrate and advise (scripted, recorded-human, live human)."""

from __future__ import annotations

from .base import Teacher
from .log import AdviceLog, execution_fingerprint, read_advice_log
from .recorded import RecordedTeacher
from .scripted import ScriptedTeacher

__all__: list[str] = []
__all__ += ["Teacher", "AdviceLog", "execution_fingerprint", "read_advice_log", "RecordedTeacher", "ScriptedTeacher"]
