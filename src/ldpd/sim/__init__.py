"""Backend-neutral simulation: array re-implementations of the highway-env physics we use."""

from .physics import (
    FOLLOW_UPS,
    HVParams,
    LaneTable,
    SimState,
    Trajectory,
    apply_actions,
    closest_lane,
    lane_table,
    predict,
    speed_to_index,
    step_decision,
    step_frame,
)

__all__ = [
    "FOLLOW_UPS",
    "HVParams",
    "LaneTable",
    "SimState",
    "Trajectory",
    "apply_actions",
    "closest_lane",
    "lane_table",
    "predict",
    "speed_to_index",
    "step_decision",
    "step_frame",
]
