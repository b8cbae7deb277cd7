"""Policy derivation: the Regressor protocol, the registry, and the built-in regressors."""

from __future__ import annotations

from .base import REGRESSORS, FitReport, Regressor, available, make, register

__all__ = ["Regressor", "FitReport", "REGRESSORS", "register", "make", "available"]
