"""The multi-agent ramp-merge environment (gymnasium id ``ldpd/merge-v0``) on highway-env.

Every CAV is a controlled highway-env ``MDPVehicle`` (DiscreteMetaAction, five target speeds);
HVs are ``IDMVehicle`` (IDM + MOBIL) with the lineage parameters. Agent slots are fixed per
density (its maximum CAV count) so observations stack: a slot with no CAV, or whose CAV crashed
or left the road, is ``alive=False``, has a zero observation and an all-True action mask.

Spaces: observation ``[A, K, F]`` float32 with F = [presence, x, y, vx, vy, cos h, sin h] (paper
eq. 1; ego row absolute, neighbours relative, sorted by distance along the ego lane); action
``MultiDiscrete([5] * A)``; the step's reward is the team reward (mean over acting CAVs), and
``info`` carries per-agent ``agent_rewards``, ``action_mask``, ``alive``, the global ``state`` and,
when the episode ends, its metrics.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle

from ldpd.vocab import FASTER, IDLE, LANE_LEFT, LANE_RIGHT, N_ACTIONS, SLOWER

from . import config as C
from .metrics import EpisodeStats
from .reward import agent_rewards, regional_rewards, reward_terms, side_lane
from .road import build_road, road_spec
from .scene import CAV, HV, Scene
from .spawn import draw_episode

__all__ = ["FASTER", "IDLE", "LANE_LEFT", "LANE_RIGHT", "N_ACTIONS", "OBS_FEATURES", "SLOWER",
           "STATE_FEATURES", "MergeEnv", "kinematics_rows", "reward_terms", "vehicle_arrays"]

OBS_FEATURES, STATE_FEATURES = C.OBS_FEATURES, C.STATE_FEATURES  # used below, and re-exported


class MergeEnv(AbstractEnv):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        # Validate before highway-env merges it silently into its defaults.
        self.cfg = C.validate_config(config)
        self.spec_road = road_spec(self.cfg)
        # lane codes for the reward: rows of spec_road.lanes, as the batched backend's
        self._lane_row = {lane.index: i for i, lane in enumerate(self.spec_road.lanes)}
        self._merge_row = self.spec_road.lane_ids.index(self.spec_road.merge_lane)
        self.n_slots = C.max_agents(self.cfg)
        self.n_state = C.max_vehicles(self.cfg)
        self.PERCEPTION_DISTANCE = float(self.cfg["perception_distance"])
        self._hv_class = type("HumanVehicle", (IDMVehicle,), {
            **self.cfg["hv_params"],
            "LENGTH": self.cfg["vehicle_length"], "WIDTH": self.cfg["vehicle_width"]})
        self._cav_class = type("ConnectedVehicle", (MDPVehicle,), {
            "LENGTH": self.cfg["vehicle_length"], "WIDTH": self.cfg["vehicle_width"]})
        self.cavs: list = []
        self.stats = None
        super().__init__(config={k: v for k, v in (config or {}).items()}, render_mode=render_mode)

    # ------------------------------------------------------------------ configuration
    @classmethod
    def default_config(cls) -> dict:
        cfg = super().default_config()
        cfg.update(C.LDPD_DEFAULTS)
        cfg.update({"screen_width": 1200, "screen_height": 200, "scaling": 2.2,
                    "centering_position": [0.5, 0.5]})
        return cfg

    def configure(self, config: dict) -> None:
        super().configure(config)
        # highway-env reads these two from config in its own methods.
        self.config["policy_frequency"] = self.cfg["policy_frequency"]
        self.config["simulation_frequency"] = self.cfg["simulation_frequency"]

    def define_spaces(self) -> None:
        k, f = self.cfg["obs_vehicles"], len(C.obs_features(self.cfg))
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.n_slots, k, f), np.float32)
        self.action_space = spaces.MultiDiscrete([N_ACTIONS] * self.n_slots)
        self.observation_type = None
        if self.cfg["observation_backend"] == "highway" and self.cavs:
            # optional path (observation_backend="highway", for cross-checks): imported on use
            from highway_env.envs.common.observation import KinematicObservation

            s = self.cfg["obs_scale"]
            self._stock_obs = [
                KinematicObservation(
                    self, features=list(OBS_FEATURES), vehicles_count=k,
                    features_range={"x": [-s["x"], s["x"]], "y": [-s["y"], s["y"]],
                                    "vx": [-s["v"], s["v"]], "vy": [-s["v"], s["v"]]},
                    absolute=False, order="sorted", normalize=True,
                    clip=bool(self.cfg["obs_clip"]), see_behind=True)
                for _ in self.cavs]
            for obs, v in zip(self._stock_obs, self.cavs):
                obs.observer_vehicle = v

    # ------------------------------------------------------------------ episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        gym.Env.reset(self, seed=seed)
        if options:
            raise ValueError(f"options={options!r}: not supported; pass config at construction")
        self.time = 0.0
        self.steps = 0  # simulation frames
        self.decision_step = 0
        self.done = False
        self._reset()
        self.define_spaces()
        obs = self._observe()
        return obs, self._info(final=False)

    def _reset(self) -> None:
        rng = self.np_random
        cfg = self.cfg
        self.road = build_road(self.spec_road, rng, record_history=self.config["show_trajectories"],
                               fast=bool(cfg["fast_road"]))
        self.road.neighbour_vehicles_connected_lanes = bool(
            self.config["neighbour_vehicles_connected_lanes"])
        ep = draw_episode(rng, cfg, self.spec_road)  # the batched backend spawns the same
        n_cav, n_hv = ep["n_cav"], ep["n_hv"]
        net = self.road.network
        self.cavs = []
        for vid, (kind, lane_id, s, speed) in enumerate(zip(ep["kind"].tolist(), ep["lane"],
                                                            ep["s"].tolist(),
                                                            ep["speed"].tolist())):
            lane = net.get_lane(self.spec_road.lane(lane_id).index)
            cls = self._cav_class if kind == CAV else self._hv_class
            if kind == CAV:
                v = cls(self.road, lane.position(s, 0.0), lane.heading_at(s), speed,
                        target_speeds=np.asarray(cfg["target_speeds"], dtype=float))
                self.cavs.append(v)
            else:
                v = cls(self.road, lane.position(s, 0.0), lane.heading_at(s), speed)
            v.ldpd_id = vid
            v.ldpd_kind = kind
            self.road.vehicles.append(v)
        self.controlled_vehicles = list(self.cavs)
        self.n_cav, self.n_hv = n_cav, n_hv
        self._alive = np.zeros(self.n_slots, dtype=bool)
        self._alive[:n_cav] = True
        self._exited = np.zeros(self.n_slots, dtype=bool)
        self._all_vehicles = list(self.road.vehicles)  # spawn order, including those that leave
        self.stats = EpisodeStats(self.spec_road, len(self._all_vehicles),
                                  float(cfg["vehicle_length"]))
        self.stats.track(self.time, self._all_vehicles, self.road.vehicles)

    # ------------------------------------------------------------------ stepping
    def step(self, action):
        if self.road is None or self.done:
            raise RuntimeError("step() called before reset() or after the episode ended")
        a = np.asarray(action).reshape(-1)
        if a.shape[0] != self.n_slots or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"action={action!r}: expected {self.n_slots} integers in 0..4 "
                             f"(one per agent slot)")
        if ((a < 0) | (a >= N_ACTIONS)).any():
            raise ValueError(f"action={a.tolist()}: each must be in 0..{N_ACTIONS - 1} "
                             f"({', '.join(C.ACTIONS)})")
        acting = self._alive.copy()
        frames = self.cfg["simulation_frequency"] // self.cfg["policy_frequency"]
        dt = 1.0 / self.cfg["simulation_frequency"]
        for frame in range(frames):
            if frame == 0:
                for i in np.flatnonzero(acting):
                    self.cavs[i].act(C.ACTIONS[a[i]])
            self.road.act()
            self.road.step(dt)
            self.steps += 1
            self.time += dt
            self.stats.track(self.time, self._all_vehicles, self.road.vehicles)
        self.decision_step += 1

        rewards = self._agent_rewards(acting)
        regional = self._regional_rewards(rewards, acting) if self.cfg["regional_reward"] \
            else None
        crashed = np.zeros(self.n_slots, dtype=bool)
        crashed[: self.n_cav] = [v.crashed for v in self.cavs]
        if self.cfg["remove_exited"]:
            end = self.spec_road.length
            gone = [v for v in self.road.vehicles if v.position[0] > end]
            for v in gone:
                self.road.vehicles.remove(v)
                if v.ldpd_kind == CAV:
                    self._exited[self.cavs.index(v)] = True
        self._alive = acting & ~crashed & ~self._exited
        any_crash = any(v.crashed for v in self.road.vehicles)
        self.stats.step(rewards, acting, self._alive, [v.speed for v in self.cavs], any_crash)

        term_on = self.cfg["terminate_on"]
        terminated = bool(
            (term_on == "cav_crash" and crashed.any())
            or (term_on == "any_crash" and any_crash)
            or not self._alive.any())
        horizon = int(round(self.cfg["duration"] * self.cfg["policy_frequency"]))
        truncated = (not terminated) and self.decision_step >= horizon
        self.done = terminated or truncated
        obs = self._observe()
        team = float(rewards[acting].mean()) if acting.any() else 0.0
        info = self._info(final=self.done, rewards=rewards, crashed=crashed)
        if regional is not None:
            info["regional_rewards"] = regional.astype(np.float32)
        return obs, team, terminated, truncated, info

    # ------------------------------------------------------------------ reward (paper eq. 2)
    def _agent_rewards(self, acting: np.ndarray) -> np.ndarray:
        """[A] float64: each acting CAV's reward (``ldpd.envs.reward``, the batched backend's
        definition too) on highway-env's vehicles; 0 for the other slots."""
        out = np.zeros(self.n_slots, dtype=np.float64)
        idx = np.flatnonzero(acting)
        if idx.size == 0:
            return out
        vehicles, egos = self.road.vehicles, [self.cavs[i] for i in idx]
        row = self._lane_row
        out[idx] = agent_rewards(
            np, self.cfg, self.spec_road,
            ego_x=np.array([v.position[0] for v in egos], dtype=float),
            ego_lane=np.array([row[v.lane_index] for v in egos], dtype=np.int64),
            ego_speed=np.array([v.speed for v in egos], dtype=float),
            ego_crashed=np.array([v.crashed for v in egos], dtype=bool),
            merge_lane=self._merge_row,
            x=np.array([v.position[0] for v in vehicles], dtype=float),
            lane=np.array([row[v.lane_index] for v in vehicles], dtype=np.int64),
            present=np.ones(len(vehicles), dtype=bool))
        return out

    def _regional_rewards(self, rewards: np.ndarray, acting: np.ndarray) -> np.ndarray:
        """[A]: MARL_CAVs' regional reward (``ldpd.envs.reward.regional_rewards``), with the
        neighbours from highway-env's ``Road.neighbour_vehicles`` on the road as it is now."""
        lanes = self.spec_road.lanes
        slot_of = {id(v): i for i, v in enumerate(self.cavs)}
        neighbours = np.full((self.n_slots, 4), -1, dtype=np.int64)
        idx = np.flatnonzero(acting)
        own = np.array([self._lane_row[self.cavs[i].lane_index] for i in idx], dtype=np.int64)
        side = side_lane(np, self.spec_road, own,
                         np.array([self.cavs[i].position[0] for i in idx], dtype=float))
        for i, pair in zip(idx, zip(own.tolist(), side.tolist())):
            v = self.cavs[i]
            for j, lane in enumerate(pair):
                if lane < 0:
                    continue
                for k, u in enumerate(self.road.neighbour_vehicles(v, lanes[lane].index)):
                    if u is not None and getattr(u, "ldpd_kind", None) == CAV:
                        neighbours[i, 2 * j + k] = slot_of[id(u)]
        return regional_rewards(np, rewards, neighbours, acting)

    # ------------------------------------------------------------------ observation
    def _observe(self) -> np.ndarray:
        k, f = self.cfg["obs_vehicles"], len(OBS_FEATURES)
        obs = np.zeros((self.n_slots, k, f), dtype=np.float32)
        if self.cfg["observation_backend"] == "highway":
            for i in np.flatnonzero(self._alive):
                obs[i] = self._stock_obs[i].observe()
        elif self.road.vehicles:
            self._kinematics(obs)
        if self.cfg["obs_target_speed"]:  # the set point, in the ego row (C.obs_features)
            col = np.zeros((self.n_slots, k, 1), dtype=np.float32)
            for i in np.flatnonzero(self._alive):
                col[i, 0, 0] = self.cavs[i].target_speed / self.cfg["obs_scale"]["v"]
            obs = np.concatenate([obs, col], axis=2)
        return obs

    def _kinematics(self, obs: np.ndarray) -> None:
        """Fill ``obs`` [A, K, 7] with the live agents' kinematics rows (paper eq. 1)."""
        k = obs.shape[1]
        vehicles = self.road.vehicles
        arr = vehicle_arrays(vehicles)
        rows = {id(v): r for r, v in enumerate(vehicles)}
        s = self.cfg["obs_scale"]
        scale = np.array([1.0, s["x"], s["y"], s["v"], s["v"], 1.0, 1.0])
        feats = np.stack([np.ones(len(vehicles)), arr["x"], arr["y"], arr["vx"], arr["vy"],
                          arr["cos"], arr["sin"]], axis=1)
        pos = np.stack([arr["x"], arr["y"]], axis=1)
        for i in np.flatnonzero(self._alive):
            ego = self.cavs[i]
            r = rows[id(ego)]
            obs[i] = kinematics_rows(feats, pos, r, ego.lane.start[0], k, self.PERCEPTION_DISTANCE,
                                     scale, bool(self.cfg["obs_clip"]))

    def action_masks(self) -> np.ndarray:
        """Available actions per slot, as highway-env's DiscreteMetaAction defines them."""
        mask = np.ones((self.n_slots, N_ACTIONS), dtype=bool)
        net = self.road.network
        for i in np.flatnonzero(self._alive):
            v = self.cavs[i]
            m = np.zeros(N_ACTIONS, dtype=bool)
            m[IDLE] = True
            for l_index in net.side_lanes(v.lane_index):
                if net.get_lane(l_index).is_reachable_from(v.position):
                    m[LANE_LEFT if l_index[2] < v.lane_index[2] else LANE_RIGHT] = True
            m[FASTER] = v.speed_index < len(v.target_speeds) - 1
            m[SLOWER] = v.speed_index > 0
            mask[i] = m
        return mask

    def global_state(self) -> np.ndarray:
        """Centralised critic input: every vehicle, CAVs by slot first then HVs in spawn order."""
        out = np.zeros((self.n_state, len(STATE_FEATURES)), dtype=np.float32)
        s = self.cfg["obs_scale"]
        on_road = {id(v) for v in self.road.vehicles}
        hv_row = self.n_slots
        for v in self._all_vehicles:
            if v.ldpd_kind == CAV:
                row = self.cavs.index(v)
            else:
                row, hv_row = hv_row, hv_row + 1
            if id(v) not in on_road:
                continue
            d = v.direction
            out[row] = (1.0, float(v.ldpd_kind == CAV), v.position[0] / s["x"],
                        v.position[1] / s["y"], v.speed * d[0] / s["v"], v.speed * d[1] / s["v"],
                        d[0], d[1])
        return out

    # ------------------------------------------------------------------ info, metrics, scene
    def _info(self, final: bool, rewards=None, crashed=None, **_) -> dict:
        info = {
            "agent_rewards": (rewards if rewards is not None else np.zeros(self.n_slots)).astype(np.float32),
            "action_mask": self.action_masks(),
            "alive": self._alive.copy(),
            "crashed": crashed if crashed is not None else np.zeros(self.n_slots, dtype=bool),
            "exited": self._exited.copy(),
            "state": self.global_state(),
            "n_cav": self.n_cav,
            "n_hv": self.n_hv,
        }
        if final:
            info["episode"] = self.episode_metrics()
            info.update(info["episode"])
        return info

    def episode_metrics(self) -> dict:
        return self.stats.metrics(n_cav=self.n_cav, n_hv=self.n_hv, steps=self.decision_step,
                                  all_exited=bool(self._exited[: self.n_cav].all()))

    def scene(self) -> Scene:
        vehicles = self.road.vehicles
        spec = self.spec_road
        lane_row = {l.index: i for i, l in enumerate(spec.lanes)}
        arr = vehicle_arrays(vehicles)
        rows = {id(v): r for r, v in enumerate(vehicles)}
        agent_vehicle = np.full(self.n_slots, -1, dtype=np.int64)
        for i in np.flatnonzero(self._alive):
            agent_vehicle[i] = rows[id(self.cavs[i])]
        return Scene(
            road=spec, t=float(self.time), step=int(self.decision_step),
            vid=np.array([v.ldpd_id for v in vehicles], dtype=np.int64),
            kind=np.array([v.ldpd_kind for v in vehicles], dtype=np.int8),
            x=arr["x"], y=arr["y"], heading=arr["heading"], speed=arr["speed"],
            length=np.array([v.LENGTH for v in vehicles], dtype=float),
            width=np.array([v.WIDTH for v in vehicles], dtype=float),
            lane=np.array([lane_row[v.lane_index] for v in vehicles], dtype=np.int64),
            target_lane=np.array([lane_row.get(v.target_lane_index, lane_row[v.lane_index])
                                  for v in vehicles], dtype=np.int64),
            target_speed=np.array([v.target_speed for v in vehicles], dtype=float),
            speed_index=np.array([getattr(v, "speed_index", -1) if v.ldpd_kind == CAV else -1
                                  for v in vehicles], dtype=np.int64),
            crashed=np.array([v.crashed for v in vehicles], dtype=bool),
            timer=np.array([getattr(v, "timer", 0.0) if v.ldpd_kind == HV else 0.0
                            for v in vehicles], dtype=float),
            agent_vehicle=agent_vehicle, action_mask=self.action_masks(),
            target_speeds=np.asarray(self.cfg["target_speeds"], dtype=float),
            hv_params=dict(self.cfg["hv_params"]),
            impact=np.array([v.impact if getattr(v, "impact", None) is not None
                             else (np.nan, np.nan) for v in vehicles], dtype=float).reshape(-1, 2),
            dt=1.0 / self.cfg["simulation_frequency"],
            frames=self.cfg["simulation_frequency"] // self.cfg["policy_frequency"],
            remove_exited=bool(self.cfg["remove_exited"]),
        )

    def render(self):
        if self.render_mode != "rgb_array":
            raise ValueError(f"render_mode={self.render_mode!r}: only 'rgb_array' is supported")
        if self.viewer is None:
            from highway_env.envs.common.graphics import EnvViewer  # pygame: on first render

            self.viewer = EnvViewer(self)
            # highway-env stops drawing under SDL_VIDEODRIVER=dummy, the usual headless setting;
            # offscreen surfaces draw fine there.
            self.viewer.enabled = True
        return super().render()


def vehicle_arrays(vehicles) -> dict[str, np.ndarray]:
    pos = np.array([v.position for v in vehicles], dtype=float).reshape(-1, 2)
    heading = np.array([v.heading for v in vehicles], dtype=float)
    speed = np.array([v.speed for v in vehicles], dtype=float)
    cos, sin = np.cos(heading), np.sin(heading)
    return {"x": pos[:, 0], "y": pos[:, 1], "heading": heading, "speed": speed,
            "cos": cos, "sin": sin, "vx": speed * cos, "vy": speed * sin}


def kinematics_rows(feats: np.ndarray, pos: np.ndarray, ego: int, lane_x0: float, k: int,
                    perception: float, scale: np.ndarray, clip: bool) -> np.ndarray:
    """One agent's observation, as highway-env's KinematicObservation computes it, in numpy.

    Neighbours within ``perception`` (Euclidean), sorted (stably) by |longitudinal distance
    along the ego lane|; every lane here runs along +x, so that is the x difference measured
    from the ego lane's start, as highway-env's local coordinates give it.
    """
    d = np.hypot(pos[:, 0] - pos[ego, 0], pos[:, 1] - pos[ego, 1])
    cand = np.flatnonzero(d < perception)
    cand = cand[cand != ego]
    key = np.abs((pos[cand, 0] - lane_x0) - (pos[ego, 0] - lane_x0))
    order = cand[np.argsort(key, kind="stable")][: k - 1]
    out = np.zeros((k, feats.shape[1]), dtype=np.float64)
    out[0] = feats[ego]
    rel = feats[order].copy()
    rel[:, 1:5] -= feats[ego, 1:5]
    out[1 : 1 + len(order)] = rel
    out /= scale
    if clip:
        out[:, 1:5] = np.clip(out[:, 1:5], -1, 1)
    return out.astype(np.float32)
