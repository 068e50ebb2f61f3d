"""Backend-neutral simulation: array re-implementations of the highway-env physics we use.

See :mod:`ldpd.sim.physics` and ``docs/safety_checker.md`` (coverage and measured fidelity).
"""

from .physics import (
    FASTER,
    FOLLOW_UPS,
    IDLE,
    LANE_LEFT,
    LANE_RIGHT,
    SLOWER,
    HVParams,
    LaneTable,
    SimState,
    Trajectory,
    apply_actions,
    closest_lane,
    idm_acceleration,
    lane_table,
    mobil,
    neighbours,
    predict,
    speed_to_index,
    step_decision,
    step_frame,
)

__all__ = [
    "FASTER",
    "FOLLOW_UPS",
    "IDLE",
    "LANE_LEFT",
    "LANE_RIGHT",
    "SLOWER",
    "HVParams",
    "LaneTable",
    "SimState",
    "Trajectory",
    "apply_actions",
    "closest_lane",
    "idm_acceleration",
    "lane_table",
    "mobil",
    "neighbours",
    "predict",
    "speed_to_index",
    "step_decision",
    "step_frame",
]
