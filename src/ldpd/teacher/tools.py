"""The planner's driving tools (paper section IV-B-2), as plain functions usable without an LLM.

Every tool takes the scene (or a :class:`ToolContext` wrapping it, which memoises the enhancer's
per-vehicle analysis) and a ``vehicle_id`` (the stable id ``Scene.vid``, as printed in the
scenario text), and returns a JSON-serialisable dict whose ``"tool"`` key is the tool's name. On a
bad argument a tool returns ``{"tool": name, "error": "..."}`` instead of raising.

========================  ==========================================  ============================
tool                      inputs                                      outputs
========================  ==========================================  ============================
``lane_query``            vehicle_id                                  ego lane/state, front/rear,
                                                                      adjacent lanes with leader /
                                                                      follower gaps, conflict
                                                                      lanes, available actions,
                                                                      intention
``predict_state``         vehicle_id, action (default IDLE),          positions/speeds/lanes of
                          n_steps (default 5)                         the ego and its neighbours
                                                                      over n_steps decision steps;
                                                                      predicted collision, min gap
``conflict_check``        vehicle_id, model ("accelerate"|"constant") conflicts with TTCP, dTTCP,
                                                                      level, who goes first; worst
                                                                      level
``conflict_resolution``   vehicle_id                                  passing order, whom the ego
                                                                      yields to, the implied action
========================  ==========================================  ============================

``conflict_resolution`` is also the negotiation step of CoDrivingLLM (its one passing-order call
per step), folded into a deterministic tool: the pairwise rule of
:func:`ldpd.teacher.enhancer.pair_first` is symmetric, so two CAVs in conflict always agree on who
goes first, with no extra LLM call.

``TOOLS`` maps each name to ``(function, OpenAI tool schema)``; :func:`run_tool` dispatches a call.
The text protocol for models without tool calling (:func:`parse_react`): lines
``Action: conflict_check {"vehicle_id": 3}`` (or ``Action: conflict_check`` followed by
``Action Input: {...}``) request tools; ``Final Answer: <ACTION>`` ends the deliberation. Action
names are parsed case-insensitively in both the highway-env spelling (``LANE_LEFT``, ``IDLE``,
``LANE_RIGHT``, ``FASTER``, ``SLOWER``) and the paper's (change left, cruise, change right, speed
up, slow down), plus common synonyms (accelerate, decelerate, brake, keep speed, ...).
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from ldpd.envs.scene import CAV, Scene
from ldpd.sim import physics
from ldpd.teacher.enhancer import (
    ACTIONS,
    LEVEL_TEXT,
    CAVRecord,
    Enhancer,
    danger_level,
    geometry,
    ttcp,
    worse,
)

__all__ = [
    "ToolContext",
    "lane_query",
    "predict_state",
    "conflict_check",
    "conflict_resolution",
    "TOOLS",
    "tool_schemas",
    "tool_descriptions",
    "run_tool",
    "ReactParse",
    "parse_react",
    "parse_action",
    "action_index",
    "ttcp",
    "danger_level",
]

IDLE, FASTER, SLOWER = 1, 3, 4


# ----------------------------------------------------------------------------------------------
# context
# ----------------------------------------------------------------------------------------------
class ToolContext:
    """A scene plus memoised enhancer analyses (one per vehicle row), shared by a round of tools."""

    def __init__(self, scene: Scene, enhancer: Enhancer | None = None, records: list[CAVRecord] | None = None,
                 n_step: int = 5) -> None:
        self.scene = scene
        self.enhancer = enhancer or Enhancer()
        self.n_step = int(n_step)
        self._by_row: dict[int, CAVRecord] = {}
        self._pred_cache: dict[tuple, Any] = {}
        for rec in records or []:
            self._by_row[rec.row] = rec

    @classmethod
    def of(cls, scene_or_ctx: "Scene | ToolContext") -> "ToolContext":
        return scene_or_ctx if isinstance(scene_or_ctx, ToolContext) else cls(scene_or_ctx)

    def row_of(self, vehicle_id: Any) -> int:
        try:
            vid = int(vehicle_id)
        except (TypeError, ValueError):
            raise ValueError(f"vehicle_id must be an integer, got {vehicle_id!r}") from None
        rows = np.flatnonzero(self.scene.vid == vid)
        if rows.size == 0:
            cavs = sorted(int(self.scene.vid[r]) for r in self.scene.agent_vehicle if r >= 0)
            raise ValueError(f"no vehicle with id {vid} on the road; CAV ids: {cavs}")
        return int(rows[0])

    def slot_of(self, row: int) -> int:
        slots = np.flatnonzero(self.scene.agent_vehicle == row)
        return int(slots[0]) if slots.size else -1

    def record(self, row: int) -> CAVRecord:
        rec = self._by_row.get(row)
        if rec is None:
            rec = self.enhancer.analyse(self.scene, row, self.slot_of(row))
            self._by_row[row] = rec
        return rec


def _vi(v: Any) -> dict | None:
    if v is None:
        return None
    d = asdict(v)
    d.pop("row", None)
    return d


def _tool_error(name: str, exc: Exception) -> dict:
    return {"tool": name, "error": str(exc)}


# ----------------------------------------------------------------------------------------------
# tools
# ----------------------------------------------------------------------------------------------
def lane_query(scene: "Scene | ToolContext", vehicle_id: int) -> dict:
    """Lanes and neighbours of ``vehicle_id``: its lane, state, front/rear vehicles, the adjacent
    lanes (reachable or not, with the nearest leader/follower and their gaps), the conflict lanes,
    the available actions and the intention."""
    ctx = ToolContext.of(scene)
    try:
        row = ctx.row_of(vehicle_id)
    except ValueError as e:
        return _tool_error("lane_query", e)
    rec = ctx.record(row)
    sc = ctx.scene
    target = int(sc.target_lane[row])
    geo = geometry(sc.road)
    return {
        "tool": "lane_query",
        "vehicle_id": rec.vehicle_id,
        "kind": "CAV" if sc.kind[row] == CAV else "HV",
        "slot": rec.slot,
        "role": rec.role,
        "lane": {"id": rec.lane.id, "name": rec.lane.name},
        "changing_to": geo.ids[target] if target != int(sc.lane[row]) else None,
        "x": rec.x,
        "speed": rec.speed,
        "target_speed": rec.target_speed,
        "speed_index": rec.speed_index,
        "target_speeds": [float(s) for s in sc.target_speeds],
        "speed_limit": rec.speed_limit,
        "length": float(sc.length[row]),
        "headway_m": rec.headway,
        "headway_s": round(rec.front.gap / rec.speed, 2) if rec.front is not None and rec.speed > 0 else None,
        "to_merge_start": rec.to_merge_start,
        "to_merge_end": rec.to_merge_end,
        "front": _vi(rec.front),
        "rear": _vi(rec.rear),
        "adjacent": [
            {"side": a.role, "id": a.id, "name": a.name, "reachable": a.reachable,
             "leader": _vi(a.leader), "follower": _vi(a.follower)}
            for a in rec.adjacent
        ],
        "conflict_lanes": [{"id": c.id, "name": c.name} for c in rec.conflict_lanes],
        "available_actions": rec.available_actions,
        "intention": {"desired_lane": rec.intention.desired_lane, "behaviour": rec.intention.behaviour},
    }


def _conflicts_for(ctx: ToolContext, row: int, model: str | None) -> list:
    if model is None or model == ctx.enhancer.cfg.ttcp_model:
        return ctx.record(row).conflicts
    enh = Enhancer(dataclasses.replace(ctx.enhancer.cfg, ttcp_model=model))
    return enh.analyse(ctx.scene, row, ctx.slot_of(row)).conflicts


def conflict_check(scene: "Scene | ToolContext", vehicle_id: int, model: str | None = None) -> dict:
    """Conflicts of ``vehicle_id`` at the merge: per conflicting vehicle the conflict point, the
    distances, TTCPs (``model``: ``"accelerate"`` = CoDrivingLLM's accelerate-at-2-m/s^2-to-the-
    limit, default; ``"constant"`` = d / v), |dTTCP|, the danger level and who goes first."""
    ctx = ToolContext.of(scene)
    if model is not None and model not in ("accelerate", "constant"):
        return {"tool": "conflict_check", "error": f"model must be 'accelerate' or 'constant', got {model!r}"}
    try:
        row = ctx.row_of(vehicle_id)
    except ValueError as e:
        return _tool_error("conflict_check", e)
    conflicts = _conflicts_for(ctx, row, model)
    worst = None
    for c in conflicts:
        worst = worse(worst, c.level)
    items = []
    for c in conflicts:
        d = asdict(c)
        d.pop("row", None)
        d["advice"] = LEVEL_TEXT[c.level]
        items.append(d)
    lo, mid, hi = ctx.enhancer.cfg.level_bounds
    if conflicts:
        summary = "; ".join(
            f"{c.kind} #{c.vehicle_id}: dTTCP {c.dttcp:.1f} s, {LEVEL_TEXT[c.level]}, "
            f"{'you go first' if c.first == 'ego' else 'it goes first'}"
            for c in conflicts
        )
    else:
        summary = "no conflicts"
    return {
        "tool": "conflict_check",
        "vehicle_id": int(ctx.scene.vid[row]),
        "model": model or ctx.enhancer.cfg.ttcp_model,
        "conflicts": items,
        "worst_level": worst or "none",
        "levels": {"safe": f"> {hi:g} s", "careful": f"{mid:g}-{hi:g} s",
                   "no_accelerate": f"{lo:g}-{mid:g} s", "decelerate": f"<= {lo:g} s"},
        "summary": summary,
    }


def conflict_resolution(scene: "Scene | ToolContext", vehicle_id: int) -> dict:
    """Passing order of ``vehicle_id`` and the vehicles it conflicts with (pairs that are not
    "safe"): who goes first, whom the ego yields to, and the action that implies for the ego
    (``"SLOWER"`` when it yields at "must decelerate", ``"IDLE"`` (no acceleration) at "must not
    accelerate", ``None`` when it is free) and for each CAV that yields to it."""
    ctx = ToolContext.of(scene)
    try:
        row = ctx.row_of(vehicle_id)
    except ValueError as e:
        return _tool_error("conflict_resolution", e)
    rec = ctx.record(row)
    sc = ctx.scene
    vid = int(sc.vid[row])
    active = [c for c in rec.conflicts if c.level != "safe"]
    before = sorted((c for c in active if c.first == "other"), key=lambda c: (c.ttcp_other, c.vehicle_id))
    after = sorted((c for c in active if c.first == "ego"), key=lambda c: (c.ttcp_other, c.vehicle_id))
    constraint = None
    for c in before:
        if c.level in ("decelerate", "no_accelerate"):
            constraint = worse(constraint, c.level)
    avail = set(rec.available_actions)
    implied = None
    if constraint == "decelerate":
        implied = "SLOWER" if "SLOWER" in avail else "IDLE"
    elif constraint == "no_accelerate":
        implied = "IDLE"
    pairs = []
    for c in active:
        yielder = c.vehicle_id if c.first == "ego" else vid
        y_action = None
        if c.level == "decelerate":
            y_action = "SLOWER"
        elif c.level == "no_accelerate":
            y_action = "IDLE"
        pairs.append({"other": c.vehicle_id, "other_kind": c.kind, "first": vid if c.first == "ego" else c.vehicle_id,
                      "yielder": yielder, "yielder_action": y_action, "dttcp": c.dttcp, "level": c.level,
                      "rule": c.rule})
    order = [c.vehicle_id for c in before] + [vid] + [c.vehicle_id for c in after]
    return {
        "tool": "conflict_resolution",
        "vehicle_id": vid,
        "order": order,
        "ego_goes_first": not any(c.level in ("decelerate", "no_accelerate") for c in before),
        "yield_to": [c.vehicle_id for c in before],
        "lead_over": [c.vehicle_id for c in after],
        "constraint": constraint or "none",
        "implied_action": implied,
        "pairs": pairs,
    }


def predict_state(scene: "Scene | ToolContext", vehicle_id: int, action: str | int = "IDLE", n_steps: int | None = None) -> dict:
    """Predict ``n_steps`` decision steps ahead (``ldpd.sim.physics.predict``: IDM/MOBIL for HVs)
    with ``action`` for the ego's first step and IDLE for every other CAV (then ``follow_up``
    IDLE); returns the trajectories of the ego and its front/rear/surrounding/conflict vehicles."""
    ctx = ToolContext.of(scene)
    try:
        row = ctx.row_of(vehicle_id)
    except ValueError as e:
        return _tool_error("predict_state", e)
    a = action_index(action) if not isinstance(action, (int, np.integer)) else int(action)
    if a is None or not 0 <= a < len(ACTIONS):
        return {"tool": "predict_state", "error": f"unknown action {action!r}; use one of {list(ACTIONS)}"}
    n = ctx.n_step if n_steps is None else int(n_steps)
    if not 1 <= n <= 50:
        return {"tool": "predict_state", "error": f"n_steps must be in 1..50, got {n}"}
    sc = ctx.scene
    slot = ctx.slot_of(row)
    actions = np.full(len(sc.agent_vehicle), IDLE, dtype=np.int64)
    if slot >= 0:
        if not sc.action_mask[slot, a]:
            return {"tool": "predict_state", "error": f"action {ACTIONS[a]} is not available to vehicle {int(sc.vid[row])}"}
        actions[slot] = a
    key = (tuple(actions.tolist()), n)
    traj = ctx._pred_cache.get(key)
    if traj is None:
        traj = physics.predict(sc, actions, n, follow_up="idle")
        ctx._pred_cache[key] = traj
    rec = ctx.record(row)
    roles: dict[int, str] = {row: "ego"}
    for name, v in (("front", rec.front), ("rear", rec.rear)):
        if v is not None:
            roles.setdefault(v.row, name)
    for v in rec.surrounding:
        roles.setdefault(v.row, f"surrounding_{v.side}")
    for c in rec.conflicts:
        roles.setdefault(c.row, "conflict")
    geo = geometry(sc.road)
    lane_ids = geo.ids
    vehicles = []
    for r, role in roles.items():
        vehicles.append({
            "vehicle_id": int(sc.vid[r]),
            "role": role,
            "x": [round(float(v), 1) for v in traj.x[:, r]],
            "y": [round(float(v), 2) for v in traj.y[:, r]],
            "speed": [round(float(v), 1) for v in traj.speed[:, r]],
            "lane": [lane_ids[int(v)] for v in traj.lane[:, r]],
        })
    # smallest bumper gap between the ego and any vehicle in its chain, over the horizon
    min_gap = None
    present = np.asarray(getattr(traj, "present", np.ones_like(traj.x, dtype=bool)))
    for k in range(1, traj.x.shape[0]):
        if not present[k, row]:
            break
        for r in range(sc.n):
            if r == row or not present[k, r]:
                continue
            if geo.chain[int(traj.lane[k, r])] != geo.chain[int(traj.lane[k, row])]:
                continue
            g = abs(float(traj.x[k, r] - traj.x[k, row])) - 0.5 * float(sc.length[r] + sc.length[row])
            min_gap = g if min_gap is None else min(min_gap, g)
    crashed = np.asarray(traj.crashed)
    ego_crash = np.flatnonzero(crashed[:, row])
    return {
        "tool": "predict_state",
        "vehicle_id": int(sc.vid[row]),
        "action": ACTIONS[a],
        "n_steps": n,
        "t": [round(float(v), 2) for v in traj.t],
        "vehicles": vehicles,
        "collision": bool((crashed[1:] & ~crashed[:1]).any()),
        "ego_collision_step": int(ego_crash[0]) if ego_crash.size else None,
        "min_gap": None if min_gap is None else round(min_gap, 1),
    }


# ----------------------------------------------------------------------------------------------
# registry
# ----------------------------------------------------------------------------------------------
def _schema(name: str, description: str, extra: dict | None = None) -> dict:
    props: dict[str, Any] = {"vehicle_id": {"type": "integer", "description": "the vehicle's id (the # number in the scenario)"}}
    props.update(extra or {})
    return {
        "type": "function",
        "function": {
            "name": name,
            "description": description,
            "parameters": {"type": "object", "properties": props, "required": ["vehicle_id"]},
        },
    }


TOOLS: dict[str, tuple[Callable[..., dict], dict]] = {
    "lane_query": (
        lane_query,
        _schema("lane_query", "Lanes around a vehicle: its lane and state, front/rear vehicles, adjacent lanes "
                "(reachable?) with leader/follower gaps, conflict lanes, available actions."),
    ),
    "predict_state": (
        predict_state,
        _schema("predict_state", "Predict positions and speeds of the vehicle and its neighbours over the next "
                "decision steps if it takes `action` (others cruise); reports a predicted collision.",
                {"action": {"type": "string", "enum": list(ACTIONS), "description": "the ego's action (default IDLE)"},
                 "n_steps": {"type": "integer", "description": "decision steps of 0.2 s (default 5)"}}),
    ),
    "conflict_check": (
        conflict_check,
        _schema("conflict_check", "Merge conflicts of the vehicle: time to the conflict point (TTCP) of both "
                "vehicles, |dTTCP| and its level (>8 s safe, 5-8 careful, 2-5 must not accelerate, <=2 must "
                "decelerate), and who goes first.",
                {"model": {"type": "string", "enum": ["accelerate", "constant"],
                           "description": "TTCP model (default accelerate: 2 m/s^2 up to the 20 m/s limit)"}}),
    ),
    "conflict_resolution": (
        conflict_resolution,
        _schema("conflict_resolution", "Passing order of the vehicle and those it conflicts with: whom it must "
                "yield to and the implied action (slow down / do not accelerate / free)."),
    ),
}


def tool_schemas(names: list[str] | None = None) -> list[dict]:
    """OpenAI ``tools=`` list (all tools, or the named ones in that order)."""
    return [TOOLS[n][1] for n in (names or list(TOOLS))]


def tool_descriptions(names: list[str] | None = None) -> str:
    out = []
    for n in names or list(TOOLS):
        fn = TOOLS[n][1]["function"]
        args = ", ".join(f"{k}: {v.get('type')}" for k, v in fn["parameters"]["properties"].items())
        out.append(f"- {n}({args}): {fn['description']}")
    return "\n".join(out)


def run_tool(name: str, arguments: Any, scene: "Scene | ToolContext") -> dict:
    """Execute one tool call; never raises (bad name/arguments -> ``{"tool", "error"}``)."""
    name = str(name or "").strip()
    if name not in TOOLS:
        return {"tool": name, "error": f"unknown tool {name!r}; tools: {', '.join(TOOLS)}"}
    if isinstance(arguments, str):
        try:
            arguments = json.loads(arguments) if arguments.strip() else {}
        except json.JSONDecodeError:
            m = re.search(r"-?\d+", arguments)
            arguments = {"vehicle_id": int(m.group())} if m else {}
    if not isinstance(arguments, dict):
        return {"tool": name, "error": "arguments must be a JSON object"}
    fn, schema = TOOLS[name]
    allowed = schema["function"]["parameters"]["properties"]
    args = {k: v for k, v in arguments.items() if k in allowed}
    if "vehicle_id" not in args:
        for alias in ("id", "vehicle", "ego", "ego_id", "vid"):
            if alias in arguments:
                args["vehicle_id"] = arguments[alias]
                break
    if "vehicle_id" not in args:
        return {"tool": name, "error": "missing argument vehicle_id"}
    try:
        return fn(scene, **args)
    except Exception as e:  # noqa: BLE001 - a tool failure is an observation, not a crash
        return {"tool": name, "error": f"{type(e).__name__}: {e}"}


# ----------------------------------------------------------------------------------------------
# text protocol
# ----------------------------------------------------------------------------------------------
_SEP = r"[\s_\-]*"
_ACTION_RES: list[tuple[int, re.Pattern]] = [
    (0, re.compile(rf"\b(?:lane{_SEP}left|change{_SEP}(?:lanes?{_SEP})?(?:to{_SEP}(?:the{_SEP})?)?left(?:{_SEP}lane)?|left{_SEP}lane{_SEP}change|merge{_SEP}left|turn{_SEP}left)\b", re.I)),
    (2, re.compile(rf"\b(?:lane{_SEP}right|change{_SEP}(?:lanes?{_SEP})?(?:to{_SEP}(?:the{_SEP})?)?right(?:{_SEP}lane)?|right{_SEP}lane{_SEP}change|turn{_SEP}right)\b", re.I)),
    (1, re.compile(rf"\b(?:idle|cruise|cruising|keep{_SEP}(?:the{_SEP})?(?:current{_SEP})?(?:speed|lane)|maintain{_SEP}(?:the{_SEP})?(?:current{_SEP})?speed|no{_SEP}op)\b", re.I)),
    (3, re.compile(rf"\b(?:faster|speed{_SEP}up|accelerat\w*)\b", re.I)),
    (4, re.compile(rf"\b(?:slower|slow{_SEP}down|decelerat\w*|brake|braking)\b", re.I)),
]
_FINAL_RE = re.compile(r"final[\s_]*answer\s*(?:is)?\s*[:：=\-]*\s*(.*)", re.I)
_ACTION_LINE_RE = re.compile(r"^\s*[*_`>#-]*\s*action\s*[*_`]*\s*[:：]\s*(.*)$", re.I | re.M)
_INPUT_RE = re.compile(r"^\s*[*_`]*\s*action[\s_]*input\s*[*_`]*\s*[:：]\s*(.*)$", re.I | re.M)


def _mentions(text: str) -> list[tuple[int, int]]:
    """(position, action) of every action mention, in text order."""
    out = []
    for a, rx in _ACTION_RES:
        for m in rx.finditer(text):
            out.append((m.start(), a))
    out.sort()
    return out


def action_index(text: Any) -> int | None:
    """The action named at the start of ``text`` (after optional quotes/markup), or a bare digit
    0-4; ``None`` if none. Used for short answers like ``"slow down"`` or ``"**FASTER**."``."""
    if isinstance(text, (int, np.integer)):
        return int(text) if 0 <= int(text) < len(ACTIONS) else None
    s = str(text or "").strip().strip("*`'\"[](){}<>.,;: ")
    if re.fullmatch(r"[0-4]", s):
        return int(s)
    m = _mentions(s)
    return m[0][1] if m else None


@dataclass
class ReactParse:
    """What a model's text says: a final ``action`` (index or ``None``) and/or tool requests."""

    action: int | None = None
    source: str | None = None  # "final_answer" | "action_line" | "mention"
    tool_calls: list[tuple[str, Any]] = field(default_factory=list)
    final_seen: bool = False  # a "Final Answer:" marker was present (even if unparseable)


def _json_after(s: str) -> Any:
    s = s.strip()
    if not s:
        return {}
    start = s.find("{")
    if start < 0:
        m = re.search(r"-?\d+", s)
        return {"vehicle_id": int(m.group())} if m else {}
    depth = 0
    for i in range(start, len(s)):
        if s[i] == "{":
            depth += 1
        elif s[i] == "}":
            depth -= 1
            if depth == 0:
                try:
                    return json.loads(s[start : i + 1])
                except json.JSONDecodeError:
                    return s[start : i + 1]
    return s[start:]


def parse_react(text: str | None, tool_names: tuple[str, ...] | None = None) -> ReactParse:
    """Parse a ReAct-style answer (see the module docstring). Precedence: ``Final Answer:`` >
    tool ``Action:`` lines > ``Action: <action name>`` > unambiguous free-text mention (all mentions
    name one action, or the last line that mentions any names exactly one)."""
    text = text or ""
    names = tool_names or tuple(TOOLS)
    out = ReactParse()
    finals = list(_FINAL_RE.finditer(text))
    if finals:
        out.final_seen = True
        seg = finals[-1].group(1).strip()
        if not seg:  # "Final Answer:\nSLOWER"
            rest = text[finals[-1].end():].strip().splitlines()
            seg = rest[0] if rest else ""
        a = action_index(seg)
        if a is None:
            ms = _mentions(seg.splitlines()[0] if seg else "")
            a = ms[0][1] if ms else None
        out.action, out.source = a, ("final_answer" if a is not None else None)
        return out
    inputs = list(_INPUT_RE.finditer(text))
    for m in _ACTION_LINE_RE.finditer(text):
        body = m.group(1).strip().strip("*`")
        word = re.match(r"[A-Za-z_]+", body)
        name = word.group(0) if word else ""
        if name.lower() in names:
            args = _json_after(body[len(name):])
            if args == {}:
                nxt = [i for i in inputs if i.start() > m.start()]
                if nxt:
                    args = _json_after(nxt[0].group(1))
            out.tool_calls.append((name.lower(), args))
        elif out.action is None:
            a = action_index(body)
            if a is not None:
                out.action, out.source = a, "action_line"
    if out.tool_calls or out.action is not None:
        if out.tool_calls:
            out.action, out.source = None, None
        return out
    ms = _mentions(text)
    if ms and len({a for _, a in ms}) == 1:
        out.action, out.source = ms[0][1], "mention"
        return out
    for line in reversed([ln for ln in text.splitlines() if ln.strip()]):
        lm = _mentions(line)
        if lm:
            if len({a for _, a in lm}) == 1:
                out.action, out.source = lm[0][1], "mention"
            break
    return out


def parse_action(text: str | None) -> int | None:
    """The final action index of a model's text answer, or ``None`` (see :func:`parse_react`)."""
    return parse_react(text).action


