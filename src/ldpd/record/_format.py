"""Topic names, JSON schemas and file naming shared by the recorder and the reader."""

from __future__ import annotations

import json
import re

FORMAT_VERSION = 1
MAGIC = b"\x89MCAP0\r\n"

# JSON channels (schema encoding "jsonschema", message encoding "json").
T_CONFIG = "/run/config"
T_ROAD = "/road"
T_EP_START = "/episode/start"
T_EP_METRICS = "/episode/metrics"
T_VEHICLES = "/vehicles"
T_AGENTS = "/agents"
T_TEACHER = "/teacher"
T_EXTRA = "/frame/extra"
# Foxglove protobuf channels.
T_SCENE = "/scene"
T_TEACHER_LOG = "/teacher/log"
T_TF = "/tf"

JSON_TOPICS = (T_CONFIG, T_ROAD, T_EP_START, T_EP_METRICS, T_VEHICLES, T_AGENTS, T_TEACHER,
               T_EXTRA)

# Keys the recorder adds to per-step messages; frame dicts must not use them as field names.
RESERVED = frozenset({"episode", "frame", "step", "t", "action_name", "_spec", "_top", "_parts",
                      "_acc"})

META_EPISODE = "ldpd.episode"  # one MCAP Metadata record per recorded episode
META_FILE = "ldpd.file"  # one per finished file: format version and the episode list

PART_SUFFIX = ".mcap.part"
RECOVERED_SUFFIX = ".recovered.mcap"

_NAME_RE = re.compile(r"^(?P<prefix>.*?)_(?P<a>\d+)(?:-(?P<b>\d+))?(?:~\d+)?"
                      r"(?P<ext>\.recovered\.mcap|\.mcap\.part|\.mcap)$")


def episode_range_from_name(name: str) -> tuple[int, int | None] | None:
    """(first, last) episode from a recorder file name; last None when open-ended (.part)."""
    m = _NAME_RE.match(name)
    if not m:
        return None
    a = int(m.group("a"))
    if m.group("b") is not None:
        return a, int(m.group("b"))
    if m.group("ext") == ".mcap":
        return a, a
    return a, None


def _obj(props: dict, title: str, required: list[str] | None = None) -> bytes:
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
              "type": "object", "properties": props}
    if required:
        schema["required"] = required
    return json.dumps(schema, separators=(",", ":")).encode()


_NUM_LIST = {"type": "array", "items": {"type": "number"}}
_INT_LIST = {"type": "array", "items": {"type": "integer"}}
_BOOL_LIST = {"type": "array", "items": {"type": "boolean"}}
_STR_LIST = {"type": "array", "items": {"type": "string"}}
_STEP = {"episode": {"type": "integer"}, "frame": {"type": "integer"},
         "step": {"type": "integer"}, "t": {"type": "number"},
         "_spec": {"type": "object", "description": "dtype/shape of each field (ldpd codec)"}}

JSON_SCHEMAS: dict[str, tuple[str, bytes]] = {
    T_CONFIG: ("ldpd.RunConfig", _obj({"config": {"type": "object"},
                                        "format_version": {"type": "integer"}}, "run config")),
    T_ROAD: ("ldpd.Road", _obj({"road": {"type": "object", "properties": {
        "length": {"type": "number"},
        "lanes": {"type": "array", "items": {"type": "object", "properties": {
            "id": {"type": "string"}, "width": {"type": "number"}, "kind": {"type": "string"},
            "forbidden": {"type": "boolean"},
            "points": {"type": "array", "items": _NUM_LIST}}}}}}}, "road geometry")),
    T_EP_START: ("ldpd.EpisodeStart", _obj({"episode": {"type": "integer"},
                                            "meta": {"type": "object"},
                                            "wall_time": {"type": "number"}}, "episode start")),
    T_EP_METRICS: ("ldpd.EpisodeMetrics", _obj({"episode": {"type": "integer"},
                                                "metrics": {"type": "object"},
                                                "summary": {"type": "object"}},
                                               "episode metrics")),
    T_VEHICLES: ("ldpd.Vehicles", _obj({**_STEP, "id": _INT_LIST, "kind": _INT_LIST,
                                        "x": _NUM_LIST, "y": _NUM_LIST, "heading": _NUM_LIST,
                                        "speed": _NUM_LIST, "length": _NUM_LIST,
                                        "width": _NUM_LIST, "lane": _STR_LIST,
                                        "alive": _BOOL_LIST, "crashed": _BOOL_LIST,
                                        "_parts": _STR_LIST,
                                        "_acc": _NUM_LIST}, "vehicle states")),
    T_AGENTS: ("ldpd.Agents", _obj({**_STEP, "vehicle_id": _INT_LIST,
                                    "observation": {"type": "array"},
                                    "action_mask": {"type": "array"}, "action": _INT_LIST,
                                    "action_name": _STR_LIST, "reward": _NUM_LIST,
                                    "alive": _BOOL_LIST}, "agent slots")),
    T_TEACHER: ("ldpd.Teacher", _obj({**_STEP, "action": _INT_LIST, "action_name": _STR_LIST,
                                      "corrected": _BOOL_LIST, "reasoning": _STR_LIST},
                                     "teacher advice")),
    T_EXTRA: ("ldpd.FrameExtra", _obj({**_STEP, "extra": {"type": "object"}},
                                      "other frame keys")),
}
