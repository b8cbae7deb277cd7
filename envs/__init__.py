"""Batched Segway RMP simulator and goal sets for the positioning task."""

from __future__ import annotations

from .features import ACT_DIM, OBS_DIM, positioning_features, wrap_angle
from .goals import (
    DEFAULT_GOAL_BOUNDS,
    GoalSet,
    GoalSetExhausted,
    bounds_from_rollout,
    practice_and_test_sets,
    sample_goals,
)
from .rollout import final_pose, rollout, rollout_from_state
from .segway import SegwayEnv, SegwayParams, SegwayState, segway_step

__all__ = [
    "positioning_features",
    "wrap_angle",
    "OBS_DIM",
    "ACT_DIM",
    "SegwayEnv",
    "SegwayParams",
    "SegwayState",
    "segway_step",
    "rollout",
    "rollout_from_state",
    "final_pose",
    "GoalSet",
    "GoalSetExhausted",
    "DEFAULT_GOAL_BOUNDS",
    "bounds_from_rollout",
    "sample_goals",
    "practice_and_test_sets",
]
