"""Observation Enhancer (paper section IV-B-1): per alive CAV, a structured record and a text.

From a :class:`~ldpd.envs.scene.Scene` the enhancer builds, for every alive CAV, a
:class:`CAVRecord`:

* lanes ``{ego, adjacent, conflict}``: the ego lane; the lanes beside it in the same road segment
  (left/right, each with a ``reachable`` flag taken from the CAV's action mask); the lanes whose
  traffic crosses the ego's path (the merge lane <-> the main lane it joins, in the merge zone; the
  on-ramp heading to the merge lane counts as conflicting with that main lane as well);
* vehicles ``{front, rear, surrounding, conflict}``: nearest ahead / behind in the ego lane;
  vehicles in the adjacent lanes within ``surround_range`` m; vehicles on conflict lanes whose
  conflict point with the ego is within ``conflict_range`` m of both and still ahead of both;
* intention ``{desired lane, desired behaviour}``;
* a concise scenario text (:attr:`CAVRecord.text`) that the planner sends to the LLM, ending with a
  fenced ```json``` block of the ego's ids and state (machine-readable, for the in-process expert).

Definitions (all deterministic, all numbers from :class:`EnhancerConfig`):

* Lanes are grouped into *physical lanes* ("chains") along x: main lane ``i`` is
  ``a-b-i -> b-c-i -> c-d-i``; the ramp chain is ``j-k-0 -> k-b-0 -> b-c-<n_main>`` (the merge
  lane). "In the ego lane" means in the same chain; a vehicle changing lanes is in the chain of its
  current lane *and* of its target lane.
* The conflict lane is ``b-c-<n_main-1>`` (``RoadSpec.conflict_lane``) and the main lane chain it
  belongs to. A *merging* vehicle is one on the ramp chain; a *main* vehicle is one on (or
  changing into) the conflict chain.
* Conflict point of a merging vehicle ``m`` (x on the main lane where it joins it): the start of the
  merge zone, ``x_cp = merge_start`` (320 m), while it is still on the on-ramp (``x < merge_start``);
  its own x projected on the main lane, ``x_cp = x_m``, once it is on the merge lane (it can join
  at any point of the zone, and does so beside where it is). For a pair (merging ``m``, main ``k``)
  ``d_m = x_cp - x_m >= 0``, ``d_k = x_cp - x_k``; the pair is a conflict when ``0 < d_k``,
  ``d_k <= conflict_range`` and ``d_m <= conflict_range`` (point ahead of both, both within 120 m).
* TTCP (time to the conflict point), default model ``"accelerate"`` (CoDrivingLLM): the vehicle
  accelerates at ``ttcp_accel`` (2 m/s^2) up to the lane speed limit (20 m/s) and then cruises;
  a vehicle already at or above the limit cruises at its own speed. Model ``"constant"``: plain
  ``d / v``. ``dTTCP = |TTCP_ego - TTCP_other|``; levels (:func:`danger_level`):
  ``> 8 s`` safe, ``(5, 8]`` careful, ``(2, 5]`` must not accelerate, ``<= 2`` must decelerate.
* Passing order of a conflict pair (:func:`pair_first`): the vehicle with the smaller TTCP goes
  first; when the two TTCPs are within ``tie_s`` (1 s) of each other an HV goes first (HVs do not
  negotiate), and between two CAVs the one with the higher paper priority
  ``a1 p_m + a2 p_e + a3 p_h`` (no noise; ties -> smaller vehicle id) goes first.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any



from ldpd.vocab import ACTION_LABELS, ACTIONS
from ldpd.envs.road import RoadSpec
from ldpd.envs.scene import CAV, Scene

__all__ = [
    "ACTIONS",
    "ACTION_LABELS",
    "LEVELS",
    "LEVEL_TEXT",
    "EnhancerConfig",
    "RoadGeometry",
    "geometry",
    "VehicleInfo",
    "LaneInfo",
    "ConflictInfo",
    "Intention",
    "CAVRecord",
    "Enhancer",
    "ttcp",
    "danger_level",
    "pair_first",
    "priority_score",
]

LEVELS = ("safe", "careful", "no_accelerate", "decelerate")
LEVEL_TEXT = {
    "safe": "safe",
    "careful": "be careful",
    "no_accelerate": "must not accelerate",
    "decelerate": "must decelerate",
}
_LEVEL_RANK = {lv: i for i, lv in enumerate(LEVELS)}


@dataclass(frozen=True)
class EnhancerConfig:
    surround_range: float = 60.0  # m, adjacent-lane vehicles listed as "surrounding"
    perception: float = 180.0  # m, front/rear/leader/follower search range
    conflict_range: float = 120.0  # m, both vehicles within this of the conflict point
    ttcp_model: str = "accelerate"  # "accelerate" (CoDrivingLLM) | "constant" (d / v)
    ttcp_accel: float = 2.0  # m/s^2
    ttcp_speed_limit: float | None = None  # m/s; None: the lane's speed limit (env.speed_limit)
    level_bounds: tuple[float, float, float] = (2.0, 5.0, 8.0)  # decel | no-accel | careful | safe
    tie_s: float = 1.0  # s, |dTTCP| below which the passing order is by kind / priority
    desired_speed: float = 25.0  # m/s, cruising speed the intention aims at
    headway_time: float = 1.2  # s (reward's t_h)
    headway_default: float = 60.0  # m, headway when no leader (lineage)
    priority_weights: tuple[float, float, float] = (1.0, 1.0, 0.5)  # a1, a2, a3 (lineage)

    def __post_init__(self) -> None:
        if self.ttcp_model not in ("accelerate", "constant"):
            raise ValueError(f"ttcp_model={self.ttcp_model!r}: use 'accelerate' or 'constant'")
        lo, mid, hi = self.level_bounds
        if not 0 <= lo <= mid <= hi:
            raise ValueError(f"level_bounds={self.level_bounds!r}: need 0 <= a <= b <= c")


# ----------------------------------------------------------------------------------------------
# TTCP and levels
# ----------------------------------------------------------------------------------------------
def ttcp(d: float, v: float, model: str = "accelerate", accel: float = 2.0, v_limit: float = 20.0) -> float:
    """Time (s) to cover ``d`` m starting at ``v`` m/s.

    ``"accelerate"``: accelerate at ``accel`` up to ``v_limit`` then cruise (a vehicle at or above
    the limit cruises at ``v``). ``"constant"``: ``d / v`` (``inf`` when ``v <= 0`` and ``d > 0``).
    """
    d = max(float(d), 0.0)
    v = max(float(v), 0.0)
    if d == 0.0:
        return 0.0
    if model == "constant":
        return d / v if v > 0 else math.inf
    if model != "accelerate":
        raise ValueError(f"unknown TTCP model {model!r}")
    if v >= v_limit or accel <= 0:
        return d / v if v > 0 else math.inf
    t_acc = (v_limit - v) / accel
    d_acc = v * t_acc + 0.5 * accel * t_acc**2
    if d <= d_acc:
        return (-v + math.sqrt(v * v + 2.0 * accel * d)) / accel
    return t_acc + (d - d_acc) / v_limit


def danger_level(dttcp: float, bounds: tuple[float, float, float] = (2.0, 5.0, 8.0)) -> str:
    """``"decelerate"`` (<= 2 s), ``"no_accelerate"`` ((2, 5]), ``"careful"`` ((5, 8]), ``"safe"`` (> 8)."""
    lo, mid, hi = bounds
    a = abs(float(dttcp))
    if a <= lo:
        return "decelerate"
    if a <= mid:
        return "no_accelerate"
    if a <= hi:
        return "careful"
    return "safe"


def worse(a: str | None, b: str | None) -> str | None:
    if a is None:
        return b
    if b is None:
        return a
    return a if _LEVEL_RANK[a] >= _LEVEL_RANK[b] else b


# ----------------------------------------------------------------------------------------------
# road geometry
# ----------------------------------------------------------------------------------------------
_SEGMENT_TEXT = {("a", "b"): "before the merge zone", ("b", "c"): "merge zone", ("c", "d"): "after the merge zone"}


@dataclass(frozen=True)
class RoadGeometry:
    """Per-lane-row lookups derived from a :class:`RoadSpec` (see the module docstring)."""

    n_main: int
    chain: tuple[str, ...]  # "main0", "main1", "ramp"
    role: tuple[str, ...]  # "main", "ramp", "merge"
    name: tuple[str, ...]
    ids: tuple[str, ...]
    side: tuple[tuple[int, int], ...]  # (left row or -1, right row or -1)
    forbidden: tuple[bool, ...]
    speed_limit: tuple[float, ...]
    x0: tuple[float, ...]
    x1: tuple[float, ...]
    conflict_chain: str
    conflict_row: int
    merge_row: int
    merge_start: float
    merge_end: float

    @property
    def merge_length(self) -> float:
        return self.merge_end - self.merge_start

    def conflict_rows(self, row: int) -> list[int]:
        """Lane rows whose traffic conflicts with traffic on lane ``row``."""
        if self.chain[row] == "ramp":
            return [r for r in range(len(self.ids)) if self.chain[r] == self.conflict_chain and self.x0[r] < self.merge_end]
        if self.chain[row] == self.conflict_chain and self.x0[row] < self.merge_end:
            return [r for r in range(len(self.ids)) if self.chain[r] == "ramp"]
        return []


@lru_cache(maxsize=32)
def geometry(road: RoadSpec) -> RoadGeometry:
    n_main = road.main_lanes
    ids, chain, role, name, forbidden, limit, x0, x1 = [], [], [], [], [], [], [], []
    by_index = {lane.index: r for r, lane in enumerate(road.lanes)}
    for lane in road.lanes:
        a, b, i = lane.index
        ids.append(lane.id)
        forbidden.append(bool(lane.forbidden))
        limit.append(float(lane.speed_limit))
        x0.append(float(lane.x0))
        x1.append(float(lane.x1))
        if lane.id == road.merge_lane:
            chain.append("ramp")
            role.append("merge")
            name.append(f"merge lane (ends at x={road.merge_end:g} m)")
        elif (a, b) in (("j", "k"), ("k", "b")):
            chain.append("ramp")
            role.append("ramp")
            name.append("on-ramp" if (a, b) == ("j", "k") else "on-ramp (converging)")
        else:
            chain.append(f"main{i}")
            role.append("main")
            main = "main lane" if n_main == 1 else ("left main lane" if i == 0 else "right main lane") if n_main == 2 else f"main lane {i}"
            name.append(f"{main}, {_SEGMENT_TEXT.get((a, b), f'{a}-{b}')}")
    side = []
    for lane in road.lanes:
        a, b, i = lane.index
        side.append((by_index.get((a, b, i - 1), -1), by_index.get((a, b, i + 1), -1)))
    return RoadGeometry(
        n_main=n_main,
        chain=tuple(chain),
        role=tuple(role),
        name=tuple(name),
        ids=tuple(ids),
        side=tuple(side),
        forbidden=tuple(forbidden),
        speed_limit=tuple(limit),
        x0=tuple(x0),
        x1=tuple(x1),
        conflict_chain=f"main{n_main - 1}",
        conflict_row=ids.index(road.conflict_lane),
        merge_row=ids.index(road.merge_lane),
        merge_start=float(road.merge_start),
        merge_end=float(road.merge_end),
    )


def _r(v: float, nd: int = 1) -> float | None:
    v = float(v)
    if math.isnan(v):
        return None
    if math.isinf(v):
        return 1e9 if v > 0 else -1e9
    return round(v, nd)


# ----------------------------------------------------------------------------------------------
# records
# ----------------------------------------------------------------------------------------------
@dataclass
class VehicleInfo:
    """A neighbour as seen from the ego: ``dx`` = x_other - x_ego (m, + ahead), ``gap`` = bumper
    gap |dx| - (L_ego + L_other)/2 (m), ``dv`` = v_other - v_ego (m/s)."""

    vehicle_id: int
    row: int
    kind: str  # "CAV" | "HV"
    lane: str
    lane_name: str
    x: float
    speed: float
    dx: float
    gap: float
    dv: float
    side: str = ""  # "", "left", "right"
    crashed: bool = False

    def short(self) -> str:
        where = f"{abs(self.dx):.1f} m {'ahead' if self.dx >= 0 else 'behind'}"
        return f"{self.kind} #{self.vehicle_id} {where} (gap {self.gap:.1f} m), {self.speed:.1f} m/s"


@dataclass
class LaneInfo:
    id: str
    name: str
    role: str  # "ego" | "left" | "right" | "conflict"
    reachable: bool = True
    leader: VehicleInfo | None = None  # nearest ahead in this lane (adjacent lanes)
    follower: VehicleInfo | None = None  # nearest behind in this lane (adjacent lanes)

    @property
    def label(self) -> str:
        return f"{self.name} [{self.id}]"


@dataclass
class ConflictInfo:
    """One conflict between the ego and ``vehicle_id`` at ``conflict_point_x`` on the main lane."""

    vehicle_id: int
    row: int
    kind: str
    lane: str
    lane_name: str
    x: float
    speed: float
    ego_merging: bool  # the ego is the merging vehicle of the pair
    conflict_point_x: float
    d_ego: float
    d_other: float
    ttcp_ego: float
    ttcp_other: float
    dttcp: float
    level: str
    first: str  # "ego" | "other": who passes the conflict point first
    rule: str  # "ttcp" | "hv" | "priority" | "id"

    def short(self) -> str:
        who = "you go first" if self.first == "ego" else f"{self.kind} #{self.vehicle_id} goes first"
        return (
            f"{self.kind} #{self.vehicle_id} on {self.lane_name} [{self.lane}] at x={self.x:.1f} m, "
            f"{self.speed:.1f} m/s; conflict point x={self.conflict_point_x:.1f} m: TTCP you "
            f"{self.ttcp_ego:.1f} s, them {self.ttcp_other:.1f} s, dTTCP {self.dttcp:.1f} s -> "
            f"{LEVEL_TEXT[self.level]}; {who}"
        )


@dataclass
class Intention:
    desired_lane: str
    desired_lane_name: str
    behaviour: str  # "merge" | "prepare to merge" | "yield" | "accelerate" | "keep speed" | "decelerate"


@dataclass
class CAVRecord:
    """Everything the planner knows about one CAV at one decision step."""

    slot: int
    vehicle_id: int
    row: int
    step: int
    t: float
    lane: LaneInfo
    x: float
    y: float
    speed: float
    target_speed: float
    speed_index: int
    speed_limit: float
    headway: float  # m, centre-to-centre to the front vehicle (headway_default when none)
    adjacent: list[LaneInfo]
    conflict_lanes: list[LaneInfo]
    front: VehicleInfo | None
    rear: VehicleInfo | None
    surrounding: list[VehicleInfo]
    conflicts: list[ConflictInfo]
    intention: Intention
    available_actions: list[str]
    role: str  # "main" | "ramp" | "merge"
    to_merge_start: float | None  # m, while on the ramp chain
    to_merge_end: float | None  # m, while on the ramp chain
    text: str = ""

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("text")
        return d

    def ego_json(self) -> dict:
        """The machine-readable block at the end of :attr:`text`."""
        return {
            "vehicle_id": self.vehicle_id,
            "slot": self.slot,
            "step": self.step,
            "lane": self.lane.id,
            "role": self.role,
            "x": self.x,
            "speed": self.speed,
            "target_speed": self.target_speed,
            "available_actions": self.available_actions,
        }


def priority_score(role: str, x: float, speed: float, headway: float, geo: RoadGeometry,
                   weights: tuple[float, float, float], headway_time: float) -> float:
    """Paper eq. (priority) without the noise term: a1 p_m + a2 p_e + a3 p_h."""
    a1, a2, a3 = weights
    on_merge = role == "merge"
    p_m = 0.5 if on_merge else 0.0
    p_e = (x - geo.merge_start) / geo.merge_length if on_merge else 0.0
    p_h = -math.log(max(headway, 1e-3) / (headway_time * speed)) if speed > 0 else 0.0
    return a1 * p_m + a2 * p_e + a3 * p_h


def pair_first(ttcp_ego: float, ttcp_other: float, other_is_hv: bool, prio_ego: float, prio_other: float,
               vid_ego: int, vid_other: int, tie_s: float) -> tuple[str, str]:
    """Who passes the conflict point first, ``("ego"|"other", rule)``; symmetric by construction."""
    if abs(ttcp_ego - ttcp_other) >= tie_s:
        return ("ego" if ttcp_ego < ttcp_other else "other"), "ttcp"
    if other_is_hv:
        return "other", "hv"
    if prio_ego != prio_other:
        return ("ego" if prio_ego > prio_other else "other"), "priority"
    return ("ego" if vid_ego < vid_other else "other"), "id"


# ----------------------------------------------------------------------------------------------
# the enhancer
# ----------------------------------------------------------------------------------------------
class Enhancer:
    """``Enhancer(cfg).enhance(scene) -> list[CAVRecord]`` (alive CAVs, slot order).

    ``analyse(scene, row, slot=-1)`` builds the record of any vehicle row (used by the tools for
    non-CAV queries: no action mask, so lane reachability is geometric).
    """

    def __init__(self, cfg: EnhancerConfig | dict | None = None) -> None:
        if isinstance(cfg, dict):
            cfg = EnhancerConfig(**cfg)
        self.cfg = cfg or EnhancerConfig()

    # -- public ------------------------------------------------------------------------------
    def enhance(self, scene: Scene) -> list[CAVRecord]:
        out = []
        for slot, row in enumerate(scene.agent_vehicle):
            if row >= 0:
                out.append(self.analyse(scene, int(row), slot))
        return out

    def analyse(self, scene: Scene, row: int, slot: int = -1) -> CAVRecord:
        cfg = self.cfg
        geo = geometry(scene.road)
        e = int(row)
        lane_row = int(scene.lane[e])
        chain = geo.chain[lane_row]
        role = geo.role[lane_row]
        x_e, v_e = float(scene.x[e]), float(scene.speed[e])
        in_chain = self._chain_members(scene, geo)

        front, rear = self._nearest(scene, geo, e, in_chain[chain])
        headway = self._headway_of(scene, geo, e, in_chain)
        ego_lane = LaneInfo(geo.ids[lane_row], geo.name[lane_row], "ego", True)

        # adjacent lanes (same segment, index -1 = left, +1 = right)
        mask = scene.action_mask[slot] if 0 <= slot < len(scene.action_mask) else None
        adjacent: list[LaneInfo] = []
        surrounding: list[VehicleInfo] = []
        taken = {v.row for v in (front, rear) if v is not None}
        for side, side_row in zip(("left", "right"), geo.side[lane_row]):
            if side_row < 0:
                continue
            if mask is not None and scene.kind[e] == CAV:
                reachable = bool(mask[0 if side == "left" else 2])
            else:
                reachable = not geo.forbidden[side_row]
            members = in_chain[geo.chain[side_row]]
            leader, follower = self._nearest(scene, geo, e, members)
            info = LaneInfo(geo.ids[side_row], geo.name[side_row], side, reachable, leader, follower)
            adjacent.append(info)
            for r in members:
                if r == e or r in taken:
                    continue
                dx = float(scene.x[r]) - x_e
                if abs(dx) <= cfg.surround_range:
                    vi = self._vinfo(scene, geo, e, r)
                    vi.side = side
                    surrounding.append(vi)
                    taken.add(r)
        surrounding.sort(key=lambda v: (abs(v.dx), v.vehicle_id))
        for info in adjacent:
            for v in (info.leader, info.follower):
                if v is not None:
                    v.side = info.role

        conflict_lanes = [LaneInfo(geo.ids[r], geo.name[r], "conflict", False) for r in geo.conflict_rows(lane_row)]
        conflicts = self._conflicts(scene, geo, e, in_chain, headway)
        intention = self._intention(scene, geo, e, role, front, conflicts)
        available = [ACTIONS[a] for a in range(len(ACTIONS)) if mask is None or mask[a]] if slot >= 0 else list(ACTIONS)

        on_ramp_chain = chain == "ramp"
        rec = CAVRecord(
            slot=int(slot),
            vehicle_id=int(scene.vid[e]),
            row=e,
            step=int(scene.step),
            t=_r(scene.t, 2),
            lane=ego_lane,
            x=_r(x_e),
            y=_r(scene.y[e], 2),
            speed=_r(v_e),
            target_speed=_r(scene.target_speed[e]),
            speed_index=int(scene.speed_index[e]),
            speed_limit=geo.speed_limit[lane_row],
            headway=_r(headway),
            adjacent=adjacent,
            conflict_lanes=conflict_lanes,
            front=front,
            rear=rear,
            surrounding=surrounding,
            conflicts=conflicts,
            intention=intention,
            available_actions=available,
            role=role,
            to_merge_start=_r(geo.merge_start - x_e) if on_ramp_chain and x_e < geo.merge_start else (0.0 if on_ramp_chain else None),
            to_merge_end=_r(geo.merge_end - x_e) if on_ramp_chain else None,
        )
        rec.text = describe(rec, scene)
        return rec

    # -- internals ---------------------------------------------------------------------------
    @staticmethod
    def _chain_members(scene: Scene, geo: RoadGeometry) -> dict[str, list[int]]:
        out: dict[str, list[int]] = {c: [] for c in set(geo.chain)}
        for r in range(scene.n):
            cs = {geo.chain[int(scene.lane[r])], geo.chain[int(scene.target_lane[r])]}
            for c in cs:
                out[c].append(r)
        return out

    def _vinfo(self, scene: Scene, geo: RoadGeometry, e: int, r: int) -> VehicleInfo:
        dx = float(scene.x[r] - scene.x[e])
        gap = abs(dx) - 0.5 * float(scene.length[e] + scene.length[r])
        lr = int(scene.lane[r])
        return VehicleInfo(
            vehicle_id=int(scene.vid[r]),
            row=int(r),
            kind="CAV" if scene.kind[r] == CAV else "HV",
            lane=geo.ids[lr],
            lane_name=geo.name[lr],
            x=_r(scene.x[r]),
            speed=_r(scene.speed[r]),
            dx=_r(dx),
            gap=_r(gap),
            dv=_r(scene.speed[r] - scene.speed[e]),
            crashed=bool(scene.crashed[r]),
        )

    def _nearest(self, scene: Scene, geo: RoadGeometry, e: int, members: list[int]) -> tuple[VehicleInfo | None, VehicleInfo | None]:
        x_e = float(scene.x[e])
        best_f = best_r = None
        df_best = dr_best = self.cfg.perception
        for r in members:
            if r == e:
                continue
            dx = float(scene.x[r]) - x_e
            # ties (dx == 0) count as ahead when the other's id is larger: deterministic
            ahead = dx > 0 or (dx == 0 and scene.vid[r] > scene.vid[e])
            if ahead and dx <= df_best:
                if best_f is None or dx < df_best or scene.vid[r] < scene.vid[best_f]:
                    best_f, df_best = r, dx
            elif not ahead and -dx <= dr_best:
                if best_r is None or -dx < dr_best or scene.vid[r] < scene.vid[best_r]:
                    best_r, dr_best = r, -dx
        return (
            self._vinfo(scene, geo, e, best_f) if best_f is not None else None,
            self._vinfo(scene, geo, e, best_r) if best_r is not None else None,
        )

    def _headway_of(self, scene: Scene, geo: RoadGeometry, r: int, in_chain: dict[str, list[int]]) -> float:
        """Centre-to-centre distance to the nearest vehicle ahead in the chain, capped at
        ``headway_default`` (lineage: 60 m when there is none)."""
        x = float(scene.x[r])
        best = self.cfg.headway_default
        for o in in_chain[geo.chain[int(scene.lane[r])]]:
            if o != r and scene.x[o] > x:
                best = min(best, float(scene.x[o]) - x)
        return best

    def _conflicts(self, scene: Scene, geo: RoadGeometry, e: int, in_chain: dict[str, list[int]], headway_e: float) -> list[ConflictInfo]:
        cfg = self.cfg
        lane_e = int(scene.lane[e])
        ego_chain = geo.chain[lane_e]
        if ego_chain == "ramp":
            ego_merging = True
            others = [r for r in in_chain[geo.conflict_chain] if geo.chain[int(scene.lane[r])] != "ramp"]
        elif geo.chain[lane_e] == geo.conflict_chain or geo.chain[int(scene.target_lane[e])] == geo.conflict_chain:
            ego_merging = False
            others = [r for r in range(scene.n) if geo.chain[int(scene.lane[r])] == "ramp"]
        else:
            return []
        out = []
        prio_e = priority_score(geo.role[lane_e], float(scene.x[e]), float(scene.speed[e]), headway_e, geo,
                                cfg.priority_weights, cfg.headway_time)
        for r in others:
            if r == e:
                continue
            m, k = (e, r) if ego_merging else (r, e)
            x_m = float(scene.x[m])
            cp = geo.merge_start if x_m < geo.merge_start else x_m
            if cp > geo.merge_end:
                continue
            d_m, d_k = cp - x_m, cp - float(scene.x[k])
            if not (0.0 < d_k <= cfg.conflict_range and 0.0 <= d_m <= cfg.conflict_range):
                continue
            d_e, d_o = (d_m, d_k) if ego_merging else (d_k, d_m)
            t_e = self._ttcp(scene, geo, e, d_e)
            t_o = self._ttcp(scene, geo, r, d_o)
            dt = abs(t_e - t_o)
            lane_r = int(scene.lane[r])
            prio_o = priority_score(geo.role[lane_r], float(scene.x[r]), float(scene.speed[r]),
                                    self._headway_of(scene, geo, r, in_chain), geo,
                                    cfg.priority_weights, cfg.headway_time)
            is_hv = scene.kind[r] != CAV
            first, rule = pair_first(_r(t_e, 2), _r(t_o, 2), bool(is_hv), round(prio_e, 6), round(prio_o, 6),
                                     int(scene.vid[e]), int(scene.vid[r]), cfg.tie_s)
            out.append(
                ConflictInfo(
                    vehicle_id=int(scene.vid[r]),
                    row=int(r),
                    kind="HV" if is_hv else "CAV",
                    lane=geo.ids[lane_r],
                    lane_name=geo.name[lane_r],
                    x=_r(scene.x[r]),
                    speed=_r(scene.speed[r]),
                    ego_merging=ego_merging,
                    conflict_point_x=_r(cp),
                    d_ego=_r(d_e),
                    d_other=_r(d_o),
                    ttcp_ego=_r(t_e, 2),
                    ttcp_other=_r(t_o, 2),
                    dttcp=_r(dt, 2),
                    level=danger_level(_r(dt, 2), cfg.level_bounds),
                    first=first,
                    rule=rule,
                )
            )
        out.sort(key=lambda c: (c.dttcp, c.vehicle_id))
        return out

    def _ttcp(self, scene: Scene, geo: RoadGeometry, r: int, d: float) -> float:
        cfg = self.cfg
        limit = cfg.ttcp_speed_limit if cfg.ttcp_speed_limit is not None else geo.speed_limit[int(scene.lane[r])]
        return ttcp(d, float(scene.speed[r]), cfg.ttcp_model, cfg.ttcp_accel, limit)

    def _intention(self, scene: Scene, geo: RoadGeometry, e: int, role: str, front: VehicleInfo | None,
                   conflicts: list[ConflictInfo]) -> Intention:
        cfg = self.cfg
        lane_row = int(scene.lane[e])
        must_yield = None
        for c in conflicts:
            if c.first == "other" and c.level in ("decelerate", "no_accelerate"):
                must_yield = worse(must_yield, c.level)
        if role in ("ramp", "merge"):
            target = geo.conflict_row
            if must_yield == "decelerate":
                behaviour = "yield"
            else:
                behaviour = "merge" if role == "merge" else "prepare to merge"
            return Intention(geo.ids[target], geo.name[target], behaviour)
        v = float(scene.speed[e])
        if must_yield is not None:
            behaviour = "yield"
        elif front is not None and front.gap < cfg.headway_time * v and front.dv < 0.5:
            behaviour = "decelerate"
        elif v < cfg.desired_speed - 1.0:
            behaviour = "accelerate"
        else:
            behaviour = "keep speed"
        return Intention(geo.ids[lane_row], geo.name[lane_row], behaviour)


# ----------------------------------------------------------------------------------------------
# text
# ----------------------------------------------------------------------------------------------
def _action_list(names: list[str]) -> str:
    return ", ".join(f"{ACTION_LABELS[ACTIONS.index(n)]} ({n})" for n in names)


def describe(rec: CAVRecord, scene: Scene | None = None) -> str:
    """The scenario text of one CAV (concise, rounded, human-readable lane names)."""
    lines = [f"Decision step {rec.step} (t={rec.t:.1f} s). You advise CAV #{rec.vehicle_id} (agent slot {rec.slot})."]
    ego = f"Ego: on the {rec.lane.label}, x={rec.x:.1f} m, speed {rec.speed:.1f} m/s (target {rec.target_speed:g} m/s, limit {rec.speed_limit:g} m/s)"
    if rec.to_merge_end is not None:
        if rec.to_merge_start and rec.to_merge_start > 0:
            ego += f"; {rec.to_merge_start:.1f} m to the merge zone"
        ego += f"; {rec.to_merge_end:.1f} m to the end of the merge lane (obstacle)"
    lines.append(ego + ".")
    adj = "; ".join(f"{a.role} = {a.label}{'' if a.reachable else ' (not reachable)'}" for a in rec.adjacent) or "none"
    conf = ", ".join(c.label for c in rec.conflict_lanes) or "none"
    lines.append(f"Lanes: ego = {rec.lane.label}; adjacent: {adj}; conflict: {conf}.")
    lines.append(f"Front: {rec.front.short() if rec.front else 'none'}. Rear: {rec.rear.short() if rec.rear else 'none'}.")
    if rec.surrounding:
        lines.append("Surrounding: " + "; ".join(f"{v.side}: {v.short()}" for v in rec.surrounding) + ".")
    else:
        lines.append("Surrounding: none.")
    if rec.conflicts:
        lines.append("Conflicts: " + "; ".join(c.short() for c in rec.conflicts) + ".")
    else:
        lines.append("Conflicts: none.")
    lines.append(f"Intention: desired lane {rec.intention.desired_lane_name} [{rec.intention.desired_lane}]; behaviour: {rec.intention.behaviour}.")
    lines.append(f"Available actions: {_action_list(rec.available_actions)}.")
    lines.append("```json\n" + json.dumps(rec.ego_json(), sort_keys=True) + "\n```")
    return "\n".join(lines)


def record_from_text(text: str) -> dict[str, Any] | None:
    """The ego JSON block of a scenario text (``None`` if there is none)."""
    for m in re.finditer(r"```json\s*(\{.*?\})\s*```", text or "", re.S):
        try:
            val = json.loads(m.group(1))
        except json.JSONDecodeError:
            continue
        if isinstance(val, dict) and "vehicle_id" in val:
            return val
    return None


def level_at_least(level: str | None, threshold: str) -> bool:
    return level is not None and _LEVEL_RANK[level] >= _LEVEL_RANK[threshold]



