"""The expert teacher vectorised over envs and CAVs: decisions from arrays, no chat round trip.

``teacher=expert`` runs, per env and per CAV, the Observation Enhancer, the ReAct loop through
litellm with the in-process ``ldpd_expert/v1`` model (which calls ``lane_query``,
``conflict_check`` and ``conflict_resolution`` and decides by :func:`ldpd.teacher.expert.expert_decide`),
then the Safety Checker, then :func:`ldpd.teacher.teacher.teacher_probs`. This module computes the
same decision for B envs and all their CAVs at once from padded arrays [B, N] / [B, A]:

* :func:`stack_scenes` turns a list of :class:`~ldpd.envs.scene.Scene` (``MergeEnv.scene()`` or
  ``BatchedMergeEnv.scenes()``) into a :class:`SceneBatch` (one pass over the scenes), and
  :func:`scene_batch` builds the same from a ``BatchedMergeEnv``'s arrays without the Scenes;
* :func:`expert_proposals` is the enhancer quantities the rule reads (front / rear and the left
  lane's leader / follower in the chains, headways, TTCPs, danger levels, passing order, the
  ``conflict_resolution`` constraint) and ``expert_decide`` itself, as [B, A, N] / [B, A] array
  expressions, with the tool results' rounding (Python's ``round``, reproduced exactly by
  :func:`pyround`) and the JSON round trip (which is exact);
* :class:`VectorisedSafetyChecker` is :class:`~ldpd.teacher.safety_checker.SafetyChecker` over
  B envs: the priority noise drawn in env order from one generator (the stream a shared checker
  consumes env after env), the B base rollouts as ONE multi-block physics rollout
  (:mod:`ldpd.sim.physics`, the same code), then the agents in priority order in rounds: every
  env's pending agents assessed at once, up to its first unsafe one, whose candidates (those of
  all the envs that need a correction in that round) are rolled out together as one more
  multi-block rollout;
* :class:`VectorisedTeacher` chains them (``decide_arrays`` -> :class:`BatchDecision` arrays,
  ``decide_batch`` -> ``list[TeacherDecision]``, ``decide(scene)`` for one scene);
* :func:`bench_vectorised` times it against ``Teacher.decide`` on the same states.

``reasoning``: no model text is produced. Each string is empty, except the annotations the
reference appends (``"[fallback (<category>): <ACTION>]"``, ``"[Safety Checker: A -> B]"``),
which are written the same way. ``plans`` is empty.

Equality with the reference (``tests/test_vectorised_expert.py``, docs/vectorised_expert.md):
action for action and probs bit for bit, on states of every scenario x density. The few places
where the reference's floating point is not numpy's are reproduced explicitly: ``round`` (exact
emulation), ``math.log`` and ``float ** 2`` (libm ``log`` / ``pow``, called through
``np.frompyfunc`` on the [B, N] per-vehicle values only: numpy's own log / square differ from
them by an ulp on ~1e-3 of the inputs).
"""

from __future__ import annotations

import ctypes
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ldpd import native
from ldpd.envs.scene import CAV, HV, ROW_DTYPE, ROW_FILL, VEHICLE_FIELDS, Scene
from ldpd.sim import physics as P
from ldpd.teacher.enhancer import ACTIONS, EnhancerConfig, geometry
from ldpd.teacher.expert import ExpertConfig
from ldpd.teacher.safety_checker import (PREFERENCE, SafetyChecker, SafetyResult,
                                        corridors)
from ldpd.schema import nested_config, plain
from ldpd.teacher import teacher as T
from ldpd.teacher.teacher import TeacherDecision
from ldpd.vocab import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, N_ACTIONS, SLOWER

__all__ = [
    "SceneBatch",
    "stack_scenes",
    "scene_batch",
    "pyround",
    "ExpertArrays",
    "expert_proposals",
    "teacher_probs_batch",
    "BatchSafetyResult",
    "VectorisedSafetyChecker",
    "BatchDecision",
    "VectorisedTeacher",
    "decide_batch",
]


# conflict levels as ranks (enhancer.LEVELS order)
SAFE, CAREFUL, NO_ACCEL, DECEL = 0, 1, 2, 3
# roles (enhancer.RoadGeometry.role)
ROLE_MAIN, ROLE_RAMP, ROLE_MERGE = 0, 1, 2
_ROLE = {"main": ROLE_MAIN, "ramp": ROLE_RAMP, "merge": ROLE_MERGE}


# ----------------------------------------------------------------------------------------------
# Python's float arithmetic where it is not numpy's
# ----------------------------------------------------------------------------------------------
_SPLIT = 134217729.0  # 2**27 + 1 (Veltkamp split)


_PYROUND = Path(__file__).with_name("pyround.c")


def _declare_pyround(lib) -> None:
    lib.ldpd_pyround.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64,
                                 ctypes.c_double]
    lib.ldpd_pyround.restype = None


def pyround(x, ndigits: int) -> np.ndarray:
    """``round(float(v), ndigits)`` for every element (``pyround.c`` where it is built: the
    same arithmetic in one call; else :func:`pyround_array`)."""
    lib = native.load(_PYROUND, "the C rounding of the teacher", _declare_pyround)
    if lib is None:
        return pyround_array(x, ndigits)
    shape = np.shape(x)
    x = np.ascontiguousarray(x, dtype=np.float64)
    out = np.empty_like(x)
    lib.ldpd_pyround(x.__array_interface__["data"][0], out.__array_interface__["data"][0],
                     x.size, 10.0 ** int(ndigits))
    return out.reshape(shape)


def pyround_array(x, ndigits: int) -> np.ndarray:
    """``round(float(v), ndigits)`` for every element, exactly as Python computes it.

    Python rounds the exact binary value half-to-even and returns the double nearest to the
    decimal result; ``np.round`` rounds ``fl(x * 10**n)`` instead, which differs near halves.
    Here ``x * 10**n`` is split into ``p + e`` exactly (Dekker's product), the integer is chosen
    from the exact value, and ``k / 10**n`` (one correctly rounded division) is the double
    nearest to the decimal. Non-finite values are returned as they are."""
    x = np.asarray(x, dtype=np.float64)
    s = 10.0 ** int(ndigits)
    with np.errstate(invalid="ignore", over="ignore"):
        ax = np.abs(x)  # round() is symmetric: work on |x| (p - floor(p) is then exact)
        p = ax * s
        c = _SPLIT * ax
        xh = c - (c - ax)
        xl = ax - xh
        c2 = _SPLIT * s
        sh = c2 - (c2 - s)
        sl = s - sh
        e = ((xh * sh - p) + xh * sl + xl * sh) + xl * sl  # |x| * s == p + e exactly
        k = np.floor(p)
        # t is exact where it can be 0 (Sterbenz), and then a multiple of ulp(p) > |e|: the
        # sign of t + e, i.e. of the exact fraction minus 1/2, is sign(t), or sign(e) at t == 0
        t = (p - k) - 0.5
        up = (t > 0) | ((t == 0) & ((e > 0) | ((e == 0) & (np.fmod(k, 2.0) != 0))))
        out = np.copysign((k + up) / s, x)
    keep = ~np.isfinite(x) | ~(np.abs(p) < 2.0 ** 52)
    return np.where(keep, x, out)


def _r(x, ndigits: int = 1) -> np.ndarray:
    """``enhancer._r`` without the None: round; +-inf -> +-1e9 (NaN stays NaN)."""
    x = np.asarray(x, dtype=np.float64)
    out = pyround(x, ndigits)
    return np.where(np.isinf(x), np.copysign(1e9, x), out)


_py_log = np.frompyfunc(math.log, 1, 1)
_py_sq = np.frompyfunc(lambda v: v ** 2, 1, 1)


def _libm(fn, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return x.copy()
    return fn(x).astype(np.float64)


# ----------------------------------------------------------------------------------------------
# stacking
# ----------------------------------------------------------------------------------------------
@dataclass
class SceneBatch:
    """B scenes as padded arrays: vehicles [B, N] (``present`` marks the real rows, the scene's
    rows in their order), agent slots [B, A]. All scenes share road, dt, frames, target speeds
    and HV parameters."""

    road: Any
    B: int
    N: int
    A: int
    present: np.ndarray  # bool [B, N]
    # the Scene's per-vehicle arrays (VEHICLE_FIELDS: vid, kind, x, y, ...), each [B, N] and
    # read as attributes (sb.x, sb.speed, ...)
    vehicles: dict
    impact: np.ndarray  # [B, N, 2], NaN rows: none
    agent_vehicle: np.ndarray  # int [B, A], row in the env's block, -1: none
    action_mask: np.ndarray  # bool [B, A, 5]
    n_slots: np.ndarray  # int [B]: each scene's own A
    target_speeds: np.ndarray
    hv_params: dict
    dt: float
    frames: int
    remove_exited: bool  # the envs' (Scene.remove_exited): do vehicles leave at the road's end
    t: np.ndarray  # [B]
    step: np.ndarray  # [B]
    scenes: list = field(default_factory=list, repr=False)

    def __getattr__(self, name: str):
        vehicles = self.__dict__.get("vehicles")
        if vehicles is not None and name in vehicles:
            return vehicles[name]
        raise AttributeError(f"SceneBatch has no {name!r}")

    @property
    def alive(self) -> np.ndarray:
        return self.agent_vehicle >= 0

    def sim_state(self, remove_exited: bool | None = None) -> P.SimState:
        """The B envs as one multi-block :class:`~ldpd.sim.physics.SimState` (``nb = B``),
        each block as ``SimState.from_scene`` of its scene, padded with absent rows
        (``remove_exited``: the scenes' own unless given)."""
        B, N = self.B, self.N
        remove_exited = self.remove_exited if remove_exited is None else remove_exited
        lt = P.lane_table(self.road)
        has = ~np.isnan(self.impact).any(axis=2)
        imp = np.where(has[..., None], self.impact, 0.0)
        av = np.where(self.agent_vehicle >= 0, self.agent_vehicle + (np.arange(B) * N)[:, None], -1)
        ox, oy = lt.obstacle

        def f(a, dtype):
            return np.array(a, dtype=dtype).reshape(-1)

        return P.SimState(
            lanes=lt, x=f(self.x, float), y=f(self.y, float), heading=f(self.heading, float),
            speed=f(self.speed, float), length=f(self.length, float), width=f(self.width, float),
            kind=f(self.kind, np.int8), vid=f(self.vid, np.int64), lane=f(self.lane, np.int64),
            target_lane=f(self.target_lane, np.int64), target_speed=f(self.target_speed, float),
            speed_index=f(self.speed_index, np.int64), crashed=f(self.crashed, bool),
            timer=f(self.timer, float), present=f(self.present, bool),
            impact=imp.reshape(B * N, 2).copy(), has_impact=f(has, bool),
            steering=np.zeros(B * N), acceleration=np.zeros(B * N),
            agent_vehicle=av.reshape(-1).astype(np.int64), target_speeds=self.target_speeds.copy(),
            obj_x=np.array([ox]), obj_y=np.array([oy]), obj_heading=np.zeros(1),
            obj_length=np.full(1, P.OBSTACLE_SIZE), obj_width=np.full(1, P.OBSTACLE_SIZE),
            hv=P.HVParams.from_dict(self.hv_params), dt=float(self.dt), frames=int(self.frames),
            t=0.0, step=0, remove_exited=remove_exited, nb=B)


def stack_scenes(scenes: Sequence[Scene]) -> SceneBatch:
    """Padded arrays of ``scenes`` (one pass over them; N = the largest scene, A = the most slots)."""
    scenes = list(scenes)
    if not scenes:
        raise ValueError("stack_scenes: no scenes")
    s0 = scenes[0]
    for s in scenes[1:]:
        if (s.road != s0.road or s.dt != s0.dt or s.frames != s0.frames
                or not np.array_equal(s.target_speeds, s0.target_speeds)
                or dict(s.hv_params) != dict(s0.hv_params)
                or s.remove_exited != s0.remove_exited):
            raise ValueError("stack_scenes: the scenes must share road, dt, frames, target speeds, "
                             "HV parameters and remove_exited (one env configuration)")
    B = len(scenes)
    N = max(1, max(s.n for s in scenes))
    A = max(int(s.agent_vehicle.shape[0]) for s in scenes)
    out = {k: np.full((B, N), ROW_FILL.get(k, 0), dtype=ROW_DTYPE.get(k, np.float64))
           for k in VEHICLE_FIELDS}
    present = np.zeros((B, N), dtype=bool)
    impact = np.full((B, N, 2), np.nan)
    av = np.full((B, A), -1, dtype=np.int64)
    mask = np.ones((B, A, N_ACTIONS), dtype=bool)
    n_slots = np.zeros(B, dtype=np.int64)
    t = np.zeros(B)
    step = np.zeros(B, dtype=np.int64)
    for b, s in enumerate(scenes):
        n, a = s.n, int(s.agent_vehicle.shape[0])
        for k in VEHICLE_FIELDS:
            out[k][b, :n] = getattr(s, k)
        present[b, :n] = True
        if s.impact is not None:
            impact[b, :n] = np.asarray(s.impact, dtype=float).reshape(n, 2)
        av[b, :a] = s.agent_vehicle
        mask[b, :a] = np.asarray(s.action_mask, dtype=bool)
        n_slots[b] = a
        t[b], step[b] = s.t, s.step
    return SceneBatch(road=s0.road, B=B, N=N, A=A, present=present, impact=impact,
                      agent_vehicle=av, action_mask=mask, n_slots=n_slots,
                      target_speeds=np.asarray(s0.target_speeds, dtype=float),
                      hv_params=dict(s0.hv_params), dt=float(s0.dt), frames=int(s0.frames),
                      remove_exited=bool(s0.remove_exited),
                      t=t, step=step, scenes=scenes, vehicles=out)


def scene_batch(env, envs: Sequence[int] | None = None) -> SceneBatch:
    """``stack_scenes(env.scenes(envs))``, from the env's arrays at once where it has them
    (``BatchedMergeEnv.scene_arrays``: no Scene per env, the same arrays); any other env
    (highway-env's, the workers') through its scenes."""
    arrays = getattr(env, "scene_arrays", None)
    if arrays is None:
        return stack_scenes(env.scenes(envs))
    d = arrays(envs)
    E, A = d["agent_vehicle"].shape
    if E == 0:
        raise ValueError("scene_batch: no envs")
    return SceneBatch(B=E, N=int(d["present"].shape[1]), A=A, n_slots=np.full(E, A, dtype=np.int64),
                      **d)


# ----------------------------------------------------------------------------------------------
# the expert: enhancer quantities, tool results and expert_decide on arrays
# ----------------------------------------------------------------------------------------------
def _lane_tables(road):
    geo = geometry(road)
    chains = sorted(set(geo.chain))
    code = {c: i for i, c in enumerate(chains)}
    return {
        "geo": geo,
        "chain": np.array([code[c] for c in geo.chain], dtype=np.int64),
        "role": np.array([_ROLE[r] for r in geo.role], dtype=np.int64),
        "left": np.array([s[0] for s in geo.side], dtype=np.int64),
        "limit": np.array(geo.speed_limit, dtype=float),
        "ramp": code["ramp"],
        "cc": code[geo.conflict_chain],
    }


def _take(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a [B, N, ...] gathered at rows idx [B, ...] (per env)."""
    b = np.arange(a.shape[0]).reshape((-1,) + (1,) * (idx.ndim - 1))
    return a[b, idx]


def _lexmin(cand: np.ndarray, key: np.ndarray, vid: np.ndarray):
    """Per [B, A]: the row minimising (key, vid) over cand [B, A, N]; (exists, row)."""
    km = np.where(cand, key, np.inf)
    kmin = km.min(axis=2, keepdims=True)
    tie = cand & (km == kmin)
    vm = np.where(tie, vid[:, None, :], np.iinfo(np.int64).max)
    return cand.any(axis=2), vm.argmin(axis=2)


def _ttcp(d, v, lim, t_acc, d_acc, model: str, accel: float):
    """``enhancer.ttcp`` element-wise; t_acc / d_acc precomputed per vehicle (libm pow)."""
    d = np.maximum(d, 0.0)
    v = np.maximum(v, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        cruise = np.where(v > 0, d / v, np.inf)
        if model == "constant":
            out = cruise
        else:
            flat = (v >= lim) | (accel <= 0)
            t_in = (-v + np.sqrt(v * v + 2.0 * accel * d)) / accel
            t_out = t_acc + (d - d_acc) / lim
            out = np.where(flat, cruise, np.where(d <= d_acc, t_in, t_out))
    return np.where(d == 0.0, 0.0, out)


@dataclass
class ExpertArrays:
    """The expert's proposals and the quantities its rule read, per [B, A] (slots without an
    alive CAV: action -1)."""

    action: np.ndarray  # int64 [B, A]: expert_decide's action (already within the mask)
    fallback: np.ndarray  # bool [B, A]: the planner would reject it (unavailable_action)
    constraint: np.ndarray  # int [B, A]: conflict_resolution's constraint (0 none, 2, 3)
    role: np.ndarray  # int [B, A]
    emergency: np.ndarray  # bool [B, A]
    v_cmd: np.ndarray  # float [B, A]
    n_conflicts: np.ndarray  # int [B, A]
    ill_defined: np.ndarray  # bool [B, A]: a conflict with both TTCPs infinite (the reference raises)


def expert_proposals(sb: SceneBatch, enhancer: EnhancerConfig | dict | None = None,
                     expert: ExpertConfig | dict | None = None) -> ExpertArrays:
    """``expert_decide(lane_query, conflict_check, conflict_resolution)`` of every alive CAV of
    every env, as the ``ldpd_expert`` model answers it through the ReAct loop."""
    ec = EnhancerConfig(**enhancer) if isinstance(enhancer, dict) else (enhancer or EnhancerConfig())
    xc = ExpertConfig(**expert) if isinstance(expert, dict) else (expert or ExpertConfig())
    L = _lane_tables(sb.road)
    geo = L["geo"]
    B, N, A = sb.B, sb.N, sb.A
    pres, x, v, vid, length = sb.present, sb.x, sb.speed, sb.vid, sb.length
    lc = L["chain"][sb.lane]  # [B, N] chain of the current lane
    tc = L["chain"][sb.target_lane]  # chain of the target lane
    role_row = L["role"][sb.lane]
    alive = sb.agent_vehicle >= 0
    e = np.where(alive, sb.agent_vehicle, 0)  # [B, A] ego rows
    xe, ve, le = _take(x, e), _take(v, e), _take(length, e)
    lane_e = _take(sb.lane, e)
    lce, tce = _take(lc, e), _take(tc, e)
    vide = _take(vid, e)
    role_e = L["role"][lane_e]
    rows = np.arange(N)[None, None, :]
    notself = pres[:, None, :] & (rows != e[:, :, None])  # [B, A, N]
    dx = x[:, None, :] - xe[:, :, None]  # x_r - x_e
    ahead = (dx > 0) | ((dx == 0) & (vid[:, None, :] > vide[:, :, None]))
    P_ = ec.perception

    def member(chain):  # [B, A, N]: rows in the chain (current or target lane)
        c = chain[:, :, None]
        return notself & ((lc[:, None, :] == c) | (tc[:, None, :] == c))

    def nearest(chain):
        m = member(chain)
        f_ok, f = _lexmin(m & ahead & (dx <= P_), dx, vid)
        r_ok, r = _lexmin(m & ~ahead & (-dx <= P_), -dx, vid)
        return (f_ok, f), (r_ok, r)

    def vinfo(r):  # rounded gap, speed, dv of rows r [B, A] seen from the ego
        d = _take(x, r) - xe
        gap = np.abs(d) - 0.5 * (le + _take(length, r))
        vr = _take(v, r)
        return _r(gap), _r(vr), _r(vr - ve)

    # ---- lane_query: front (ego chain), the left lane's leader / follower
    (f_ok, f_row), _ = nearest(lce)
    f_gap, f_speed, _ = vinfo(f_row)
    left_row = L["left"][lane_e]  # [B, A], -1: none
    has_left = left_row >= 0
    left_chain = L["chain"][np.where(has_left, left_row, 0)]
    (l_ok, l_row), (fo_ok, fo_row) = nearest(left_chain)
    l_ok &= has_left
    fo_ok &= has_left
    l_gap, _, l_dv = vinfo(l_row)
    fo_gap, fo_speed, fo_dv = vinfo(fo_row)

    # ---- headways (chain of the current lane, capped) and priorities of every row
    in_own = pres[:, None, :] & ((lc[:, None, :] == lc[:, :, None]) | (tc[:, None, :] == lc[:, :, None]))
    in_own &= np.arange(N)[None, :, None] != np.arange(N)[None, None, :]
    dxx = x[:, None, :] - x[:, :, None]  # [B, N(r), N(o)]
    hw = np.minimum(ec.headway_default, np.where(in_own & (dxx > 0), dxx, np.inf).min(axis=2))
    a1, a2, a3 = ec.priority_weights
    merge = role_row == ROLE_MERGE
    p_m = np.where(merge, 0.5, 0.0)
    p_e = np.where(merge, (x - geo.merge_start) / geo.merge_length, 0.0)
    pos = v > 0
    arg = np.where(pos, np.maximum(hw, 1e-3) / (ec.headway_time * np.where(pos, v, 1.0)), 1.0)
    p_h = np.where(pos, -_libm(_py_log, arg), 0.0)
    prio = pyround(a1 * p_m + a2 * p_e + a3 * p_h, 6)  # [B, N]

    # ---- conflicts (Enhancer._conflicts) and conflict_resolution's constraint
    ego_ramp = lce == L["ramp"]
    ego_main = ~ego_ramp & ((lce == L["cc"]) | (tce == L["cc"]))
    oth_if_ramp = ((lc == L["cc"]) | (tc == L["cc"])) & (lc != L["ramp"])
    oth_if_main = lc == L["ramp"]
    others = notself & np.where(ego_ramp[:, :, None], oth_if_ramp[:, None, :],
                                ego_main[:, :, None] & oth_if_main[:, None, :])
    xr = np.broadcast_to(x[:, None, :], (B, A, N))
    xeb = np.broadcast_to(xe[:, :, None], (B, A, N))
    x_m = np.where(ego_ramp[:, :, None], xeb, xr)
    x_k = np.where(ego_ramp[:, :, None], xr, xeb)
    ms, me, R = geo.merge_start, geo.merge_end, ec.conflict_range
    cp = np.where(x_m < ms, ms, x_m)
    d_m, d_k = cp - x_m, cp - x_k
    conf = others & ~(cp > me) & (0.0 < d_k) & (d_k <= R) & (0.0 <= d_m) & (d_m <= R)
    d_e = np.where(ego_ramp[:, :, None], d_m, d_k)
    d_o = np.where(ego_ramp[:, :, None], d_k, d_m)
    # per-vehicle TTCP terms (the lane's speed limit unless configured)
    lim = L["limit"][sb.lane] if ec.ttcp_speed_limit is None else np.full((B, N), float(ec.ttcp_speed_limit))
    acc = float(ec.ttcp_accel)
    vv = np.maximum(v, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_acc = (lim - vv) / acc if acc != 0 else np.full((B, N), np.inf)
    t_acc_sq = _libm(_py_sq, np.where(np.isfinite(t_acc), t_acc, 0.0))
    d_acc = vv * t_acc + 0.5 * acc * t_acc_sq
    t_e = _ttcp(d_e, _take(v, e)[:, :, None], _take(lim, e)[:, :, None], _take(t_acc, e)[:, :, None],
                _take(d_acc, e)[:, :, None], ec.ttcp_model, acc)
    t_o = _ttcp(d_o, v[:, None, :], lim[:, None, :], t_acc[:, None, :], d_acc[:, None, :],
                ec.ttcp_model, acc)
    with np.errstate(invalid="ignore"):
        dtt = np.abs(t_e - t_o)
    ill = (conf & np.isnan(dtt)).any(axis=2)
    te_r, to_r, dt_r = _r(t_e, 2), _r(t_o, 2), _r(dtt, 2)
    lo, mid, hi = ec.level_bounds
    adt = np.abs(dt_r)
    level = np.where(adt <= lo, DECEL, np.where(adt <= mid, NO_ACCEL, np.where(adt <= hi, CAREFUL, SAFE)))
    is_hv = (sb.kind != CAV)[:, None, :]
    pe, po = _take(prio, e)[:, :, None], prio[:, None, :]
    first_ego = np.where(np.abs(te_r - to_r) >= ec.tie_s, te_r < to_r,
                         np.where(is_hv, False, np.where(pe != po, pe > po, vide[:, :, None] < vid[:, None, :])))
    yield_lv = np.where(conf & ~first_ego & (level >= NO_ACCEL), level, SAFE)
    constraint = yield_lv.max(axis=2)  # SAFE (none), NO_ACCEL or DECEL

    # ---- expert_decide
    mask = sb.action_mask
    avail = np.where(mask.any(axis=2, keepdims=True), mask, True)  # [] -> ACTIONS
    vs = _r(ve)  # the rounded speed the rule reads
    v_cmd = np.full((B, A), xc.cruise_speed)
    with np.errstate(divide="ignore", invalid="ignore"):
        desired = xc.min_gap + xc.time_gap * vs
        v_cmd = np.where(f_ok, np.minimum(v_cmd, f_speed + (f_gap - desired) / xc.gap_tau), v_cmd)
        closing = vs - f_speed
        emergency = f_ok & ((f_gap < xc.min_gap + 0.3 * vs)
                            | ((closing > 0) & (f_gap / np.where(closing > 0, closing, 1.0) < xc.ttc_emergency)))
    ramp_chain = ego_ramp  # role ramp or merge: to_merge_end is set
    to_end = _r(me - xe)
    dd = np.maximum(to_end - 0.5 * le - 3.0, 0.0)
    v_cmd = np.where(ramp_chain, np.minimum(v_cmd, np.sqrt(2.0 * xc.obstacle_decel * dd)), v_cmd)
    # _speed_action: towards the largest target <= v_cmd + tolerance
    ts = sb.target_speeds
    idx = _take(sb.speed_index, e)
    ts_e = _r(_take(sb.target_speed, e))
    near_idx = np.abs(ts[None, None, :] - ts_e[:, :, None]).argmin(axis=2)
    idx = np.where(idx < 0, near_idx, idx)
    ok_ts = ts[None, None, :] <= (v_cmd + xc.speed_tolerance)[:, :, None]
    want = np.where(ok_ts.any(axis=2), ts.shape[0] - 1 - ok_ts[:, :, ::-1].argmax(axis=2), 0)
    speed = np.where(want > idx, FASTER, np.where(want < idx, SLOWER, IDLE))
    speed = np.where(emergency, SLOWER, speed)
    speed = np.where(constraint == DECEL, SLOWER, np.where((constraint == NO_ACCEL) & (speed == FASTER), IDLE, speed))

    changing = _take(sb.target_lane, e) != lane_e
    reach = mask[:, :, LANE_LEFT]  # the CAV's mask decides reachability
    can_left = has_left & reach & avail[:, :, LANE_LEFT] & ~changing

    def gaps_ok(relaxed):
        k = np.where(relaxed, 0.5, 1.0)
        cl = np.maximum(0.0, -l_dv)
        need_f = k * (xc.merge_front_gap + xc.merge_front_time * vs + xc.closing_time * cl)
        ok_f = ~l_ok | (l_gap >= need_f)
        cr = np.maximum(0.0, fo_dv)
        need_r = k * (xc.merge_rear_gap + xc.merge_rear_time * fo_speed + xc.closing_time * cr)
        ok_r = ~fo_ok | (fo_gap >= need_r)
        return ok_f, ok_r

    decel = constraint == DECEL
    # merge-lane CAV, not changing lanes
    ok_f, ok_r = gaps_ok(to_end < xc.urgent_distance)
    room = ~l_ok | (l_gap > 2.0 * (xc.merge_front_gap + xc.merge_front_time * vs) + 10.0)
    sprint = room & ~emergency & (constraint == SAFE) & avail[:, :, FASTER] & (vs < xc.cruise_speed + 2.5)
    merge_act = np.where(ok_f & ok_r & ~decel, LANE_LEFT,
                         np.where(decel | ~ok_f, SLOWER, np.where(sprint, FASTER, SLOWER)))
    merge_act = np.where(can_left, merge_act, speed)
    # main-lane CAV yielding at "must decelerate": change left instead
    ok_f0, ok_r0 = gaps_ok(np.zeros((B, A), dtype=bool))
    coop = ((role_e == ROLE_MAIN) & decel & bool(xc.cooperative_lane_change) & can_left
            & ok_f0 & ok_r0 & ~emergency)
    action = np.where((role_e == ROLE_MERGE) & ~changing, merge_act, np.where(coop, LANE_LEFT, speed))
    # finish(): an action not in the available list becomes IDLE (or the first available)
    a_ok = np.take_along_axis(avail, action[:, :, None], axis=2)[:, :, 0]
    first_av = avail.argmax(axis=2)
    action = np.where(a_ok, action, np.where(avail[:, :, IDLE], IDLE, first_av))
    # the planner rejects an action the mask rules out (only possible with an all-False mask)
    fallback = alive & ~np.take_along_axis(mask, action[:, :, None], axis=2)[:, :, 0]
    return ExpertArrays(action=np.where(alive, action, -1).astype(np.int64), fallback=fallback,
                        constraint=np.where(alive, constraint, 0), role=role_e,
                        emergency=emergency & alive, v_cmd=v_cmd, n_conflicts=conf.sum(axis=2) * alive,
                        ill_defined=ill & alive)


# ----------------------------------------------------------------------------------------------
# teacher_probs over [B, A]
# ----------------------------------------------------------------------------------------------
def teacher_probs_batch(action: np.ndarray, mask: np.ndarray, alive: np.ndarray, epsilon: float) -> np.ndarray:
    """:func:`ldpd.teacher.teacher.teacher_probs` for [B, A] at once (float32 [B, A, 5])."""
    m = np.asarray(mask, dtype=bool)
    m = np.where(m.any(axis=-1, keepdims=True), m, True)
    act = np.asarray(action, dtype=np.int64)
    live = np.asarray(alive, dtype=bool) & (act >= 0)
    a = np.where(live, act, 0)
    onehot = np.arange(m.shape[-1]) == a[..., None]
    m2 = m | (onehot & live[..., None])
    k = m2.sum(axis=-1)
    eps = np.where(k > 1, np.minimum(float(epsilon), 1.0 / np.maximum(k, 1)), 0.0)
    p_live = np.where(onehot, (1.0 - eps * (k - 1))[..., None], np.where(m2, eps[..., None], 0.0))
    p_dead = np.where(m, (1.0 / m.sum(axis=-1))[..., None], 0.0)
    return np.where(live[..., None], p_live, p_dead).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# the Safety Checker over envs
# ----------------------------------------------------------------------------------------------
def _blocks(st0: P.SimState, idx: np.ndarray) -> P.SimState:
    """A multi-block state of the blocks ``idx`` of ``st0`` (repeats allowed)."""
    idx = np.asarray(idx, dtype=np.int64)
    N, A, K = st0.n_per, st0.n_agents, idx.shape[0]
    rows = (idx[:, None] * N + np.arange(N)[None, :]).reshape(-1)
    kw = {}
    for name in P._ARRAYS:
        if name == "agent_vehicle":
            continue
        kw[name] = getattr(st0, name)[rows]
    av = st0.agent_vehicle.reshape(-1, A)[idx]
    local = np.where(av >= 0, av - idx[:, None] * N, -1)
    kw["agent_vehicle"] = np.where(local >= 0, local + (np.arange(K) * N)[:, None], -1).reshape(-1)
    return replace(st0, nb=int(K), **kw)


@dataclass
class _Traj:
    x: np.ndarray  # [T+1, K, N]
    lane: np.ndarray
    target_lane: np.ndarray
    crashed: np.ndarray
    present: np.ndarray
    length: np.ndarray  # [K, N]


def _rollout(st0: P.SimState, idx: np.ndarray, joint: np.ndarray, n_steps: int, follow_up: str) -> _Traj:
    """``physics.predict`` of block idx[k] of st0 under joint[k] [K, A], all K at once."""
    st = _blocks(st0, idx)
    K, N = st.nb, st.n_per
    a0 = np.asarray(joint, dtype=np.int64).reshape(-1)
    idle = np.full_like(a0, IDLE)
    T = int(n_steps)
    shape = (T + 1, K * N)
    x = np.empty(shape)
    lane, tl = np.empty(shape, dtype=np.int64), np.empty(shape, dtype=np.int64)
    cr, pr = np.empty(shape, dtype=bool), np.empty(shape, dtype=bool)

    def rec(k):
        x[k], lane[k], tl[k], cr[k], pr[k] = st.x, st.lane, st.target_lane, st.crashed, st.present

    rec(0)
    for k in range(T):
        P._step_decision_inplace(st, a0 if (k == 0 or follow_up == "repeat") else idle)
        rec(k + 1)
    s = (T + 1, K, N)
    return _Traj(x.reshape(s), lane.reshape(s), tl.reshape(s), cr.reshape(s), pr.reshape(s),
                 st0.length.reshape(-1, N)[idx])


def _gaps(x, corr, pres, length, row, c, obst_x, obst_c, obst_len):
    """``safety_checker._neighbour_gaps`` with one ego row per rollout: x/corr/pres [T, K, N],
    length [K, N], row [K], c [T, K]."""
    K, N = x.shape[1], x.shape[2]
    kk = np.arange(K)
    xe = x[:, kk, row][..., None]  # [T, K, 1]
    le = length[kk, row]  # [K]
    others = pres & (np.arange(N)[None, None, :] != row[None, :, None])
    inc = others & (corr == c[..., None])
    half = (length[None, :, :] + le[None, :, None]) / 2
    ahead = inc & (x >= xe)
    behind = inc & (x < xe)
    gap_pre = np.where(ahead, (x - xe) - half, np.inf).min(axis=2)
    gap_fol = np.where(behind, (xe - x) - half, np.inf).min(axis=2)
    ob = (obst_c == c) & (obst_x >= xe[..., 0])
    gap_ob = np.where(ob, (obst_x - xe[..., 0]) - (obst_len + le[None, :]) / 2, np.inf)
    return np.minimum(gap_pre, gap_ob), gap_fol


def _assess(tr: _Traj, row: np.ndarray, action: np.ndarray, corr_table, lt, cap: float):
    """``SafetyChecker._assess`` + ``safety_margins`` with one ego row and action per rollout."""
    K = row.shape[0]
    kk = np.arange(K)
    crashed = tr.crashed[1:, kk, row]  # [T, K]
    T = crashed.shape[0]
    any_crash = crashed.any(axis=0)
    first = np.where(any_crash, np.argmax(crashed, axis=0) + 1, T + 1)
    corr = corr_table[tr.lane]  # [T+1, K, N]
    c0 = corr[0, kk, row]
    ct = corr_table[tr.target_lane[1, kk, row]]
    lane_change = ((action == LANE_LEFT) | (action == LANE_RIGHT)) & (ct != c0)
    ox, _ = lt.obstacle
    obst_c = corr_table[lt.merge_lane]
    x, cr, pr = tr.x[1:], corr[1:], tr.present[1:]
    ego_c = cr[:, kk, row]
    pre_e, _ = _gaps(x, cr, pr, tr.length, row, ego_c, ox, obst_c, P.OBSTACLE_SIZE)
    c0b = np.broadcast_to(c0[None, :], (T, K))
    ctb = np.broadcast_to(ct[None, :], (T, K))
    pre_t, fol_t = _gaps(x, cr, pr, tr.length, row, ctb, ox, obst_c, P.OBSTACLE_SIZE)
    pre_c, fol_c = _gaps(x, cr, pr, tr.length, row, c0b, ox, obst_c, P.OBSTACLE_SIZE)
    lc = np.minimum(np.minimum(pre_t, fol_t), np.minimum(pre_c, fol_c))
    m = np.where(lane_change[None, :], lc, pre_e)
    m = np.minimum(m, cap)
    before = np.where(crashed, np.inf, m).min(axis=0)
    before = np.where(np.isinf(before) & any_crash, -np.inf, before)
    return any_crash, first, m.min(axis=0), before


@dataclass
class BatchSafetyResult:
    """:class:`~ldpd.teacher.safety_checker.SafetyResult` fields for B envs ([B, A] arrays)."""

    actions: np.ndarray
    corrected: np.ndarray
    priority: np.ndarray
    min_margin: np.ndarray
    predicted_collision: np.ndarray
    order: np.ndarray  # int [B, A]: slots in check order, -1 padded
    collision_after: np.ndarray
    proposed: np.ndarray
    cand_crash: np.ndarray  # bool [B, A, 5] for the slots that needed a correction
    cand_margin: np.ndarray  # float [B, A, 5], NaN: not evaluated
    needed: np.ndarray  # bool [B, A]: the slot was unsafe (its candidates were evaluated)
    n_slots: np.ndarray  # [B]
    counts: dict = field(default_factory=dict)  # the stats' counters per env ([B] each)
    seconds: float = 0.0

    def result(self, b: int) -> SafetyResult:
        """Env b's result as a ``SafetyResult`` (its own A slots)."""
        A = int(self.n_slots[b])
        cands = {}
        for i in np.flatnonzero(self.needed[b, :A]):
            ok = ~np.isnan(self.cand_margin[b, i])
            cands[int(i)] = {int(a): (bool(self.cand_crash[b, i, a]), float(self.cand_margin[b, i, a]))
                             for a in np.flatnonzero(ok)}
        return SafetyResult(actions=self.actions[b, :A].copy(), corrected=self.corrected[b, :A].copy(),
                            priority=self.priority[b, :A].copy(), min_margin=self.min_margin[b, :A].copy(),
                            predicted_collision=self.predicted_collision[b, :A].copy(),
                            order=[int(i) for i in self.order[b] if i >= 0],
                            collision_after=self.collision_after[b, :A].copy(),
                            proposed=self.proposed[b, :A].copy(), candidates=cands)

    def results(self) -> list[SafetyResult]:
        return [self.result(b) for b in range(self.actions.shape[0])]


class VectorisedSafetyChecker(SafetyChecker):
    """``SafetyChecker`` for B envs at once: its arguments, parameters and stats, the same
    results as its ``check`` per env (the ``rng`` is consumed env after env, as one checker asked
    about the envs in order)."""

    @classmethod
    def from_checker(cls, checker) -> "VectorisedSafetyChecker":
        """The same checker (parameters, and its ``rng`` object itself: the two then consume
        one noise stream) as a :class:`~ldpd.teacher.safety_checker.SafetyChecker`."""
        out = cls(n_step=checker.n_step, margin_threshold=checker.margin_threshold,
                  margin_cap=checker.margin_cap, follow_up=checker.follow_up)
        out.priority_cfg = checker.priority_cfg
        out.rng = checker.rng
        return out

    # ---------------------------------------------------------------- priority
    def priority_base(self, sb: SceneBatch) -> np.ndarray:
        """a1 p_m + a2 p_e + a3 p_h per [B, A] (NaN for slots without a live CAV), as
        ``safety_checker.priority_terms``."""
        c = self.priority_cfg
        lt = P.lane_table(sb.road)
        alive = sb.alive
        e = np.where(alive, sb.agent_vehicle, 0)
        x, lane = sb.x, sb.lane
        xe, le = _take(x, e), _take(lane, e)
        ahead = sb.present[:, None, :] & (lane[:, None, :] == le[:, :, None]) & (x[:, None, :] > xe[:, :, None])
        hw = np.minimum(np.where(ahead, x[:, None, :] - xe[:, :, None], np.inf).min(axis=2), c.headway_default)
        on_merge = le == lt.merge_lane
        L = lt.merge_end - lt.merge_start
        p_m = np.where(on_merge, c.merge_value, 0.0)
        p_e = np.where(on_merge, (xe - lt.merge_start) / L, 0.0)
        d = np.maximum(hw, c.min_headway)
        vv = np.maximum(_take(sb.speed, e), c.min_speed)
        p_h = -np.log(d / (c.headway_time * vv))
        a1, a2, a3 = c.weights
        p = a1 * p_m + a2 * p_e + a3 * p_h
        return np.where(alive, p, np.nan)

    def draw_noise(self, alive: np.ndarray, envs: np.ndarray | None = None) -> np.ndarray:
        """[B, A] noise for the alive slots of ``envs`` (all by default), drawn in env order."""
        c = self.priority_cfg
        sel = np.zeros(alive.shape[0], dtype=bool)
        sel[np.arange(alive.shape[0]) if envs is None else envs] = True
        take = alive & sel[:, None]
        out = np.zeros(alive.shape)
        if c.noise_std > 0 and take.any():
            out[take] = self.rng.normal(0.0, c.noise_std, size=int(take.sum()))
        return out

    # ---------------------------------------------------------------- check
    def check_batch(self, scenes: "Sequence[Scene] | SceneBatch", actions, record: bool = True,
                    envs=None, noise: np.ndarray | None = None, state: P.SimState | None = None) -> BatchSafetyResult:
        """Check (and correct) the joint actions [B, A] of the B scenes. ``envs``: only these envs
        (the others keep their actions and draw no noise). ``noise``: the priority noise [B, A]
        (default: drawn from ``self.rng`` in env order). ``state``: the multi-block physics state
        to roll out (default ``SceneBatch.sim_state()``)."""
        t0 = time.perf_counter()
        sb = scenes if isinstance(scenes, SceneBatch) else stack_scenes(scenes)
        B, A = sb.B, sb.A
        proposed = np.asarray(actions, dtype=np.int64).reshape(B, -1)
        if proposed.shape[1] < A:
            proposed = np.concatenate([proposed, np.full((B, A - proposed.shape[1]), IDLE)], axis=1)
        if ((proposed < 0) | (proposed >= N_ACTIONS)).any():
            raise ValueError(f"actions: each must be in 0..{N_ACTIONS - 1}")
        sel = np.zeros(B, dtype=bool)
        sel[np.arange(B) if envs is None else np.asarray(envs, dtype=np.int64)] = True
        alive = sb.alive & sel[:, None]
        if noise is None:
            noise = self.draw_noise(sb.alive, np.flatnonzero(sel))
        pri = self.priority_base(sb) + noise
        pri = np.where(sb.alive, pri, -np.inf)
        order = np.argsort(-pri, axis=1, kind="stable")
        n_alive = alive.sum(axis=1)
        order = np.where(np.arange(A)[None, :] < n_alive[:, None], order, -1)
        joint = proposed.copy()
        corrected = np.zeros((B, A), dtype=bool)
        pred_col = np.zeros((B, A), dtype=bool)
        col_after = np.zeros((B, A), dtype=bool)
        needed = np.zeros((B, A), dtype=bool)
        min_margin = np.full((B, A), np.nan)
        cand_crash = np.zeros((B, A, N_ACTIONS), dtype=bool)
        cand_margin = np.full((B, A, N_ACTIONS), np.nan)
        roll_env = sel.astype(np.int64)  # rollouts per env: its base, then its candidates
        envs_run = np.flatnonzero(n_alive > 0)
        if envs_run.size:
            st0 = sb.sim_state() if state is None else state
            lt = st0.lanes
            corr = corridors(lt)
            base = _rollout(st0, envs_run, joint[envs_run], self.n_step, self.follow_up)
            pos = np.full(B, -1, dtype=np.int64)
            pos[envs_run] = np.arange(envs_run.size)  # env -> its block in base
            thr = self.margin_threshold
            pref_rank = np.empty((N_ACTIONS, N_ACTIONS), dtype=np.int64)  # [a0, a]
            for a0 in range(N_ACTIONS):
                seq = [a0] + [p for p in PREFERENCE if p != a0]
                for r_, a in enumerate(seq):
                    pref_rank[a0, a] = r_
            # Rounds instead of ranks: every env's pending agents are assessed at once on its
            # current base rollout; the agents before its first unsafe one are final (the base
            # does not change before them), the first unsafe one is corrected, and the env's
            # later agents wait for the next round (its base may have changed). Without any
            # unsafe agent (the common case) that is one round.
            nxt = np.zeros(B, dtype=np.int64)  # each env's next rank to check
            ranks = np.arange(A)[None, :]
            while True:
                pend = (ranks >= nxt[:, None]) & (ranks < n_alive[:, None])
                if not pend.any():
                    break
                pe_, pk_ = np.nonzero(pend)  # env-major, ranks ascending
                pi_ = order[pe_, pk_]
                crash, first, m, before = _assess(_sub(base, pos[pe_]), sb.agent_vehicle[pe_, pi_],
                                                  joint[pe_, pi_], corr, lt, self.margin_cap)
                bad = crash if thr is None else crash | (m < thr)
                fu = np.full(B, A, dtype=np.int64)  # first unsafe rank per env (A: none)
                np.minimum.at(fu, pe_[bad], pk_[bad])
                upto = pk_ <= fu[pe_]  # checked in this round: up to the first unsafe agent
                pred_col[pe_[upto], pi_[upto]] = crash[upto]
                min_margin[pe_[upto], pi_[upto]] = m[upto]
                nxt = np.where(fu < A, fu + 1, n_alive)
                sel_u = np.flatnonzero(pk_ == fu[pe_])
                if not sel_u.size:
                    break
                eb, i, a0 = pe_[sel_u], pi_[sel_u], joint[pe_[sel_u], pi_[sel_u]]
                crash, first, m, before = crash[sel_u], first[sel_u], m[sel_u], before[sel_u]
                U = sel_u.size
                u = np.arange(U)
                ue, ui, ua0 = eb[u], i[u], a0[u]
                needed[ue, ui] = True
                cand_crash[ue, ui, ua0] = crash[u]
                cand_margin[ue, ui, ua0] = m[u]
                # the other available actions of each unsafe agent, env-major, actions ascending
                others = sb.action_mask[ue, ui] & (np.arange(N_ACTIONS)[None, :] != ua0[:, None])
                cu, ca = np.nonzero(others)
                tr = None
                g = np.arange(U)
                keys = [~crash[u], first[u], before[u], -pref_rank[ua0, ua0]]
                acts, marg, src = ua0, m[u], np.full(U, -1, dtype=np.int64)
                if cu.size:
                    J = joint[ue[cu]].copy()
                    J[np.arange(cu.size), ui[cu]] = ca
                    tr = _rollout(st0, ue[cu], J, self.n_step, self.follow_up)
                    roll_env += np.bincount(ue[cu], minlength=B)
                    c_b, f_b, m_b, bf_b = _assess(tr, sb.agent_vehicle[ue[cu], ui[cu]], ca, corr, lt,
                                                  self.margin_cap)
                    cand_crash[ue[cu], ui[cu], ca] = c_b
                    cand_margin[ue[cu], ui[cu], ca] = m_b
                    g = np.concatenate([g, cu])
                    keys = [np.concatenate([keys[0], ~c_b]), np.concatenate([keys[1], f_b]),
                            np.concatenate([keys[2], bf_b]), np.concatenate([keys[3], -pref_rank[ua0[cu], ca]])]
                    acts = np.concatenate([acts, ca])
                    marg = np.concatenate([marg, m_b])
                    src = np.concatenate([src, np.arange(cu.size)])
                # argmax of (no crash, later first crash, min margin before any crash,
                # preference) per env: the last entry of each env after a lexicographic sort
                # (the preference differs between entries, so the maximum is unique)
                srt = np.lexsort((keys[3], keys[2], keys[1], keys[0], g))
                gs = srt[np.r_[g[srt][1:] != g[srt][:-1], True]]  # one per env, in env order
                best_a, best_m, best_src = acts[gs], marg[gs], src[gs]
                nocrash = keys[0][gs]
                chg = best_a != ua0
                joint[ue[chg], ui[chg]] = best_a[chg]
                corrected[ue[chg], ui[chg]] = True
                if chg.any():
                    _put(base, pos[ue[chg]], tr, best_src[chg])
                min_margin[ue, ui] = best_m
                col_after[ue, ui] = ~nocrash
        # each slot is checked once and corrected at most once, so the counters add up per env
        counts = {"calls": sel.astype(np.int64), "checks": n_alive,
                  "predicted": pred_col.sum(axis=1), "unsafe": needed.sum(axis=1),
                  "corrections": corrected.sum(axis=1), "unresolved": col_after.sum(axis=1),
                  "rollouts": roll_env}
        seconds = time.perf_counter() - t0
        if record:
            self.record_counts(counts, seconds)
        return BatchSafetyResult(actions=joint, corrected=corrected, priority=pri, min_margin=min_margin,
                                 predicted_collision=pred_col, order=order, collision_after=col_after,
                                 proposed=proposed, cand_crash=cand_crash, cand_margin=cand_margin,
                                 needed=needed, n_slots=sb.n_slots.copy(), counts=counts,
                                 seconds=seconds)

    def record_counts(self, counts: dict, seconds: float, envs=slice(None)) -> None:
        """Adds the per-env counters of a ``check_batch`` (of ``envs`` only) to ``stats``."""
        c = {k: int(v[envs].sum()) for k, v in counts.items()}
        self._record(c["calls"], c["checks"], c["predicted"], c["unsafe"], c["corrections"],
                     c["unresolved"], c["rollouts"], seconds)

    def check(self, scene: Scene, actions, record: bool = True) -> SafetyResult:
        """``SafetyChecker.check`` of one scene (a batch of one)."""
        return self.check_batch([scene], np.asarray(actions)[None, :], record=record).result(0)

    def safe_action_batch(self, scenes, default: int = IDLE, envs=None, noise=None) -> np.ndarray:
        """``SafetyChecker.safe_action`` of each scene: [B, A] (not counted in ``stats``)."""
        sb = scenes if isinstance(scenes, SceneBatch) else stack_scenes(scenes)
        return self.check_batch(sb, np.full((sb.B, sb.A), int(default), dtype=np.int64), record=False,
                                envs=envs, noise=noise).actions


def _sub(tr: _Traj, k: np.ndarray) -> _Traj:
    return _Traj(tr.x[:, k], tr.lane[:, k], tr.target_lane[:, k], tr.crashed[:, k], tr.present[:, k],
                 tr.length[k])


def _put(dst: _Traj, k: np.ndarray, src: _Traj, j: np.ndarray) -> None:
    dst.x[:, k] = src.x[:, j]
    dst.lane[:, k] = src.lane[:, j]
    dst.target_lane[:, k] = src.target_lane[:, j]
    dst.crashed[:, k] = src.crashed[:, j]
    dst.present[:, k] = src.present[:, j]


# ----------------------------------------------------------------------------------------------
# the teacher
# ----------------------------------------------------------------------------------------------
@dataclass
class BatchDecision:
    """``TeacherDecision`` fields for B envs: [B, A] / [B, A, 5] arrays (A = the most slots;
    env b's own slots are the first ``n_slots[b]``)."""

    action: np.ndarray  # int64 [B, A], -1 where no alive CAV
    probs: np.ndarray  # float32 [B, A, 5]
    valid: np.ndarray  # bool [B, A]
    corrected: np.ndarray
    fallback: np.ndarray
    proposed: np.ndarray  # int64 [B, A], -1 where no alive CAV
    n_slots: np.ndarray
    reasoning: list = field(default_factory=list)  # B lists of A strings
    expert: ExpertArrays | None = None
    safety: BatchSafetyResult | None = None

    def rows(self, envs: slice) -> "BatchDecision":
        """The decision of the envs ``envs`` (a slice of this batch's), as arrays."""
        r = self.reasoning
        return replace(self, **{k: getattr(self, k)[envs] for k in
                                ("action", "probs", "valid", "corrected", "fallback", "proposed",
                                 "n_slots")}, reasoning=r[envs] if r else r, expert=None, safety=None)

    def decisions(self) -> list[TeacherDecision]:
        out = []
        for b in range(self.action.shape[0]):
            A = int(self.n_slots[b])
            out.append(TeacherDecision(action=self.action[b, :A].copy(), probs=self.probs[b, :A].copy(),
                                       valid=self.valid[b, :A].copy(), corrected=self.corrected[b, :A].copy(),
                                       fallback=self.fallback[b, :A].copy(), reasoning=list(self.reasoning[b][:A]),
                                       plans=[], proposed=self.proposed[b, :A].copy()))
        return out


class VectorisedTeacher:
    """The ``teacher=expert`` Teacher for B envs at once, from arrays.

    Built like :class:`ldpd.teacher.teacher.Teacher`: ``cfg`` (the teacher's settings: a dict of
    some of ``teacher.DEFAULTS``' keys, or a ``TeacherConfig``), ``safety`` (the Safety Checker's
    settings, ``SafetyConfig`` or a dict; the checker is made by ``teacher.make_safety_checker``,
    so its parameters and noise seed are the reference's) and ``seed`` (the run's). Of the
    teacher's keys, ``model`` must name the ``ldpd_expert`` provider (this is that model's
    decision, not a general LLM's), and ``epsilon``, ``enhancer`` and ``expert`` matter; the
    request-layer keys are accepted and ignored."""

    @classmethod
    def from_config(cls, teacher_cfg: Any, safety_cfg: Any = None, seed: int = 0) -> "VectorisedTeacher":
        """As ``Teacher.from_config``: a run's ``teacher`` and ``safety`` nodes."""
        cfg = plain(teacher_cfg)
        cfg.pop("kind", None)
        return cls(cfg, safety=safety_cfg, seed=seed)

    def __init__(self, cfg: Any = None, safety: Any = None, seed: int = 0) -> None:
        cfg = plain(cfg)
        unknown = sorted(set(cfg) - set(T.DEFAULTS))
        if unknown:
            raise ValueError(f"unknown teacher config keys {unknown}; allowed: {', '.join(T.DEFAULTS)}")
        self.cfg = c = {**T.DEFAULTS, **cfg}
        if str(c["model"]).split("/", 1)[0] != "ldpd_expert":
            raise ValueError(f"model={c['model']!r}: the vectorised teacher is the ldpd_expert model only")
        if not 0.0 <= float(c["epsilon"]) < 1.0:
            raise ValueError(f"epsilon={c['epsilon']!r}: must be in [0, 1)")
        self.enhancer_cfg = nested_config(c["enhancer"], EnhancerConfig)
        self.expert_cfg = nested_config(c["expert"], ExpertConfig)
        self.safety = s = T.safety_settings(safety)
        self.checker = (VectorisedSafetyChecker.from_checker(T.make_safety_checker(s, seed))
                        if s["teacher"] else None)
        self.epsilon = float(c["epsilon"])
        self.counters: dict[str, float] = {"decisions": 0, "cav_decisions": 0, "fallbacks": 0, "corrections": 0,
                                           "decide_s": 0.0, "planner_s": 0.0, "safety_s": 0.0}

    def __repr__(self) -> str:
        return f"VectorisedTeacher(safety_check={self.checker is not None})"

    def decide_arrays(self, scenes: "Sequence[Scene] | SceneBatch") -> BatchDecision:
        sb = scenes if isinstance(scenes, SceneBatch) else stack_scenes(scenes)
        return decide_groups([self], sb, [sb.B])

    def same_settings(self, other: "VectorisedTeacher") -> bool:
        """Whether ``other`` decides as this teacher does (its noise stream aside), so that
        both can be asked in one batch (:func:`decide_groups`)."""
        return self.cfg == other.cfg and self.safety == other.safety

    def _noise(self, alive: np.ndarray, fallback: np.ndarray):
        """This teacher's Safety Checker noise for its envs, drawn as it would alone: the
        reference draws the safe action's noise, then the check's, env by env."""
        B, A = alive.shape
        fb_env, ck_env = fallback.any(axis=1), alive.any(axis=1)
        noise_safe = np.zeros((B, A))
        if not fb_env.any():
            return noise_safe, self.checker.draw_noise(alive, np.flatnonzero(ck_env)), fb_env, ck_env
        n = alive.sum(axis=1)
        seg = np.where(fb_env, n, 0) + np.where(ck_env, n, 0)
        std = self.checker.priority_cfg.noise_std
        z = self.checker.rng.normal(0.0, std, size=int(seg.sum())) if std > 0 \
            else np.zeros(int(seg.sum()))
        noise_chk = np.zeros((B, A))
        off = np.concatenate([[0], np.cumsum(seg)])
        for b in np.flatnonzero(seg):  # only envs with a fallback split their draws
            w = z[off[b]:off[b + 1]]
            sl = np.flatnonzero(alive[b])
            if fb_env[b]:
                noise_safe[b, sl], w = w[:sl.size], w[sl.size:]
            if ck_env[b]:
                noise_chk[b, sl] = w
        return noise_safe, noise_chk, fb_env, ck_env

    def decide_batch(self, scenes: "Sequence[Scene] | SceneBatch") -> list[TeacherDecision]:
        """One ``TeacherDecision`` per scene, as ``Teacher.decide`` gives them env after env."""
        return self.decide_arrays(scenes).decisions()

    decide_many = decide_batch  # the name TeacherTransform calls (as Teacher.decide_many)

    def decide(self, scene: Scene) -> TeacherDecision:
        """``Teacher.decide(scene)`` for one scene (a batch of one)."""
        return self.decide_arrays([scene]).decisions()[0]

    def stats_dict(self, prefix: str = "teacher/") -> dict[str, float]:
        out: dict[str, float] = {}
        for k, v in self.counters.items():
            out[prefix + k] = float(v) if isinstance(v, float) else int(v)
        n = max(int(self.counters["cav_decisions"]), 1)
        out[prefix + "fallback_rate"] = self.counters["fallbacks"] / n
        out[prefix + "correction_rate"] = self.counters["corrections"] / n
        for k, v in (self.checker.stats if self.checker is not None else {}).items():
            out[f"{prefix}safety/{k}"] = float(v)
        return out

    def reset_stats(self) -> None:
        for k in self.counters:
            self.counters[k] = 0.0 if isinstance(self.counters[k], float) else 0
        if self.checker is not None:
            self.checker.reset_stats()


def decide_groups(teachers: "Sequence[VectorisedTeacher]", sb: SceneBatch,
                  sizes: Sequence[int]) -> BatchDecision:
    """One decision for the envs of several teachers with the same settings (a population's
    runs, ``TeacherTransform``): teacher g decides for the next ``sizes[g]`` envs of ``sb``.
    Every env is decided on its own (the expert and the Safety Checker's rollouts never mix
    envs), each teacher's noise is drawn from its own stream and its counters get its own
    envs' counts, so each teacher ends as if asked alone; one batch pays the physics' fixed
    cost per frame once instead of once per teacher."""
    t0 = time.perf_counter()
    lead = teachers[0]
    if any(not lead.same_settings(t) for t in teachers[1:]):
        raise ValueError("decide_groups: the teachers' settings differ; ask them one by one")
    bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    if int(bounds[-1]) != sb.B:
        raise ValueError(f"decide_groups: sizes {list(sizes)} do not add up to {sb.B} envs")
    parts = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
    B, A = sb.B, sb.A
    alive = sb.alive
    mask = sb.action_mask
    ex = expert_proposals(sb, lead.enhancer_cfg, lead.expert_cfg)
    t1 = time.perf_counter()
    proposed = np.where(alive, ex.action, IDLE)
    fallback = ex.fallback
    res = None
    if lead.checker is not None:
        drawn = [t._noise(alive[p], fallback[p]) for t, p in zip(teachers, parts)]
        noise_safe, noise_chk, fb_env, ck_env = (np.concatenate([d[k] for d in drawn])
                                                 for k in range(4))
        if fb_env.any():
            safe = lead.checker.safe_action_batch(sb, envs=np.flatnonzero(fb_env), noise=noise_safe)
            proposed = np.where(fallback, safe, proposed)
        if ck_env.any():
            res = lead.checker.check_batch(sb, proposed, envs=np.flatnonzero(ck_env),
                                           noise=noise_chk, record=False)
            for t, p in zip(teachers, parts):
                t.checker.record_counts(res.counts, res.seconds * (p.stop - p.start) / B, p)
            final = res.actions.copy()
        else:
            final = proposed.copy()
    else:
        proposed = np.where(fallback, IDLE, proposed)
        final = proposed.copy()
    t2 = time.perf_counter()
    ok = np.take_along_axis(mask, final[:, :, None], axis=2)[:, :, 0]
    final = np.where(alive & ~ok, IDLE, final)
    corrected = alive & (final != proposed)
    action = np.where(alive, final, -1).astype(np.int64)
    probs = teacher_probs_batch(action, mask, alive, lead.epsilon)
    reasoning = [[""] * int(sb.n_slots[b]) for b in range(B)]
    for b, i in zip(*np.nonzero(fallback | corrected)):
        extra = []
        if fallback[b, i]:
            extra.append(f"[fallback (unavailable_action): {ACTIONS[proposed[b, i]]}]")
        if corrected[b, i]:
            extra.append(f"[Safety Checker: {ACTIONS[proposed[b, i]]} -> {ACTIONS[final[b, i]]}]")
        reasoning[b][i] = " ".join(extra)
    t3 = time.perf_counter()
    for t, p in zip(teachers, parts):  # each teacher's counters: its envs, its share of time
        share = (p.stop - p.start) / B
        c = t.counters
        c["decisions"] += p.stop - p.start
        c["cav_decisions"] += int(alive[p].sum())
        c["fallbacks"] += int(fallback[p].sum())
        c["corrections"] += int(corrected[p].sum())
        c["planner_s"] += (t1 - t0) * share
        c["safety_s"] += (t2 - t1) * share
        c["decide_s"] += (t3 - t0) * share
    return BatchDecision(action=action, probs=probs, valid=alive.copy(), corrected=corrected,
                         fallback=fallback.copy(), proposed=np.where(alive, proposed, -1).astype(np.int64),
                         n_slots=sb.n_slots.copy(), reasoning=reasoning, expert=ex, safety=res)


def decide_batch(scenes: "Sequence[Scene] | SceneBatch", cfg: Any = None, safety: Any = None,
                 seed: int = 0) -> list[TeacherDecision]:
    """``VectorisedTeacher(cfg, safety, seed).decide_batch(scenes)``: a fresh teacher, as a fresh
    ``Teacher(cfg, safety=safety, seed=seed)`` asked about the scenes in order. Keep one
    :class:`VectorisedTeacher` to continue its noise stream across calls."""
    return VectorisedTeacher(cfg, safety=safety, seed=seed).decide_batch(scenes)
