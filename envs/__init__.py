"""Batched Segway RMP simulator and goal sets for the positioning task."""

from __future__ import annotations

from .features import ACT_DIM, OBS_DIM, positioning_features, wrap_angle

__all__ = ["positioning_features", "wrap_angle", "OBS_DIM", "ACT_DIM"]
