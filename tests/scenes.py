"""Constructed scenes for the physics and Safety Checker tests.

A real ``MergeEnv`` with a fixed number of CAVs and HVs, whose highway-env vehicles are then
moved to chosen lanes, positions and speeds (lane index, lane and target lane updated as
highway-env would set them), so the same situation can be stepped by the real env and by
:mod:`ldpd.sim`.
"""

from __future__ import annotations

import numpy as np

from ldpd.envs.merge import MergeEnv
from ldpd.envs.scene import CAV


def make_env(scenario: int = 1, n_cav: int = 1, n_hv: int = 1, seed: int = 0,
             fast_road: bool = False, **cfg) -> MergeEnv:
    """A reset MergeEnv with exactly ``n_cav`` CAVs (rows 0..n_cav-1) and ``n_hv`` HVs, on
    highway-env's own Road unless ``fast_road`` (the env's vectorised default)."""
    env = MergeEnv(config={"scenario": scenario, "cav_range": [n_cav, n_cav],
                           "hv_range": [n_hv, n_hv], "fast_road": fast_road, **cfg})
    env.reset(seed=seed)
    return env


def place(env: MergeEnv, row: int, lane_id: str, x: float, speed: float, lateral: float = 0.0,
          target_speed: float | None = None, timer: float | None = None) -> None:
    """Move vehicle ``row`` of ``env.road.vehicles`` onto ``lane_id`` at world x, lane lateral
    offset ``lateral``, heading along the lane, ``speed``; target lane = its lane. A CAV's target
    speed is snapped to its discrete speeds (as MDPVehicle does); an HV keeps ``target_speed``
    (default: ``speed``)."""
    v = env.road.vehicles[row]
    net = env.road.network
    index = env.spec_road.lane(lane_id).index
    lane = net.get_lane(index)
    s = x - lane.start[0]
    v.position = np.asarray(lane.position(s, lateral), dtype=float)
    v.heading = float(lane.heading_at(s))
    v.speed = float(speed)
    v.lane_index = net.get_closest_lane_index(v.position, v.heading)
    v.lane = net.get_lane(v.lane_index)
    v.target_lane_index = v.lane_index
    ts = float(speed if target_speed is None else target_speed)
    if v.ldpd_kind == CAV:
        v.speed_index = int(v.speed_to_index(ts))
        v.target_speed = float(v.index_to_speed(v.speed_index))
    else:
        v.target_speed = ts
        if timer is not None:
            v.timer = float(timer)
    v.crashed = False
    v.impact = None
    v.action = {"steering": 0.0, "acceleration": 0.0}


def park_far(env: MergeEnv, row: int, x: float = 5.0) -> None:
    """Put a vehicle out of the way (the start of the main road, slow)."""
    place(env, row, "a-b-0", x, 10.0)


def run_env(env: MergeEnv, first: np.ndarray, n_steps: int, follow_up: int = 1) -> dict:
    """Step the real env: ``first`` then ``follow_up`` (IDLE) for ``n_steps`` decisions or until
    it ends. Returns whether any CAV / each row crashed and the steps taken."""
    A = env.n_slots
    crashed_rows = np.zeros(len(env.road.vehicles), dtype=bool)
    vehicles = list(env.road.vehicles)
    steps = 0
    cav_crash = False
    for k in range(n_steps):
        a = np.asarray(first if k == 0 else np.full(A, follow_up), dtype=np.int64)
        _, _, term, trunc, info = env.step(a)
        steps += 1
        crashed_rows |= np.array([v.crashed for v in vehicles])
        cav_crash |= bool(info["crashed"].any())
        if term or trunc:
            break
    return {"cav_crash": cav_crash, "crashed": crashed_rows, "steps": steps}
