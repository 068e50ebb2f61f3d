"""A batched simulator backend: ``B`` ramp-merge episodes stepped at once by array operations.

``BatchedMergeEnv(BatchedEnvBase)``, batch_size ``[B]``, has the keys and specs of
:class:`ldpd.envs.torchrl_env.MergeTorchEnv` with a leading ``B``::

    ("agents", "observation") float32 [B, A, K, F]   ("agents", "action") int64 [B, A]
    ("agents", "action_mask") bool    [B, A, 5]      ("agents", "reward") float32 [B, A, 1]
    ("agents", "alive")       bool    [B, A]         "state"              float32 [B, S, 8]
    "done" / "terminated" / "truncated" bool [B, 1]  ("episode", name)    float32 [B, 1]

The dynamics are :mod:`ldpd.sim.physics` itself (one implementation): the ``B`` episodes are the
``B`` blocks of one :class:`~ldpd.sim.physics.SimState` (``nb = B``), each with a fixed number of
vehicle rows (the density's max CAVs + max HVs) and a ``present`` mask. Rows of a block: the
episode's CAVs (row i = agent slot i), then its HVs, in ``MergeEnv``'s spawn order, then unused
rows (``present=False``, they take no part). The state's arrays are numpy arrays or torch tensors
(``array_backend``: "numpy" on a CPU, where it is the faster, "torch" on a GPU), stepped by the
same code through :mod:`ldpd.sim.xp`.

Seeds: env seed ``s`` (``set_seed``), env index ``b``, that env's episode counter ``k`` ->
``episode_seed = SeedSequence([s, b, k]).generate_state(1)[0] & 0x7FFFFFFF``, and the episode is
spawned exactly as ``MergeEnv.reset(seed=episode_seed)`` spawns it (``ldpd.envs.spawn``, the
draws of both backends): the same seed gives the same episode on both backends. A reset
tensordict carrying ``"episode_seed"`` [B] (or [B, 1]) uses those instead.

Resets are TorchRL's partial resets: ``done`` lives at the root, [B, 1]; the Collector and
``rollout(break_when_any_done=False)`` call ``reset`` with a ``"_reset"`` [B, 1] mask and only
those envs are re-spawned (the others keep their state).

PET needs every frame's positions: each env records ``x`` and a lane code per frame (a
``[B, 301, N]`` buffer) and ``ldpd.envs.metrics.merge_pet_batch`` runs on CPU, once for all the
envs whose episode ends at a step (``pet=False`` skips it: ``avg_pet`` is then NaN).

The reward (``ldpd.envs.reward``), the specs (``ldpd.envs.torchrl_env.merge_specs``) and the
end-of-episode metrics (``ldpd.envs.metrics.episode_metrics``) are the highway backend's own
definitions, evaluated here on the batch's arrays. ``BatchedEnvBase`` is what this env and
``ldpd.sim.workers.WorkerBatchedEnv`` share: the config, sizes and specs, the seeds, the reset
request, and the per-env interface (``scenes``, ``counts``, ``episode_end``, ...).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from ldpd.envs import config as C
from ldpd.envs.config import STATE_FEATURES
from ldpd.envs.metrics import (ABSENT, ELSEWHERE, ON_CONFLICT_LANE, ON_MERGE_LANE,
                               average_speed, episode_metrics, merge_pet_batch)
from ldpd.envs.reward import agent_rewards, regional_rewards, side_lane
from ldpd.envs.road import road_spec
from ldpd.envs.scene import CAV, HV, ROW_DTYPE, ROW_FILL, VEHICLE_FIELDS, Scene
from ldpd.envs.spawn import draw_episode
from ldpd.envs.torchrl_env import MergeEnvBase
from ldpd.vocab import (ACTION, ACTION_MASK, AGENTS, ALIVE, DONE, EPISODE, EPISODE_KEYS,
                        EPISODE_SEED, OBSERVATION, REGIONAL_REWARD, REWARD, STATE, TERMINATED,
                        TRUNCATED)

from . import physics as P
from . import xp as X

ARRAY_BACKENDS = ("auto", "numpy", "torch")


def episode_seed(seed, env_index, counter) -> np.ndarray:
    """The counter-based episode seed of env ``env_index``'s ``counter``-th episode under env
    seed ``seed`` (one seed, or one per env: a population's runs each have theirs)."""
    b = np.atleast_1d(np.asarray(env_index, dtype=np.int64))
    k = np.broadcast_to(np.asarray(counter, dtype=np.int64), b.shape)
    s = np.broadcast_to(np.asarray(seed, dtype=np.int64), b.shape)
    return np.array([int(np.random.SeedSequence([int(e), int(i), int(j)])
                         .generate_state(1, np.uint32)[0]) & 0x7FFFFFFF
                     for e, i, j in zip(s, b, k)], dtype=np.int64)


def spawn(cfg: dict, spec, seed: int) -> dict:
    """One episode's vehicles as ``MergeEnv.reset(seed=seed)`` creates them (the same draws,
    ``ldpd.envs.spawn.draw_episode``), as arrays: ``n_cav``, ``n_hv``, ``x``, ``y``, ``speed``,
    ``kind`` [n] in spawn order."""
    ep = draw_episode(np.random.default_rng(seed), cfg, spec)
    n = ep["kind"].size
    x0, y = np.empty(n), np.empty(n)
    for i, lane_id in enumerate(ep["lane"]):
        lane = spec.lane(lane_id)
        if lane.kind != "straight":
            raise ValueError(f"spawn lane {lane_id!r} is not straight")
        x0[i], y[i] = lane.x0, lane.y + 0.0
    # StraightLane.position(s, 0) = start + s * (1, 0) + 0 * (-0, 1)
    return {"n_cav": ep["n_cav"], "n_hv": ep["n_hv"], "x": x0 + ep["s"], "y": y,
            "speed": ep["speed"], "kind": ep["kind"]}


def check_num_envs(num_envs) -> None:
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise C.ConfigError(f"num_envs={num_envs!r}: expected a positive integer")


def new_seed(seed: int | None) -> int:
    """The env seed: ``seed``, or a fresh one from the OS's entropy when None."""
    return int(np.random.SeedSequence().entropy % (2**31)) if seed is None else int(seed)


class BatchedEnvBase(MergeEnvBase):
    """What the batched backend's two envs share (``BatchedMergeEnv`` steps its ``B`` episodes
    in this process, ``WorkerBatchedEnv`` in worker processes): batch ``[B]``, the validated
    config and the sizes and timings derived from it, the specs, the env seed, the reset
    request, and the per-env interface of :class:`~ldpd.envs.torchrl_env.MergeEnvBase`:

    * ``scenes(envs=None) -> list[Scene]`` (None: all ``B``, in batch order); ``scene(b)``;
    * ``episode_end(b, episode_td=None) -> dict``: env b's end-of-episode metrics, with
      ``MergeEnv``'s names and types, from the env's arrays (call it on the step where env b
      is done, before its reset);
    * ``counts(envs=None) -> (n_cav, n_hv)`` int64 arrays;
    * ``episode_pets(b)`` / ``episode_pet(b)``: PET values / their mean so far;
    * ``sim_state(b)``: env b's physics state; ``num_envs`` (B), ``scenario``, ``density``,
      ``spec_road``.
    """

    def __init__(self, config: dict | None, num_envs: int, device: str | torch.device,
                 seed: int | None, pet: bool):
        check_num_envs(num_envs)
        super().__init__(device=torch.device(device), batch_size=torch.Size([num_envs]))
        cfg = C.validate_config(config)
        self._configure(cfg, road_spec(cfg))
        self.B = num_envs
        self.n_per = self.n_state
        self.pet = bool(pet)
        self.frames = cfg["simulation_frequency"] // cfg["policy_frequency"]
        self.dt = 1.0 / cfg["simulation_frequency"]
        self.horizon = int(round(cfg["duration"] * cfg["policy_frequency"]))
        self._seed = new_seed(seed)

    def _reset_request(self, tensordict: TensorDictBase | None):
        """(envs to reset, their episode seeds or None) from a reset tensordict: the
        ``"_reset"`` mask (all envs without one) and optional ``"episode_seed"``."""
        B = self.B
        mask = np.ones(B, dtype=bool)
        seeds = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                mask = tensordict.get("_reset").reshape(B).cpu().numpy().astype(bool)
            if EPISODE_SEED in tensordict.keys():
                seeds = tensordict.get(EPISODE_SEED).reshape(B).cpu().numpy().astype(np.int64)
        envs = np.flatnonzero(mask)
        return envs, None if seeds is None else seeds[envs]

    def episode_pets(self, b: int) -> list[float]:
        raise NotImplementedError

    def episode_pet(self, b: int) -> float:
        """avg PET (s) of env b's episode so far (NaN when none or ``pet=False``)."""
        vals = self.episode_pets(b)
        return float(np.mean(vals)) if vals else float("nan")

    def sim_state(self, b: int = 0) -> P.SimState:
        """Env ``b``'s physics state (numpy, present rows only), as SimState.from_env gives."""
        return P.SimState.from_scene(self.scene(b), remove_exited=bool(self.cfg["remove_exited"]))


class BatchedMergeEnv(BatchedEnvBase):
    """``B`` episodes stepped in this process as the blocks of one ``SimState`` (module
    docstring); the per-env interface of :class:`BatchedEnvBase` reads its arrays."""

    def __init__(self, config: dict | None = None, num_envs: int = 1,
                 device: str | torch.device = "cpu", seed: int | None = None,
                 array_backend: str = "auto", pet: bool = True, dtype=None,
                 env_offset: int = 0):
        if array_backend not in ARRAY_BACKENDS:
            raise C.ConfigError(f"array_backend={array_backend!r}: allowed values are "
                                f"{', '.join(ARRAY_BACKENDS)}")
        super().__init__(config, num_envs, device, seed, pet)
        cfg, spec, B, A, N = self.cfg, self.spec_road, self.B, self.n_agents, self.n_per
        # Index of this env's first episode slot in the seed scheme: a worker of
        # ldpd.sim.workers stepping envs [offset, offset + B) plays their episodes.
        self.env_offset = int(env_offset)
        if array_backend == "auto":
            array_backend = "numpy" if self.device.type == "cpu" else "torch"
        self.array_backend = array_backend
        lt = P.lane_table(spec)
        self._ts = np.asarray(cfg["target_speeds"], dtype=float)
        st = self._empty_state(lt)
        self.st = st if array_backend == "numpy" else st.to(self.device, dtype)
        self.xp = self.st.xp
        xp = self.xp
        s = cfg["obs_scale"]
        self._scale = xp.asarray(np.array([1.0, s["x"], s["y"], s["v"], s["v"], 1.0, 1.0]))
        self._sscale = xp.asarray(np.array([1.0, 1.0, s["x"], s["y"], s["v"], s["v"], 1.0, 1.0]))
        # per-env bookkeeping
        self.n_cav = xp.zeros(B, dtype=np.int64)
        self.n_hv = xp.zeros(B, dtype=np.int64)
        self.steps = xp.zeros(B, dtype=np.int64)
        self.alive = xp.zeros((B, A), dtype=bool)
        self.exited = xp.zeros((B, A), dtype=bool)
        self.ep_reward = xp.zeros(B)
        self.speed_sum = xp.zeros(B)
        self.speed_n = xp.zeros(B, dtype=np.int64)
        self.collision = xp.zeros(B, dtype=bool)
        self.state_row = xp.full((B, N), -1, dtype=np.int64)
        self.counter = np.zeros(B, dtype=np.int64)
        self.last_seed = np.full(B, -1, dtype=np.int64)
        T = self.horizon * self.frames + 1
        self._tgrid = np.zeros(T)
        for f in range(1, T):  # EpisodeStats' time: dt added frame by frame
            self._tgrid[f] = self._tgrid[f - 1] + self.dt
        if self.pet:
            self.x_hist = xp.full((B, T, N), np.nan)
            self.code_hist = xp.full((B, T, N), ABSENT, dtype=np.int8)
        self._last = None  # the last (observation, mask, state): see _outputs
        # Each env's place in the seed scheme (set_groups: a population of runs in one batch).
        self._env_seed = np.full(B, self._seed, dtype=np.int64)
        self._env_index = np.arange(B, dtype=np.int64) + self.env_offset
        self._reset_envs(np.arange(B), None)

    def set_groups(self, seeds, size: int) -> None:
        """A population of runs in one batch: env ``g * size + b`` plays the episodes that env
        ``b`` of a ``size``-env batch seeded ``seeds[g]`` plays, so each group of ``size``
        envs is the env of one run, episode for episode. Respawns every env, as construction
        does (its episode counters restart)."""
        seeds = [int(s) for s in seeds]
        if len(seeds) * int(size) != self.B:
            raise ValueError(f"{len(seeds)} groups of {size} envs do not make a batch of {self.B}")
        self._env_seed = np.repeat(np.asarray(seeds, dtype=np.int64), int(size))
        self._env_index = np.tile(np.arange(int(size), dtype=np.int64), len(seeds))
        self.counter[:] = 0
        self._reset_envs(np.arange(self.B), None)

    def set_group_seed(self, envs, seed: int) -> None:
        """``set_seed`` for some envs only (one run of a population, on resume)."""
        envs = np.asarray(envs, dtype=np.int64)
        self._env_seed[envs] = new_seed(seed)
        self.counter[envs] = 0

    def _empty_state(self, lt) -> P.SimState:
        B, N, A = self.B, self.n_per, self.n_agents
        n = B * N
        ox, oy = lt.obstacle
        z = np.zeros(n)
        return P.SimState(
            lanes=lt, x=z.copy(), y=z.copy(), heading=z.copy(), speed=z.copy(),
            length=np.full(n, float(self.cfg["vehicle_length"])),
            width=np.full(n, float(self.cfg["vehicle_width"])),
            kind=np.full(n, HV, dtype=np.int8), vid=np.tile(np.arange(N, dtype=np.int64), B),
            lane=np.zeros(n, dtype=np.int64), target_lane=np.zeros(n, dtype=np.int64),
            target_speed=z.copy(), speed_index=np.full(n, -1, dtype=np.int64),
            crashed=np.zeros(n, dtype=bool), timer=z.copy(), present=np.zeros(n, dtype=bool),
            impact=np.zeros((n, 2)), has_impact=np.zeros(n, dtype=bool), steering=z.copy(),
            acceleration=z.copy(), agent_vehicle=np.full(B * A, -1, dtype=np.int64),
            target_speeds=self._ts.copy(),
            obj_x=np.array([ox]), obj_y=np.array([oy]), obj_heading=np.zeros(1),
            obj_length=np.full(1, P.OBSTACLE_SIZE), obj_width=np.full(1, P.OBSTACLE_SIZE),
            hv=P.HVParams.from_dict(self.cfg["hv_params"]), dt=self.dt, frames=self.frames,
            remove_exited=bool(self.cfg["remove_exited"]), nb=B)

    # ------------------------------------------------------------------ seeding and spawning
    def _set_seed(self, seed: int | None):
        self._seed = new_seed(seed)
        self._env_seed[:] = self._seed
        self.counter[:] = 0

    def _reset_envs(self, envs: np.ndarray, seeds: np.ndarray | None) -> None:
        """Spawn new episodes in envs (numpy indices), all their rows written at once."""
        if envs.size == 0:
            return
        self._last = None  # those envs' cached outputs are stale now
        if seeds is None:
            seeds = episode_seed(self._env_seed[envs], self._env_index[envs], self.counter[envs])
            self.counter[envs] += 1
        self.last_seed[envs] = seeds
        cfg, spec, lt = self.cfg, self.spec_road, self.st.lanes.h
        B, N, A = self.B, self.n_per, self.n_agents
        E = envs.size
        x, y, v = np.zeros((E, N)), np.zeros((E, N)), np.zeros((E, N))
        kind = np.full((E, N), HV, dtype=np.int8)
        pres = np.zeros((E, N), dtype=bool)
        ncav, nhv = np.zeros(E, dtype=np.int64), np.zeros(E, dtype=np.int64)
        for i, s in enumerate(seeds):
            sp = spawn(cfg, spec, int(s))
            n = sp["x"].size
            x[i, :n], y[i, :n], v[i, :n], kind[i, :n] = sp["x"], sp["y"], sp["speed"], sp["kind"]
            pres[i, :n] = True
            ncav[i], nhv[i] = sp["n_cav"], sp["n_hv"]
        heading = np.zeros((E, N))
        lane = P.closest_lane(lt, x.reshape(-1), y.reshape(-1), heading.reshape(-1)).reshape(E, N)
        is_cav = pres & (kind == CAV)
        sidx = np.where(is_cav, P.speed_to_index(v, self._ts), -1)
        tspeed = np.where(is_cav, self._ts[np.clip(sidx, 0, None)], v)
        hvp = self.cfg["hv_params"]["LANE_CHANGE_DELAY"]
        timer = np.where(pres & ~is_cav, ((x + y) * np.pi) % hvp, 0.0)
        col = np.arange(N)[None, :]
        srow = np.where(col < ncav[:, None], col, A + col - ncav[:, None])
        srow = np.where(pres, srow, -1)
        av = np.where(np.arange(A)[None, :] < ncav[:, None],
                      envs[:, None] * N + np.arange(A)[None, :], -1)
        rows = (envs[:, None] * N + col).reshape(-1)
        xp, st = self.xp, self.st
        t = xp.asarray
        put = {"x": x, "y": y, "heading": heading, "speed": v, "kind": kind, "lane": lane,
               "target_lane": lane, "target_speed": tspeed, "speed_index": sidx,
               "crashed": np.zeros((E, N), dtype=bool), "timer": timer, "present": pres,
               "has_impact": np.zeros((E, N), dtype=bool), "steering": np.zeros((E, N)),
               "acceleration": np.zeros((E, N))}
        ri = t(rows)
        for name, a in put.items():
            getattr(st, name)[ri] = t(a.reshape(-1))
        st.impact[ri] = 0.0
        arows = t((envs[:, None] * A + np.arange(A)[None, :]).reshape(-1))
        st.agent_vehicle[arows] = t(av.reshape(-1))
        e = t(envs)
        self.n_cav[e], self.n_hv[e] = t(ncav), t(nhv)
        self.steps[e] = 0
        self.alive[e] = t(np.arange(A)[None, :] < ncav[:, None])
        self.exited[e] = False
        self.ep_reward[e] = 0.0
        self.speed_sum[e] = 0.0
        self.speed_n[e] = 0
        self.collision[e] = False
        self.state_row[e] = t(srow)
        if self.pet:
            self.x_hist[e] = np.nan
            self.code_hist[e] = ABSENT
            self._track(e, xp.zeros(E, dtype=np.int64))

    # ------------------------------------------------------------------ per-frame tracking
    def _track(self, envs, frame_idx) -> None:
        """EpisodeStats.track for envs (index array) at frame indices frame_idx."""
        st, lt, xp = self.st, self.st.lanes, self.xp
        N = self.n_per
        rows = envs[:, None] * N + xp.arange(N)[None, :]
        pres = st.present[rows]
        lane = st.lane[rows]
        code = xp.where(lane == lt.h.conflict_lane, ON_CONFLICT_LANE,
                        xp.where(lane == lt.h.merge_lane, ON_MERGE_LANE, ELSEWHERE))
        code = xp.where(pres, code, ABSENT)
        self.x_hist[envs, frame_idx] = xp.where(pres, st.x[rows], np.nan)
        self.code_hist[envs, frame_idx] = X.as_int(code).astype(np.int8) if xp is np else \
            code.to(torch.int8)

    # ------------------------------------------------------------------ observation etc.
    def _blocks(self, a):
        return a.reshape(self.B, self.n_per)

    def _sel(self, envs):
        """Index of the envs an output is computed for: all (None) or an index array."""
        return slice(None) if envs is None else self.xp.asarray(envs)

    def observation(self, envs=None):
        """[B, A, K, F] float32 (or [len(envs), ...]), MergeEnv._observe / kinematics_rows
        semantics, vectorised."""
        xp, st, lt = self.xp, self.st, self.st.lanes
        N, A, K = self.n_per, self.n_agents, self.k_obs
        e = self._sel(envs)
        x, y = self._blocks(st.x)[e], self._blocks(st.y)[e]
        sp, h = self._blocks(st.speed)[e], self._blocks(st.heading)[e]
        pres = self._blocks(st.present)[e]
        B = x.shape[0]
        c, s = xp.cos(h), xp.sin(h)
        feats = xp.stack([xp.ones((B, N)), x, y, sp * c, sp * s, c, s], axis=2)  # [B, N, 7]
        ex, ey = x[:, :A], y[:, :A]  # agent slot i = row i
        x0 = lt.x0[self._blocks(st.lane)[e][:, :A]]
        d = xp.hypot(x[:, None, :] - ex[:, :, None], y[:, None, :] - ey[:, :, None])
        cand = pres[:, None, :] & (d < float(self.cfg["perception_distance"]))
        cand &= ~X.eye_mask(xp, A, N)[None]
        key = xp.abs((x[:, None, :] - x0[:, :, None]) - (ex[:, :, None] - x0[:, :, None]))
        key = xp.where(cand, key, np.inf)
        order = X.argsort_stable(key)[:, :, :K - 1]  # [B, A, K-1]
        valid = X.take_along(key, order) < np.inf
        bi = xp.arange(B)[:, None, None]
        nb = feats[bi, order]  # [B, A, K-1, 7]
        ego = feats[:, :A]  # [B, A, 7]
        rel = xp.concatenate([nb[..., :1], nb[..., 1:5] - ego[:, :, None, 1:5], nb[..., 5:]],
                             axis=3)
        rel = xp.where(valid[..., None], rel, 0.0)
        if rel.shape[2] < K - 1:  # fewer other vehicles than neighbour rows (e.g. 1 CAV + 1 HV):
            pad = xp.zeros((B, A, K - 1 - rel.shape[2], rel.shape[3]))  # absent, as the spec's K
            rel = xp.concatenate([rel, pad], axis=2)
        out = xp.concatenate([ego[:, :, None, :], rel], axis=2) / self._scale
        if self.cfg["obs_clip"]:
            out[..., 1:5] = xp.clip(out[..., 1:5], -1, 1)
        if self.cfg["obs_target_speed"]:  # the ego's set point, in its row (C.obs_features)
            col = xp.zeros((B, A, K, 1))
            col[:, :, 0, 0] = self._blocks(st.target_speed)[e][:, :A] / self._scale[3]
            out = xp.concatenate([out, col], axis=3)
        out = xp.where(self.alive[e][:, :, None, None], out, 0.0)
        return out

    def action_masks(self, envs=None):
        """[B, A, 5] bool (or [len(envs), ...]), MergeEnv.action_masks semantics."""
        xp, st, lt = self.xp, self.st, self.st.lanes
        A = self.n_agents
        e = xp.arange(self.B) if envs is None else xp.asarray(envs)
        rows = (e * self.n_per)[:, None] + xp.arange(A)[None, :]
        lane, px, py = st.lane[rows], st.x[rows], st.y[rows]
        left = P.reachable(lt, lt.side_left[lane], px, py)
        right = P.reachable(lt, lt.side_right[lane], px, py)
        si = st.speed_index[rows]
        n = self._ts.size
        m = xp.stack([left, xp.ones(left.shape, dtype=bool), right, si < n - 1, si > 0], axis=2)
        return m | ~self.alive[e][:, :, None]

    def global_state(self, envs=None):
        """[B, S, 8] float32 (or [len(envs), ...]), MergeEnv.global_state layout (CAVs by
        slot, then HVs)."""
        xp, st = self.xp, self.st
        N, S = self.n_per, self.n_state
        if envs is None:
            B, rows = self.B, slice(None)
        else:
            e = xp.asarray(envs)
            B, rows = e.shape[0], (e[:, None] * N + xp.arange(N)[None, :]).reshape(-1)
        h, x, y, v = st.heading[rows], st.x[rows], st.y[rows], st.speed[rows]
        c, s = xp.cos(h), xp.sin(h)
        pres = st.present[rows]
        feat = xp.stack([xp.ones(B * N), xp.where(st.kind[rows] == CAV, 1.0, 0.0), x, y,
                         v * c, v * s, c, s], axis=1) / self._sscale
        srow = self.state_row[self._sel(envs)].reshape(-1)
        ok = pres & (srow >= 0)
        dest = (xp.arange(B * N) // N) * S + srow
        out = xp.zeros((B * S, len(STATE_FEATURES)))
        out[dest[ok]] = feat[ok]
        return out.reshape(B, S, -1)

    def rewards(self, acting):
        """[B, A] float64, paper eq. 2 (``ldpd.envs.reward``, MergeEnv's definition) on the
        blocks, 0 where not ``acting``."""
        st, A = self.st, self.n_agents
        x, lane = self._blocks(st.x), self._blocks(st.lane)
        return agent_rewards(
            self.xp, self.cfg, self.spec_road, ego_x=x[:, :A], ego_lane=lane[:, :A],
            ego_speed=self._blocks(st.speed)[:, :A], ego_crashed=self._blocks(st.crashed)[:, :A],
            merge_lane=st.lanes.h.merge_lane, x=x, lane=lane, present=self._blocks(st.present),
            acting=acting)

    def regional(self, rewards, acting):
        """[B, A]: MARL_CAVs' regional reward (``ldpd.envs.reward.regional_rewards``) from
        ``rewards`` [B, A], the neighbours found as highway-env's ``Road.neighbour_vehicles``
        finds them (``physics._Ctx.neigh``) on the road as it is now."""
        xp, st, B, N, A = self.xp, self.st, self.B, self.n_per, self.n_agents
        e = ((xp.arange(B) * N)[:, None] + xp.arange(A)[None, :]).reshape(-1)
        own = st.lane[e]
        side = side_lane(xp, self.spec_road, own, st.x[e])
        ctx = P._Ctx(st)
        cols = []
        for lane in (own, side):
            f, r = ctx.neigh(e, xp.where(lane >= 0, lane, own))
            for k in (f, r):
                cav = ((k >= 0) & (k < B * N) & (k % N < A)
                       & (st.kind[xp.clip(k, 0, B * N - 1)] == CAV) & (lane >= 0))
                cols.append(xp.where(cav, k % N, -1))
        neighbours = xp.stack(cols, axis=1).reshape(B, A, 4)
        return regional_rewards(xp, rewards, neighbours, acting)

    # ------------------------------------------------------------------ stepping
    def step_arrays(self, actions):
        """One decision for every env (actions [B, A] in the state's namespace). Returns a dict
        of namespace arrays: rewards [B, A], terminated, truncated [B], and for the envs whose
        episode ended, their metrics (``episode``: dict of [B] arrays, valid where done)."""
        self._last = None  # the cached outputs no longer describe the state
        xp, st = self.xp, self.st
        B, N, A, F = self.B, self.n_per, self.n_agents, self.frames
        acting = X.copy(self.alive)
        out = {}
        benv = xp.arange(B)
        frame = [0]

        def on_frame(_st):
            frame[0] += 1
            if self.pet:
                self._track(benv, xp.clip(self.steps * F + frame[0], 0, self._tgrid.size - 1))

        def before_exit(_st):
            out["rewards"] = self.rewards(acting)
            if self.cfg["regional_reward"]:
                out["regional_rewards"] = self.regional(out["rewards"], acting)

        present_before = None
        a = xp.asarray(actions).reshape(-1)
        P._step_decision_inplace(st, a, on_frame=on_frame, before_exit=before_exit)
        rows = (benv * N)[:, None] + xp.arange(A)[None, :]
        slot_has_cav = xp.arange(A)[None, :] < self.n_cav[:, None]
        crashed = st.crashed[rows] & slot_has_cav
        gone = slot_has_cav & ~st.present[rows] & ~crashed
        del present_before
        self.exited |= gone
        self.alive = acting & ~crashed & ~self.exited
        self.steps += 1
        r = out["rewards"]
        n_act = acting.sum(axis=1)
        self.ep_reward += xp.where(n_act > 0, r.sum(axis=1) / xp.maximum(n_act, 1), 0.0)
        sp = st.speed[rows]
        self.speed_sum += xp.where(self.alive, sp, 0.0).sum(axis=1)
        self.speed_n += self.alive.sum(axis=1)
        any_crash = self._blocks(st.crashed & st.present).any(axis=1)
        self.collision |= any_crash
        term_on = self.cfg["terminate_on"]
        terminated = ~self.alive.any(axis=1)
        if term_on == "cav_crash":
            terminated = terminated | crashed.any(axis=1)
        elif term_on == "any_crash":
            terminated = terminated | any_crash
        truncated = ~terminated & (self.steps >= self.horizon)
        out["terminated"], out["truncated"] = terminated, truncated
        done = terminated | truncated
        out["done"] = done
        out["episode"] = self._episode_metrics(done)
        return out

    def _episode_metrics(self, done):
        """The ``("episode", k)`` entries of a step: dict of [B] arrays of ``EPISODE_KEYS``,
        the envs' :meth:`_end_metrics` where ``done``, 0 elsewhere."""
        xp = self.xp
        B = self.B
        if not done.any():
            return {k: xp.zeros(B) for k in EPISODE_KEYS}
        d = X.to_numpy(xp.flatnonzero(done))
        ends = self._end_metrics(d)
        ep = {k: np.zeros(B) for k in EPISODE_KEYS}
        for k, v in ep.items():
            v[d] = [float(m[k]) for m in ends]
        return {k: xp.asarray(v) for k, v in ep.items()}

    def _end_metrics(self, envs: np.ndarray) -> list[dict]:
        """``episode_metrics`` of envs' episodes (so far), PET of all of them in one pass."""
        e = self.xp.asarray(envs)
        got = [X.to_numpy(a[e]).tolist() for a in (  # python scalars, all envs at once
            self.ep_reward, self.collision, self.speed_sum, self.speed_n, self.n_cav, self.n_hv,
            self.steps, self.exited)]
        return [episode_metrics(reward=rew, collision=col, avg_speed=average_speed(ssum, sn),
                                pet=pet, n_cav=nc, n_hv=nh, steps=steps, all_exited=all(ex[:nc]))
                for (rew, col, ssum, sn, nc, nh, steps, ex), pet
                in zip(zip(*got), self._pets(envs))]

    def _pets(self, envs: np.ndarray) -> list[list[float]]:
        """PET values of envs' episodes so far, all envs in one vectorised pass."""
        if not self.pet or envs.size == 0:
            return [[] for _ in envs]
        nf = X.to_numpy(self.steps)[envs] * self.frames + 1
        T = int(nf.max())
        x = X.to_numpy(self.x_hist[self.xp.asarray(envs), :T])
        code = X.to_numpy(self.code_hist[self.xp.asarray(envs), :T])
        out = merge_pet_batch(self._tgrid[:T], np.nan_to_num(x, nan=-1e9), code,
                              float(self.cfg["vehicle_length"]),
                              (self.spec_road.merge_start, self.spec_road.merge_end), nf)
        return [vals if n >= 2 else [] for vals, n in zip(out, nf)]

    def episode_pets(self, b: int) -> list[float]:
        return self._pets(self.env_indices([b]))[0]

    # ------------------------------------------------------------------ TorchRL
    def _tt(self, a, dtype=None):
        t = torch.from_numpy(np.ascontiguousarray(a)) if isinstance(a, np.ndarray) else a
        t = t.to(self.device)
        return t if dtype is None else t.to(dtype)

    def _outputs(self, envs=None) -> tuple:
        """(observation, action_mask, state) of every env. With ``envs`` (a partial reset),
        only those envs are computed, the others come from the last call: they have not
        moved since. The cached arrays are never written in place (the tensordicts handed
        out may share their memory)."""
        if envs is None or self._last is None:
            out = (self.observation(), self.action_masks(), self.global_state())
        elif len(envs) == 0:
            out = self._last
        else:
            e = self.xp.asarray(envs)
            out = tuple(X.copy(a) for a in self._last)
            out[0][e] = self.observation(envs)
            out[1][e] = self.action_masks(envs)
            out[2][e] = self.global_state(envs)
        self._last = out
        return out

    def _obs_td(self, reward=None, episode=None, envs=None, regional=None) -> TensorDict:
        B, A = self.B, self.n_agents
        obs, mask, state = self._outputs(envs)
        agents = {OBSERVATION[1]: self._tt(obs, torch.float32),
                  ACTION_MASK[1]: self._tt(mask, torch.bool),
                  ALIVE[1]: self._tt(X.copy(self.alive), torch.bool)}  # no shared memory
        if reward is not None:
            agents[REWARD[1]] = self._tt(reward, torch.float32).unsqueeze(-1)
        if regional is not None:
            agents[REGIONAL_REWARD[1]] = self._tt(regional, torch.float32).unsqueeze(-1)
        if episode is None:
            ep = {k: torch.zeros(B, 1, dtype=torch.float32, device=self.device)
                  for k in EPISODE_KEYS}
        else:
            ep = {k: self._tt(v, torch.float32).reshape(B, 1) for k, v in episode.items()}
        return TensorDict(
            {AGENTS: TensorDict(agents, batch_size=[B, A], device=self.device),
             STATE: self._tt(state, torch.float32),
             EPISODE: TensorDict(ep, batch_size=[B], device=self.device)},
            batch_size=[B], device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B = self.B
        envs, seeds = self._reset_request(tensordict)
        last = self._last
        self._reset_envs(envs, seeds)
        self._last = last  # the other envs' outputs are still current: recompute envs only
        td = self._obs_td(envs=None if len(envs) == B else envs)
        z = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        for key in (DONE, TERMINATED, TRUNCATED):
            td.set(key, z.clone())
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        act = tensordict.get(ACTION)
        act = act.detach().cpu().numpy().astype(np.int64) if self.xp is np else act.to(
            self.st.x.device, torch.int64)
        out = self.step_arrays(act)
        td = self._obs_td(reward=out["rewards"], episode=out["episode"],
                          regional=out.get("regional_rewards"))
        for key in (TERMINATED, TRUNCATED, DONE):
            td.set(key, self._tt(out[key], torch.bool).reshape(self.B, 1))
        return td

    # ------------------------------------------------------------------ per-env interface
    def scenes(self, envs: Sequence[int] | None = None) -> list[Scene]:
        """The scenes of envs (None: all, in batch order); rows: each env's vehicles on the
        road, in spawn order."""
        return [self._scene(int(b)) for b in self.env_indices(envs)]

    def scene_arrays(self, envs: Sequence[int] | None = None) -> dict:
        """What ``scenes(envs)`` holds, as padded numpy arrays at once (no Scene per env):
        ``vehicles`` (Scene's per-vehicle fields, each [E, N]: every env's rows on the road
        first, in spawn order, as its Scene lists them; N the most of any env, at least 1),
        ``present`` [E, N], ``impact`` [E, N, 2] (NaN: none), ``agent_vehicle`` [E, A] (row in
        the env's own rows, -1: not alive), ``action_mask`` [E, A, 5], ``t`` and ``step`` [E],
        and what every Scene shares (``road``, ``target_speeds``, ``hv_params``, ``dt``,
        ``frames``, ``remove_exited``). Padding rows hold ``ROW_FILL`` (as ``stack_scenes``)."""
        e = self.env_indices(envs)
        A = self.n_agents
        st = self.st

        def block(a):
            return np.asarray(X.to_numpy(a)).reshape(self.B, self.n_per)[e]

        present = block(st.present).astype(bool)
        order = np.argsort(~present, axis=1, kind="stable")  # rows on the road first, in order
        cnt = present.sum(axis=1)
        N = max(1, int(cnt.max()) if cnt.size else 0)
        idx = order[:, :N]
        keep = np.arange(N)[None, :] < cnt[:, None]
        kind = np.take_along_axis(block(st.kind), idx, axis=1)
        vehicles = {}
        for k in VEHICLE_FIELDS:
            v = np.take_along_axis(block(getattr(st, k)), idx, axis=1)
            if k == "speed_index":  # as Scene: HVs have none
                v = np.where(kind == CAV, v, -1)
            elif k == "timer":  # as Scene: CAVs have no MOBIL timer
                v = np.where(kind == HV, v, 0.0)
            vehicles[k] = np.where(keep, v, ROW_FILL.get(k, 0)).astype(ROW_DTYPE.get(k, np.float64))
        has = np.take_along_axis(block(st.has_impact).astype(bool), idx, axis=1) & keep
        imp = np.asarray(X.to_numpy(st.impact), dtype=np.float64).reshape(self.B, self.n_per, 2)[e]
        imp = np.take_along_axis(imp, idx[:, :, None], axis=1)
        local = np.cumsum(present, axis=1) - 1  # an agent's row (slot i = row i) among the env's
        alive = np.asarray(X.to_numpy(self.alive))[e]
        steps = np.asarray(X.to_numpy(self.steps))[e].astype(np.int64)
        nf = np.minimum(steps * self.frames, self._tgrid.size - 1)
        return {"vehicles": vehicles, "present": keep,
                "impact": np.where(has[:, :, None], imp, np.nan),
                "agent_vehicle": np.where(alive, local[:, :A], -1).astype(np.int64),
                "action_mask": np.asarray(X.to_numpy(self.action_masks(e)), dtype=bool),
                "t": self._tgrid[nf], "step": steps,
                "road": self.spec_road, "target_speeds": self._ts.copy(),
                "hv_params": dict(self.cfg["hv_params"]), "dt": float(self.dt),
                "frames": int(self.frames), "remove_exited": bool(self.cfg["remove_exited"])}

    def _scene(self, b: int) -> Scene:
        st = self.st.block(b).numpy()
        rows = np.flatnonzero(st.present)
        local = np.full(self.n_per, -1, dtype=np.int64)
        local[rows] = np.arange(rows.size)
        alive = X.to_numpy(self.alive[b])
        agent_vehicle = np.where(alive, local[np.arange(self.n_agents)], -1)
        imp = np.where(st.has_impact[rows, None], st.impact[rows], np.nan)
        nf = int(self.steps[b]) * self.frames
        return Scene(
            road=self.spec_road, t=float(self._tgrid[min(nf, self._tgrid.size - 1)]),
            step=int(self.steps[b]), vid=st.vid[rows].copy(), kind=st.kind[rows].copy(),
            x=st.x[rows], y=st.y[rows], heading=st.heading[rows], speed=st.speed[rows],
            length=st.length[rows], width=st.width[rows], lane=st.lane[rows],
            target_lane=st.target_lane[rows], target_speed=st.target_speed[rows],
            speed_index=np.where(st.kind[rows] == CAV, st.speed_index[rows], -1),
            crashed=st.crashed[rows], timer=np.where(st.kind[rows] == HV, st.timer[rows], 0.0),
            agent_vehicle=agent_vehicle, action_mask=X.to_numpy(self.action_masks([b])[0]),
            target_speeds=self._ts.copy(), hv_params=dict(self.cfg["hv_params"]),
            impact=imp.reshape(-1, 2), dt=self.dt, frames=self.frames,
            remove_exited=bool(self.cfg["remove_exited"]))

    def counts(self, envs: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        e = self.env_indices(envs)
        return X.to_numpy(self.n_cav)[e].copy(), X.to_numpy(self.n_hv)[e].copy()

    def _episode_end(self, b: int) -> dict:
        return self._end_metrics(np.array([b]))[0]

    def load_state(self, b: int, state: P.SimState, n_cav: int | None = None) -> None:
        """Put a single (numpy) SimState, e.g. ``SimState.from_env(merge_env)``, into env b.

        Rows follow this env's own layout: the vehicle with spawn index ``vid`` goes to row
        ``vid`` (CAV slot i = vid i, then the HVs), so a CAV that left the road or crashed keeps
        its slot. ``n_cav`` is the episode's CAV count (``MergeEnv.n_cav``); by default the
        first HV's vid. The agents' alive and exited flags come from the state; the episode's
        sums (reward, speed, collision, step) are left as they are."""
        self._last = None
        n = state.n
        vid = X.to_numpy(state.vid).astype(np.int64)
        N, A = self.n_per, self.n_agents
        if n and (vid.min() < 0 or vid.max() >= N or np.unique(vid).size != n):
            raise ValueError(f"state vids {vid.tolist()}: expected distinct spawn indices in "
                             f"0..{N - 1} (this env has {N} vehicle slots)")
        kind = X.to_numpy(state.kind)
        if n_cav is None:
            hv_v, cav_v = vid[kind != CAV], vid[kind == CAV]
            n_cav = int(hv_v.min()) if hv_v.size else int(cav_v.max(initial=-1)) + 1
        if (vid[kind == CAV] >= n_cav).any() or (vid[kind != CAV] < n_cav).any():
            raise ValueError(f"state vids {vid.tolist()} do not fit n_cav={n_cav}: CAVs come "
                             "first in spawn order")
        st, t = self.st, self.xp.asarray
        rows = b * N + np.arange(N)
        for name in P._ARRAYS:
            if name == "agent_vehicle":
                continue
            a = X.to_numpy(getattr(state, name))
            full = np.zeros((N,) + a.shape[1:], dtype=a.dtype)
            if name in ("length", "width"):
                full[:] = self.cfg["vehicle_" + name]
            elif name == "vid":
                full[:] = np.arange(N)
            elif name == "kind":
                full[:] = np.where(np.arange(N) < n_cav, CAV, HV)
            full[vid] = a
            getattr(st, name)[t(rows)] = t(full)
        pres = np.zeros(N, dtype=bool)
        pres[vid] = X.to_numpy(state.present)
        st.present[t(rows)] = t(pres)
        av = X.to_numpy(state.agent_vehicle)
        slot_row = np.where(av >= 0, vid[np.clip(av, 0, None)] if n else -1, -1)
        st.agent_vehicle[t(b * A + np.arange(A))] = t(np.where(slot_row >= 0, b * N + slot_row, -1))
        self.n_cav[b] = n_cav
        self.alive[b] = t(av >= 0)
        # a CAV slot whose vehicle is not on the road any more has left it (MergeEnv._exited)
        self.exited[b] = t((np.arange(A) < n_cav) & ~pres[:A])
        col = np.arange(N)
        self.state_row[b] = t(np.where(col < n_cav, col, A + col - n_cav))
