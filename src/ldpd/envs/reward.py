"""The reward (paper eq. 2), defined once on arrays for both backends.

Every function takes the array namespace ``xp`` first: the ``numpy`` module, or the torch
namespace of ``ldpd.sim.xp`` (numpy's names over tensors), so the highway backend
(``MergeEnv``, numpy arrays of its CAVs, highway-env computing the physics) and the batched
backend (``[B, A]`` arrays or tensors) evaluate the same expressions.

    r = w_c r_c + w_s r_s + w_h r_h + w_m r_m
    r_c = -1 when crashed, r_s = clip((v - 10) / 20, 0, 1),
    r_h = min(0, log(d / (1.2 v))) for v > 0 (else 0), d: gap to the leader in the lane,
    r_m = -exp(-(x - merge_end)^2 / (10 L)) on the merge lane (L: its length).
"""

from __future__ import annotations

import functools

import numpy as np

from .road import RoadSpec


def ahead_gaps(xp, ego_x, ego_lane, x, lane, present):
    """``[..., A, N]``: the gap (m, centre to centre) from each ego ``[..., A]`` to each of the
    ``[..., N]`` vehicles that is ``present``, in its lane and ahead of it; inf for the others."""
    ahead = (present[..., None, :] & (lane[..., None, :] == ego_lane[..., :, None])
             & (x[..., None, :] > ego_x[..., :, None]))
    return xp.where(ahead, x[..., None, :] - ego_x[..., :, None], np.inf)


def leader_gap(xp, ego_x, ego_lane, x, lane, present, default: float):
    """Gap (m, centre to centre) from each ego ``[..., A]`` to the nearest vehicle ahead in
    its lane among ``[..., N]`` (``present`` ones), ``default`` when there is none."""
    return xp.minimum(xp.amin(ahead_gaps(xp, ego_x, ego_lane, x, lane, present), axis=-1),
                      float(default))


def reward_arrays(xp, *, crashed, speed, headway, on_merge_lane, x, merge_end: float,
                  merge_length: float, speed_range=(10.0, 30.0), headway_time: float = 1.2,
                  weights=(200.0, 1.0, 4.0, 4.0)) -> dict:
    """Eq. 2 element-wise: the terms ``collision``, ``speed``, ``headway``, ``merge`` and
    ``total`` (float64 arrays of the inputs' shape)."""
    lo, hi = speed_range
    r_c = xp.where(crashed, -1.0, 0.0)
    r_s = xp.clip((speed - lo) / (hi - lo), 0.0, 1.0)
    vpos = speed > 0
    r_h = xp.where(vpos, xp.minimum(0.0, xp.log(headway / (headway_time
                                                           * xp.where(vpos, speed, 1.0)))), 0.0)
    r_m = xp.where(on_merge_lane, -xp.exp(-((x - merge_end) ** 2) / (10.0 * merge_length)), 0.0)
    w_c, w_s, w_h, w_m = weights
    total = w_c * r_c + w_s * r_s + w_h * r_h + w_m * r_m
    return {"collision": r_c, "speed": r_s, "headway": r_h, "merge": r_m, "total": total}


def agent_rewards(xp, cfg: dict, road: RoadSpec, *, ego_x, ego_lane, ego_speed, ego_crashed,
                  merge_lane, x, lane, present, acting=None):
    """Each CAV's eq. 2 reward ``[..., A]`` (0 where not ``acting``), from the config's weights:
    egos ``[..., A]`` (x, lane code, speed, crashed), every vehicle ``[..., N]`` (x, lane code,
    present) for the headway, ``merge_lane`` the merge lane's code."""
    hd = leader_gap(xp, ego_x, ego_lane, x, lane, present, cfg["headway_default"])
    total = reward_arrays(
        xp, crashed=ego_crashed, speed=ego_speed, headway=hd, on_merge_lane=ego_lane == merge_lane,
        x=ego_x, merge_end=road.merge_end, merge_length=road.merge_end - road.merge_start,
        speed_range=tuple(cfg["speed_reward_range"]), headway_time=cfg["headway_time"],
        weights=(cfg["collision_weight"], cfg["speed_weight"], cfg["headway_weight"],
                 cfg["merge_weight"]))["total"]
    return total if acting is None else xp.where(acting, total, 0.0)


def reward_terms(*, crashed: bool, speed: float, headway: float, on_merge_lane: bool, x: float,
                 merge_end: float, merge_length: float, speed_range=(10.0, 30.0),
                 headway_time: float = 1.2, weights=(200.0, 1.0, 4.0, 4.0)) -> dict:
    """Eq. 2 for one CAV, as python floats (:func:`reward_arrays` on scalars)."""
    r = reward_arrays(np, crashed=np.asarray(bool(crashed)), speed=np.asarray(float(speed)),
                      headway=np.asarray(float(headway)),
                      on_merge_lane=np.asarray(bool(on_merge_lane)), x=np.asarray(float(x)),
                      merge_end=merge_end, merge_length=merge_length, speed_range=speed_range,
                      headway_time=headway_time, weights=weights)
    return {k: float(v) for k, v in r.items()}


# ---------------------------------------------------------------------- regional reward
# MARL_CAVs' ``regionalR`` (merge_env_v1._regional_reward), which its MAACKTR trains on: each
# CAV's reward is the mean of the eq. 2 rewards of itself and of the CAVs among its neighbours,
# the vehicles just ahead of and behind it (highway-env's neighbour_vehicles) on its own lane
# and on one side lane.

@functools.lru_cache(maxsize=8)  # RoadSpec is frozen: one table per road
def side_lanes(road: RoadSpec) -> tuple[np.ndarray, int, int, float]:
    """The side lane each lane's vehicles look at, as lane rows (``road.lanes`` order):
    ``(side [L], ab, kb, ramp_end)``. ``side``: highway-env's ``side_lanes(lane)[0]`` (the
    lane to the left, else to the right, in the same segment), -1 if none. Where that is none,
    MARL_CAVs' two ramp rules: the main lane beside the ramp (row ``ab``) looks at the ramp's
    converging lane (row ``kb``) once x > ``ramp_end`` (the ramp's straight part ends), and the
    converging lane looks at that main lane."""
    rows = {lane.index: i for i, lane in enumerate(road.lanes)}
    side = np.full(len(road.lanes), -1, dtype=np.int64)
    for lane in road.lanes:
        a, b, i = lane.index
        for j in (i - 1, i + 1):
            if (a, b, j) in rows:
                side[rows[lane.index]] = rows[(a, b, j)]
                break
    ab, kb = rows[("a", "b", road.main_lanes - 1)], rows[("k", "b", 0)]
    return side, ab, kb, float(road.lane("j-k-0").x1)


def side_lane(xp, road: RoadSpec, ego_lane, ego_x):
    """The side lane row that egos ``[...]`` (lane rows, x) look at for the regional reward,
    -1 if none (their own lane is the other one they look at)."""
    side, ab, kb, ramp_end = side_lanes(road)
    s = (side if xp is np else xp.t(side))[ego_lane]
    s = xp.where((s < 0) & (ego_lane == ab) & (ego_x > ramp_end), kb, s)
    return xp.where((s < 0) & (ego_lane == kb), ab, s)


def regional_rewards(xp, local, neighbour_slot, acting):
    """Each acting CAV's regional reward ``[..., A]``: the mean of ``local [..., A]`` over
    itself and its neighbours ``neighbour_slot [..., A, M]`` (their agent slots, -1 for an HV,
    an obstacle or none; only acting CAVs count); 0 where not ``acting``."""
    A = local.shape[-1]
    # adj[..., a, b]: CAV b is one of a's neighbours (a vehicle is one neighbour at most once)
    adj = (neighbour_slot[..., :, :, None] == xp.arange(A)[None, None, :]).any(axis=-2)
    adj = adj & acting[..., None, :]
    total = local + xp.where(adj, local[..., None, :], 0.0).sum(axis=-1)
    return xp.where(acting, total / (1 + adj.sum(axis=-1)), 0.0)
