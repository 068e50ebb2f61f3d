"""Per-episode metrics: success, collision, average speed, PET (reference.md section 2).

PET (post-encroachment time) at the merge. A merging vehicle's conflict area is the stretch of
the main lane it merges into, one vehicle length long, centred on the x where its centre first
enters that lane (inside the merge zone). A vehicle occupies the area while its footprint
overlaps it (|x - x_merge| < length, on that lane). For the merger and every other vehicle that
passes the area on that lane, PET = (entry time of the second) - (exit time of the first), or 0
when their occupations overlap. Per merger we keep the pairs that interact: the last vehicle
through before it, the first after it, and any that overlap it. Times are interpolated between
simulation frames (15 Hz), in seconds.
"""

from __future__ import annotations

import numpy as np

from .road import RoadSpec

ON_CONFLICT_LANE, ON_MERGE_LANE, ELSEWHERE, ABSENT = 0, 1, 2, 3


def _crossing(t: np.ndarray, x: np.ndarray, ok: np.ndarray, threshold: float, start: int) -> float | None:
    """First time from frame ``start`` on at which x reaches ``threshold`` (linear interpolation)."""
    idx = np.flatnonzero((x[start:] >= threshold) & ok[start:])
    if idx.size == 0:
        return None
    f = start + int(idx[0])
    if f == 0 or not ok[f - 1] or x[f - 1] >= threshold:
        return float(t[f])
    frac = (threshold - x[f - 1]) / (x[f] - x[f - 1])
    return float(t[f - 1] + frac * (t[f] - t[f - 1]))


def merge_pet(t: np.ndarray, x: np.ndarray, lane: np.ndarray, length: float,
              zone: tuple[float, float]) -> list[float]:
    """PET values (s) of the interacting pairs at the merge.

    t: [T] times; x: [T, N] longitudinal positions; lane: [T, N] codes ON_CONFLICT_LANE,
    ON_MERGE_LANE, ELSEWHERE, ABSENT.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    lane = np.asarray(lane)
    T, N = x.shape
    pets: list[float] = []
    on_main = lane == ON_CONFLICT_LANE
    for m in range(N):
        was_merging = np.maximum.accumulate(lane[:, m] == ON_MERGE_LANE)
        entered = np.flatnonzero(was_merging & on_main[:, m])
        if entered.size == 0:
            continue
        f_m = int(entered[0])
        x_m = x[f_m, m]
        if not zone[0] <= x_m <= zone[1]:
            continue
        m_in = float(t[f_m])
        m_out = _crossing(t, x[:, m], on_main[:, m], x_m + length, f_m)
        before, after, overlap = None, None, []
        for j in range(N):
            if j == m:
                continue
            # j must be on the conflict lane while it passes the area
            j_in = _crossing(t, x[:, j], on_main[:, j], x_m - length, 0)
            j_out = _crossing(t, x[:, j], on_main[:, j], x_m + length, 0)
            if j_in is None or j_out is None:
                if j_in is not None and m_out is None:
                    overlap.append(0.0)
                continue
            if j_out <= m_in:
                gap = m_in - j_out
                before = gap if before is None else min(before, gap)
            elif m_out is not None and j_in >= m_out:
                gap = j_in - m_out
                after = gap if after is None else min(after, gap)
            else:
                overlap.append(0.0)
        pets += [p for p in (before, after) if p is not None] + overlap
    return pets


class EpisodeStats:
    """Accumulates one episode's metrics while the env steps."""

    def __init__(self, road: RoadSpec, n_vehicles: int, length: float):
        self.road = road
        self.length = length
        self.n = n_vehicles
        self.t: list[float] = []
        self.x: list[np.ndarray] = []
        self.lane: list[np.ndarray] = []
        self.reward = 0.0
        self.speed_sum = 0.0
        self.speed_n = 0
        self.collision = False
        conflict = road.lane(road.conflict_lane).index
        merge = road.lane(road.merge_lane).index
        self._codes = {conflict: ON_CONFLICT_LANE, merge: ON_MERGE_LANE}

    def track(self, t: float, all_vehicles, on_road) -> None:
        present = {id(v) for v in on_road}
        x = np.full(self.n, np.nan)
        code = np.full(self.n, ABSENT, dtype=np.int8)
        for i, v in enumerate(all_vehicles):
            if id(v) in present:
                x[i] = v.position[0]
                code[i] = self._codes.get(v.lane_index, ELSEWHERE)
        self.t.append(t)
        self.x.append(x)
        self.lane.append(code)

    def step(self, rewards, acting, alive, speeds, any_crash: bool) -> None:
        if acting.any():
            self.reward += float(rewards[acting].mean())
        for i in np.flatnonzero(alive):
            self.speed_sum += float(speeds[i])
            self.speed_n += 1
        self.collision |= bool(any_crash)

    def pet(self) -> list[float]:
        if len(self.t) < 2:
            return []
        x = np.stack(self.x)
        return merge_pet(np.asarray(self.t), np.nan_to_num(x, nan=-1e9), np.stack(self.lane),
                         self.length, (self.road.merge_start, self.road.merge_end))

    def metrics(self, n_cav: int, n_hv: int, steps: int, all_exited: bool) -> dict:
        pet = self.pet()
        return {
            "success": (not self.collision),
            "collision": self.collision,
            "avg_speed": self.speed_sum / self.speed_n if self.speed_n else float("nan"),
            "pet": pet,
            "avg_pet": float(np.mean(pet)) if pet else float("nan"),
            "reward": self.reward,
            "n_cav": n_cav,
            "n_hv": n_hv,
            "steps": steps,
            "all_exited": all_exited,
        }
