"""A backend-neutral snapshot of the scene: arrays of vehicle states plus the road's geometry.

The teacher's tools, the Safety Checker's prediction and the MCAP recorder read this, never
highway-env objects, so the same code runs on any simulator backend that can fill one in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .road import RoadSpec

CAV, HV = 0, 1

# A Scene's per-vehicle fields; stacked scenes pad them with ROW_FILL (the rest 0) in ROW_DTYPE
# (the rest float64): ldpd.teacher.vectorised.stack_scenes, BatchedMergeEnv.scene_arrays.
VEHICLE_FIELDS = ("vid", "kind", "x", "y", "heading", "speed", "length", "width", "lane",
                  "target_lane", "target_speed", "speed_index", "crashed", "timer")
ROW_FILL = {"vid": -1, "kind": HV, "length": 5.0, "width": 2.0, "speed_index": -1}
ROW_DTYPE = {"vid": np.int64, "kind": np.int8, "lane": np.int64, "target_lane": np.int64,
             "speed_index": np.int64, "crashed": bool}


@dataclass
class Scene:
    road: RoadSpec
    t: float  # seconds since the episode started
    step: int  # decision steps since the episode started
    vid: np.ndarray  # int [N] stable vehicle ids
    kind: np.ndarray  # int8 [N] CAV=0 / HV=1
    x: np.ndarray  # float [N] m
    y: np.ndarray
    heading: np.ndarray  # rad
    speed: np.ndarray  # m/s
    length: np.ndarray
    width: np.ndarray
    lane: np.ndarray  # int [N] index into road.lanes
    target_lane: np.ndarray  # int [N]
    target_speed: np.ndarray  # float [N]
    speed_index: np.ndarray  # int [N], -1 for HVs
    crashed: np.ndarray  # bool [N]
    timer: np.ndarray  # float [N] HVs' MOBIL timer (s)
    agent_vehicle: np.ndarray  # int [A] row of each agent slot's vehicle, -1 if none/not alive
    action_mask: np.ndarray  # bool [A, 5]
    target_speeds: np.ndarray  # the CAVs' five target speeds
    hv_params: dict = field(default_factory=dict)
    # [N, 2] pending collision displacement that highway-env applies at the next step (NaN rows:
    # none); None when the backend has no such thing.
    impact: np.ndarray | None = None
    dt: float = 1.0 / 15
    frames: int = 3  # simulation steps per decision
    # whether a vehicle past the road's end leaves it (the env's remove_exited): a prediction
    # from this scene (the Safety Checker's, the tools') rolls the road on as the env does
    remove_exited: bool = True

    @property
    def n(self) -> int:
        return int(self.x.shape[0])

    def lane_id(self, row: int) -> str:
        return self.road.lanes[int(self.lane[row])].id

    def frame(self) -> dict:
        """The vehicles part of an MCAP frame (see ldpd.record)."""
        return {
            "id": self.vid.astype(np.int64),
            "kind": self.kind.astype(np.int8),
            "x": self.x.astype(np.float64),
            "y": self.y.astype(np.float64),
            "heading": self.heading.astype(np.float64),
            "speed": self.speed.astype(np.float64),
            "length": self.length.astype(np.float64),
            "width": self.width.astype(np.float64),
            "lane": [self.road.lanes[int(i)].id for i in self.lane],
            "alive": ~self.crashed,
            "crashed": self.crashed.copy(),
        }
