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


def _first_at_least(run_max: np.ndarray, rows, thr: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per query q: the first frame f < hi[q] with run_max[rows[q], f] >= thr[q], else -1.

    ``run_max`` [R, T] is a running maximum (non-decreasing along T), so a binary search finds
    the first frame at which the series itself reaches the threshold; every query at once."""
    lo = np.zeros(thr.shape, dtype=np.int64)
    up = hi.astype(np.int64).copy()
    while True:
        act = lo < up
        if not act.any():
            break
        mid = (lo + up) // 2
        ok = run_max[rows, np.minimum(mid, run_max.shape[1] - 1)] >= thr
        up = np.where(act & ok, mid, up)
        lo = np.where(act & ~ok, mid + 1, lo)
    return np.where(lo < hi, lo, -1)


def merge_pet_batch(t: np.ndarray, x: np.ndarray, lane: np.ndarray, length: float,
                    zone: tuple[float, float], n_frames=None) -> list[list[float]]:
    """``merge_pet`` for E episodes at once: x, lane [E, T, N] (absent: x = -1e9, lane ABSENT),
    t [T], ``n_frames`` [E] (frames of each episode, default T). Returns E lists of PET values,
    each in merge_pet's order (per merger in row order: before, after, then the overlaps)."""
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    lane = np.asarray(lane)
    E, T, N = x.shape
    nf = np.full(E, T, dtype=np.int64) if n_frames is None else np.asarray(n_frames, np.int64)
    live = np.arange(T)[None, :, None] < nf[:, None, None]
    on_main = (lane == ON_CONFLICT_LANE) & live
    # Mergers: the first frame on the main lane after having been on the merge lane.
    was_merging = np.maximum.accumulate((lane == ON_MERGE_LANE) & live, axis=1)
    entered = was_merging & on_main
    has = entered.any(axis=1)  # [E, N]
    qe, qm = np.nonzero(has)  # row-major: by episode, then merger row m ascending
    out: list[list[float]] = [[] for _ in range(E)]
    if qe.size == 0:
        return out
    f_m = np.argmax(entered[qe, :, qm], axis=1)
    x_m = x[qe, f_m, qm]
    keep = (zone[0] <= x_m) & (x_m <= zone[1])
    qe, qm, f_m, x_m = qe[keep], qm[keep], f_m[keep], x_m[keep]
    Q = qe.size
    if Q == 0:
        return out
    m_in = t[f_m]
    # Crossings of series (e, j) from frame 0: first frames where the running max of x over the
    # frames on the main lane reaches the threshold.
    xs = x.transpose(0, 2, 1).reshape(E * N, T)  # series rows e * N + j
    oks = on_main.transpose(0, 2, 1).reshape(E * N, T)
    run = np.maximum.accumulate(np.where(oks, xs, -np.inf), axis=1)
    # The merger's own exit, searched from f_m on.
    own = qe * N + qm
    after_fm = np.arange(T)[None, :] >= f_m[:, None]
    own_run = np.maximum.accumulate(np.where(oks[own] & after_fm, xs[own], -np.inf), axis=1)
    f_out = _first_at_least(own_run, np.arange(Q), x_m + length, nf[qe])
    m_out = _crossing_rows(t, xs[own], oks[own], np.arange(Q), np.maximum(f_out, 0),
                           x_m + length)
    m_out = np.where(f_out >= 0, m_out, np.nan)
    # Every other vehicle j of the merger's episode: entry and exit of the conflict area.
    jj = np.broadcast_to(np.arange(N)[None, :], (Q, N))
    rows = (qe[:, None] * N + jj).reshape(-1)
    hi = np.repeat(nf[qe], N)
    lo_thr = np.repeat(x_m - length, N)
    hi_thr = np.repeat(x_m + length, N)
    f_in = _first_at_least(run, rows, lo_thr, hi)
    f_ex = _first_at_least(run, rows, hi_thr, hi)
    j_in = np.where(f_in >= 0, _crossing_rows(t, xs, oks, rows, np.maximum(f_in, 0), lo_thr),
                    np.nan).reshape(Q, N)
    j_out = np.where(f_ex >= 0, _crossing_rows(t, xs, oks, rows, np.maximum(f_ex, 0), hi_thr),
                     np.nan).reshape(Q, N)
    other = jj != qm[:, None]
    has_in, has_out = ~np.isnan(j_in), ~np.isnan(j_out)
    both = other & has_in & has_out
    mo = m_out[:, None]
    is_before = both & (j_out <= m_in[:, None])
    is_after = both & ~is_before & ~np.isnan(mo) & (j_in >= mo)
    overlap = (both & ~is_before & ~is_after) | (other & has_in & ~has_out & np.isnan(mo))
    with np.errstate(invalid="ignore"):
        before = np.where(is_before, m_in[:, None] - j_out, np.inf).min(axis=1)
        after = np.where(is_after, j_in - mo, np.inf).min(axis=1)
    n_over = overlap.sum(axis=1)
    for e, b, a, k in zip(qe.tolist(), before.tolist(), after.tolist(), n_over.tolist()):
        vals = out[e]
        if b != np.inf:
            vals.append(b)
        if a != np.inf:
            vals.append(a)
        vals.extend([0.0] * k)
    return out


def _crossing_rows(t, xs, oks, rows, f, thr) -> np.ndarray:
    """The time at which series ``rows`` of xs (ok where oks, [R, T]) reach thr, given f, the
    first frame at or above thr: interpolated from frame f - 1 when that frame is ok and below
    thr, else t[f] (merge_pet's definition)."""
    fp = np.maximum(f - 1, 0)
    xf, xp = xs[rows, f], xs[rows, fp]
    exact = (f == 0) | ~oks[rows, fp] | (xp >= thr)
    with np.errstate(divide="ignore", invalid="ignore"):
        inter = t[fp] + (thr - xp) / (xf - xp) * (t[f] - t[fp])
    return np.where(exact, t[f], inter)


def merge_pet(t: np.ndarray, x: np.ndarray, lane: np.ndarray, length: float,
              zone: tuple[float, float]) -> list[float]:
    """PET values (s) of the interacting pairs at the merge.

    t: [T] times; x: [T, N] longitudinal positions; lane: [T, N] codes ON_CONFLICT_LANE,
    ON_MERGE_LANE, ELSEWHERE, ABSENT. (One episode of :func:`merge_pet_batch`.)
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or np.shape(lane) != x.shape:
        raise ValueError(f"merge_pet: x and lane must be [T, N] of one shape, got "
                         f"{list(x.shape)} and {list(np.shape(lane))}")
    if x.shape[0] == 0:
        return []
    return merge_pet_batch(t, x[None], np.asarray(lane)[None], length, zone)[0]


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
        return episode_metrics(reward=self.reward, collision=self.collision,
                               avg_speed=average_speed(self.speed_sum, self.speed_n),
                               pet=self.pet(), n_cav=n_cav, n_hv=n_hv, steps=steps,
                               all_exited=all_exited)


def average_speed(speed_sum, speed_n) -> float:
    """Mean CAV speed over the alive CAV-steps (m/s), NaN when there were none."""
    return float(speed_sum) / int(speed_n) if int(speed_n) else float("nan")


def _scalar(v):
    """A python/numpy scalar, or a one-element array or tensor, as a python scalar."""
    return v.item() if hasattr(v, "item") else v


def episode_metrics(*, reward, collision, avg_speed, pet, n_cav, n_hv, steps, all_exited,
                    success=None, avg_pet=None) -> dict:
    """The end-of-episode metrics dict, with ``MergeEnv``'s names and types (its
    ``info["episode"]``; what the recorder writes at an episode's end), for either backend.

    Arguments are python or numpy scalars, or one-element arrays / tensors (e.g. a row of the
    done step's ``("episode", ...)`` tensordict, float32: ``n_cav`` and ``steps`` are rounded).
    ``success`` and ``avg_pet`` are derived (``not collision``, the mean of ``pet`` or NaN); a
    value passed for them, as such a row holds, is ignored.

    Returns ``success``, ``collision``, ``all_exited`` (bool), ``avg_speed``, ``avg_pet``,
    ``reward`` (float), ``pet`` (list of float), ``n_cav``, ``n_hv``, ``steps`` (int).
    """
    pet = [float(p) for p in pet]
    collision = bool(_scalar(collision))
    return {
        "success": not collision,
        "collision": collision,
        "avg_speed": float(_scalar(avg_speed)),
        "pet": pet,
        "avg_pet": float(np.mean(pet)) if pet else float("nan"),
        "reward": float(_scalar(reward)),
        "n_cav": int(round(float(_scalar(n_cav)))),
        "n_hv": int(round(float(_scalar(n_hv)))),
        "steps": int(round(float(_scalar(steps)))),
        "all_exited": bool(_scalar(all_exited)),
    }
