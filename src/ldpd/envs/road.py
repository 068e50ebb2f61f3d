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


def _fast_classes():
    """highway-env's Road and RoadNetwork with the two hottest loops vectorised (same results).

    Profiling a hard scene (16 vehicles) put ~28% of a step in the all-pairs collision loop and
    ~20% in the per-vehicle closest-lane search over every lane; both are numpy here.
    """
    # highway-env only here: the RoadSpec users (teacher, recorder, array physics) need none
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.utils import wrap_to_pi

    class FastRoadNetwork(RoadNetwork):
        _arrays = None

        def add_lane(self, _from, _to, lane):
            super().add_lane(_from, _to, lane)
            self._arrays = None

        def _lane_arrays(self):
            if self._arrays is None:
                idx, rows = [], []
                for _from, to_dict in self.graph.items():
                    for _to, lanes in to_dict.items():
                        for _id, l in enumerate(lanes):
                            if abs(l.direction[0] - 1.0) > 0 or l.direction[1] != 0:
                                raise ValueError("FastRoadNetwork supports lanes along +x only")
                            sine = hasattr(l, "amplitude")
                            rows.append((l.start[0], l.start[1], l.length, float(sine),
                                         getattr(l, "amplitude", 0.0), getattr(l, "pulsation", 0.0),
                                         getattr(l, "phase", 0.0)))
                            idx.append((_from, _to, _id))
                self._arrays = (idx, np.array(rows, dtype=float).T)
            return self._arrays

        def get_closest_lane_index(self, position, heading=None):
            # Same formula as AbstractLane.distance_with_heading, for all lanes at once.
            idx, (x0, y0, length, sine, amp, pul, phase) = self._lane_arrays()
            s = position[0] - x0
            wave = amp * np.sin(pul * s + phase) * sine
            r = (position[1] - y0) - wave
            d = np.abs(r) + np.maximum(s - length, 0) + np.maximum(-s, 0)
            if heading is not None:
                lane_heading = np.arctan(amp * pul * np.cos(pul * s + phase)) * sine
                d = d + np.abs(wrap_to_pi(heading - lane_heading))
            return idx[int(np.argmin(d))]

    from highway_env.road.lane import AbstractLane  # (highway-env: see above)
    from highway_env.vehicle.objects import Landmark

    class FastRoad(Road):
        def neighbour_vehicles(self, vehicle, lane_index=None):
            # Road.neighbour_vehicles with the per-object lane projection done in numpy.
            lane_index = lane_index or vehicle.lane_index
            if not lane_index:
                return None, None
            if self.neighbour_vehicles_connected_lanes:
                return super().neighbour_vehicles(vehicle, lane_index)
            lane = self.network.get_lane(lane_index)
            s = lane.local_coordinates(vehicle.position)[0]
            others = [v for v in self.vehicles + self.objects
                      if v is not vehicle and not isinstance(v, Landmark)]
            if not others:
                return None, None
            pos = np.array([v.position for v in others], dtype=float)
            s_v = pos[:, 0] - lane.start[0]
            r = pos[:, 1] - lane.start[1]
            if hasattr(lane, "amplitude"):
                r = r - lane.amplitude * np.sin(lane.pulsation * s_v + lane.phase)
            on = (np.abs(r) <= lane.width / 2 + 1) & (-AbstractLane.VEHICLE_LENGTH <= s_v) & (
                s_v < lane.length + AbstractLane.VEHICLE_LENGTH)
            v_front = v_rear = None
            ahead = np.flatnonzero(on & (s_v >= s))
            if ahead.size:  # ties: the loop keeps the last one it meets
                best = s_v[ahead].min()
                v_front = others[int(ahead[s_v[ahead] == best][-1])]
            behind = np.flatnonzero(on & (s_v < s))
            if behind.size:  # ties: the loop keeps the first one
                best = s_v[behind].max()
                v_rear = others[int(behind[s_v[behind] == best][0])]
            return v_front, v_rear

        def step(self, dt: float) -> None:
            for vehicle in self.vehicles:
                vehicle.step(dt)
            vs, objs = self.vehicles, self.objects
            if not vs:
                return
            # Broad phase in numpy with _is_colliding's own sphere test; the exact polygon test
            # runs only on surviving pairs, in highway-env's order (impacts depend on it).
            allv = vs + objs
            pos = np.array([v.position for v in allv], dtype=float)
            diag = np.array([v.diagonal for v in allv], dtype=float)
            speed = np.array([v.speed for v in vs], dtype=float)
            dx = pos[None, :, 0] - pos[: len(vs), None, 0]
            dy = pos[None, :, 1] - pos[: len(vs), None, 1]
            dist = np.sqrt(dx * dx + dy * dy)  # as np.linalg.norm computes it, not hypot
            near = dist <= (diag[: len(vs), None] + diag[None, :]) / 2 + speed[:, None] * dt
            n = len(vs)
            for i in range(n):
                row = near[i]
                for j in np.flatnonzero(row[i + 1 : n]) + i + 1:
                    vs[i].handle_collisions(vs[j], dt)
                for j in np.flatnonzero(row[n:]):
                    vs[i].handle_collisions(objs[j], dt)

    return FastRoad, FastRoadNetwork


def build_road(spec: RoadSpec, np_random, record_history: bool = False, fast: bool = True):
    """A highway-env ``Road`` for the spec, with the obstacle at the end of the merge lane."""
    # highway-env only here: the RoadSpec users (teacher, recorder, array physics) need none
    from highway_env.road.lane import LineType, SineLane, StraightLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.objects import Obstacle

    if fast:
        Road, RoadNetwork = _fast_classes()  # noqa: N806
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
