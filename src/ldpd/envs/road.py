"""The two ramp-merge roads of the paper, built as highway-env road networks.

Node names follow highway-env's merge-v0: main road ``a -> b -> c -> d`` (before the merge,
merge zone, after), ramp ``j -> k -> b`` (straight, sine) joining the merge lane ``b -> c``,
which ends at an obstacle. Lane ids count from the leftmost (y = 0) lane.

    scenario 1                         scenario 2
    y=0    a-b-0 | b-c-0 | c-d-0       y=0   a-b-0 | b-c-0 | c-d-0
    y=4          | b-c-1 |  (merge)    y=4   a-b-1 | b-c-1 | c-d-1
    y=10.5 j-k-0 \\ k-b-0 (ramp)        y=8         | b-c-2 |  (merge)
                                       y=14.5 j-k-0 \\ k-b-0 (ramp)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class LaneSpec:
    """One lane, backend-neutral: every lane here runs towards +x along a horizontal base line."""

    id: str  # "a-b-0"
    index: tuple[str, str, int]
    kind: str  # "straight" | "sine"
    x0: float
    x1: float
    y: float  # centre line y (for a sine lane: of its base line)
    width: float
    forbidden: bool
    amplitude: float = 0.0
    pulsation: float = 0.0
    phase: float = 0.0
    speed_limit: float = 20.0

    def centre_y(self, x: np.ndarray | float) -> np.ndarray | float:
        if self.kind == "sine":
            return self.y + self.amplitude * np.sin(self.pulsation * (np.asarray(x) - self.x0) + self.phase)
        return self.y + 0.0 * np.asarray(x)

    @property
    def length(self) -> float:
        return self.x1 - self.x0


@dataclass(frozen=True)
class RoadSpec:
    """The road's geometry as arrays and ids: what tools, recorders and array physics read."""

    scenario: int
    lanes: tuple[LaneSpec, ...]
    main_lanes: int
    merge_lane: str  # id of the acceleration lane
    conflict_lane: str  # id of the main lane the merge lane joins
    merge_start: float
    merge_end: float  # obstacle position
    length: float
    obstacle: tuple[float, float]
    lane_ids: tuple[str, ...] = field(default=())

    def lane(self, lane_id: str) -> LaneSpec:
        for lane in self.lanes:
            if lane.id == lane_id:
                return lane
        raise KeyError(f"no lane {lane_id!r}; lanes: {', '.join(l.id for l in self.lanes)}")

    def polylines(self, step: float = 5.0) -> list[dict]:
        out = []
        for lane in self.lanes:
            n = max(2, int(np.ceil(lane.length / step)) + 1)
            xs = np.linspace(lane.x0, lane.x1, n)
            ys = lane.centre_y(xs)
            out.append(
                {
                    "id": lane.id,
                    "points": np.stack([xs, ys], 1).round(3).tolist(),
                    "width": lane.width,
                    "kind": lane.kind,
                    "forbidden": lane.forbidden,
                }
            )
        return out

    def to_dict(self) -> dict:
        return {"scenario": self.scenario, "length": self.length, "lanes": self.polylines(),
                "merge_lane": self.merge_lane, "conflict_lane": self.conflict_lane,
                "merge_zone": [self.merge_start, self.merge_end]}


def road_spec(cfg: dict) -> RoadSpec:
    ramp, sine, merge, after = (float(e) for e in cfg["ends"])
    w = float(cfg["lane_width"])
    amp = float(cfg["sine_amplitude"])
    limit = float(cfg["speed_limit"])
    n_main = 1 if cfg["scenario"] == 1 else 2
    x_b, x_c = ramp + sine, ramp + sine + merge
    x_d = x_c + after
    lanes: list[LaneSpec] = []
    for i in range(n_main):
        y = i * w
        for a, b, x0, x1 in (("a", "b", 0.0, x_b), ("b", "c", x_b, x_c), ("c", "d", x_c, x_d)):
            lanes.append(LaneSpec(f"{a}-{b}-{i}", (a, b, i), "straight", x0, x1, y, w, False,
                                  speed_limit=limit))
    y_merge = n_main * w
    y_ramp = y_merge + 2 * amp
    lanes.append(LaneSpec("j-k-0", ("j", "k", 0), "straight", 0.0, ramp, y_ramp, w, True,
                          speed_limit=limit))
    lanes.append(LaneSpec("k-b-0", ("k", "b", 0), "sine", ramp, x_b, y_merge + amp, w, True,
                          amplitude=amp, pulsation=2 * np.pi / (2 * sine), phase=np.pi / 2,
                          speed_limit=limit))
    lanes.append(LaneSpec(f"b-c-{n_main}", ("b", "c", n_main), "straight", x_b, x_c, y_merge, w,
                          True, speed_limit=limit))
    return RoadSpec(
        scenario=cfg["scenario"],
        lanes=tuple(lanes),
        main_lanes=n_main,
        merge_lane=f"b-c-{n_main}",
        conflict_lane=f"b-c-{n_main - 1}",
        merge_start=x_b,
        merge_end=x_c,
        length=x_d,
        obstacle=(x_c, y_merge),
        lane_ids=tuple(l.id for l in lanes),
    )


def build_road(spec: RoadSpec, np_random, record_history: bool = False):
    """A highway-env ``Road`` for the spec, with the obstacle at the end of the merge lane."""
    from highway_env.road.lane import LineType, SineLane, StraightLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.objects import Obstacle

    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    net = RoadNetwork()
    for lane in spec.lanes:
        a, b, i = lane.index
        if lane.kind == "sine":
            obj = SineLane([lane.x0, lane.y], [lane.x1, lane.y], lane.amplitude, lane.pulsation,
                           lane.phase, width=lane.width, line_types=[c, c],
                           forbidden=lane.forbidden, speed_limit=lane.speed_limit)
        else:
            if (a, b) == ("j", "k"):
                lines = [c, c]
            elif lane.id == spec.merge_lane:
                lines = [n, c]
            else:
                left = c if i == 0 else n
                right = c if i == spec.main_lanes - 1 else s
                if (a, b) == ("b", "c") and i == spec.main_lanes - 1:
                    right = s  # striped towards the merge lane: merging is allowed here
                lines = [left, right]
            obj = StraightLane([lane.x0, lane.y], [lane.x1, lane.y], width=lane.width,
                               line_types=lines, forbidden=lane.forbidden,
                               speed_limit=lane.speed_limit)
        net.add_lane(a, b, obj)
    road = Road(network=net, np_random=np_random, record_history=record_history)
    road.objects.append(Obstacle(road, np.array(spec.obstacle, dtype=float)))
    return road
