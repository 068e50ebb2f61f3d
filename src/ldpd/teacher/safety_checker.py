"""The teacher's Safety Checker (paper section IV-B, eqs. priority, pm, pe, ph, action_correct).

Given a Scene and the Planner's joint action, the checker ranks the CAVs by priority
``p_i = a1 p_m + a2 p_e + a3 p_h + sigma_i`` and, highest priority first, rolls the scene
``n_step`` decisions ahead with the array physics of :mod:`ldpd.sim` (HVs: highway-env IDM + MOBIL;
CAVs: the joint action at the first decision, then IDLE). If the agent's own vehicle is predicted
to crash (or its safety margin falls below ``margin_threshold``), its action is replaced by the
available action that maximises the minimum safety margin over the horizon
(``a' = argmax_{a in A_available} min_k d_sm,k``). Agents already checked keep their (possibly
corrected) actions for the agents after them; the rollout of the current joint action is reused
until an action changes, and the candidates of one agent are rolled out together as one batch.

See ``docs/safety_checker.md`` for the definitions and the choices where the paper is silent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ldpd.sim.physics import (
    FASTER,
    FOLLOW_UPS,
    IDLE,
    LANE_LEFT,
    LANE_RIGHT,
    N_ACTIONS,
    OBSTACLE_SIZE,
    SLOWER,
    LaneTable,
    SimState,
    lane_table,
    predict,
)

# Tie-break among equally ranked candidates: the proposed action first, then this order (braking
# first: ties happen mostly among candidates that all crash at the same step).
PREFERENCE = (SLOWER, IDLE, FASTER, LANE_LEFT, LANE_RIGHT)


# ---------------------------------------------------------------------------------------------
# Priority (paper eqs. priority, pm, pe, ph)


@dataclass(frozen=True)
class PriorityConfig:
    """Parameters of ``p_i = a1 p_m + a2 p_e + a3 p_h + sigma_i``.

    ``noise_std`` is the standard deviation of sigma_i: the paper writes N(0, 0.001) and the
    lineage draws it as ``normal(0, 0.001)`` (numpy's scale = std), so 0.001 is read as the std;
    pass ``noise_std=sqrt(0.001)`` for the variance reading."""

    weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # (a1, a2, a3), paper: all 1
    merge_value: float = 0.5  # p_m on the merge lane
    headway_time: float = 1.2  # t_h (s)
    headway_default: float = 60.0  # d_headway with no leader, and its cap (as the env's reward)
    min_speed: float = 0.1  # v floor in p_h (m/s): a stopped CAV gets a finite, low p_h
    min_headway: float = 1e-3  # d_headway floor (m)
    noise_std: float = 0.001


def _as_priority_config(cfg) -> PriorityConfig:
    if cfg is None:
        return PriorityConfig()
    if isinstance(cfg, PriorityConfig):
        return cfg
    if isinstance(cfg, dict):
        kw = dict(cfg)
        if "weights" in kw:
            kw["weights"] = tuple(float(w) for w in kw["weights"])
        return PriorityConfig(**kw)
    raise TypeError(f"cfg={cfg!r}: expected a PriorityConfig, a dict or None")


def headways(scene, rows: np.ndarray, default: float = 60.0) -> np.ndarray:
    """Gap (m) from each row's vehicle to the nearest vehicle ahead on the same lane, centre to
    centre, capped at ``default`` (the env's reward headway, ``MergeEnv._headway``)."""
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0:
        return np.zeros(0)
    x, lane = scene.x, scene.lane
    ahead = (lane[None, :] == lane[rows, None]) & (x[None, :] > x[rows, None])
    gap = np.where(ahead, x[None, :] - x[rows, None], np.inf).min(axis=1)
    return np.minimum(gap, default)


def priority_terms(scene, cfg=None) -> dict[str, np.ndarray]:
    """The three terms per agent slot (NaN for slots without a live CAV): p_m, p_e, p_h."""
    c = _as_priority_config(cfg)
    av = np.asarray(scene.agent_vehicle)
    alive = av >= 0
    rows = av[alive]
    lt = lane_table(scene.road)
    A = av.shape[0]
    out = {k: np.full(A, np.nan) for k in ("p_m", "p_e", "p_h", "headway")}
    on_merge = scene.lane[rows] == lt.merge_lane
    L = lt.merge_end - lt.merge_start
    out["p_m"][alive] = np.where(on_merge, c.merge_value, 0.0)
    out["p_e"][alive] = np.where(on_merge, (scene.x[rows] - lt.merge_start) / L, 0.0)
    d = np.maximum(headways(scene, rows, c.headway_default), c.min_headway)
    v = np.maximum(scene.speed[rows], c.min_speed)
    out["p_h"][alive] = -np.log(d / (c.headway_time * v))
    out["headway"][alive] = d
    return out


def priority(scene, cfg=None, rng: np.random.Generator | None = None,
             noise: bool = True) -> np.ndarray:
    """p_i = a1 p_m + a2 p_e + a3 p_h + sigma_i per agent slot; -inf for slots without a live
    CAV. sigma_i ~ N(0, cfg.noise_std) is drawn from ``rng`` when ``noise`` and an ``rng`` is
    given (one draw per live slot, in slot order); otherwise sigma = 0."""
    c = _as_priority_config(cfg)
    t = priority_terms(scene, c)
    a1, a2, a3 = c.weights
    p = a1 * t["p_m"] + a2 * t["p_e"] + a3 * t["p_h"]
    alive = np.asarray(scene.agent_vehicle) >= 0
    if noise and rng is not None and c.noise_std > 0:
        p[alive] += rng.normal(0.0, c.noise_std, size=int(alive.sum()))
    p[~alive] = -np.inf
    return p


# ---------------------------------------------------------------------------------------------
# Safety margin (paper eq. d_sm)


def corridors(lt: LaneTable) -> np.ndarray:
    """Lane row -> corridor: the lane of the widest road (the merge zone b-c, which has every
    lateral position) nearest to where the lane ends. Main lanes i -> i; the ramp (straight,
    sine) and the merge lane -> the merge lane's id. Vehicles on lanes of one corridor are in
    the same 'lane' for the margin, across the a-b / b-c / c-d segments."""
    widest = int(np.argmax([np.sum(lt.road == r) for r in range(lt.road.max() + 1)]))
    ref = np.flatnonzero(lt.road == widest)
    y_end = lt.y0 + np.where(lt.sine, lt.amp * np.sin(lt.puls * lt.length + lt.phase), 0.0)
    nearest = np.argmin(np.abs(y_end[:, None] - lt.y0[None, ref]), axis=1)
    return lt.lid[ref][nearest]


def _neighbour_gaps(x, corr, pres, length, row, c, obst_x, obst_c, obst_len):
    """Bumper-to-bumper gaps [T, B] to the preceding and following vehicle of ``row`` in
    corridor ``c`` [T, B] (inf where none). Arrays x/corr/pres are [T, B, N]."""
    N = x.shape[2]
    xe = x[..., row][..., None]
    le = length[row]
    others = pres & (np.arange(N) != row)
    inc = others & (corr == c[..., None])
    half = (length[None, None, :] + le) / 2
    ahead = inc & (x >= xe)
    behind = inc & (x < xe)
    gap_pre = np.where(ahead, (x - xe) - half, np.inf).min(axis=2)
    gap_fol = np.where(behind, (xe - x) - half, np.inf).min(axis=2)
    # the obstacle at the end of the merge lane is a preceding object of its corridor
    ob = (obst_c == c) & (obst_x >= xe[..., 0])
    gap_ob = np.where(ob, (obst_x - xe[..., 0]) - (obst_len + le) / 2, np.inf)
    return np.minimum(gap_pre, gap_ob), gap_fol


def safety_margins(traj, row: int, actions_row, corr_table: np.ndarray, lt: LaneTable,
                   cap: float = np.inf) -> np.ndarray:
    """d_sm,k for k = 1..T of vehicle ``row`` under each rollout of ``traj`` ([T, B]; [T] for
    an unbatched trajectory).

    * lane change (the action is LANE_LEFT/RIGHT and it changed the target corridor): the min
      over the preceding and following vehicles on the target and on the current corridor of
      the bumper-to-bumper gap |x_o - x_e| - (l_o + l_e) / 2;
    * otherwise: the gap to the preceding vehicle (or the obstacle) on the ego's corridor.

    No such vehicle: ``cap``. Gaps are longitudinal (x), negative when the boxes overlap in x.
    """
    batched = traj.x.ndim == 3
    X = traj.x if batched else traj.x[:, None, :]
    lane = traj.lane if batched else traj.lane[:, None, :]
    tl = traj.target_lane if batched else traj.target_lane[:, None, :]
    pres = traj.present if batched else traj.present[:, None, :]
    a = np.broadcast_to(np.asarray(actions_row, dtype=np.int64).reshape(-1), (X.shape[1],))
    corr = corr_table[lane]  # [T+1, B, N]
    c0 = corr[0, :, row]  # current corridor at the decision [B]
    ct = corr_table[tl[1, :, row]]  # target corridor after the action [B]
    lane_change = ((a == LANE_LEFT) | (a == LANE_RIGHT)) & (ct != c0)
    ox, oy = lt.obstacle
    obst_lane = lt.merge_lane
    obst_c = corr_table[obst_lane]
    x, cr, pr = X[1:], corr[1:], pres[1:]
    T, B = x.shape[0], x.shape[1]
    length = traj.length
    ego_c = cr[..., row]  # [T, B]
    pre_e, _ = _neighbour_gaps(x, cr, pr, length, row, ego_c, ox, obst_c, OBSTACLE_SIZE)
    c0b = np.broadcast_to(c0[None, :], (T, B))
    ctb = np.broadcast_to(ct[None, :], (T, B))
    pre_t, fol_t = _neighbour_gaps(x, cr, pr, length, row, ctb, ox, obst_c, OBSTACLE_SIZE)
    pre_c, fol_c = _neighbour_gaps(x, cr, pr, length, row, c0b, ox, obst_c, OBSTACLE_SIZE)
    lc = np.minimum(np.minimum(pre_t, fol_t), np.minimum(pre_c, fol_c))
    m = np.where(lane_change[None, :], lc, pre_e)
    m = np.minimum(m, cap)
    return m if batched else m[:, 0]


# ---------------------------------------------------------------------------------------------
# The checker


@dataclass
class SafetyResult:
    actions: np.ndarray  # [A] the checked (corrected) joint action
    corrected: np.ndarray  # [A] bool: the action was replaced
    priority: np.ndarray  # [A] p_i (-inf for slots without a live CAV)
    min_margin: np.ndarray  # [A] min_k d_sm,k of the final action when the agent was checked
    predicted_collision: np.ndarray  # [A] bool: the proposed action was predicted to crash
    order: list[int]  # agent slots in the order they were checked (decreasing priority)
    collision_after: np.ndarray = field(default=None)  # [A] bool: the final action still crashes
    proposed: np.ndarray = field(default=None)  # [A] the actions that came in
    candidates: dict = field(default_factory=dict)  # slot -> {action: (crash, min margin)}


class SafetyChecker:
    """The paper's Safety Checker on the array physics.

    :param n_step: prediction horizon T_n in decision steps (lineage: 5 = 15 sim steps).
    :param weights: (a1, a2, a3) of the priority (paper: all 1; lineage (1, 1, 0.5)).
    :param noise_std: std of the priority noise sigma_i (see :class:`PriorityConfig`).
    :param margin_threshold: an agent is unsafe when its vehicle is predicted to crash or its
        min safety margin (bumper-to-bumper, m) is below this; ``None``: collisions only.
        Default 0: the boxes overlap longitudinally with a vehicle in the relevant lanes.
    :param seed: seeds the priority noise generator.
    :param margin_cap: margins are capped here (m), so 'more than enough room' ties and the
        tie-break (proposed action first, then SLOWER, IDLE, FASTER, LEFT, RIGHT) decides.
    :param follow_up: the CAVs' actions after the first predicted decision ("idle"/"repeat").
    """

    def __init__(self, n_step: int = 5, weights=(1.0, 1.0, 1.0), noise_std: float = 0.001,
                 margin_threshold: float | None = 0.0, seed: int | None = None,
                 headway_time: float = 1.2, headway_default: float = 60.0,
                 margin_cap: float = 60.0, follow_up: str = "idle") -> None:
        if int(n_step) < 1:
            raise ValueError(f"n_step={n_step!r}: must be >= 1")
        if follow_up not in FOLLOW_UPS:
            raise ValueError(f"follow_up={follow_up!r}: allowed values are {', '.join(FOLLOW_UPS)}")
        self.n_step = int(n_step)
        self.priority_cfg = PriorityConfig(weights=tuple(float(w) for w in weights),
                                           headway_time=headway_time,
                                           headway_default=headway_default, noise_std=noise_std)
        self.margin_threshold = margin_threshold
        self.margin_cap = float(margin_cap)
        self.follow_up = follow_up
        self.rng = np.random.default_rng(seed)
        self.stats = self._zero_stats()

    @staticmethod
    def _zero_stats() -> dict:
        return {"calls": 0, "checks": 0, "predicted_collisions": 0, "unsafe": 0,
                "corrections": 0, "unresolved": 0, "rollouts": 0, "time_s": 0.0}

    def reset_stats(self) -> None:
        self.stats = self._zero_stats()

    def _record(self, calls: int, checks: int, predicted: int, unsafe: int, corrections: int,
                unresolved: int, rollouts: int, seconds: float) -> None:
        s = self.stats
        s["calls"] += calls
        s["checks"] += checks
        s["predicted_collisions"] += predicted
        s["unsafe"] += unsafe
        s["corrections"] += corrections
        s["unresolved"] += unresolved
        s["rollouts"] += rollouts
        s["time_s"] += seconds

    # ------------------------------------------------------------------ rollouts
    def _rollout(self, st: SimState, joint: np.ndarray):
        """Trajectories for joint actions [B, A] (one batched physics rollout)."""
        return predict(st, joint, self.n_step, follow_up=self.follow_up)

    def _assess(self, traj, row: int, actions_row, corr, lt):
        """Per rollout b: (crash predicted, first crash step or T+1, min margin over the horizon,
        min margin over the steps before the first crash; -inf if it crashes at step 1)."""
        crashed = traj.crashed[1:, :, row]  # [T, B]
        T = crashed.shape[0]
        any_crash = crashed.any(axis=0)
        first = np.where(any_crash, np.argmax(crashed, axis=0) + 1, T + 1)
        m = safety_margins(traj, row, actions_row, corr, lt, cap=self.margin_cap)
        before = np.where(crashed, np.inf, m).min(axis=0)
        before = np.where(np.isinf(before) & any_crash, -np.inf, before)
        return any_crash, first, m.min(axis=0), before

    def _unsafe(self, crash: bool, margin: float) -> bool:
        return bool(crash) or (self.margin_threshold is not None
                               and margin < self.margin_threshold)

    # ------------------------------------------------------------------ check
    def check(self, scene, actions, record: bool = True,
              state: SimState | None = None) -> SafetyResult:
        """Check (and correct) the joint action ``actions`` [A] for ``scene``.

        ``state``: the physics state to roll out instead of ``SimState.from_scene(scene)``, e.g.
        ``SimState.from_env(env)``, which also carries highway-env's pending collision impacts
        (a Scene does not; it matters only right after a collision)."""
        t0 = time.perf_counter()
        proposed = np.asarray(actions, dtype=np.int64).reshape(-1).copy()
        A = scene.agent_vehicle.shape[0]
        if proposed.shape[0] != A:
            raise ValueError(f"actions: expected {A} (one per agent slot), got {proposed.shape[0]}")
        if ((proposed < 0) | (proposed >= N_ACTIONS)).any():
            raise ValueError(f"actions={proposed.tolist()}: each must be in 0..{N_ACTIONS - 1}")
        st = SimState.from_scene(scene) if state is None else state
        if st.nb != 1 or st.n != scene.n:
            raise ValueError("state: expected a single SimState with the scene's rows")
        lt = st.lanes
        corr = corridors(lt)
        pri = priority(scene, self.priority_cfg, self.rng)
        alive = np.asarray(scene.agent_vehicle) >= 0
        order = [int(i) for i in np.argsort(-pri, kind="stable") if alive[i]]
        joint = proposed.copy()
        corrected = np.zeros(A, dtype=bool)
        pred_col = np.zeros(A, dtype=bool)
        col_after = np.zeros(A, dtype=bool)
        min_margin = np.full(A, np.nan)
        cands: dict = {}
        n_roll = 0
        base = self._rollout(st, joint[None, :])  # the current joint action, reused
        n_roll += 1
        unsafe_n = unresolved = 0
        for i in order:
            row = int(scene.agent_vehicle[i])
            a0 = int(joint[i])
            crash, first, m, before = (v[0] for v in self._assess(base, row, joint[i:i + 1],
                                                                  corr, lt))
            crash, m = bool(crash), float(m)
            pred_col[i] = crash
            if not self._unsafe(crash, m):
                min_margin[i] = m
                continue
            unsafe_n += 1
            avail = np.flatnonzero(np.asarray(scene.action_mask[i], dtype=bool))
            others = [int(a) for a in avail if a != a0]
            info = {a0: (crash, m)}
            # candidates: (action, rank key, min margin, rollout or its index in the batch)
            pref = {a: k for k, a in enumerate([a0] + [p for p in PREFERENCE if p != a0])}
            scored = [(a0, (not crash, int(first), float(before), -pref[a0]), m, None)]
            tr = None
            if others:
                J = np.repeat(joint[None, :], len(others), axis=0)
                J[:, i] = others
                tr = self._rollout(st, J)
                n_roll += len(others)
                c_b, f_b, m_b, bf_b = self._assess(tr, row, J[:, i], corr, lt)
                for b, a in enumerate(others):
                    info[a] = (bool(c_b[b]), float(m_b[b]))
                    scored.append((a, (not bool(c_b[b]), int(f_b[b]), float(bf_b[b]), -pref[a]),
                                   float(m_b[b]), b))
            # argmax of (no crash, later first crash, min margin before any crash), then the
            # preference order (the proposed action first)
            a_best, key, m_best, b = max(scored, key=lambda s_: s_[1])
            cands[i] = info
            if a_best != a0:
                joint[i] = a_best
                corrected[i] = True
                base = _select(tr, b)
            min_margin[i] = m_best
            col_after[i] = not key[0]
            unresolved += int(not key[0])
        if record:
            self._record(1, len(order), int(pred_col.sum()), unsafe_n, int(corrected.sum()),
                         unresolved, n_roll, time.perf_counter() - t0)
        return SafetyResult(actions=joint, corrected=corrected, priority=pri,
                            min_margin=min_margin, predicted_collision=pred_col, order=order,
                            collision_after=col_after, proposed=proposed, candidates=cands)

    def safe_action(self, scene, default: int = IDLE) -> np.ndarray:
        """A fallback joint action (e.g. when an LLM answer is unusable): ``default`` (IDLE) for
        every agent, corrected by the checker where it is predicted unsafe. Not counted in
        ``stats``."""
        A = scene.agent_vehicle.shape[0]
        return self.check(scene, np.full(A, int(default), dtype=np.int64), record=False).actions


def _select(traj, b: int):
    """Rollout ``b`` of a batched trajectory as a batch of one (same layout as ``base``)."""
    sl = slice(b, b + 1)
    return replace(traj, x=traj.x[:, sl], y=traj.y[:, sl], speed=traj.speed[:, sl],
                   heading=traj.heading[:, sl], lane=traj.lane[:, sl],
                   target_lane=traj.target_lane[:, sl], crashed=traj.crashed[:, sl],
                   present=traj.present[:, sl], actions=traj.actions[:, sl], final=None)
