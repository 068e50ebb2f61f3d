"""The offline, deterministic "expert" planner model: a ReAct LLM stand-in served through litellm.

``register_expert()`` registers :class:`ExpertModel` (a :class:`ldpd.teacher.llm.LocalModel`) as
the litellm custom provider ``ldpd_expert``; ``LLMClient("ldpd_expert/v1")`` then talks to it
through the same client, cache, budget and counters as a real model. It sees only the messages:

1. first turn (no tool results yet): it reads the ego's ``vehicle_id`` from the ```json``` block of
   the scenario text and asks for ``lane_query``, ``conflict_check`` and ``conflict_resolution`` of
   the ego - as native tool calls when the request carries ``tools``, else as text-protocol lines
   ``Action: <tool> {"vehicle_id": <id>}``;
2. next turn: it reads the tool results (``role="tool"`` messages, or the ``Observation:`` user
   message of the text protocol) and answers ``Thought: ... Final Answer: <ACTION>`` by
   :func:`expert_decide`.

The rule (:func:`expert_decide`, numbers in :class:`ExpertConfig`):

* speed: a command ``v_cmd`` = the cruise speed (25 m/s), capped by car following (the front
  vehicle's speed plus (gap - desired gap) / ``gap_tau``, desired bumper gap ``min_gap +
  time_gap * v``) and, on the ramp chain, by the speed that still stops before the merge-lane end;
  the action moves the target-speed index towards the largest target <= ``v_cmd``
  (FASTER / IDLE / SLOWER). Front bumper gap below ``min_gap + 0.3 v`` or time-to-collision below
  ``ttc_emergency`` -> SLOWER.
* conflicts (``conflict_resolution``): yielding at "must decelerate" -> SLOWER; at "must not
  accelerate" -> no FASTER.
* merge-lane CAV: change left when the left lane is reachable, the CAV is not already changing
  lanes, it does not have to yield at "must decelerate", and the target-lane gaps are adequate
  (leader: ``merge_front_gap + 0.3 s * v + 1.5 s * closing``; follower: ``merge_rear_gap + 0.5 s *
  v_follower + 1.5 s * closing``; halved within ``urgent_distance`` of the merge-lane end);
  otherwise slow down behind a blocking leader, or speed up past a close follower when the lane
  ahead is clear.
* main-lane CAV that must yield at "must decelerate": change left instead when a left lane is
  reachable with adequate gaps (``cooperative_lane_change``), else SLOWER.
* a CAV never changes right and never starts a second lane change while one is in progress.

:func:`expert_action` runs the same tools and rule directly on a scene (no LLM).
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import dataclass
from typing import Any

from ldpd.teacher.enhancer import ACTIONS, record_from_text
from ldpd.teacher.llm import register_custom_provider
from ldpd.teacher.tools import ToolContext, run_tool

__all__ = [
    "PROVIDER",
    "MODEL",
    "ExpertConfig",
    "expert_decide",
    "expert_action",
    "register_expert",
    "ExpertModel",
    "EXPERT_TOOLS",
]

PROVIDER = "ldpd_expert"
MODEL = f"{PROVIDER}/v1"
EXPERT_TOOLS = ("lane_query", "conflict_check", "conflict_resolution")
_ORDER = {"SLOWER": 0, "IDLE": 1, "FASTER": 2}


@dataclass(frozen=True)
class ExpertConfig:
    cruise_speed: float = 25.0
    min_gap: float = 4.0  # m, bumper gap at standstill
    time_gap: float = 1.0  # s, desired bumper time gap
    gap_tau: float = 3.0  # s, time to close a gap error
    ttc_emergency: float = 3.0  # s
    obstacle_decel: float = 3.0  # m/s^2, comfortable braking towards the merge-lane end
    merge_front_gap: float = 3.0  # m
    merge_rear_gap: float = 3.0  # m
    merge_front_time: float = 0.3  # s * ego speed
    merge_rear_time: float = 0.5  # s * follower speed
    closing_time: float = 1.5  # s * closing speed
    urgent_distance: float = 25.0  # m to the merge-lane end
    cooperative_lane_change: bool = True
    speed_tolerance: float = 0.5  # m/s


def _speed_action(v_cmd: float, lane: dict, cfg: ExpertConfig) -> str:
    ts = lane.get("target_speeds") or [10.0, 15.0, 20.0, 25.0, 30.0]
    idx = lane.get("speed_index")
    if idx is None or idx < 0:
        idx = min(range(len(ts)), key=lambda i: abs(ts[i] - float(lane.get("target_speed", lane.get("speed", 0)))))
    want = 0
    for i, s in enumerate(ts):
        if s <= v_cmd + cfg.speed_tolerance:
            want = i
    if want > idx:
        return "FASTER"
    if want < idx:
        return "SLOWER"
    return "IDLE"


def _gaps_ok(adj: dict, v: float, cfg: ExpertConfig, relaxed: bool) -> tuple[bool, bool, str]:
    k = 0.5 if relaxed else 1.0
    leader, follower = adj.get("leader"), adj.get("follower")
    ok_f = ok_r = True
    why = []
    if leader is not None:
        closing = max(0.0, -float(leader["dv"]))  # the leader is slower
        need = k * (cfg.merge_front_gap + cfg.merge_front_time * v + cfg.closing_time * closing)
        ok_f = float(leader["gap"]) >= need
        why.append(f"leader {leader['kind']} #{leader['vehicle_id']} gap {leader['gap']:.1f} m (need {need:.1f})")
    if follower is not None:
        closing = max(0.0, float(follower["dv"]))  # the follower is faster
        need = k * (cfg.merge_rear_gap + cfg.merge_rear_time * float(follower["speed"]) + cfg.closing_time * closing)
        ok_r = float(follower["gap"]) >= need
        why.append(f"follower {follower['kind']} #{follower['vehicle_id']} gap {follower['gap']:.1f} m (need {need:.1f})")
    return ok_f, ok_r, "; ".join(why) or "target lane empty"


def expert_decide(lane: dict, conflict: dict | None, resolution: dict | None, cfg: ExpertConfig | None = None) -> tuple[str, str]:
    """The expert's decision from the three tool results: ``(ACTION_NAME, thought)``."""
    cfg = cfg or ExpertConfig()
    if not lane or "error" in lane:
        return "IDLE", "Thought: no lane information; cruise."
    avail = list(lane.get("available_actions") or ACTIONS)
    v = float(lane["speed"])
    role = lane.get("role", "main")
    thought: list[str] = [f"I am CAV #{lane['vehicle_id']} on the {lane['lane']['name']} at {v:.1f} m/s."]
    resolution = resolution if resolution and "error" not in resolution else {}
    constraint = resolution.get("constraint", "none")
    if conflict and "error" not in conflict and conflict.get("conflicts"):
        thought.append(f"Conflicts: {conflict.get('summary')}.")
    if constraint != "none":
        thought.append(f"I yield to {resolution.get('yield_to')} ({constraint.replace('_', ' ')}).")

    # 1) speed command
    v_cmd = cfg.cruise_speed
    front = lane.get("front")
    emergency = False
    if front is not None:
        gap, vf = float(front["gap"]), float(front["speed"])
        desired = cfg.min_gap + cfg.time_gap * v
        v_cmd = min(v_cmd, vf + (gap - desired) / cfg.gap_tau)
        closing = v - vf
        emergency = gap < cfg.min_gap + 0.3 * v or (closing > 0 and gap / closing < cfg.ttc_emergency)
        thought.append(f"Front {front['kind']} #{front['vehicle_id']} gap {gap:.1f} m at {vf:.1f} m/s.")
    to_end = lane.get("to_merge_end")
    if role in ("ramp", "merge") and to_end is not None:
        d = max(float(to_end) - 0.5 * float(lane.get("length", 5.0)) - 3.0, 0.0)
        v_cmd = min(v_cmd, math.sqrt(2.0 * cfg.obstacle_decel * d))
    speed = "SLOWER" if emergency else _speed_action(v_cmd, lane, cfg)
    if constraint == "decelerate":
        speed = "SLOWER"
    elif constraint == "no_accelerate" and speed == "FASTER":
        speed = "IDLE"

    def finish(action: str, why: str) -> tuple[str, str]:
        if action not in avail:
            action = "IDLE" if "IDLE" in avail else avail[0]
        thought.append(why)
        return action, "Thought: " + " ".join(thought) + f"\nFinal Answer: {action}"

    changing = lane.get("changing_to")
    left = next((a for a in lane.get("adjacent", []) if a.get("side") == "left"), None)
    can_left = left is not None and left.get("reachable") and "LANE_LEFT" in avail and not changing

    if role == "merge" and not changing:
        if can_left:
            relaxed = to_end is not None and float(to_end) < cfg.urgent_distance
            ok_f, ok_r, why = _gaps_ok(left, v, cfg, relaxed)
            if ok_f and ok_r and constraint != "decelerate":
                return finish("LANE_LEFT", f"Target lane gaps are adequate ({why}): merge now.")
            if constraint == "decelerate" or not ok_f:
                return finish(min(speed, "SLOWER", key=_ORDER.get), f"Cannot merge yet ({why}): slow down for a gap behind.")
            # only the follower is too close: get ahead of it if the lane ahead allows
            leader = left.get("leader")
            room = leader is None or float(leader["gap"]) > 2.0 * (cfg.merge_front_gap + cfg.merge_front_time * v) + 10.0
            if room and not emergency and constraint == "none" and "FASTER" in avail and v < cfg.cruise_speed + 2.5:
                return finish("FASTER", f"Follower too close ({why}): speed up to merge ahead of it.")
            return finish(min(speed, "SLOWER", key=_ORDER.get), f"Follower too close ({why}): slow down and merge behind it.")
        return finish(speed, "No reachable target lane yet: adjust speed.")

    if role == "main" and constraint == "decelerate" and cfg.cooperative_lane_change and can_left:
        ok_f, ok_r, why = _gaps_ok(left, v, cfg, False)
        if ok_f and ok_r and not emergency:
            return finish("LANE_LEFT", f"Yielding: change to the left lane to open a gap ({why}).")
    if speed == "IDLE":
        return finish("IDLE", "Keep the current speed.")
    return finish(speed, "Speed up towards the cruise speed." if speed == "FASTER" else "Slow down to keep a safe gap / yield.")


def expert_action(scene: Any, vehicle_id: int, cfg: ExpertConfig | None = None, ctx: Any = None) -> tuple[int, str]:
    """The expert's action index and thought for ``vehicle_id``, calling the tools directly (with
    a JSON round trip, exactly as the model sees them)."""
    ctx = ctx or ToolContext(scene)
    res = {n: json.loads(json.dumps(run_tool(n, {"vehicle_id": int(vehicle_id)}, ctx), sort_keys=True)) for n in EXPERT_TOOLS}
    name, thought = expert_decide(res["lane_query"], res["conflict_check"], res["conflict_resolution"], cfg)
    return ACTIONS.index(name), thought


# ----------------------------------------------------------------------------------------------
# reading a conversation
# ----------------------------------------------------------------------------------------------
def _content(m: Any) -> str:
    c = m.get("content") if isinstance(m, dict) else getattr(m, "content", None)
    if isinstance(c, list):
        return "".join(p.get("text", "") for p in c if isinstance(p, dict))
    return c or ""


def _role(m: Any) -> str:
    return (m.get("role") if isinstance(m, dict) else getattr(m, "role", "")) or ""


def read_conversation(messages: list) -> tuple[dict | None, dict[str, dict]]:
    """(the ego JSON block, {tool name: latest result for that ego}) from a conversation."""
    ego = None
    for m in messages:
        if _role(m) == "user":
            ego = record_from_text(_content(m))
            if ego is not None:
                break
    results: dict[str, dict] = {}

    def take(obj: Any) -> None:
        if isinstance(obj, dict) and isinstance(obj.get("tool"), str):
            if ego is None or obj.get("vehicle_id") in (None, ego.get("vehicle_id")):
                results[obj["tool"]] = obj

    for m in messages:
        role, text = _role(m), _content(m)
        if role == "tool":
            try:
                take(json.loads(text))
            except (json.JSONDecodeError, TypeError):
                pass
        elif role == "user" and text.lstrip().lower().startswith("observation"):
            for line in text.splitlines():
                s = line.strip()
                if s.startswith("[") and "]" in s:
                    s = s[s.index("]") + 1 :].strip()
                if s.startswith("{"):
                    try:
                        take(json.loads(s))
                    except json.JSONDecodeError:
                        pass
    return ego, results


def _respond(messages: list, tools: list | None, cfg: ExpertConfig) -> dict:
    ego, results = read_conversation(messages)
    if ego is None:
        return {"content": "Thought: the scenario has no ego vehicle block, so I keep the current speed.\nFinal Answer: IDLE"}
    vid = int(ego["vehicle_id"])
    offered = None
    if tools:
        offered = [t.get("function", {}).get("name") for t in tools if isinstance(t, dict)]
    wanted = [n for n in EXPERT_TOOLS if offered is None or n in offered]
    missing = [n for n in wanted if n not in results]
    asked_before = any(_role(m) == "tool" for m in messages) or any(
        _role(m) == "user" and _content(m).lstrip().lower().startswith("observation") for m in messages)
    if missing and not asked_before:
        if tools:
            return {"tool_calls": [{"name": n, "arguments": {"vehicle_id": vid}} for n in missing]}
        lines = "\n".join(f"Action: {n} {json.dumps({'vehicle_id': vid})}" for n in missing)
        return {"content": f"Thought: I need the lanes and the conflicts of CAV #{vid} first.\n{lines}"}
    name, thought = expert_decide(results.get("lane_query") or {}, results.get("conflict_check"),
                                  results.get("conflict_resolution"), cfg)
    return {"content": thought}


# ----------------------------------------------------------------------------------------------
# the litellm provider (built lazily: LocalModel needs litellm)
# ----------------------------------------------------------------------------------------------
_lock = threading.Lock()
_instances: dict[tuple[str, ExpertConfig], Any] = {}
_cls: Any = None


def _expert_class() -> type:
    global _cls
    if _cls is None:
        from ldpd.teacher.llm import LocalModel  # built on first use: it imports litellm

        class ExpertModel(LocalModel):  # type: ignore[misc, valid-type]
            """In-process ReAct expert (see the module docstring)."""

            def __init__(self, cfg: ExpertConfig | None = None) -> None:
                super().__init__()
                self.cfg = cfg or ExpertConfig()

            def respond(self, messages: list[dict], tools: list[dict] | None) -> dict:
                return _respond(messages, tools, self.cfg)

        ExpertModel.__module__ = __name__
        _cls = ExpertModel
    return _cls


def register_expert(name: str = PROVIDER, cfg: ExpertConfig | dict | None = None) -> Any:
    """Register the expert as litellm provider ``name`` (idempotent); returns the handler.
    Model strings ``"<name>/<anything>"`` are then served in-process."""
    if isinstance(cfg, dict):
        cfg = ExpertConfig(**cfg)
    cfg = cfg or ExpertConfig()
    with _lock:
        inst = _instances.get((name, cfg))
        if inst is None:
            inst = _expert_class()(cfg)
            _instances[(name, cfg)] = inst
    return register_custom_provider(name, inst)


def __getattr__(name: str) -> Any:
    if name == "ExpertModel":
        return _expert_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
