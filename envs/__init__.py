"""Batched Segway RMP simulator and goal sets for the positioning task."""

from __future__ import annotations

from .features import ACT_DIM, OBS_DIM, positioning_features, wrap_angle
from .goals import (
    COMPACT_GOAL_BOUNDS,
    DEFAULT_GOAL_BOUNDS,
    GoalSet,
    GoalSetExhausted,
    bounds_from_rollout,
    practice_and_test_sets,
    sample_goals,
)
from .noise import CounterNoise, mix_key
from .rollout import final_pose, rollout, rollout_from_state
from .segway import SegwayEnv, SegwayParams, SegwayState, segway_step

__all__ = [
    "ACT_DIM",
    "COMPACT_GOAL_BOUNDS",
    "DEFAULT_GOAL_BOUNDS",
    "OBS_DIM",
    "CounterNoise",
    "GoalSet",
    "GoalSetExhausted",
    "SegwayEnv",
    "SegwayParams",
    "SegwayState",
    "bounds_from_rollout",
    "final_pose",
    "mix_key",
    "positioning_features",
    "practice_and_test_sets",
    "rollout",
    "rollout_from_state",
    "sample_goals",
    "segway_step",
    "wrap_angle",
]
