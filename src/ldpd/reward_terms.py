"""Where an episode's evaluation reward goes: paper eq. 2's four terms, from recorded episodes
(``python -m ldpd.replay RUN... --reward-terms``).

The evaluation reward of an episode is the sum over its decision steps of the team reward, the
mean over the acting CAVs of ``w_c r_c + w_s r_s + w_h r_h + w_m r_m`` (``ldpd.envs.reward``).
This splits that sum into its four weighted terms, recomputed from each frame's vehicles
(position, lane, speed, crashed) with the episode's own reward settings, and checks that they
add up to the reward the env recorded. A paper's row such as 80.44 at 27.14 m/s can then be
read as "so much from speed, so much lost to headways, to the merge lane, to collisions":

| term | per CAV-step | best an episode can do |
|---|---|---|
| ``speed`` | ``w_s clip((v - 10) / 20, 0, 1)`` | +100 (30 m/s for 100 steps) |
| ``headway`` | ``w_h min(0, log(d / 1.2 v))`` | 0 (a 1.2 s gap or more) |
| ``merge`` | ``-w_m exp(-(x - 420)^2 / 10 L)`` on the merge lane | 0 (off the merge lane) |
| ``collision`` | ``-w_c`` on the step a CAV crashes | 0 |

An episode cut by a collision also loses the steps it did not drive; ``steps`` shows that. The
headway term is also split by whom it is kept to: ``behind HV`` and ``behind CAV`` (the
nearest vehicle ahead in the ego's lane), which add up to ``headway``.
"""

from __future__ import annotations

import numpy as np

from ldpd.envs.config import LDPD_DEFAULTS
from ldpd.envs.reward import ahead_gaps, leader_gap, reward_arrays
from ldpd.envs.scene import CAV, HV

TERMS = ("speed", "headway", "merge", "collision")
#: the headway term split by the kind of the leader it is kept to (they add up to ``headway``)
HEADWAY_BEHIND = ("behind_hv", "behind_cav")
#: env keys of eq. 2 (``ldpd.envs.config``); an episode's ``env.overrides`` may change them
REWARD_KEYS = ("collision_weight", "speed_weight", "headway_weight", "merge_weight",
               "speed_reward_range", "headway_time", "headway_default")
#: the largest |terms' sum - recorded reward| taken as equal (float64 sums of 100 steps)
TOLERANCE = 1e-6


def reward_settings(ep: dict) -> dict:
    """Eq. 2's settings an episode ran with: the env's defaults under its config's
    ``env.overrides``."""
    over = ((ep.get("config") or {}).get("env") or {}).get("overrides") or {}
    return {k: over.get(k, LDPD_DEFAULTS[k]) for k in REWARD_KEYS}


def frame_terms(frame: dict, road: dict, cfg: dict, vid=None) -> dict:
    """One decision step's team reward split into ``TERMS`` (the mean over its acting CAVs of
    each weighted term) and ``total``; all 0 when no CAV acted. ``vid``: each agent's vehicle
    id (default: the frame's own; a frame names no vehicle for a CAV that crashed in it)."""
    veh, agents = frame["vehicles"], frame["agents"]
    vid = np.asarray(agents["vehicle_id"] if vid is None else vid, dtype=np.int64)
    acting = np.asarray(agents["alive"], dtype=bool) & (vid >= 0)
    if not acting.any():
        return {k: 0.0 for k in (*TERMS, *HEADWAY_BEHIND, "total")}
    ids = np.asarray(veh["id"], dtype=np.int64)
    row = {int(i): n for n, i in enumerate(ids)}
    try:
        ego = np.array([row[int(i)] for i in vid[acting]], dtype=np.int64)
    except KeyError as e:
        # with env.remove_exited=true a CAV past the road's end is rewarded, then removed:
        # the frame, drawn after that, no longer holds the state its reward was computed on
        raise ValueError(f"step {frame.get('step')}: agent vehicle {e} is not among the "
                         f"frame's vehicles {ids.tolist()} (it left the road: the terms "
                         "need episodes recorded with env.remove_exited=false)") from None
    names = sorted(set(veh["lane"]))
    code = {name: k for k, name in enumerate(names)}
    lane = np.array([code[s] for s in veh["lane"]], dtype=np.int64)
    x, speed = np.asarray(veh["x"], float), np.asarray(veh["speed"], float)
    merge_lane = code.get(road.get("merge_lane"), -1)
    lo, hi = road["merge_zone"]
    every = np.ones(len(ids), bool)
    hd = leader_gap(np, x[ego], lane[ego], x, lane, every, cfg["headway_default"])
    r = reward_arrays(np, crashed=np.asarray(veh["crashed"], bool)[ego], speed=speed[ego],
                      headway=hd, on_merge_lane=lane[ego] == merge_lane, x=x[ego],
                      merge_end=float(hi), merge_length=float(hi) - float(lo),
                      speed_range=tuple(cfg["speed_reward_range"]),
                      headway_time=cfg["headway_time"],
                      weights=(cfg["collision_weight"], cfg["speed_weight"],
                               cfg["headway_weight"], cfg["merge_weight"]))
    w = {"collision": cfg["collision_weight"], "speed": cfg["speed_weight"],
         "headway": cfg["headway_weight"], "merge": cfg["merge_weight"]}
    out = {k: float(w[k] * r[k].mean()) for k in TERMS}
    # who each ego's leader is: the nearest vehicle ahead in its lane, as leader_gap finds it
    gaps = ahead_gaps(np, x[ego], lane[ego], x, lane, every)
    lead_kind = np.where(np.isfinite(gaps).any(axis=1),
                         np.asarray(veh["kind"])[gaps.argmin(axis=1)], -1)
    h = w["headway"] * r["headway"]
    out["behind_hv"] = float(np.where(lead_kind == HV, h, 0.0).mean())
    out["behind_cav"] = float(np.where(lead_kind == CAV, h, 0.0).mean())
    out["total"] = float(r["total"].mean())
    return out


def episode_terms(ep: dict) -> dict:
    """A loaded episode's (``ldpd.record.load_episode``) reward split: each of ``TERMS``,
    ``HEADWAY_BEHIND`` and ``total`` summed over its steps, the ``recorded`` reward (its
    metrics), ``steps``, ``success`` and ``avg_speed``."""
    cfg, road = reward_settings(ep), ep.get("road") or {}
    if "merge_zone" not in road:
        raise ValueError("the recording has no road description (merge_zone) to place the "
                         "merge lane")
    sums = {k: 0.0 for k in (*TERMS, *HEADWAY_BEHIND, "total")}
    vid = None
    for frame in ep["frames"]:
        own = np.asarray(frame["agents"]["vehicle_id"], dtype=np.int64)
        # an agent keeps its vehicle for the episode: the step it crashes in, the frame no
        # longer names it, but its -w_c is part of that step's reward
        vid = own if vid is None else np.where(own >= 0, own, vid)
        for k, v in frame_terms(frame, road, cfg, vid).items():
            sums[k] += v
    m = ep.get("metrics") or {}
    return {**sums, "recorded": float(m.get("reward", np.nan)), "steps": len(ep["frames"]),
            "success": bool(m.get("success", False)),
            "avg_speed": float(m.get("avg_speed", np.nan))}


def _row(label: str, eps: list[dict]) -> str:
    if not eps:
        return f"{label:<11} {0:>4}"
    mean = {k: float(np.mean([e[k] for e in eps]))
            for k in ("recorded", *TERMS, *HEADWAY_BEHIND, "steps", "avg_speed")}
    return (f"{label:<11} {len(eps):>4} {mean['recorded']:>8.2f} "
            + " ".join(f"{mean[k]:>9.2f}" for k in TERMS) + " "
            + " ".join(f"{mean[k]:>10.2f}" for k in HEADWAY_BEHIND)
            + f" {mean['steps']:>6.1f} {mean['avg_speed']:>6.2f}")


def terms_table(groups: list[tuple[str, list[dict]]]) -> str:
    """Per group (a label and its ``episode_terms``): the mean per episode of the reward and
    its terms, over all episodes, the successful ones and those with a collision; then the
    check that the terms add up to the recorded rewards."""
    head = (f"{'episodes':<11} {'n':>4} {'reward':>8} "
            + " ".join(f"{k:>9}" for k in TERMS)
            + " " + " ".join(f"{k.replace('_', ' ').replace('hv', 'HV').replace('cav', 'CAV'):>10}"
                             for k in HEADWAY_BEHIND)
            + f" {'steps':>6} {'m/s':>6}")
    lines, worst, n_all, bad = [], 0.0, 0, 0
    for label, eps in groups:
        lines += [f"## {label}", head, _row("all", eps),
                  _row("successful", [e for e in eps if e["success"]]),
                  _row("collision", [e for e in eps if not e["success"]]), ""]
        for e in eps:
            d = abs(e["total"] - e["recorded"])
            worst, n_all, bad = max(worst, d), n_all + 1, bad + (not d <= TOLERANCE)
    lines.append(f"check: the terms add up to the recorded reward in {n_all - bad} of {n_all} "
                 f"episode(s) (largest difference {worst:.1e})")
    return "\n".join(lines)
