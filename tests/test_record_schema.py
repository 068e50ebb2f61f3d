"""The JSON schemas of the recorder's channels, checked against what it really writes.

* every message of real recordings (evaluation episodes of the highway env, training episodes
  of both backends, an episode cut mid-way, a killed run's ``.mcap.part`` and its recovered
  file) is valid against the schema of its channel, NaN/±inf in arrays and metrics included;
* every schema is one Foxglove can turn into message paths (the rules of its parseJsonSchema);
* files of format version 1 (NaN/inf written as ``null`` in place) still read back exactly.

Validation uses ``jsonschema`` when it is installed, else :func:`validate`, a small validator of
the subset the schemas use (type, properties, required, items, enum, additionalProperties),
which is itself checked here.
"""

from __future__ import annotations

import base64
import json
import lzma
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from ldpd.record import RecordError, RunRecorder, list_episodes, load_episode, recover
from ldpd.record import _codec, recorder as recorder_mod
from ldpd.record._format import (JSON_SCHEMAS, JSON_TOPICS, META_FILE, METRICS_PROPERTIES,
                                 T_AGENTS, T_EP_METRICS, T_EXTRA, T_TEACHER, T_VEHICLES)
from ldpd.record.reader import _Tolerant

try:
    import jsonschema
except ImportError:  # pragma: no cover - the small validator below does the work then
    jsonschema = None

NAN, INF = float("nan"), float("inf")


# ----------------------------------------------------------------------------- validators
def _is_type(x, t: str) -> bool:
    if t == "null":
        return x is None
    if t == "boolean":
        return isinstance(x, bool)
    if t == "integer":  # JSON Schema: 1.0 is an integer too
        return (isinstance(x, int) and not isinstance(x, bool)) or (
            isinstance(x, float) and x.is_integer())
    if t == "number":
        return isinstance(x, (int, float)) and not isinstance(x, bool)
    if t == "string":
        return isinstance(x, str)
    if t == "array":
        return isinstance(x, list)
    if t == "object":
        return isinstance(x, dict)
    raise ValueError(f"unknown JSON type {t!r}")


def validate(x, schema: dict, where: str = "$") -> list[str]:
    """Errors of ``x`` against ``schema`` for the keywords the recorder's schemas use."""
    errors: list[str] = []
    t = schema.get("type")
    if t is not None:
        types = t if isinstance(t, list) else [t]
        if not any(_is_type(x, tt) for tt in types):
            return [f"{where}: {x!r:.60} is not of type {t}"]
    if "enum" in schema and x not in schema["enum"]:
        errors.append(f"{where}: {x!r} not in {schema['enum']}")
    if isinstance(x, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            if key not in x:
                errors.append(f"{where}: {key!r} is required")
        extra = schema.get("additionalProperties", True)
        for key, val in x.items():
            if key in props:
                errors += validate(val, props[key], f"{where}.{key}")
            elif extra is False:
                errors.append(f"{where}: additional property {key!r}")
            elif isinstance(extra, dict):
                errors += validate(val, extra, f"{where}.{key}")
    if isinstance(x, list) and isinstance(schema.get("items"), dict):
        for i, item in enumerate(x):
            errors += validate(item, schema["items"], f"{where}[{i}]")
    return errors


def schema_errors(x, schema: dict) -> list[str]:
    if jsonschema is not None:
        cls = jsonschema.validators.validator_for(schema)
        return [f"{'.'.join(map(str, e.absolute_path))}: {e.message}"
                for e in cls(schema).iter_errors(x)]
    return validate(x, schema)  # pragma: no cover


_VALIDATOR_CASES = [
    ({"type": "number"}, 1.5, True), ({"type": "number"}, None, False),
    ({"type": "number"}, True, False), ({"type": "integer"}, 3, True),
    ({"type": "integer"}, 3.0, True), ({"type": "integer"}, 3.5, False),
    ({"type": ["number", "null"]}, None, True), ({"type": "string"}, 1, False),
    ({"type": "array", "items": {"type": "number"}}, [1, 2.5], True),
    ({"type": "array", "items": {"type": "number"}}, [1, None], False),
    ({"type": "array", "items": {"type": "boolean"}}, [True, 0], False),
    ({"type": "object", "properties": {"a": {"type": "integer"}}, "required": ["a"]},
     {"a": 1, "b": None}, True),
    ({"type": "object", "properties": {"a": {"type": "integer"}}, "required": ["a"]},
     {"b": 1}, False),
    ({"type": "object", "properties": {"a": {"type": "integer"}},
      "additionalProperties": False}, {"a": 1, "b": 2}, False),
    ({"type": "object", "properties": {"o": {"type": "object", "properties": {
        "x": {"type": "array", "items": {"type": "string"}}}}}}, {"o": {"x": ["a", 1]}}, False),
    ({"type": "string", "enum": ["a", "b"]}, "c", False), ({"type": "object"}, [], False),
]


@pytest.mark.parametrize("schema, instance, ok", _VALIDATOR_CASES)
def test_small_validator(schema, instance, ok):
    assert (validate(instance, schema) == []) is ok
    if jsonschema is not None:  # ... and it agrees with jsonschema
        cls = jsonschema.validators.validator_for(schema)
        assert cls(schema).is_valid(instance) is ok


def foxglove_problems(schema: dict, where: str = "") -> list[str]:
    """Why Foxglove's parseJsonSchema (packages/mcap-support, the strictest of its versions)
    would reject a channel's schema: every object needs "type": "object" and "properties";
    every field one type name, or a oneOf of numeric consts; every array "items" whose type is
    boolean, string, number, integer or object (no nested arrays, no type lists)."""
    if schema.get("type") != "object":
        return [f"{where or '<root>'}: expected type object, got {schema.get('type')!r}"]
    if not isinstance(schema.get("properties"), dict):
        return [f"{where or '<root>'}: object without properties"]
    out = []
    for name, field in schema["properties"].items():
        path = f"{where}.{name}" if where else name
        if isinstance(field.get("oneOf"), list):
            if not all(isinstance(alt.get("const"), (int, float)) for alt in field["oneOf"]):
                out.append(f"{path}: oneOf alternatives must be numeric consts")
            continue
        t = field.get("type")
        if t in ("boolean", "number", "integer"):
            continue
        if t == "string":
            if field.get("contentEncoding") not in (None, "base64"):
                out.append(f"{path}: contentEncoding {field['contentEncoding']!r}")
        elif t == "object":
            out += foxglove_problems(field, path)
        elif t == "array":
            items = field.get("items")
            if not isinstance(items, dict):
                out.append(f"{path}: array without items")
            elif items.get("type") == "object":
                out += foxglove_problems(items, path)
            elif items.get("type") not in ("boolean", "string", "number", "integer"):
                out.append(f"{path}: unsupported array item type {items.get('type')!r}")
        else:
            out.append(f"{path}: unsupported type {t!r}")
    return out


def test_foxglove_rules_catch_what_foxglove_rejects():
    assert foxglove_problems({"type": "object", "properties": {"a": {"type": "array"}}})
    assert foxglove_problems({"type": "object", "properties": {
        "a": {"type": ["number", "null"]}}})
    assert foxglove_problems({"type": "object", "properties": {
        "a": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}}})
    assert foxglove_problems({"type": "object", "properties": {"m": {"type": "object"}}})
    assert not foxglove_problems({"type": "object", "properties": {
        "m": {"type": "object", "properties": {}},
        "l": {"type": "array", "items": {"type": "object", "properties": {
            "k": {"type": "integer"}}}}}})


def test_schemas_are_valid_and_foxglove_readable():
    assert set(JSON_SCHEMAS) == set(JSON_TOPICS)
    for topic, (name, data) in JSON_SCHEMAS.items():
        schema = json.loads(data)
        if jsonschema is not None:
            jsonschema.validators.validator_for(schema).check_schema(schema)
        assert foxglove_problems(schema) == [], (topic, name)


def test_metrics_schema_lists_the_platform_metrics():
    props = json.loads(JSON_SCHEMAS[T_EP_METRICS][1])["properties"]["metrics"]
    assert props.get("additionalProperties", True) is not False
    want = {"reward": "number", "success": "boolean", "collision": "boolean",
            "avg_speed": "number", "avg_pet": "number", "n_cav": "integer", "n_hv": "integer",
            "steps": "integer", "all_exited": "boolean", "seed": "integer"}
    for key, t in want.items():
        assert props["properties"][key]["type"] == t, key
    assert props["properties"]["pet"] == {"type": "array", "items": {"type": "number"}}


# ----------------------------------------------------------------------------- real recordings
def validate_file(path: Path, old: bool = False) -> dict[str, int]:
    """Validate every JSON message of an MCAP file (finished or cut) against the schema of its
    channel (the one this ldpd registers: ``old`` files registered others); returns the number
    of messages per topic."""
    from mcap.records import Channel, Message, Schema

    schemas: dict[int, dict] = {}
    channels: dict[int, tuple[str, dict | None]] = {}
    counts: dict[str, int] = {}
    errors: list[str] = []
    for rec in _Tolerant(path).records():
        if isinstance(rec, Schema):
            if rec.encoding == "jsonschema":
                schemas[rec.id] = json.loads(rec.data)
        elif isinstance(rec, Channel):
            channels[rec.id] = (rec.topic, schemas.get(rec.schema_id)
                                if rec.message_encoding == "json" else None)
        elif isinstance(rec, Message):
            topic, schema = channels[rec.channel_id]
            counts[topic] = counts.get(topic, 0) + 1
            if schema is None:
                continue
            if old:
                schema = json.loads(JSON_SCHEMAS[topic][1])
            else:
                assert schema == json.loads(JSON_SCHEMAS[topic][1]), topic
            for e in schema_errors(_codec.loads(rec.data), schema):
                errors.append(f"{path.name} {topic} #{counts[topic]}: {e}")
    assert errors == [], "\n".join(errors[:20])
    return counts


class Spiked:
    """A RunRecorder in front of a real env's episodes that adds NaN/±inf where the platform
    could have them (arrays, a reward, the metrics), a teacher's advice and extra frame keys;
    ``cut`` copies the open .part file in the middle of the last episode, then stops there."""

    def __init__(self, rec: RunRecorder, spike: set[int], cut_dir: Path | None = None,
                 cut_episode: int | None = None) -> None:
        self.rec, self.spike, self.cut_dir, self.cut_episode = rec, spike, cut_dir, cut_episode
        self.episode = None
        self.i = 0
        self.cut = None

    def start_episode(self, episode, meta):
        self.episode, self.i = episode, 0
        meta = dict(meta, score=NAN) if episode in self.spike else meta
        return self.rec.start_episode(episode, meta)

    def log_step(self, frame):
        i, self.i = self.i, self.i + 1
        if self.episode == self.cut_episode and self.cut is not None:
            return  # killed here
        if self.episode in self.spike:
            v, a = dict(frame["vehicles"]), dict(frame["agents"])
            if i == 1:
                v["speed"] = v["speed"].copy()
                v["speed"][0] = np.inf
                v["x"] = v["x"].copy()
                v["x"][-1] = np.nan
                a["observation"] = a["observation"].copy()
                a["observation"][0, 0, :3] = [-np.inf, np.nan, np.inf]
            if i == 2:
                a["reward"] = a["reward"].copy()
                a["reward"][0] = np.nan  # the running reward is NaN from here on
            frame = dict(frame, vehicles=v, agents=a)
            if i % 2 == 0:
                n = len(a["vehicle_id"])
                frame["teacher"] = {"action": np.full(n, 3, dtype=np.int64),
                                    "corrected": np.arange(n) == 0,
                                    "reasoning": ["merge after the truck"] + [""] * (n - 1)}
            if i == 3:
                frame["info"] = {"gap": np.float32("nan"), "pair": (1.0, -INF), "ok": True}
        self.rec.log_step(frame)
        if self.episode == self.cut_episode and i == 6:
            part = self.rec._file.part
            self.cut = self.cut_dir / part.name
            shutil.copy(part, self.cut)

    def end_episode(self, metrics):
        if self.episode == self.cut_episode:
            return None
        if self.episode in self.spike:
            metrics = dict(metrics, reward=NAN, pet=list(metrics["pet"]) + [INF],
                           avg_speed=-INF)
        return self.rec.end_episode(metrics)


def _act_idle(td, _env):
    td.set(("agents", "action"), torch.ones_like(td.get(("agents", "alive")), dtype=torch.int64))
    return td


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Real recordings: evaluation episodes (highway env, scenario 2 hard, 10 steps each) with
    NaN/inf added to some, one left in progress and its .part copied; training episodes of the
    highway and batched backends recorded by the env's RecordTransform."""
    from ldpd.environment import make_env
    from ldpd.evaluation import run_episodes

    tmp = tmp_path_factory.mktemp("schema")
    eval_dir, cut_dir = tmp / "eval", tmp / "cut"
    cut_dir.mkdir()
    env = make_env(2, "hard", seed=0, duration=2.0)
    rec = RunRecorder(eval_dir, episodes_per_file=2, chunk_size=4096)
    rec.start_run({"scenario": 2, "inf_value": INF}, env.env.spec_road.to_dict())
    spiked = Spiked(rec, spike={1, 2, 3}, cut_dir=cut_dir, cut_episode=3)
    metrics = run_episodes(env, _act_idle, [7, 8, 9, 10], recorder=spiked,
                           meta={"train_episode": 200})
    rec.close()  # episode 3 still in progress: kept as incomplete
    env.close()
    train = {}
    for backend in ("highway", "batched"):
        run = tmp / f"train_{backend}"
        tenv = make_env(1, "easy", num_envs=2, seed=0, duration=2.0, parallel=False,
                        backend=backend,
                        record={"run_dir": str(run), "train_every": 1, "config": {"a": 1}})
        tenv.rollout(25, break_when_any_done=False)
        tenv.close()
        train[backend] = run
    return {"eval": eval_dir, "cut": spiked.cut, "metrics": metrics, "train": train,
            "tmp": tmp}


def test_every_message_matches_its_channel_schema(recordings):
    files = sorted((recordings["eval"] / "mcap").iterdir())
    assert [f.name for f in files] == ["ep_000000-000001.mcap", "ep_000002-000003.mcap"]
    assert math.isnan(recordings["metrics"][0]["avg_pet"])  # no PET pair: NaN from the env
    seen: dict[str, int] = {}
    for f in files:
        for topic, n in validate_file(f).items():
            seen[topic] = seen.get(topic, 0) + n
    assert set(JSON_TOPICS) <= set(seen), set(JSON_TOPICS) - set(seen)
    assert seen[T_EP_METRICS] == 3 and seen[T_TEACHER] > 0 and seen[T_EXTRA] == 3
    # a killed run's .part, cut mid-episode, and what recover makes of it
    cut = recordings["cut"]
    assert cut is not None and cut.name == "ep_000002.mcap.part"
    assert validate_file(cut)[T_VEHICLES] > 10
    fixed = recover(cut, recordings["tmp"] / "fixed.mcap")
    assert fixed["incomplete"] == 1
    validate_file(Path(fixed["path"]))
    for backend, run in recordings["train"].items():
        tfiles = sorted((run / "mcap").iterdir())
        assert len(tfiles) >= 4, (backend, tfiles)
        for f in tfiles:
            counts = validate_file(f)
            assert counts.get(T_VEHICLES, 0) > 0 and counts.get(T_AGENTS, 0) > 0


def test_training_metrics_are_declared(recordings):
    """Every metric the platform ends an episode with has a declared type in the schema."""
    for backend, run in recordings["train"].items():
        infos = [i for i in list_episodes(run) if i.complete]
        assert infos, backend
        got = load_episode(run / "mcap" / Path(infos[0].file).name, infos[0].episode)["metrics"]
        assert set(got) <= set(METRICS_PROPERTIES), (backend, set(got) - set(METRICS_PROPERTIES))
        assert {"phase", "worker", "train_episode"} <= set(infos[0].meta)
    assert set(recordings["metrics"][0]) <= set(METRICS_PROPERTIES)


def test_spiked_values_read_back_exactly(recordings):
    ep = load_episode(recordings["eval"], 1)
    assert math.isnan(ep["meta"]["score"]) and ep["meta"]["train_episode"] == 200
    f1, f2, f3 = ep["frames"][1], ep["frames"][2], ep["frames"][3]
    assert f1["vehicles"]["speed"][0] == np.inf and np.isnan(f1["vehicles"]["x"][-1])
    assert f1["vehicles"]["x"].dtype == np.float64 and f1["vehicles"]["x"].ndim == 1
    obs = f1["agents"]["observation"]
    assert obs.dtype == np.float32 and obs.shape == (8, 5, 7)
    assert obs[0, 0, 0] == -np.inf and np.isnan(obs[0, 0, 1]) and obs[0, 0, 2] == np.inf
    assert np.isnan(f2["agents"]["reward"][0])
    assert np.isnan(f3["info"]["gap"]) and f3["info"]["gap"].dtype == np.float32
    assert f3["info"]["pair"] == (1.0, -INF) and f3["info"]["ok"] is True
    m = ep["metrics"]
    assert math.isnan(m["reward"]) and m["avg_speed"] == -INF and m["pet"][-1] == INF
    assert math.isnan(m["avg_pet"]) and list(m) == list(recordings["metrics"][1])
    assert ep["info"].reward is None  # not finite: None, as in format 1
    cut = {i.episode: i for i in list_episodes(recordings["cut"])}
    assert cut[3].outcome == "incomplete" and cut[3].reward is None and cut[3].steps > 0


def test_edge_cases_match_their_schemas(tmp_path):
    """No road, plain extra keys (their _spec is 0), numpy step/t, an episode with no frame, a
    NaN reward in the metrics, no metrics at all; and an empty .part (killed before anything
    reached the disk), which recovers to a file with no episode."""
    v = {"id": np.arange(2), "x": np.zeros(2), "y": np.zeros(2)}
    with RunRecorder(tmp_path, scene=False) as rec:
        rec.start_run({}, None)
        rec.start_episode(0)
        for i in range(3):
            rec.log_step({"step": np.int64(i), "t": np.float32(0.2 * i), "vehicles": v,
                          "note": {"a": 1, "b": [1, "x"]}})
        rec.end_episode(None)
        rec.start_episode(1, {"phase": "eval", "seed": 3})
        rec.end_episode({"reward": NAN, "steps": 0})
    for f in sorted((tmp_path / "mcap").iterdir()):
        validate_file(f)
    ep = load_episode(tmp_path, 0)
    assert ep["road"] == {} and ep["frames"][2]["note"] == {"a": 1, "b": [1, "x"]}
    assert ep["frames"][2]["t"] == np.float32(0.4) and ep["frames"][2]["step"].dtype == np.int64
    assert math.isnan(load_episode(tmp_path, 1)["metrics"]["reward"])
    empty = tmp_path / "train0_1000000.mcap.part"
    empty.write_bytes(b"")
    assert list_episodes(empty) == []
    res = recover(empty)
    assert res["episodes"] == 0 and list_episodes(res["path"]) == []


# ----------------------------------------------------------------------------- the codec
def test_nonfinite_values_move_into_the_spec():
    fields, spec = _codec.pack_fields({"a": np.array([1.0, np.nan, np.inf]), "b": np.arange(3),
                                       "c": [1.5, 2.5]})
    assert list(fields) == ["b", "c"] and spec["b"] == {"nd": "<i8", "shape": [3]}
    assert json.loads(_codec.dumps(spec["a"])) == {"nd": "<f8", "shape": [3], "inf": [2],
                                                  "v": [1.0, None, None]}
    out = _codec.unpack_fields(_codec.loads(_codec.dumps(fields)),
                               _codec.loads(_codec.dumps(spec)))
    assert list(out) == ["a", "b", "c"] and out["a"][2] == np.inf and np.isnan(out["a"][1])
    d = {"x": 1.0, "nan": NAN, "pet": [1.0, INF], "sub": {"k": -INF, "j": 2}, "t": (1, 2.0)}
    value, spec = _codec.to_plain(d)
    assert value == {"x": 1.0, "sub": {"j": 2}, "t": [1, 2.0]}  # no null left anywhere
    back = _codec.decode(_codec.loads(_codec.dumps(value)), _codec.loads(_codec.dumps(spec)))
    assert list(back) == list(d) and list(back["sub"]) == ["k", "j"]
    assert math.isnan(back["nan"]) and back["pet"] == [1.0, INF] and back["sub"]["k"] == -INF
    assert back["t"] == (1, 2.0)
    # format 1: the null in place, no "v": still decoded
    assert _codec.decode({"x": None}, {"d": {"x": {"f": "nan"}}})["x"] != 0
    a = _codec.decode([1.0, None, None], {"nd": "<f4", "shape": [3], "ninf": [2]})
    assert a.dtype == np.float32 and np.isnan(a[1]) and a[2] == -np.inf


# ----------------------------------------------------------------------------- format 1
def v1_content():
    """What the embedded format-1 file holds (written by the recorder of format version 1:
    ``RunRecorder(run, episodes_per_file=3, scene=False, compression=None)``, episodes 0 and 1
    ended, episode 2 left in progress by ``close()``)."""
    config = {"scenario": 1, "inf_value": INF, "nan": NAN, "pair": (1.0, -INF)}
    road = {"length": 100.0, "lanes": [{"id": "a-b-0", "points": [[0.0, 0.0], [100.0, 0.0]],
                                        "width": 4.0, "kind": "straight", "forbidden": False}]}
    episodes = []
    for e, steps, complete in ((0, 3, True), (1, 2, True), (2, 2, False)):
        frames = []
        for s in range(steps):
            x = np.array([10.0 + s, 20.0 + 2 * s, 30.0])
            speed = np.array([20.0, 21.5, 22.0], dtype=np.float32)
            obs = (np.arange(12, dtype=np.float32).reshape(2, 2, 3) + s) / 4
            reward = np.array([0.5 * s - e, 1.0])
            if e == 0 and s == 1:
                x[1] = np.nan
                speed[2] = np.inf
                obs[0, 0, 0], obs[0, 1, 2], obs[1, 0, 1] = np.inf, -np.inf, np.nan
            if e == 0 and s == 2:
                reward[0] = np.nan  # the running reward of the episode becomes NaN
            frame = {
                "step": s, "t": 0.2 * s,
                "vehicles": {"id": np.array([3, 4, 5], dtype=np.int64),
                             "kind": np.array([0, 0, 1], dtype=np.int8), "x": x,
                             "y": np.array([0.0, 0.0, 4.0]), "speed": speed,
                             "lane": ["a-b-0", "a-b-0", "b-c-1"],
                             "alive": np.ones(3, bool), "crashed": np.zeros(3, bool)},
                "agents": {"vehicle_id": np.array([3, 4], dtype=np.int64), "observation": obs,
                           "action_mask": np.array([[True] * 5, [False, True, True, True, False]]),
                           "action": np.array([1, 3], dtype=np.int64), "reward": reward,
                           "alive": np.ones(2, bool)},
            }
            if s == 0:
                frame["teacher"] = {"action": np.array([3, 1], dtype=np.int64),
                                    "corrected": np.array([True, False]),
                                    "reasoning": ["gap ahead", ""]}
            if e == 0 and s == 2:
                frame["info"] = {"gap": np.float32("nan"), "who": (1, 2), "m": -INF}
            frames.append(frame)
        metrics = None
        if complete:
            metrics = {"reward": NAN if e == 0 else 2.5, "success": True, "collision": False,
                       "avg_speed": 21.0, "avg_pet": NAN, "pet": [1.5, INF] if e == 0 else [],
                       "n_cav": 2, "n_hv": 1, "steps": steps, "seed": 10 + e}
        meta = {"seed": 10 + e, "phase": "eval", "scenario": 1, "density": "easy",
                "n_cav": 2, "n_hv": 1, "x": NAN}
        episodes.append((e, meta, frames, metrics))
    return config, road, episodes


# ep_000000-000002.mcap as format version 1 wrote it: lzma, then base85.
V1_FILE = """
{Wp48S^xk9=GL@E0stWa8~^|S5YJf5;8tu3aa{mJlSE_`%`Je=M%LIUs$I2q?i_(T<+6^4J#thaG~2p?$>ngdy7jOQO_3}`;
d~S$_ud7Gr{{J=T2-h293oq2#E%uQa~1!n=Lgfbvt|jz53x}M1j>i<`FxQnE!j%~8{}-DA7_Jmv_&;*x<)PYik0fYdXlaG&N
<rYQ)DXSH>S@N!i(0hyGsPsJNGira&ZeslV5jy8EcQCI~cDPGUo@t-V@fa=k^5q%ln17Hyc^F4J#(2l0q4+Sfty=DCOXz{(0
>X&|b2Me|>p2(k6;-Jag-B2Grf^JhwVX#yQg3sHZB8_I52|;`HMfs|TA>>&XBBzLfw(J6kxjhA;bE>9-4*WuSB>D&T}pecxl
&u51X#=#w}F@H#N$g1+-4z}8o~t*>Vf3ilZbzRZOdzs2J~vwTzAK6DQUB23Zo-M#)Y+40y}jI6<(uf!4nE%vu5oMqS<NSpP^
=KBkW^(b8hEK<lu>ulPSJ?5suEpQXrhfCPyb&87lR`SYc+)YV4)d6Pbxkoa~>YxjYDPI>&ZgzZ{2o+*g%pAY($;p4JT7O&gR
W1*P=Km<T!abWVtib523>;o@OzJOY6=R6ymh|et0EQUukn`LU94a)uZLnUlu9PI|iq}4TUgr;Y!Jas>gUH(o4ll-*8Qfuc#B
wg)5!n7~kdE!;5H8dkw#?@2@1|^se(r#r>6PmuW=vo5@)489?I^;-F1JFBUww2!RCwof{ADEr6&91~hzxze5;98;kR)Z;<>N
0E;@al#0Wvq1Ci7yMTXO(2XzkiQ20z5M&7L|T2h)5afUvYUdB)IV`fmk=Nxah)x&GmPLuN^9pV(=K<->J<G|E!Z8GZF(cEwq
5uY}ff14x`n`AmQIN2#5Hw%dc0$m2-e3x6#Les#B)bx`^b&7(zoJeXfiq?mU|+Y>6%+zm4g>a*L+?+z)tz=0AAH=HG>sOqeX
rZ&q6G;z5xi(<k?xIb{urRVzp!z99UAt`Y!J068``u3D#h4tb7bRLfqZ|z_$R<LJ3;e*rtNq{w+b#<s$*l2^Xd?l^T1AiVWI
SxzljovCYkH=W?gB#x)F5TDWRRuOK!YhCIAK)b^dP;B@H&Zg4WeSqjn1P+st_3?Y?s(#keJe#>kshxpD{ttk&Ej-0COoYrM<
(7@1btQ@OA?TiZ)m1@`b#HM*5f)$SU!#$`^%<3VMUDHh8vWmk)5r;ZkJ0iUHE_<uUXzG_DE3O9+q99@t_37o+HKP_LWqv1-)
uQql;fQ9}>`-LB5CDyZEV<Rb*Zi`4nJqA@_iQ7RI079_c4g!*H!sp7li2aNaxyF*^l%0*JzJhkxvizR=wcS5y6NS*CBm6J~!
2Zd(2UnTAH&jo2*h{OR?xx-%}#XIZoO74h!jGub>}ft3>E?U@J(vA2Sfa?5|ukow_Kk}>Y8EsE@1H=XR{mx*<xk|t1Rku6~n
tvHo~h7Kq7Tv!-fw!szjf5)C{artk3xG0FI@&0I(Jlts_6SLZtWzp7~s#H{vhGCXx5((OwrYDRBR$=kqz(gKm3R=QRBnUw6>
Kn;j59^G`c1A@M{z!>91m&boyNJ86Ky%J3+8Dwfen-cNUeF$HPbsH0FExmhmZqT+_Rh7X`8yod)W>obYN_ow)Hw4lW+9TYvZ
aw+$iY!_V>0Ws(HOI3k60nw9&UuH_6<c4VhS3-onD?qK!Qhj@Uyk{y%(J+3N`$e^%Xez5BOsxcTfKeWGgf$fWMpP|6AyHi=(
=}AcA(5KTEX9K=~-vbrys_4r9e=*%=?-W)DF{rR1OS9M8UQXTLcd>3qb4=#Iy<X4+ZB$_NS#^0s1-HFE!mfE{4x!sI0W<J60
wJ*v3x;Lgx}OL(YBkB9uE{-yK}-0RBQTa0~<3YNE!|Id3kZB7t4aIX~YFiZh(G(;h}ybqz#gTiE6g_a&0Y%c&$Ll5?4u)<xX
Bhvzq7<85ccb`k6*zcr;+pqt07jY4qc&1Q+#bJcly6WTEhhxU1mvK14(u68Ybhe{iALVrFB>u*mpw5_7SM{`R4=?8)=ll=kD
JhXTxJNGvVt`UBU~MAC*a2gI>%y)g$I=)M-1aI@RdQzVtVTdLpwI;UL;0<IZ3prsI02TB6*>8vS%JIqy>Y>ek3b#kq&B=AWE
&<eTBC_7=%T3pPN<YWuf8?-Mst9*(PP3K-_t?-hmACK<jf8+&1%Gi|2aK$2<81~*vN~+5>4vt`jRS%()jbXH3$pX2QbTUA!Z
g7X@6pL`ukS+l$ay2s@bn9??0qKtarI6cu@RudnuM#6ynk~7dvOH$(1G4no7Y^9Z_?@e+%h0G&K+j8Tj%W`a^YDb`k;*oNsa
iJpeQ62FZ@Q4}da<d@hqz!DZOE9C?zok`-dERh#|)Gu`0lTU^|1(Uf-cZn)2yLYbR@tZK0*rF;}X!L~12K^K==w=n5fKq)eu
*kJ4aFQ@AsQ);z=3bIw>f`&cY&K=BAN+aB<XdQP1H*0*hk2LLvbdMXsH_{w+Xj!3ky|e+V>n0Fqxl~-!NObAC8%<`N_AK5UA
F{uIYuE{%x9N4&U>8b@AK4H0^^UlgPK5b7?8u8p`;&j&U2U@O)w@SoU5A3OhRi;;VnOZf1f^D4-&nUv8!inyKh^Wob)vD2KZ
x^bO8UQzWouJ<c$&nnFf*ehp`U^O@ouu85qy0XV4|y}twV&%#oly14u27^8yim2Vkm=+$1HBbU9mr62ne&j;&ni<p1F-DCuR
Y7evmpb`>-vHIS~WIMlBoo=F!QAY`c_S4w$&cCn&i2iv8S)lPUei9VZu`(QTnag~zpf_II*=<)o1*$YP|gw3QePBZT3yHmL!
7W-n1$zRO*^{=pZZHh@E^>6s}4x{jz_22`8cC_C`Kl2&;!#mOI{>Ez6uPc7>)!EnnLwy5b+ty^0Jqe-SW#^qJjECMuwB%7v}
foeJ%Lf!G5|6{qg=FtqcgE@z=P$vFFcVuMPem#&CRx-NykHnmQ@<!Y%CD4nUUkjMSFaRtO^Ia?E>K$dK>T5K`O)p<jXB@?53
h1EBzx<P%@?0V!R2-aUXAf*_RRUzmd|Bs5MyUGh&EJOi!YhA;&oacV<ZDrT(+{Pd%NGrJO-6G+!IKJ8pK}T#yAgXcUP5q?f(
!3&ib8C>+1F9GVq&0fs2kP!7L1<3u1rB4dOIlHnb!>k#;i#eC&#_f1v3cW6j4_75!RT8>+#1&o33|sT!E=ULT4*7`?bZYIm7
Y-6y?+cMUI{5v?I43xzEUW897*4?k>u!<1E|hc3!nN<?VfdX)Slt-q2kGM9#BIVX&%)u|*2)&<+T{vfTN84U0NV!MUbp<>2d
DllVKE-4#>Uz`6gos=Lo=2=*Kj4Ty={F=)WAF&CJYfpV19-!eD}!G`Rc2)o%D5*71@mtJ%`*R(eMl)&h(OSt2n%y^|9ntg-v
G5A~#G@?T&7tz%7t{%L)00000$F_JB?c!kH00E5^?W_R+iN_ZtvBYQl0ssI200dcD
"""


def same(a, b, where="value"):
    """Exact equality: types, dtypes, shapes, key order, NaN equal to NaN."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, where
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), f"{where}: {list(b)} != {list(a)}"
        for k in a:
            same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), f"{where}: {b!r} != {a!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}[{i}]")
    elif isinstance(a, (float, np.floating)) and math.isnan(a):
        assert type(a) is type(b) and math.isnan(b), where
    else:
        assert type(a) is type(b) and a == b, f"{where}: {b!r} != {a!r}"


def _v1_file(tmp_path: Path) -> Path:
    path = tmp_path / "mcap" / "ep_000000-000002.mcap"
    path.parent.mkdir(parents=True)
    path.write_bytes(lzma.decompress(base64.b85decode("".join(V1_FILE.split()))))
    return path


def test_format1_file_reads_back_exactly(tmp_path):
    path = _v1_file(tmp_path)
    config, road, episodes = v1_content()
    infos = list_episodes(tmp_path)
    assert [(i.episode, i.steps, i.outcome, i.reward) for i in infos] == [
        (0, 3, "success", None), (1, 2, "success", 2.5), (2, 2, "incomplete", -1.5)]
    for e, meta, frames, metrics in episodes:
        ep = load_episode(tmp_path, e)
        same(config, ep["config"], "config")
        same(road, ep["road"], "road")
        same(meta, ep["meta"], "meta")
        same(metrics, ep["metrics"], "metrics")
        assert len(ep["frames"]) == len(frames)
        for i, (want, got) in enumerate(zip(frames, ep["frames"])):
            same(want, got, f"ep{e}.frame{i}")
    # its messages hold null in number fields: what the schemas of format 2 rule out
    with pytest.raises(AssertionError, match="is not of type|None is not"):
        validate_file(path, old=True)
    # cut in the middle (as a killed run leaves it): the stream reader, then recover
    part = tmp_path / "cut" / "ep_000000.mcap.part"
    part.parent.mkdir()
    part.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.6)])
    cut = list_episodes(part)
    assert cut and cut[0].episode == 0 and cut[0].complete
    same(episodes[0][2], load_episode(part, 0)["frames"], "cut.ep0")
    res = recover(part)
    from mcap.reader import make_reader

    with open(res["path"], "rb") as fh:
        meta = [m for m in make_reader(fh).iter_metadata() if m.name == META_FILE]
    assert meta[0].metadata["format_version"] == "1"  # copied messages keep their format
    same(episodes[0][2], load_episode(res["path"], 0)["frames"], "recovered.ep0")


def test_newer_format_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setattr(recorder_mod, "FORMAT_VERSION", 99)
    with RunRecorder(tmp_path, scene=False) as rec:
        rec.start_run({}, None)
        rec.start_episode(0, {"phase": "eval"})
        rec.log_step({"step": 0, "t": 0.0, "vehicles": {"id": np.arange(2), "x": np.zeros(2),
                                                         "y": np.zeros(2)}})
        rec.end_episode({"reward": 1.0})
        rec.start_episode(1, {"phase": "eval"})  # left open: a .part
        rec.log_step({"step": 0, "t": 0.0, "vehicles": {"id": np.arange(2), "x": np.zeros(2),
                                                         "y": np.zeros(2)}})
        rec._file.writer.flush()  # its chunk (with /run/config) reaches the file
        rec._file.fh.flush()
        shutil.copy(rec._file.part, tmp_path / "copy.mcap.part")
    done = tmp_path / "mcap" / "ep_000000.mcap"
    for call in (lambda: list_episodes(done), lambda: load_episode(done, 0)):
        with pytest.raises(RecordError, match=r"ep_000000.mcap.*format version 99.*reads "
                                              r"versions 1, 2") as ex:
            call()
        assert "\n" not in str(ex.value)
    with pytest.raises(RecordError, match=r"copy.mcap.part: recording format version 99"):
        list_episodes(tmp_path / "copy.mcap.part")
    with pytest.raises(RecordError, match="format version 99"):
        recover(tmp_path / "copy.mcap.part")
    assert not (tmp_path / "copy.recovered.mcap").exists()
