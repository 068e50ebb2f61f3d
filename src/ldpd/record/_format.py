"""Topic names, JSON schemas and file naming shared by the recorder and the reader."""

from __future__ import annotations

import json
import re

FORMAT_VERSION = 2  # 2: non-finite values in the spec, not in place (see _codec)
READABLE_VERSIONS = (1, 2)  # what the reader reads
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


# JSON schemas (draft 2020-12) of the JSON channels. Two rules hold for all of them:
#
# * they are true of every message the recorder writes: a field declared "number" is always a
#   finite number, because a value holding NaN/inf is moved into the field's `_spec` entry
#   (ldpd.record._codec, format version 2), and a member that can be absent is not "required";
# * they stay inside the subset of JSON Schema that Foxglove turns into message paths (its
#   parseJsonSchema): one type name per field, "properties" on every object, "items" with a
#   scalar or object type on every array. A field that subset cannot describe (a nested array
#   such as an observation [A, K, F] or a lane's points, a nullable value, a spec that may be 0)
#   is left undeclared: JSON Schema lets it be anything, Foxglove shows it in Raw Messages.
#
# Objects allow additional properties (frames carry any extra field, metrics any extra key).

def _o(props: dict, description: str | None = None) -> dict:
    out: dict = {"type": "object", "properties": props, "additionalProperties": True}
    if description:
        out["description"] = description
    return out


def _a(item: dict) -> dict:
    return {"type": "array", "items": item}


def _schema(props: dict, title: str, description: str, required: list[str]) -> bytes:
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
              "description": description, **_o(props), "required": required}
    return json.dumps(schema, separators=(",", ":")).encode()


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_NUM_LIST = _a(_NUM)
_INT_LIST = _a(_INT)
_BOOL_LIST = _a(_BOOL)
_STR_LIST = _a(_STR)
_SPEC = _o({}, "how to rebuild each field: dtype, shape, non-finite values (ldpd.record codec)")
_STEP = {"episode": _INT, "frame": _INT, "step": _INT, "t": _NUM, "_spec": _SPEC}
_STEP_REQUIRED = ["episode", "frame", "step", "t"]
_NOTE = ("Fields with a NaN/inf are carried in _spec (value under 'v'), not in place; nested "
         "arrays are not declared.")

# The metrics the platform ends an episode with: ldpd.envs.metrics.EpisodeStats.metrics (the
# highway env's info["episode"]), the batched backend's episode_end(b) (same names and types),
# plus "seed" (ldpd.evaluation.run_episodes) and the two counts the recorder's summary reads.
METRICS_PROPERTIES = {
    "reward": _NUM, "success": _BOOL, "collision": _BOOL, "avg_speed": _NUM, "avg_pet": _NUM,
    "pet": _NUM_LIST, "n_cav": _INT, "n_hv": _INT, "steps": _INT, "all_exited": _BOOL,
    "seed": _INT, "collisions": _INT, "teacher_corrections": _INT,
}
# What the platform's loops put in an episode's meta (evaluation and the training recorder).
META_PROPERTIES = {
    "seed": _INT, "phase": _STR, "scenario": _INT, "density": _STR, "n_cav": _INT,
    "n_hv": _INT, "train_episode": _INT, "worker": _INT,
}
SUMMARY_PROPERTIES = {
    "episode": _INT, "steps": _INT, "last_step": _INT, "reward": _NUM,
    "outcome": {"type": "string", "enum": ["success", "collision", "timeout", "incomplete"]},
    "collisions": _INT, "teacher_corrections": _INT, "t_start_ns": _INT, "t_end_ns": _INT,
    "meta": _o({}),
}

JSON_SCHEMAS: dict[str, tuple[str, bytes]] = {
    T_CONFIG: ("ldpd.RunConfig", _schema(
        {"config": _o({}, "the run's config"), "format_version": _INT},
        "run config", "The run's config as given to start_run; _spec rebuilds it.",
        ["config", "format_version"])),
    T_ROAD: ("ldpd.Road", _schema({"road": _o({
        "scenario": _INT, "length": _NUM, "merge_lane": _STR, "conflict_lane": _STR,
        "merge_zone": _NUM_LIST,
        "lanes": _a(_o({"id": _STR, "width": _NUM, "kind": _STR, "forbidden": _BOOL},
                       "a lane; points: its centre line [[x, y], ...] (m)"))})},
        "road geometry", "The road dict as given (absent when there is none).", [])),
    T_EP_START: ("ldpd.EpisodeStart", _schema(
        {"episode": _INT, "meta": _o(META_PROPERTIES), "wall_time": _NUM},
        "episode start", "An episode's start: its meta as given. " + _NOTE,
        ["episode", "meta", "wall_time"])),
    T_EP_METRICS: ("ldpd.EpisodeMetrics", _schema(
        {"episode": _INT, "metrics": _o(METRICS_PROPERTIES, "as given to end_episode"),
         "summary": _o(SUMMARY_PROPERTIES, "what list_episodes reports (reward, last_step: "
                                           "absent when not finite / no frame)")},
        "episode metrics", "An episode's end. " + _NOTE, ["episode", "metrics", "summary"])),
    T_VEHICLES: ("ldpd.Vehicles", _schema({
        **_STEP, "id": _INT_LIST, "kind": _INT_LIST, "x": _NUM_LIST, "y": _NUM_LIST,
        "heading": _NUM_LIST, "speed": _NUM_LIST, "length": _NUM_LIST, "width": _NUM_LIST,
        "lane": _STR_LIST, "alive": _BOOL_LIST, "crashed": _BOOL_LIST,
        "_top": _o({}, "specs of step and t when not plain, of _acc when not finite"),
        "_parts": _STR_LIST,
        "_acc": {**_NUM_LIST, "description": "running reward, crashed vehicles, corrections"}},
        "vehicle states", "A frame's vehicles; written last, it commits the frame. " + _NOTE,
        [*_STEP_REQUIRED, "_spec", "_parts"])),
    T_AGENTS: ("ldpd.Agents", _schema({
        **_STEP, "vehicle_id": _INT_LIST, "action": _INT_LIST, "action_name": _STR_LIST,
        "reward": _NUM_LIST, "alive": _BOOL_LIST},
        "agent slots", "A frame's agent slots (observation [A, K, F] and action_mask [A, 5] "
                       "are nested arrays). " + _NOTE, [*_STEP_REQUIRED, "_spec"])),
    T_TEACHER: ("ldpd.Teacher", _schema({
        **_STEP, "action": _INT_LIST, "action_name": _STR_LIST, "corrected": _BOOL_LIST,
        "reasoning": _STR_LIST},
        "teacher advice", "The teacher's advice on a step where it was active. " + _NOTE,
        [*_STEP_REQUIRED, "_spec"])),
    T_EXTRA: ("ldpd.FrameExtra", _schema({
        "episode": _INT, "frame": _INT, "step": _INT, "t": _NUM, "extra": _o({})},
        "other frame keys", "A frame's other top-level keys under extra (_spec: 0 when all "
                            "are plain JSON). " + _NOTE, ["episode", "frame", "step", "t",
                                                          "extra"])),
}
