"""Array physics: one highway-env simulation frame of our merge road, in numpy.

This is a re-implementation, on a state of arrays, of exactly what highway-env 1.12.1 does for
the vehicles of :class:`ldpd.envs.merge.MergeEnv` during one frame:

* ``Road.act()`` in row order: every HV (``IDMVehicle.act``: ``follow_road``, MOBIL
  ``change_lane_policy`` with its timer and abort rule, ``steering_control``, IDM on the current
  lane and, while changing lanes, the min with the target lane, ``ACC_MAX`` clip) and every CAV
  (``MDPVehicle``/``ControlledVehicle.act``: ``follow_road``, ``steering_control``,
  ``speed_control``);
* ``Road.step(dt)``: every ``Vehicle.step`` (``clip_actions``, crashed vehicles braking to a stop,
  kinematic bicycle, pending ``impact``, ``on_state_update`` lane), then pairwise collisions in row
  order, vehicles then the obstacle (``handle_collisions`` / ``_is_colliding`` /
  ``utils.are_polygons_intersecting``: spherical pre-check, separating axes, impact transition).

The CAVs' meta-actions are applied by :func:`apply_actions` at the first frame of a decision, as
``MergeEnv.step`` does (``MDPVehicle.act(action)`` for alive agents, then ``Road.act()``).

Geometry is the :class:`~ldpd.envs.road.RoadSpec` (every lane runs along +x: straight lanes and
one sine lane, highway-env's ``StraightLane``/``SineLane`` local coordinates), turned into lane
tables once (:func:`lane_table`). Everything is vectorised over vehicles; the only Python loops
are over lanes (lane ends, a handful), over the HVs that are mid-lane-change (highway-env's abort
rule reads the other vehicles' targets in row order, so it is sequential by nature) and over the
colliding pairs (rare). No highway-env object is touched here.

A state can hold a batch of independent copies (``SimState.tile``): blocks of rows that never
interact, stepped by the same array expressions, which is how :func:`predict` rolls several joint
actions at once (the Safety Checker's candidates) for about the cost of one.

Public API: :class:`SimState` (``from_scene``, ``from_env``, ``copy``, ``tile``, ``block``),
:func:`apply_actions`, :func:`step_frame`, :func:`step_decision`, :func:`predict` ->
:class:`Trajectory`; helpers :func:`neighbours`, :func:`idm_acceleration`, :func:`mobil`,
:func:`closest_lane`, :func:`speed_to_index`. Fidelity and coverage: ``docs/safety_checker.md``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, fields

import numpy as np

from ldpd.envs.config import HV_PARAMS as DEFAULT_HV_PARAMS
from ldpd.envs.scene import HV
from ldpd.vocab import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, N_ACTIONS, SLOWER

from . import cframe
from . import xp as X
from .xp import ns

# ---------------------------------------------------------------------------------------------
# highway-env constants (ControlledVehicle, Vehicle, AbstractLane, RoadObject, utils). A test
# checks them against the installed highway-env.
TAU_ACC = 0.6
TAU_HEADING = 0.2
TAU_LATERAL = 0.6
TAU_PURSUIT = 0.5 * TAU_HEADING
KP_A = 1 / TAU_ACC
KP_HEADING = 1 / TAU_HEADING
KP_LATERAL = 1 / TAU_LATERAL
MAX_STEERING_ANGLE = np.pi / 3
MAX_SPEED = 40.0
MIN_SPEED = -40.0
LANE_VEHICLE_LENGTH = 5.0  # AbstractLane.VEHICLE_LENGTH (on_lane, is_reachable_from, after_end)
NOT_ZERO_EPS = 1e-2
OBSTACLE_SIZE = 2.0  # RoadObject.LENGTH = WIDTH = 2
NEIGHBOUR_MARGIN = 1.0  # Road.neighbour_vehicles: on_lane(..., margin=1)


def not_zero(x: np.ndarray, eps: float = NOT_ZERO_EPS) -> np.ndarray:
    """``utils.not_zero`` element-wise: x if |x| > eps, else +-eps (sign of x, +eps at 0)."""
    xp = ns(x)
    return xp.where(xp.abs(x) > eps, x, xp.where(x >= 0, eps, -eps))


def wrap_to_pi(x: np.ndarray) -> np.ndarray:
    xp = ns(x)
    return xp.mod(x + np.pi, 2 * np.pi) - np.pi


# ---------------------------------------------------------------------------------------------
# Lane tables


@dataclass(frozen=True, eq=False)
class LaneTable:
    """The RoadSpec's lanes as arrays (index = row of ``RoadSpec.lanes``), plus the network's
    topology as highway-env's ``RoadNetwork`` builds it from ``build_road``."""

    ids: tuple[str, ...]
    kind: np.ndarray  # int, 0 straight / 1 sine
    x0: np.ndarray
    y0: np.ndarray  # start y of the (base) line
    length: np.ndarray
    width: np.ndarray
    amp: np.ndarray
    puls: np.ndarray
    phase: np.ndarray
    forbidden: np.ndarray  # bool
    speed_limit: np.ndarray
    road: np.ndarray  # int id of the (from, to) road
    lid: np.ndarray  # id of the lane within its road
    road_n: np.ndarray  # number of lanes of its road
    road_lane: np.ndarray  # [n_roads, max_lanes] lane row of (road, id), -1 if none
    side_left: np.ndarray  # lane row of (from, to, id - 1), -1 if none
    side_right: np.ndarray  # lane row of (from, to, id + 1), -1 if none
    graph_order: np.ndarray  # lane rows in RoadNetwork iteration order (closest-lane ties)
    next_roads: tuple  # per lane: tuple of lane-row arrays, one per next road in graph order
    sine: np.ndarray  # bool, kind == 1
    has_sine: bool
    merge_lane: int
    conflict_lane: int
    merge_start: float
    merge_end: float
    road_end: float
    obstacle: tuple[float, float]
    # The numpy table this one was converted from (``to``); None for a numpy table. Python-level
    # loops over lanes read their per-lane scalars from the host table.
    host: object = None
    xp: object = np

    @property
    def n(self) -> int:
        return len(self.ids)

    @functools.cached_property
    def sine_rows(self) -> list:
        """Rows of the sine lanes (a python list: indexes numpy and torch alike)."""
        return [int(i) for i in np.flatnonzero(self.sine)]

    @property
    def h(self) -> "LaneTable":
        return self if self.host is None else self.host

    def to(self, device="cpu", dtype=None) -> "LaneTable":
        """The same table as torch tensors on ``device`` (float ``dtype``, default float64),
        cached per (device, dtype)."""
        import torch  # optional: only the torch array path needs it

        host = self.h
        dtype = dtype or torch.float64
        key = (str(torch.device(device)), dtype)
        cache = host.__dict__.setdefault("_to_cache", {})
        if key in cache:
            return cache[key]
        xp = X.torch_ns(torch.device(device), dtype)
        kw = {}
        for f in fields(host):
            v = getattr(host, f.name)
            if isinstance(v, np.ndarray):
                v = xp.t(v, float if v.dtype.kind == "f" else None)
            kw[f.name] = v
        kw["next_roads"] = tuple(tuple(xp.t(a) for a in roads) for roads in host.next_roads)
        kw["host"] = host
        kw["xp"] = xp
        out = LaneTable(**kw)
        cache[key] = out
        return out

    def local(self, x: np.ndarray, y: np.ndarray, lanes: np.ndarray | None = None):
        """highway-env ``lane.local_coordinates`` of points: (longitudinal, lateral).

        ``lanes=None``: every lane x every point, shape [n_lanes, P]; else one lane per point.
        """
        xp = self.xp
        if lanes is None:
            s = x - self.x0[:, None]
            r = y - self.y0[:, None]
            if self.has_sine and x.shape[0] <= 256:  # small: one where over every lane
                r = xp.where(self.sine[:, None], r - self.amp[:, None]
                             * xp.sin(self.puls[:, None] * s + self.phase[:, None]), r)
            elif self.has_sine:  # only the sine lanes' rows change (same values as the where)
                k = self.h.sine_rows
                r[k] = r[k] - self.amp[k][:, None] * xp.sin(self.puls[k][:, None] * s[k]
                                                          + self.phase[k][:, None])
            return s, r
        else:
            x0, y0, amp, puls, phase, sine = (self.x0[lanes], self.y0[lanes], self.amp[lanes],
                                              self.puls[lanes], self.phase[lanes], self.sine[lanes])
        # StraightLane: dot(delta, (1, 0)) and dot(delta, (-0, 1)) are exactly dx and dy here.
        s = x - x0
        r = y - y0
        if self.has_sine:
            r = xp.where(sine, r - amp * xp.sin(puls * s + phase), r)
        return s, r

    def heading_at(self, s: np.ndarray, lanes: np.ndarray | None = None) -> np.ndarray:
        xp = self.xp
        if not self.has_sine:
            return xp.zeros(xp.shape(s))
        if lanes is None and s.shape[-1] <= 256:
            return xp.where(self.sine[:, None], xp.arctan(
                self.amp[:, None] * self.puls[:, None] * xp.cos(self.puls[:, None] * s
                                                                 + self.phase[:, None])), 0.0)
        if lanes is None:
            out = xp.zeros(xp.shape(s))
            k = self.h.sine_rows
            out[k] = xp.arctan(self.amp[k][:, None] * self.puls[k][:, None]
                               * xp.cos(self.puls[k][:, None] * s[k] + self.phase[k][:, None]))
            return out
        else:
            amp, puls, phase, sine = (self.amp[lanes], self.puls[lanes], self.phase[lanes],
                                      self.sine[lanes])
        return xp.where(sine, xp.arctan(amp * puls * xp.cos(puls * s + phase)), 0.0)


@functools.lru_cache(maxsize=32)
def lane_table(spec) -> LaneTable:
    """Lane tables of a :class:`~ldpd.envs.road.RoadSpec` (cached per spec)."""
    lanes = spec.lanes
    n = len(lanes)
    roads: list[tuple[str, str]] = []
    for lane in lanes:
        if lane.index[:2] not in roads:
            roads.append(lane.index[:2])
    road_of = np.array([roads.index(l.index[:2]) for l in lanes], dtype=np.int64)
    lid = np.array([l.index[2] for l in lanes], dtype=np.int64)
    road_n = np.array([int((road_of == road_of[i]).sum()) for i in range(n)], dtype=np.int64)
    road_lane = np.full((len(roads), int(road_n.max())), -1, dtype=np.int64)
    for i in range(n):
        road_lane[road_of[i], lid[i]] = i
    side_left = np.array([road_lane[road_of[i], lid[i] - 1] if lid[i] > 0 else -1
                          for i in range(n)], dtype=np.int64)
    side_right = np.array([road_lane[road_of[i], lid[i] + 1] if lid[i] < road_n[i] - 1 else -1
                           for i in range(n)], dtype=np.int64)
    # RoadNetwork.graph: dict _from -> dict _to -> [lanes] in add_lane (spec) order.
    graph: dict[str, dict[str, list[int]]] = {}
    for i, lane in enumerate(lanes):
        a, b, _ = lane.index
        graph.setdefault(a, {}).setdefault(b, []).append(i)
    order = [i for a in graph for b in graph[a] for i in sorted(graph[a][b], key=lambda j: lid[j])]
    next_roads = []
    for lane in lanes:
        _to = lane.index[1]
        nxt = tuple(np.array(sorted(graph[_to][b], key=lambda j: lid[j]), dtype=np.int64)
                    for b in graph.get(_to, {}))
        next_roads.append(nxt)
    kind = np.array([1 if l.kind == "sine" else 0 for l in lanes], dtype=np.int64)
    ids = tuple(l.id for l in lanes)
    return LaneTable(
        ids=ids,
        kind=kind,
        x0=np.array([l.x0 for l in lanes], dtype=float),
        y0=np.array([l.y for l in lanes], dtype=float),
        length=np.array([l.x1 - l.x0 for l in lanes], dtype=float),
        width=np.array([l.width for l in lanes], dtype=float),
        amp=np.array([l.amplitude for l in lanes], dtype=float),
        puls=np.array([l.pulsation for l in lanes], dtype=float),
        phase=np.array([l.phase for l in lanes], dtype=float),
        forbidden=np.array([l.forbidden for l in lanes], dtype=bool),
        speed_limit=np.array([l.speed_limit for l in lanes], dtype=float),
        road=road_of, lid=lid, road_n=road_n, road_lane=road_lane,
        side_left=side_left, side_right=side_right,
        graph_order=np.array(order, dtype=np.int64),
        next_roads=tuple(next_roads),
        sine=kind == 1, has_sine=bool((kind == 1).any()),
        merge_lane=ids.index(spec.merge_lane), conflict_lane=ids.index(spec.conflict_lane),
        merge_start=float(spec.merge_start), merge_end=float(spec.merge_end),
        road_end=float(spec.length), obstacle=tuple(float(v) for v in spec.obstacle),
    )


def closest_lane(lt: LaneTable, x, y, heading) -> np.ndarray:
    """``RoadNetwork.get_closest_lane_index(position, heading)``: argmin of
    ``distance_with_heading`` over the lanes in graph order (first minimum wins)."""
    xp = lt.xp
    s, r = lt.local(x, y)
    if x.shape[0] <= 256:  # small states: dense formulas
        ang = xp.abs(wrap_to_pi(heading - lt.heading_at(s)))
        L = lt.length[:, None]
        d = xp.abs(r) + xp.maximum(s - L, 0) + xp.maximum(0 - s, 0) + 1.0 * ang
        return lt.graph_order[xp.argmin(d[lt.graph_order], axis=0)]
    # Large (batched) states: a straight lane's heading is 0, so its angle term is the same
    # |wrap(heading)| for every straight lane; only the sine lanes need their own. The argmin
    # over the few lanes is a running comparison (first minimum wins, as argmin).
    h = lt.h
    ang0 = xp.abs(wrap_to_pi(heading))
    best = best_d = None
    for row in h.graph_order.tolist():
        sr = s[row]
        if h.sine[row]:
            a = xp.abs(wrap_to_pi(heading - lt.heading_at(sr, xp.full(sr.shape, row))))
        else:
            a = ang0
        d = xp.abs(r[row]) + xp.maximum(sr - float(h.length[row]), 0) \
            + xp.maximum(0 - sr, 0) + 1.0 * a
        if best is None:
            best, best_d = xp.full(sr.shape, row, dtype=np.int64), d
        else:
            better = d < best_d
            best = xp.where(better, row, best)
            best_d = xp.where(better, d, best_d)
    return best


def lane_distance_l1(lt: LaneTable, lane: int, px, py):
    """``lane.distance(position)``: |lateral| + distance beyond either end."""
    xp = lt.xp
    s, r = lt.local(px, py, xp.full(xp.shape(px), lane))
    return xp.abs(r) + xp.maximum(s - lt.length[lane], 0) + xp.maximum(0 - s, 0)


def reachable(lt: LaneTable, lanes: np.ndarray, x, y) -> np.ndarray:
    """``lane.is_reachable_from(position)`` (False for -1 lanes)."""
    xp = lt.xp
    ok = lanes >= 0
    li = xp.where(ok, lanes, 0)
    s, r = lt.local(x, y, li)
    close = (xp.abs(r) <= 2 * lt.width[li]) & (0 <= s) & (s < lt.length[li] + LANE_VEHICLE_LENGTH)
    return ok & ~lt.forbidden[li] & close


# ---------------------------------------------------------------------------------------------
# State


@dataclass(frozen=True)
class HVParams:
    """The HVs' IDM + MOBIL parameters; defaults: the env's table (``ldpd.envs.config``)."""

    ACC_MAX: float = float(DEFAULT_HV_PARAMS["ACC_MAX"])
    COMFORT_ACC_MAX: float = float(DEFAULT_HV_PARAMS["COMFORT_ACC_MAX"])
    COMFORT_ACC_MIN: float = float(DEFAULT_HV_PARAMS["COMFORT_ACC_MIN"])
    DISTANCE_WANTED: float = float(DEFAULT_HV_PARAMS["DISTANCE_WANTED"])
    TIME_WANTED: float = float(DEFAULT_HV_PARAMS["TIME_WANTED"])
    DELTA: float = float(DEFAULT_HV_PARAMS["DELTA"])
    POLITENESS: float = float(DEFAULT_HV_PARAMS["POLITENESS"])
    LANE_CHANGE_MIN_ACC_GAIN: float = float(DEFAULT_HV_PARAMS["LANE_CHANGE_MIN_ACC_GAIN"])
    LANE_CHANGE_MAX_BRAKING_IMPOSED: float = float(
        DEFAULT_HV_PARAMS["LANE_CHANGE_MAX_BRAKING_IMPOSED"])
    LANE_CHANGE_DELAY: float = float(DEFAULT_HV_PARAMS["LANE_CHANGE_DELAY"])

    @classmethod
    def from_dict(cls, d: dict | None) -> "HVParams":
        names = {f.name for f in fields(cls)}
        return cls(**{k: float(v) for k, v in (d or {}).items() if k in names})


_ARRAYS = ("x", "y", "heading", "speed", "length", "width", "kind", "vid", "lane", "target_lane",
           "target_speed", "speed_index", "crashed", "timer", "present", "impact", "has_impact",
           "steering", "acceleration", "agent_vehicle")
_STATIC = ("target_speeds", "obj_x", "obj_y", "obj_heading", "obj_length", "obj_width")


@dataclass
class SimState:
    """Every vehicle's state as arrays, rows in highway-env's ``road.vehicles`` order (the
    Scene's rows). Rows are never removed: a vehicle that leaves the road gets ``present=False``
    and takes no further part (``MergeEnv`` removes it from the road).

    A state may hold ``nb`` independent copies of a scene (a batch, see :meth:`tile`): the
    vehicle arrays are then ``nb`` blocks of ``n_per`` rows, vehicles of different blocks never
    interact, and ``agent_vehicle`` is ``nb`` blocks of ``A`` slots holding global rows. The
    obstacle arrays (``obj_*``) are static and shared by every block."""

    lanes: LaneTable
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    length: np.ndarray
    width: np.ndarray
    kind: np.ndarray  # int8 CAV=0 / HV=1
    vid: np.ndarray
    lane: np.ndarray  # int, row of lanes
    target_lane: np.ndarray
    target_speed: np.ndarray
    speed_index: np.ndarray  # CAVs; -1 for HVs
    crashed: np.ndarray
    timer: np.ndarray  # HVs' MOBIL timer (s)
    present: np.ndarray  # on the road
    impact: np.ndarray  # [n, 2] pending collision displacement (applied at the next step)
    has_impact: np.ndarray  # bool [n]
    steering: np.ndarray  # last low-level action
    acceleration: np.ndarray
    agent_vehicle: np.ndarray  # [nb * A] row per agent slot, -1 if none / not alive
    target_speeds: np.ndarray  # the CAVs' discrete target speeds
    obj_x: np.ndarray  # static obstacles (road.objects), shared by all blocks
    obj_y: np.ndarray
    obj_heading: np.ndarray
    obj_length: np.ndarray
    obj_width: np.ndarray
    hv: HVParams = field(default_factory=HVParams)
    dt: float = 1.0 / 15
    frames: int = 3
    t: float = 0.0
    step: int = 0
    remove_exited: bool = True
    nb: int = 1

    @property
    def n(self) -> int:
        """Rows in total (``nb * n_per``)."""
        return int(self.x.shape[0])

    @property
    def n_per(self) -> int:
        return self.n // self.nb

    @property
    def n_agents(self) -> int:
        """Agent slots per block."""
        return int(self.agent_vehicle.shape[0]) // self.nb

    def copy(self) -> "SimState":
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for name in _ARRAYS:
            kw[name] = X.copy(kw[name])
        return SimState(**kw)

    @property
    def xp(self):
        return self.lanes.xp

    def to(self, device="cpu", dtype=None) -> "SimState":
        """A copy with every array as a torch tensor on ``device`` (floats as ``dtype``, default
        float64): the same functions then step it with torch operations."""
        lt = self.lanes.to(device, dtype)
        xp = lt.xp
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for name in _ARRAYS + _STATIC:
            a = X.to_numpy(kw[name])
            kw[name] = xp.array(a, float if a.dtype.kind == "f" else None)
        kw["lanes"] = lt
        return SimState(**kw)

    def numpy(self) -> "SimState":
        """A copy with numpy arrays (the inverse of :meth:`to`)."""
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for name in _ARRAYS + _STATIC:
            a = X.to_numpy(kw[name])
            kw[name] = np.array(a, dtype=np.float64 if a.dtype.kind == "f" else a.dtype)
        kw["lanes"] = self.lanes.h
        return SimState(**kw)

    def tile(self, nb: int) -> "SimState":
        """A batch of ``nb`` independent copies of this (single) state."""
        if self.nb != 1:
            raise ValueError("tile() needs a single state (nb == 1)")
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        xp = self.xp
        for name in _ARRAYS:
            a = kw[name]
            kw[name] = xp.tile(a, (nb,) + (1,) * (a.ndim - 1))
        av = self.agent_vehicle
        offs = xp.repeat(xp.arange(nb) * self.n, av.shape[0])
        kw["agent_vehicle"] = xp.where(xp.tile(av, (nb,)) >= 0, xp.tile(av, (nb,)) + offs, -1)
        kw["nb"] = int(nb)
        return SimState(**kw)

    def block(self, b: int) -> "SimState":
        """Block ``b`` of a batch as a single state."""
        N, A = self.n_per, self.n_agents
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for name in _ARRAYS:
            a = kw[name]
            kw[name] = X.copy(a[b * A:(b + 1) * A] if name == "agent_vehicle" else a[b * N:(b + 1) * N])
        kw["agent_vehicle"] = self.xp.where(kw["agent_vehicle"] >= 0, kw["agent_vehicle"] - b * N, -1)
        kw["nb"] = 1
        return SimState(**kw)

    def alive_agents(self) -> np.ndarray:
        """bool [nb * A]: slots whose CAV is on the road and not crashed (``MergeEnv._alive``)."""
        av = self.agent_vehicle
        row = self.xp.where(av >= 0, av, 0)
        return (av >= 0) & self.present[row] & ~self.crashed[row]

    @classmethod
    def from_scene(cls, scene, impact: np.ndarray | None = None,
                   remove_exited: bool | None = None) -> "SimState":
        """A state from a :class:`~ldpd.envs.scene.Scene`.

        A Scene's ``impact`` [N, 2] (NaN rows = none) restores highway-env's pending collision
        displacement (applied one frame after the overlap was detected); ``impact=`` overrides
        it. Without it the first frame after a collision can differ. ``remove_exited``: the
        scene's own (its env's setting) unless given."""
        if remove_exited is None:
            remove_exited = bool(scene.remove_exited)
        lt = lane_table(scene.road)
        n = scene.n
        if impact is None:
            impact = getattr(scene, "impact", None)
        if impact is None:
            imp = np.zeros((n, 2))
            has = np.zeros(n, dtype=bool)
        else:
            impact = np.asarray(impact, dtype=float).reshape(n, 2)
            has = ~np.isnan(impact).any(axis=1)
            imp = np.where(has[:, None], impact, 0.0)
        ox, oy = lt.obstacle

        def arr(v, dtype):
            return np.array(v, dtype=dtype)  # always a copy

        return cls(
            lanes=lt,
            x=arr(scene.x, float), y=arr(scene.y, float), heading=arr(scene.heading, float),
            speed=arr(scene.speed, float), length=arr(scene.length, float),
            width=arr(scene.width, float), kind=arr(scene.kind, np.int8),
            vid=arr(scene.vid, np.int64), lane=arr(scene.lane, np.int64),
            target_lane=arr(scene.target_lane, np.int64),
            target_speed=arr(scene.target_speed, float),
            speed_index=arr(scene.speed_index, np.int64), crashed=arr(scene.crashed, bool),
            timer=arr(scene.timer, float), present=np.ones(n, dtype=bool),
            impact=imp, has_impact=has, steering=np.zeros(n), acceleration=np.zeros(n),
            agent_vehicle=arr(scene.agent_vehicle, np.int64),
            target_speeds=arr(scene.target_speeds, float),
            obj_x=np.array([ox]), obj_y=np.array([oy]), obj_heading=np.zeros(1),
            obj_length=np.full(1, OBSTACLE_SIZE), obj_width=np.full(1, OBSTACLE_SIZE),
            hv=HVParams.from_dict(scene.hv_params),
            dt=float(scene.dt), frames=int(scene.frames), t=float(scene.t), step=int(scene.step),
            remove_exited=remove_exited,
        )

    @classmethod
    def from_env(cls, env) -> "SimState":
        """``from_scene(env.scene())`` plus the vehicles' pending collision impacts (the one piece
        of highway-env state a Scene does not carry). Only reads the env."""
        impact = np.array([v.impact if getattr(v, "impact", None) is not None else (np.nan, np.nan)
                           for v in env.road.vehicles], dtype=float).reshape(-1, 2)
        return cls.from_scene(env.scene(), impact=impact,
                              remove_exited=bool(env.cfg.get("remove_exited", True)))


# ---------------------------------------------------------------------------------------------
# Frame context. Positions do not change during Road.act(), so the lane coordinates of every
# object on every lane, the neighbour tables and the per-vehicle IDM terms are computed once.


@functools.lru_cache(maxsize=64)
def _block_cols(B: int, N: int, Mo: int) -> np.ndarray:
    """[B, N + Mo]: the object columns a vehicle of block b can see (its block's vehicles, then
    the shared obstacles)."""
    return np.concatenate([np.arange(B * N).reshape(B, N),
                           np.broadcast_to(np.arange(B * N, B * N + Mo), (B, Mo))], axis=1)


_XCACHE: dict = {}


def _cached(xp, fn, *args):
    """``fn(*args)`` (an lru-cached numpy index table) in namespace ``xp`` (cached per device)."""
    if xp is np:
        return fn(*args)
    key = (fn.__name__, args, str(xp.device))
    out = _XCACHE.get(key)
    if out is None:
        v = fn(*args)
        out = _XCACHE[key] = tuple(xp.t(a) for a in v) if isinstance(v, tuple) else xp.t(v)
    return out


class _Ctx:
    __slots__ = ("xp", "B", "N", "BN", "K", "ox", "ov", "oc", "os", "ovx", "ovy", "x0e", "free",
                 "gap0", "S", "on", "S3", "on3")

    def __init__(self, st: SimState):
        lt, hp = st.lanes, st.hv
        xp = self.xp = lt.xp
        B, N, Mo = st.nb, st.n_per, st.obj_x.shape[0]
        self.B, self.N, self.BN, self.K = B, N, B * N, N + Mo
        self.ox = xp.concatenate([st.x, st.obj_x])
        oh = xp.concatenate([st.heading, st.obj_heading])
        self.ov = xp.concatenate([st.speed, xp.zeros(Mo)])
        self.oc, self.os = xp.cos(oh), xp.sin(oh)
        self.ovx, self.ovy = self.ov * self.oc, self.ov * self.os
        # Every object on every lane: local coordinates and on_lane(margin=1).
        S, LAT = lt.local(self.ox, xp.concatenate([st.y, st.obj_y]))
        on = ((xp.abs(LAT) <= lt.width[:, None] / 2 + NEIGHBOUR_MARGIN)
              & (-LANE_VEHICLE_LENGTH <= S) & (S < lt.length[:, None] + LANE_VEHICLE_LENGTH))
        on[:, :self.BN] &= st.present
        self.S, self.on = S, on
        self.S3 = self.on3 = None
        # IDM terms of each vehicle as an ego (its own lane's speed limit and coordinates).
        A = hp.COMFORT_ACC_MAX
        v0 = xp.clip(st.target_speed, 0, lt.speed_limit[st.lane])
        self.free = A * (1 - xp.power(xp.maximum(st.speed, 0) / xp.abs(not_zero(v0)), hp.DELTA))
        self.gap0 = hp.DISTANCE_WANTED + st.speed * hp.TIME_WANTED
        self.x0e = lt.x0[st.lane]

    def neigh(self, e: np.ndarray, lanes: np.ndarray, rear: bool = True):
        """``Road.neighbour_vehicles(vehicle e, lane)`` for Q (e, lane) pairs, over the vehicles
        of e's block then the objects, those on_lane(margin=1) of the lane. front: s_e <= s_o,
        the smallest s_o, a later object wins ties; rear: s_o < s_e, the largest s_o, the first
        wins ties. Global object indices, -1 for None."""
        xp = self.xp
        Q = e.shape[0]
        if self.B == 1:
            cols = None
            Sq, onq = self.S[lanes], self.on[lanes]
            notself = xp.arange(self.K)[None, :] != e[:, None]
        else:
            # Row gathers of per-block tables [L, B, K] (columns: the block's vehicles, then
            # the shared objects) instead of element gathers of the flat ones.
            if self.S3 is None:
                self._blocked()
            blk = e // self.N
            cols = blk
            Sq, onq = self.S3[lanes, blk], self.on3[lanes, blk]
            notself = xp.arange(self.K)[None, :] != (e - blk * self.N)[:, None]
        se = self.S[lanes, e][:, None]
        cand = onq & notself
        fr = cand & (se <= Sq)
        fk = self.K - 1 - xp.argmin(X.flip_last(xp.where(fr, Sq, xp.inf)), axis=1)
        if cols is not None:
            fk = self._glob(cols, fk)
        front = xp.where(fr.any(axis=1), fk, -1)
        if not rear:
            return front, None
        rr = cand & (Sq < se)
        rk = xp.argmax(xp.where(rr, Sq, -xp.inf), axis=1)
        if cols is not None:
            rk = self._glob(cols, rk)
        return front, xp.where(rr.any(axis=1), rk, -1)

    def _glob(self, blk, k):
        """Block-local column k of block blk -> global object index."""
        return self.xp.where(k < self.N, blk * self.N + k, self.BN + (k - self.N))

    def _blocked(self):
        xp, B, N, L = self.xp, self.B, self.N, self.S.shape[0]
        Mo = self.K - N

        def blocked(a):
            veh = a[:, :self.BN].reshape(L, B, N)
            obj = xp.broadcast_to(a[:, self.BN:][:, None, :], (L, B, Mo))
            return xp.concatenate([veh, obj], axis=2)

        self.S3, self.on3 = blocked(self.S), blocked(self.on)


def _two_sqrt_ab(hp: HVParams) -> float:
    return 2 * np.sqrt(-hp.COMFORT_ACC_MAX * hp.COMFORT_ACC_MIN)


def _desired_gap(st: SimState, ctx: _Ctx, e: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``IDMVehicle.desired_gap(e, f)`` (projected)."""
    ce, se = ctx.oc[e], ctx.os[e]
    dv = (ctx.ovx[e] - ctx.ovx[f]) * ce + (ctx.ovy[e] - ctx.ovy[f]) * se
    return ctx.gap0[e] + ctx.ov[e] * dv / _two_sqrt_ab(st.hv)


def _idm(st: SimState, ctx: _Ctx, ego: np.ndarray, front: np.ndarray) -> np.ndarray:
    """``IDMVehicle.acceleration(ego_vehicle=ego, front_vehicle=front)`` with the HVs'
    parameters; ego/front index vehicles then objects, -1 = None. 0 for no ego or an obstacle."""
    xp = ctx.xp
    valid = (ego >= 0) & (ego < ctx.BN)
    e = xp.where(valid, ego, 0)
    hasf = front >= 0
    f = xp.where(hasf, front, 0)
    x0 = ctx.x0e[e]
    d = (ctx.ox[f] - x0) - (ctx.ox[e] - x0)
    q = _desired_gap(st, ctx, e, f) / not_zero(d)
    acc = ctx.free[e] - xp.where(hasf, st.hv.COMFORT_ACC_MAX * (q * q), 0.0)
    return xp.where(valid, acc, 0.0)


def _follow_road(st: SimState, mask: np.ndarray) -> None:
    """``ControlledVehicle.follow_road`` for the rows in ``mask`` (in place on target_lane):
    past ``length - VEHICLE_LENGTH / 2`` of the target lane, switch to ``next_lane``."""
    lt = st.lanes
    xp, h = lt.xp, lt.h
    tl = X.copy(st.target_lane)
    s = st.x - lt.x0[tl]  # target lane longitudinal
    need = mask & (s > lt.length[tl] - LANE_VEHICLE_LENGTH / 2)
    if not need.any():
        return
    rows = xp.flatnonzero(need)
    for L in X.to_list(xp.unique(tl[rows])):
        r = rows[tl[rows] == L]
        roads = lt.next_roads[L]
        if not roads:  # no road leaves this lane's end node: KeyError -> stay
            continue
        # Projected position on the current target lane: lane.position(long, 0).
        long, _ = lt.local(st.x[r], st.y[r], xp.full(r.shape, L))
        px = lt.x0[L] + long
        py = lt.y0[L] + (lt.amp[L] * xp.sin(lt.puls[L] * long + lt.phase[L]) if h.sine[L]
                         else xp.zeros(r.shape))
        best_lane = xp.full(r.shape, -1, dtype=np.int64)
        best_d = xp.full(r.shape, np.inf, dtype=float)
        for road_lanes, host_lanes in zip(roads, h.next_roads[L]):
            # next_lane: the next road whose chosen lane is closest
            if len(host_lanes) == h.road_n[L]:  # same lane count: keep the lane id
                nl = int(host_lanes[h.lid[L]])
                cand = xp.full(r.shape, nl, dtype=np.int64)
                dist = lane_distance_l1(lt, nl, px, py)
            else:  # the closest lane (first minimum)
                ds = xp.stack([lane_distance_l1(lt, int(l), px, py) for l in host_lanes])
                k = xp.argmin(ds, axis=0)
                cand = road_lanes[k]
                dist = ds[k, xp.arange(r.shape[0])]
            better = dist < best_d
            best_lane = xp.where(better, cand, best_lane)
            best_d = xp.where(better, dist, best_d)
        st.target_lane[r] = best_lane


def _steering(st: SimState, rows: np.ndarray) -> np.ndarray:
    """``ControlledVehicle.steering_control(target_lane)`` for ``rows``."""
    lt = st.lanes
    xp = lt.xp
    tl = st.target_lane[rows]
    v, h = st.speed[rows], st.heading[rows]
    long, lat = lt.local(st.x[rows], st.y[rows], tl)
    fut = lt.heading_at(long + v * TAU_PURSUIT, tl)
    nz = not_zero(v)
    head_cmd = xp.arcsin(xp.clip(-KP_LATERAL * lat / nz, -1, 1))
    head_ref = fut + xp.clip(head_cmd, -np.pi / 4, np.pi / 4)
    rate = KP_HEADING * wrap_to_pi(head_ref - h)
    slip = xp.arcsin(xp.clip(st.length[rows] / 2 / nz * rate, -1, 1))
    steer = xp.arctan(2 * xp.tan(slip))
    return xp.clip(steer, -MAX_STEERING_ANGLE, MAX_STEERING_ANGLE)


def speed_to_index(speed: np.ndarray, target_speeds: np.ndarray) -> np.ndarray:
    """``MDPVehicle.speed_to_index`` (uniform target speeds, rounding half to even)."""
    xp = ns(speed)
    ts = target_speeds
    n = ts.shape[0]
    x = (speed - ts[0]) / (ts[-1] - ts[0])
    return X.as_int(xp.clip(xp.round(x * (n - 1)), 0, n - 1))


# ---------------------------------------------------------------------------------------------
# The CAVs' meta-actions


def _apply_actions_inplace(st: SimState, actions) -> None:
    xp = st.xp
    a = xp.asarray(actions).reshape(-1)
    if a.shape[0] != st.agent_vehicle.shape[0]:
        raise ValueError(f"actions: expected {st.agent_vehicle.shape[0]} (one per agent slot"
                         f"{' per block' if st.nb > 1 else ''}), got {a.shape[0]}")
    if ((a < 0) | (a >= N_ACTIONS)).any():
        raise ValueError(f"actions={a.tolist()}: each must be in 0..{N_ACTIONS - 1}")
    alive = st.alive_agents()
    if not alive.any():
        return
    rows = st.agent_vehicle[alive]
    act = a[alive]
    if xp is np and cframe.apply_actions(st, rows, act):
        return
    mask = xp.zeros(st.n, dtype=bool)
    mask[rows] = True
    _follow_road(st, mask)  # ControlledVehicle.act starts with follow_road
    lt = st.lanes
    # FASTER / SLOWER: from the current speed's index (MDPVehicle.act).
    sp = (act == FASTER) | (act == SLOWER)
    if sp.any():
        r = rows[sp]
        n = st.target_speeds.shape[0]
        idx = speed_to_index(st.speed[r], st.target_speeds) + xp.where(act[sp] == FASTER, 1, -1)
        idx = xp.clip(idx, 0, n - 1)
        st.speed_index[r] = idx
        st.target_speed[r] = st.target_speeds[idx]
    # LANE_LEFT / LANE_RIGHT: relative to the target lane, if reachable.
    lc = (act == LANE_LEFT) | (act == LANE_RIGHT)
    if lc.any():
        r = rows[lc]
        t = st.target_lane[r]
        new_id = xp.clip(lt.lid[t] + xp.where(act[lc] == LANE_RIGHT, 1, -1), 0, lt.road_n[t] - 1)
        new_lane = lt.road_lane[lt.road[t], new_id]
        ok = reachable(lt, new_lane, st.x[r], st.y[r])
        st.target_lane[r] = xp.where(ok, new_lane, t)


def apply_actions(state: SimState, actions) -> SimState:
    """The CAVs' meta-actions (``MDPVehicle.act(action)`` for each alive agent slot): target
    lane / target speed updates. Returns a new state."""
    st = state.copy()
    _apply_actions_inplace(st, actions)
    return st


# ---------------------------------------------------------------------------------------------
# Road.act()


def _act_inplace(st: SimState) -> None:
    lt, hp = st.lanes, st.hv
    xp = lt.xp
    N = st.n
    if N == 0:
        return
    ctx = _Ctx(st)
    is_hv = st.kind == HV
    hv_act = st.present & is_hv & ~st.crashed  # IDMVehicle.act returns early when crashed
    ctl = st.present & (~is_hv | ~st.crashed)  # vehicles that run follow_road + steering
    tgt_pre = X.copy(st.target_lane)
    _follow_road(st, ctl)

    # ---- MOBIL (IDMVehicle.change_lane_policy + mobil), all firing HVs and both sides at once
    changing = hv_act & (st.lane != st.target_lane)
    fire = hv_act & ~changing & (hp.LANE_CHANGE_DELAY < st.timer)  # utils.do_every
    if fire.any():
        st.timer[fire] = 0.0
        e = xp.flatnonzero(fire)
        F = e.shape[0]
        lane_e = st.lane[e]
        cl, cr = lt.side_left[lane_e], lt.side_right[lane_e]
        cli, cri = xp.where(cl >= 0, cl, 0), xp.where(cr >= 0, cr, 0)
        fr_, re_ = ctx.neigh(xp.concatenate([e, e, e]), xp.concatenate([lane_e, cli, cri]))
        (op, npl, npr), (of, nfl, nfr) = fr_.reshape(3, F), re_.reshape(3, F)
        egos = xp.concatenate([e, of, of, nfl, nfl, e, nfr, nfr, e])
        fronts = xp.concatenate([op, e, op, npl, e, npl, npr, e, npr])
        acc = _idm(st, ctx, egos, fronts).reshape(9, F)
        self_a, of_a, of_pred_a = acc[0], acc[1], acc[2]
        moving = xp.abs(st.speed[e]) >= 1
        new_t = st.target_lane[e]
        for c, (nf_a, nf_pred_a, self_pred_a) in ((cl, acc[3:6]), (cr, acc[6:9])):
            ok = (c >= 0) & moving & reachable(lt, c, st.x[e], st.y[e])
            ok &= ~(nf_pred_a < -hp.LANE_CHANGE_MAX_BRAKING_IMPOSED)
            jerk = self_pred_a - self_a + hp.POLITENESS * (nf_pred_a - nf_a + of_pred_a - of_a)
            ok &= ~(jerk < hp.LANE_CHANGE_MIN_ACC_GAIN)
            new_t = xp.where(ok, c, new_t)  # left then right: right wins if both pass
        st.target_lane[e] = new_t

    # ---- abort rule, sequential in row order: a lane change on the same road is aborted if
    # another (controlled) vehicle, not on that lane, targets it and is 0 < d < d* ahead.
    # Vehicles earlier in the row order have acted this frame (their new target counts), later
    # ones still show the target they had before this frame's Road.act(). Blocks never interact,
    # so the rows are taken in block-local order, every block at once.
    abort = changing & (lt.road[st.lane] == lt.road[st.target_lane])
    if abort.any():
        npb = st.n_per
        rows = xp.flatnonzero(abort)
        local = rows % npb
        cols = xp.arange(npb)[None, :]
        for r in X.to_list(xp.unique(local)):
            J = rows[local == r]
            V = (J // npb * npb)[:, None] + cols  # [nJ, n_per]: the rows of J's block
            tj = st.target_lane[J][:, None]
            seen = xp.where(V < J[:, None], st.target_lane[V], tgt_pre[V])
            cand = st.present[V] & (V != J[:, None]) & (st.lane[V] != tj) & (seen == tj)
            x0 = lt.x0[st.lane[J]][:, None]
            d = (st.x[V] - x0) - (st.x[J][:, None] - x0)
            d_star = _desired_gap(st, ctx, xp.broadcast_to(J[:, None], V.shape), V)
            hit = (cand & (0 < d) & (d < d_star)).any(axis=1)
            if hit.any():
                st.target_lane[J[hit]] = st.lane[J[hit]]

    # ---- low-level control
    rows = xp.flatnonzero(ctl)
    st.steering[rows] = _steering(st, rows)
    cav = rows[~is_hv[rows]]
    st.acceleration[cav] = KP_A * (st.target_speed[cav] - st.speed[cav])
    h = xp.flatnonzero(hv_act)
    if h.shape[0]:
        # IDM to the front vehicle of the current lane, and while changing lanes the minimum
        # with the target lane's (the second search only for the HVs that are changing).
        lh, th = st.lane[h], st.target_lane[h]
        chg = xp.flatnonzero(lh != th)
        hc = h[chg]
        hh = xp.concatenate([h, hc])
        front, _ = ctx.neigh(hh, xp.concatenate([lh, th[chg]]), rear=False)
        acc_all = _idm(st, ctx, hh, front)
        n = h.shape[0]
        acc = X.copy(acc_all[:n])
        acc[chg] = xp.minimum(acc[chg], acc_all[n:])
        st.acceleration[h] = xp.clip(acc, -hp.ACC_MAX, hp.ACC_MAX)


# ---------------------------------------------------------------------------------------------
# Road.step(dt)


def _polygons(x, y, heading, length, width) -> np.ndarray:
    """``RoadObject.polygon()`` without the closing point: [P, 4, 2]."""
    xp = ns(x)
    hl, hw = (length / 2)[:, None], (width / 2)[:, None]
    px = xp.concatenate([-hl, -hl, hl, hl], axis=1)
    py = xp.concatenate([-hw, hw, hw, -hw], axis=1)
    c, s = xp.cos(heading)[:, None], xp.sin(heading)[:, None]
    return xp.stack([c * px - s * py + x[:, None], s * px + c * py + y[:, None]], axis=2)


_EDGE_END = [1, 2, 3, 0, 5, 6, 7, 4]  # p2 of each edge, a's 4 corners then b's


def _sat(pa: np.ndarray, pb: np.ndarray, da: np.ndarray, db: np.ndarray):
    """``utils.are_polygons_intersecting`` for P pairs of 4-gons at once: separating axes (the
    edge normals of a then b), static overlap, overlap swept by the relative displacement, and
    the translation along the axis of least |distance| (first minimum), pointing from b to a.

    Returns (intersecting [P], will_intersect [P], translation [P, 2])."""
    xp = ns(pa)
    P = pa.shape[0]
    pts = xp.concatenate([pa, pb], axis=1)  # [P, 8, 2]: a's corners then b's
    px, py = pts[..., 0], pts[..., 1]  # [P, 8]
    # Edge normals p1 -> p2 (a's edges then b's). Component arrays and pairwise min/max
    # instead of tiny matmuls and reductions over axes of 2 or 4: numpy's per-call overhead
    # dominates at these shapes (about 2x faster for a few thousand pairs).
    nx = -(py[:, _EDGE_END] - py)
    ny = px[:, _EDGE_END] - px
    nrm = xp.sqrt(nx * nx + ny * ny)
    nx, ny = nx / nrm, ny / nrm
    proj = px[:, :, None] * nx[:, None, :] + py[:, :, None] * ny[:, None, :]  # [P, corner, axis]
    c = [proj[:, k] for k in range(8)]  # contiguous [P, axis] per corner
    lo, hi = xp.minimum, xp.maximum
    min_a, max_a = lo(lo(c[0], c[1]), lo(c[2], c[3])), hi(hi(c[0], c[1]), hi(c[2], c[3]))
    min_b, max_b = lo(lo(c[4], c[5]), lo(c[6], c[7])), hi(hi(c[4], c[5]), hi(c[6], c[7]))
    static = xp.where(min_a < min_b, min_b - max_a, min_a - max_b)
    intersecting = (static <= 0).all(axis=1)
    rd = da - db
    vp = nx * rd[:, 0:1] + ny * rd[:, 1:2]  # [P, 8]
    neg = vp < 0
    min_a2 = xp.where(neg, min_a + vp, min_a)
    max_a2 = xp.where(neg, max_a, max_a + vp)
    dist = xp.where(min_a2 < min_b, min_b - max_a2, min_a2 - max_b)
    will = (dist <= 0).all(axis=1)
    ar = xp.arange(P)
    k = xp.argmin(xp.abs(dist), axis=1)
    nkx, nky = nx[ar, k], ny[ar, k]
    dc = (pa.sum(axis=1) - pb.sum(axis=1)) * 0.25  # centre difference (sign only)
    mag = xp.abs(dist[ar, k]) * xp.where(dc[:, 0] * nkx + dc[:, 1] * nky > 0, 1.0, -1.0)
    translation = xp.stack([mag * nkx, mag * nky], axis=1)
    return intersecting, will, translation


@functools.lru_cache(maxsize=64)
def _pairs(B: int, N: int, M_obj: int):
    """Collision pairs in ``Road.step`` order within each block: for each i, (i, j > i) then
    (i, object). Objects are indexed after all B * N vehicles."""
    a, b = [], []
    for i in range(N):  # one block, local indices (objects as N + m)
        a += [i] * (N - 1 - i + M_obj)
        b += list(range(i + 1, N)) + list(range(N, N + M_obj))
    a, b = np.array(a, dtype=np.int64), np.array(b, dtype=np.int64)
    off = (np.arange(B, dtype=np.int64) * N)[:, None]
    ga = (a[None, :] + off).reshape(-1)
    gb = np.where(b[None, :] < N, b[None, :] + off, B * N + (b[None, :] - N)).reshape(-1)
    return ga, gb


def _step_inplace(st: SimState, dt: float) -> None:
    if st.n == 0:
        return
    xp = st.xp
    pres = st.present
    st.timer = xp.where(pres & (st.kind == HV), st.timer + dt, st.timer)  # IDMVehicle.step
    # Vehicle.clip_actions: a crashed vehicle brakes to a stop, straight.
    crashed = st.crashed
    steer = xp.where(crashed, 0.0, st.steering)
    v = st.speed
    acc = xp.where(crashed, -1.0 * v, st.acceleration)
    acc = xp.where(v > MAX_SPEED, xp.minimum(acc, 1.0 * (MAX_SPEED - v)),
                   xp.where(v < MIN_SPEED, xp.maximum(acc, 1.0 * (MIN_SPEED - v)), acc))
    st.steering = xp.where(pres, steer, st.steering)
    st.acceleration = xp.where(pres, acc, st.acceleration)
    # Vehicle.step: kinematic bicycle, then the pending impact.
    beta = xp.arctan(1 / 2 * xp.tan(steer))
    hb = st.heading + beta
    nx = st.x + v * xp.cos(hb) * dt
    ny = st.y + v * xp.sin(hb) * dt
    imp = pres & st.has_impact
    if imp.any():
        nx = xp.where(imp, nx + st.impact[:, 0], nx)
        ny = xp.where(imp, ny + st.impact[:, 1], ny)
        st.crashed = crashed | imp
        st.has_impact = st.has_impact & ~imp
    nh = st.heading + v * xp.sin(beta) / (st.length / 2) * dt
    st.x = xp.where(pres, nx, st.x)
    st.y = xp.where(pres, ny, st.y)
    st.heading = xp.where(pres, nh, st.heading)
    st.speed = xp.where(pres, v + acc * dt, v)
    # on_state_update
    st.lane = xp.where(pres, closest_lane(st.lanes, st.x, st.y, st.heading), st.lane)
    _collisions(st, dt)


def _collisions(st: SimState, dt: float) -> None:
    """``Road.step``'s pairwise ``handle_collisions``: vehicles i < j, then each vehicle with
    the obstacle; spherical pre-check with the first object's speed, then separating axes."""
    xp = st.xp
    B, N, Mo = st.nb, st.n_per, st.obj_x.shape[0]
    if N == 0 or (N == 1 and Mo == 0):
        return
    ox = xp.concatenate([st.x, st.obj_x])
    oy = xp.concatenate([st.y, st.obj_y])
    ol = xp.concatenate([st.length, st.obj_length])
    ow = xp.concatenate([st.width, st.obj_width])
    half_diag = xp.sqrt(ol ** 2 + ow ** 2) / 2
    BN = B * N

    if B * N * (N + Mo) <= 4096:  # small (the Safety Checker's states): the cached pair list
        ia, ib = _cached(xp, _pairs, B, N, Mo)
        opres = xp.concatenate([st.present, xp.ones(Mo, dtype=bool)])
        dx, dy = ox[ib] - ox[ia], oy[ib] - oy[ia]
        reach = (half_diag[ia] * 2 + half_diag[ib] * 2) / 2 + st.speed[ia] * dt
        near = opres[ia] & opres[ib] & ~(xp.sqrt(dx * dx + dy * dy) > reach)
        if not near.any():
            return
        _resolve(st, ox, oy, ol, ow, ia[near], ib[near], dt)
        return

    def blocked(a, fill):  # [B, K]: the block's vehicles, then the shared objects
        obj = xp.broadcast_to(a[BN:][None, :], (B, Mo)) if fill is None else xp.full((B, Mo), fill)
        return xp.concatenate([a[:BN].reshape(B, N), obj], axis=1)

    # Broad phase on [B, N, K] (i, then j > i among the vehicles, then the objects): row-major
    # order of its nonzero entries is Road.step's pair order.
    bx = blocked(ox, None)
    bp = blocked(st.present, True)
    # The block-local pairs of Road.step, in its order: (i, j > i), then (i, object).
    pi, pj = _cached(xp, _pairs, 1, N, Mo)
    # Pre-filter on |dx| against an upper bound of the reach (the norm is >= |dx|), then the
    # exact test of RoadObject._is_colliding on the survivors:
    # norm > (diag_a + diag_b) / 2 + speed_a * dt -> no collision
    bound = float(half_diag.max()) * 2 + max(float(st.speed.max()), 0.0) * dt + 1.0
    dx = bx[:, pj] - bx[:, pi]  # [B, pairs]
    flat = xp.flatnonzero(xp.abs(dx) <= bound)  # row-major: Road.step's pair order per block
    if flat.shape[0] == 0:
        return
    npair = pi.shape[0]
    blk, k = flat // npair, flat % npair
    li, lj = pi[k], pj[k]
    ok = bp[blk, li] & bp[blk, lj]
    blk, li, lj = blk[ok], li[ok], lj[ok]
    a = blk * N + li
    b = xp.where(lj < N, blk * N + lj, BN + (lj - N))
    ddx, ddy = ox[b] - ox[a], oy[b] - oy[a]
    reach = (half_diag[a] * 2 + half_diag[b] * 2) / 2 + st.speed[a] * dt
    near = ~(xp.sqrt(ddx * ddx + ddy * ddy) > reach)
    if not near.any():
        return
    _resolve(st, ox, oy, ol, ow, a[near], b[near], dt)


def _resolve(st: SimState, ox, oy, ol, ow, a, b, dt: float) -> None:
    """The narrow phase and impacts of the broad phase's pairs (a, b), in pair order."""
    xp = st.xp
    Mo = st.obj_x.shape[0]
    BN = st.n
    used = xp.zeros(ox.shape[0], dtype=bool)  # a mask, not unique(): no sort
    used[a] = True
    used[b] = True
    used = xp.flatnonzero(used)
    oh = xp.concatenate([st.heading, st.obj_heading])
    ov = xp.concatenate([st.speed, xp.zeros(Mo)])
    poly = xp.zeros((ox.shape[0], 4, 2))
    poly[used] = _polygons(ox[used], oy[used], oh[used], ol[used], ow[used])
    disp = xp.zeros((ox.shape[0], 2))
    disp[used, 0] = ov[used] * xp.cos(oh[used]) * dt
    disp[used, 1] = ov[used] * xp.sin(oh[used]) * dt
    inter, will, trans = _sat(poly[a], poly[b], disp[a], disp[b])
    if not will.any():
        return
    # handle_collisions in pair order: impacts are assigned (the last pair wins), crashes OR-ed.
    k = xp.flatnonzero(will)
    i, j, tr, hit = a[k], b[k], trans[k], inter[k]
    veh = j < BN  # the other is a vehicle (else the Obstacle: the vehicle takes it all)
    jv = j[veh]
    tgt = xp.concatenate([i, jv])
    val = xp.concatenate([xp.where(veh[:, None], tr / 2, tr), -tr[veh] / 2])
    order = xp.concatenate([k, k[veh]])
    last = X.scatter_max(BN, tgt, order, -1)
    sel = order == last[tgt]
    st.impact[tgt[sel]] = val[sel]
    st.has_impact[tgt] = True
    st.crashed[i[hit]] = True
    st.crashed[j[hit & veh]] = True


# ---------------------------------------------------------------------------------------------
# Inspection helpers (the same code paths as a frame, on the state as it is)


def neighbours(state: SimState, rows, lanes) -> tuple[np.ndarray, np.ndarray]:
    """``Road.neighbour_vehicles(vehicle, lane)`` for each (row, lane) pair: (front, rear) as
    indices into the vehicles then the obstacles (``>= state.n`` is an obstacle), -1 = None."""
    ctx = _Ctx(state)
    xp = ctx.xp
    rows, lanes = xp.broadcast_arrays(xp.atleast_1d(xp.asarray(rows, dtype=np.int64)),
                                      xp.atleast_1d(xp.asarray(lanes, dtype=np.int64)))
    return ctx.neigh(X.copy(rows), X.copy(lanes))


def idm_acceleration(state: SimState, ego, front) -> np.ndarray:
    """``IDMVehicle.acceleration(ego_vehicle=ego, front_vehicle=front)`` (HV parameters, ego's
    lane speed limit, not clipped to ACC_MAX); -1 = None, indices >= n are obstacles."""
    ctx = _Ctx(state)
    xp = ctx.xp
    ego, front = xp.broadcast_arrays(xp.atleast_1d(xp.asarray(ego, dtype=np.int64)),
                                     xp.atleast_1d(xp.asarray(front, dtype=np.int64)))
    return _idm(state, ctx, ego, front)


def mobil(state: SimState, rows, lanes) -> np.ndarray:
    """``IDMVehicle.mobil(lane)`` for each (row, lane) pair: would MOBIL accept the change?
    (The timer, reachability and the moving check of ``change_lane_policy`` are not applied.)"""
    st = state
    hp = st.hv
    ctx = _Ctx(st)
    xp = ctx.xp
    e, c = xp.broadcast_arrays(xp.atleast_1d(xp.asarray(rows, dtype=np.int64)),
                               xp.atleast_1d(xp.asarray(lanes, dtype=np.int64)))
    F = e.shape[0]
    fr_, re_ = ctx.neigh(xp.concatenate([e, e]), xp.concatenate([st.lane[e], c]))
    (op, np_), (of, nf) = fr_.reshape(2, F), re_.reshape(2, F)
    acc = _idm(st, ctx, xp.concatenate([e, of, of, nf, nf, e]),
               xp.concatenate([op, e, op, np_, e, np_])).reshape(6, F)
    self_a, of_a, of_pred_a, nf_a, nf_pred_a, self_pred_a = acc
    ok = ~(nf_pred_a < -hp.LANE_CHANGE_MAX_BRAKING_IMPOSED)
    jerk = self_pred_a - self_a + hp.POLITENESS * (nf_pred_a - nf_a + of_pred_a - of_a)
    return ok & ~(jerk < hp.LANE_CHANGE_MIN_ACC_GAIN)


# ---------------------------------------------------------------------------------------------
# Public stepping


def step_frame(state: SimState, dt: float | None = None) -> SimState:
    """One simulation frame (``Road.act()`` then ``Road.step(dt)``); returns a new state.
    Meta-actions are not applied here: see :func:`apply_actions` / :func:`step_decision`."""
    st = state.copy()
    dt = st.dt if dt is None else float(dt)
    _frame(st, dt)
    st.t += dt
    return st


def _frame(st: SimState, dt: float) -> None:
    """One frame in place: the C frame for numpy states where it is built (the same bits), the
    array code otherwise (torch states, ``LDPD_SIM_KERNEL=numpy``)."""
    if st.xp is np and cframe.frame(st, dt):
        return
    _act_inplace(st)
    _step_inplace(st, dt)


def _step_decision_inplace(st: SimState, actions, on_frame=None, before_exit=None) -> None:
    """One decision in place. ``on_frame(st)`` runs after each frame and ``before_exit(st)``
    after the last one, before vehicles past the road's end leave (where ``MergeEnv.step``
    tracks its metrics and computes the rewards)."""
    _apply_actions_inplace(st, actions)
    if on_frame is None and st.xp is np and cframe.frame(st, st.dt, st.frames):
        for _ in range(st.frames):  # the frames in one call; the clock as the loop below
            st.t += st.dt
    else:
        for _ in range(st.frames):
            _frame(st, st.dt)
            st.t += st.dt
            if on_frame is not None:
                on_frame(st)
    st.step += 1
    if before_exit is not None:
        before_exit(st)
    if st.remove_exited:
        st.present &= ~(st.x > st.lanes.road_end)
    # MergeEnv._alive: a slot whose CAV crashed or left stops acting.
    st.agent_vehicle = st.xp.where(st.alive_agents(), st.agent_vehicle, -1)


def step_decision(state: SimState, actions) -> SimState:
    """One decision step as ``MergeEnv.step(actions)`` does it: the alive agents' meta-actions,
    then ``frames`` simulation frames, then the removal of vehicles past the road's end.
    ``actions``: [A] (or [nb, A] for a batch)."""
    st = state.copy()
    _step_decision_inplace(st, actions)
    return st


@dataclass
class Trajectory:
    """States at decision steps 0..T (index 0 = the start), per vehicle row: arrays [T+1, N]
    (or [T+1, B, N] for a batch of B action sets)."""

    t: np.ndarray  # [T+1]
    x: np.ndarray
    y: np.ndarray
    speed: np.ndarray
    heading: np.ndarray
    lane: np.ndarray
    target_lane: np.ndarray
    crashed: np.ndarray
    present: np.ndarray
    vid: np.ndarray  # [N]
    kind: np.ndarray  # [N]
    length: np.ndarray  # [N]
    agent_vehicle: np.ndarray  # [A] rows at the start (per block, local rows)
    actions: np.ndarray  # [T, A] (or [T, B, A]) actions applied at each decision
    final: SimState | None = None

    @property
    def n_steps(self) -> int:
        return int(self.t.shape[0]) - 1


FOLLOW_UPS = ("idle", "repeat")


def predict(scene_or_state, actions, n_steps: int, follow_up: str = "idle") -> Trajectory:
    """Roll the physics ``n_steps`` decisions ahead from a Scene or a single SimState.

    CAVs take ``actions`` at the first decision, then IDLE (``follow_up="idle"``) or the same
    actions again (``"repeat"``); HVs follow IDM + MOBIL throughout. ``actions`` [A] gives arrays
    [T+1, N]; [B, A] rolls B action sets at once (one batched state) and gives [T+1, B, N]."""
    if follow_up not in FOLLOW_UPS:
        raise ValueError(f"follow_up={follow_up!r}: allowed values are {', '.join(FOLLOW_UPS)}")
    st = (scene_or_state.copy() if isinstance(scene_or_state, SimState)
          else SimState.from_scene(scene_or_state))
    if st.nb != 1:
        raise ValueError("predict() takes a single state; pass a [B, A] action array to batch")
    acts = np.asarray(actions, dtype=np.int64)
    batched = acts.ndim == 2
    B = acts.shape[0] if batched else 1
    A = st.n_agents
    if acts.shape[-1] != A:
        raise ValueError(f"actions: expected [{A}] or [B, {A}], got {list(acts.shape)}")
    agent_vehicle = st.agent_vehicle.copy()
    N = st.n
    if batched:
        st = st.tile(B)
    a0 = acts.reshape(-1)
    T = int(n_steps)
    shape = (T + 1, B * N)
    x, y, sp, hd = (np.empty(shape) for _ in range(4))
    lane, tlane = np.empty(shape, dtype=np.int64), np.empty(shape, dtype=np.int64)
    crashed, present = np.empty(shape, dtype=bool), np.empty(shape, dtype=bool)
    t = np.empty(T + 1)
    applied = np.empty((T, B * A), dtype=np.int64)
    idle = np.full_like(a0, IDLE)

    def record(k):
        x[k], y[k], sp[k], hd[k] = st.x, st.y, st.speed, st.heading
        lane[k], tlane[k], crashed[k], present[k], t[k] = (st.lane, st.target_lane, st.crashed,
                                                           st.present, st.t)

    record(0)
    for k in range(T):
        a = a0 if (k == 0 or follow_up == "repeat") else idle
        applied[k] = a
        _step_decision_inplace(st, a)
        record(k + 1)
    out = (T + 1, B, N) if batched else (T + 1, N)

    def r(arr):
        return arr.reshape(out)

    return Trajectory(t=t, x=r(x), y=r(y), speed=r(sp), heading=r(hd), lane=r(lane),
                      target_lane=r(tlane), crashed=r(crashed), present=r(present),
                      vid=st.vid[:N].copy(), kind=st.kind[:N].copy(), length=st.length[:N].copy(),
                      agent_vehicle=agent_vehicle,
                      actions=applied.reshape((T, B, A) if batched else (T, A)), final=st)
