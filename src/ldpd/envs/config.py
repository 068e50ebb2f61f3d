"""The environment's configuration: every number of the paper and its lineage is a key here.

highway-env's convention is a flat dict merged over ``default_config()``; we keep that, but
validate every key and value first so a typo fails at construction with the allowed values
instead of being silently ignored.
"""

from __future__ import annotations

import copy
from typing import Any

from ldpd.vocab import ACTION_LABELS, ACTIONS  # noqa: F401  (re-exported: the env's action names)

SCENARIOS = (1, 2)
# the columns of a CAV's observation rows and of the critic's global state rows (both backends)
OBS_FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
# with obs_target_speed: one more column, the ego's target speed (obs_features)
TARGET_SPEED_FEATURE = "target_v"
STATE_FEATURES = ("presence", "is_cav", "x", "y", "vx", "vy", "cos_h", "sin_h")
DENSITIES = ("easy", "medium", "hard")
TERMINATE_ON = ("cav_crash", "any_crash", "never")
OBS_BACKENDS = ("numpy", "highway")
#: density -> [[CAV min, max], [HV min, max]] of each reading of the traffic counts. "paper": the
#: paper's text (2-4, 4-6, 6-8 CAVs and HVs); "lineage": MARL_CAVs' merge_env_v1._reset (easy
#: 1-3 + 1-3, medium 2-4 + 2-4, hard 4-6 CAVs + 3-5 HVs), where the paper's figures come from
#: (docs/env.md, results/lineage_counts.md).
TRAFFIC = {
    "paper": {"easy": [[2, 4], [2, 4]], "medium": [[4, 6], [4, 6]], "hard": [[6, 8], [6, 8]]},
    "lineage": {"easy": [[1, 3], [1, 3]], "medium": [[2, 4], [2, 4]], "hard": [[4, 6], [3, 5]]},
}

# IDM + MOBIL parameters of the HVs (reference.md section 1, lineage values). DISTANCE_WANTED is
# highway-env's jam distance; the lineage wrote it as 5 m + vehicle length.
HV_PARAMS = {
    "ACC_MAX": 6.0,
    "COMFORT_ACC_MAX": 3.0,
    "COMFORT_ACC_MIN": -5.0,
    "DISTANCE_WANTED": 10.0,
    "TIME_WANTED": 1.5,
    "DELTA": 4.0,
    "POLITENESS": 0.0,
    "LANE_CHANGE_MIN_ACC_GAIN": 0.1,
    "LANE_CHANGE_MAX_BRAKING_IMPOSED": 9.0,
    "LANE_CHANGE_DELAY": 1.0,
}

LDPD_DEFAULTS: dict[str, Any] = {
    "scenario": 1,
    "density": "easy",
    # Traffic counts per density: "paper" (the paper's "2-4, 4-6, and 6-8 CAVs and HVs") or
    # "lineage" (what MARL_CAVs' merge_env_v1 drew, fewer, see TRAFFIC). It sets density_ranges.
    "traffic": "paper",
    # (CAV range, HV range), inclusive, drawn uniformly per episode; TRAFFIC[traffic] unless set.
    "density_ranges": copy.deepcopy(TRAFFIC["paper"]),
    "cav_range": None,  # overrides the density's CAV range when set, e.g. [3, 3]
    "hv_range": None,
    # Geometry (m): ramp straight, sine (converging), merge lane, after the merge.
    "ends": [220.0, 100.0, 100.0, 100.0],
    "lane_width": 4.0,
    "sine_amplitude": 3.25,
    # highway-env's lane default; ldpd.run sets env.speed_limit (30: the lineage's HVs, whose
    # IDM target speed was not capped by the lane, see ldpd.config.EnvConfig)
    "speed_limit": 20.0,
    # Spawn slots (longitudinal x, m). Scenario 2's second main lane uses the ramp slots.
    "spawn_main_x": [10.0, 50.0, 90.0, 130.0, 170.0, 210.0],
    "spawn_ramp_x": [5.0, 45.0, 85.0, 125.0, 165.0, 205.0],
    # Extra main-road slots, used only when an episode has more vehicles than the slots above
    # (scenario 1 hard: up to 16 vehicles for 12 lineage slots).
    "spawn_extra_x": [30.0, 70.0, 110.0, 150.0, 190.0, 230.0],
    "spawn_noise": 1.5,
    "initial_speed": [25.0, 27.0],
    "vehicle_length": 5.0,
    "vehicle_width": 2.0,
    "hv_params": dict(HV_PARAMS),
    "target_speeds": [10.0, 15.0, 20.0, 25.0, 30.0],
    # Timing: 15 Hz physics, 5 Hz decisions, 20 s episodes = 100 decision steps.
    "simulation_frequency": 15,
    "policy_frequency": 5,
    "duration": 20.0,
    # Reward (paper eq. 2, lineage weights).
    "collision_weight": 200.0,
    "speed_weight": 1.0,
    "headway_weight": 4.0,
    "merge_weight": 4.0,
    "speed_reward_range": [10.0, 30.0],
    "headway_time": 1.2,
    "headway_default": 60.0,
    # Also give each CAV MARL_CAVs' regional reward (ldpd.envs.reward.regional_rewards):
    # info["regional_rewards"], ("agents", "regional_reward"); algo.reward_type=regional sets it.
    "regional_reward": False,
    # Observation (paper eq. 1): ego row absolute, neighbours relative, sorted by distance.
    "obs_vehicles": 5,
    "perception_distance": 180.0,
    "obs_scale": {"x": 150.0, "y": 12.0, "v": 45.0},
    "obs_clip": False,
    # Not the paper's (eq. 1 has kinematics only): also observe the ego's target speed, the set
    # point FASTER / SLOWER move, which the teacher reads and the kinematics do not carry.
    "obs_target_speed": False,
    "observation_backend": "numpy",
    # Vectorised closest-lane search and collision broad phase (same results as highway-env's
    # loops); False runs highway-env's own Road, for benchmarks and cross-checks.
    "fast_road": True,
    # Episode end. remove_exited: a vehicle past the road's end leaves it, and an episode in
    # which every CAV has left is over. The lineage's env never removed one (its CAVs drive on
    # past x 520 until the horizon); ldpd.run's env.remove_exited=false gives that episode.
    "terminate_on": "cav_crash",
    "remove_exited": True,
}

# Keys of highway-env's AbstractEnv that stay meaningful here (rendering and the like).
HIGHWAY_KEYS = {
    "observation",
    "action",
    "other_vehicles_type",
    "screen_width",
    "screen_height",
    "centering_position",
    "scaling",
    "show_trajectories",
    "render_agent",
    "offscreen_rendering",
    "manual_control",
    "real_time_rendering",
    "neighbour_vehicles_connected_lanes",
}


class ConfigError(ValueError):
    """A bad configuration value; the message names the key and what is allowed."""


def _num(cfg: dict, key: str, lo: float | None = None, strict: bool = False) -> None:
    v = cfg[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{key}={v!r}: expected a number")
    if lo is not None and (v <= lo if strict else v < lo):
        raise ConfigError(f"{key}={v!r}: must be {'>' if strict else '>='} {lo}")


def _range(key: str, v: Any) -> None:
    ok = (
        isinstance(v, (list, tuple))
        and len(v) == 2
        and all(isinstance(a, int) and not isinstance(a, bool) for a in v)
        and 0 <= v[0] <= v[1]
    )
    if not ok:
        raise ConfigError(f"{key}={v!r}: expected [min, max] integers with 0 <= min <= max")


#: the env keys a run sets as ``env.KEY`` (``ldpd.config.EnvConfig``) and a checkpoint's
#: evaluation takes from its training: an old run's config without the key ran with its
#: ``env.overrides.KEY`` or the env's default (``LDPD_DEFAULTS``)
RUN_ENV_KEYS = ("speed_limit", "remove_exited", "traffic")


#: the ``env.overrides`` keys that set a run's traffic counts one by one
COUNT_KEYS = ("cav_range", "hv_range")


def counts_traffic(run_cfg: dict) -> str | None:
    """The ``TRAFFIC`` reading whose counts a run's ``env.overrides.cav_range`` and ``hv_range``
    are for its density (runs before ``env.traffic`` gave MARL_CAVs' counts that way), or None."""
    over = (run_cfg.get("env") or {}).get("overrides") or {}
    if not all(k in over for k in COUNT_KEYS):
        return None
    counts = [list(over[k]) for k in COUNT_KEYS]
    return next((name for name, by in TRAFFIC.items()
                 if by.get(run_cfg.get("density")) == counts), None)


def run_env_value(run_cfg: dict, key: str):
    """What a run's config (a plain dict: config.yaml, a checkpoint's) ran the env with for one
    of ``RUN_ENV_KEYS``: its ``env.KEY``; a config from before that key had its
    ``env.overrides.KEY`` or the env's default (``LDPD_DEFAULTS``). For ``traffic``: the reading
    its counts given one by one are (``counts_traffic``), so that a checkpoint evaluated on
    another density draws that reading's counts there, not the paper's."""
    if key not in RUN_ENV_KEYS:
        raise KeyError(f"{key!r}: run-level env keys are {', '.join(RUN_ENV_KEYS)}")
    env = run_cfg.get("env") or {}
    v = env.get(key)
    if v is None:
        v = (env.get("overrides") or {}).get(key, LDPD_DEFAULTS[key])
    if key == "traffic" and v == "paper":
        v = counts_traffic(run_cfg) or v
    return type(LDPD_DEFAULTS[key])(v)


def validate_config(overrides: dict | None, base: dict | None = None) -> dict:
    """Merge ``overrides`` over the defaults and check every key and value."""
    cfg = copy.deepcopy(base if base is not None else LDPD_DEFAULTS)
    for key, value in (overrides or {}).items():
        if key not in LDPD_DEFAULTS and key not in HIGHWAY_KEYS:
            allowed = ", ".join(sorted(LDPD_DEFAULTS))
            raise ConfigError(f"unknown env config key {key!r}; allowed keys: {allowed}")
        if key == "hv_params":
            if not isinstance(value, dict):
                raise ConfigError(f"hv_params={value!r}: expected a mapping")
            for k in value:
                if k not in HV_PARAMS:
                    raise ConfigError(
                        f"unknown hv_params key {k!r}; allowed: {', '.join(HV_PARAMS)}"
                    )
            cfg["hv_params"] = {**cfg.get("hv_params", HV_PARAMS), **value}
        else:
            cfg[key] = copy.deepcopy(value)

    for key, default in LDPD_DEFAULTS.items():  # switches are booleans, not truthy values
        if isinstance(default, bool) and not isinstance(cfg[key], bool):
            raise ConfigError(f"{key}={cfg[key]!r}: expected true or false")
    if cfg["scenario"] not in SCENARIOS or isinstance(cfg["scenario"], bool):
        raise ConfigError(f"scenario={cfg['scenario']!r}: allowed values are 1, 2")
    if cfg["density"] not in DENSITIES:
        raise ConfigError(f"density={cfg['density']!r}: allowed values are {', '.join(DENSITIES)}")
    if cfg["traffic"] not in TRAFFIC:
        raise ConfigError(f"traffic={cfg['traffic']!r}: allowed values are {', '.join(TRAFFIC)}")
    if "density_ranges" not in (overrides or {}):
        cfg["density_ranges"] = copy.deepcopy(TRAFFIC[cfg["traffic"]])
    elif cfg["traffic"] != "paper" and cfg["density_ranges"] != TRAFFIC[cfg["traffic"]]:
        # two places for one set of counts: say which one counts rather than pick one silently
        raise ConfigError(f"traffic={cfg['traffic']!r} and density_ranges both set the traffic "
                          "counts: give one (traffic=paper with your density_ranges)")
    ranges = cfg["density_ranges"]
    if not isinstance(ranges, dict) or set(ranges) != set(DENSITIES):
        raise ConfigError(f"density_ranges must map each of {', '.join(DENSITIES)} to [[cav], [hv]]")
    for name, (cav, hv) in ranges.items():
        _range(f"density_ranges.{name}.cav", cav)
        _range(f"density_ranges.{name}.hv", hv)
    for key in ("cav_range", "hv_range"):
        if cfg[key] is not None:
            _range(key, cfg[key])
    if cav_range(cfg)[0] < 1:
        raise ConfigError(f"cav_range={cav_range(cfg)}: at least one CAV is needed")
    if cfg["terminate_on"] not in TERMINATE_ON:
        raise ConfigError(
            f"terminate_on={cfg['terminate_on']!r}: allowed values are {', '.join(TERMINATE_ON)}"
        )
    if cfg["observation_backend"] not in OBS_BACKENDS:
        raise ConfigError(
            f"observation_backend={cfg['observation_backend']!r}: allowed values are "
            f"{', '.join(OBS_BACKENDS)}"
        )
    ends = cfg["ends"]
    if not (isinstance(ends, (list, tuple)) and len(ends) == 4 and all(e > 0 for e in ends)):
        raise ConfigError(f"ends={ends!r}: expected 4 positive lengths [ramp, sine, merge, after]")
    for key in ("lane_width", "speed_limit", "vehicle_length", "vehicle_width", "duration",
                "perception_distance", "headway_time", "headway_default"):
        _num(cfg, key, 0, strict=True)
    for key in ("sine_amplitude", "spawn_noise", "collision_weight", "speed_weight",
                "headway_weight", "merge_weight"):
        _num(cfg, key, 0)
    for key in ("simulation_frequency", "policy_frequency", "obs_vehicles"):
        v = cfg[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{key}={v!r}: expected a positive integer")
    if cfg["simulation_frequency"] % cfg["policy_frequency"]:
        raise ConfigError(
            f"simulation_frequency={cfg['simulation_frequency']} must be a multiple of "
            f"policy_frequency={cfg['policy_frequency']}"
        )
    ts = cfg["target_speeds"]
    if not (isinstance(ts, (list, tuple)) and len(ts) >= 2 and list(ts) == sorted(ts)):
        raise ConfigError(f"target_speeds={ts!r}: expected at least 2 increasing speeds")
    lo, hi = cfg["initial_speed"]
    if not 0 <= lo <= hi:
        raise ConfigError(f"initial_speed={cfg['initial_speed']!r}: expected [lo, hi], 0 <= lo <= hi")
    scale = cfg["obs_scale"]
    if not isinstance(scale, dict) or set(scale) != {"x", "y", "v"} or min(scale.values()) <= 0:
        raise ConfigError(f"obs_scale={scale!r}: expected positive {{x, y, v}}")
    return cfg


#: the env keys that shape what a student sees: a checkpoint's actor runs only on observations
#: made with its own values (``ldpd.evaluate`` takes them from the checkpoint's config)
OBSERVATION_KEYS = ("obs_vehicles", "obs_target_speed", "obs_scale", "obs_clip",
                    "perception_distance")


def obs_features(cfg: dict) -> tuple[str, ...]:
    """The columns of an observation row under ``cfg``: ``OBS_FEATURES``, then with
    ``obs_target_speed`` the ego's target speed over ``obs_scale.v`` (in the ego row; 0 in the
    neighbours' rows, whose set points an agent does not see)."""
    return OBS_FEATURES + ((TARGET_SPEED_FEATURE,) if cfg.get("obs_target_speed") else ())


def cav_range(cfg: dict) -> list[int]:
    return list(cfg["cav_range"] or cfg["density_ranges"][cfg["density"]][0])


def hv_range(cfg: dict) -> list[int]:
    return list(cfg["hv_range"] or cfg["density_ranges"][cfg["density"]][1])


def traffic_counts(overrides: dict) -> dict:
    """What an env with ``overrides`` draws per episode, for a run's eval.json: ``{"traffic":
    name, "cav_range": [min, max], "hv_range": [min, max]}`` (cav_range / hv_range set one by
    one win over the traffic reading)."""
    cfg = validate_config(overrides)
    return {"traffic": cfg["traffic"], "cav_range": cav_range(cfg), "hv_range": hv_range(cfg)}


def max_agents(cfg: dict) -> int:
    """Agent slots: the density's maximum CAV count (fixed, so batches stack)."""
    return cav_range(cfg)[1]


def max_vehicles(cfg: dict) -> int:
    return cav_range(cfg)[1] + hv_range(cfg)[1]
