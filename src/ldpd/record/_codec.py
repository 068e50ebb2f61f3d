"""JSON encoding of frames that round-trips numpy arrays exactly (dtype, shape, NaN/inf).

Each JSON message keeps its fields as plain JSON (numbers as lists, so Foxglove's Plot and Raw
Messages panels can read them) and carries a ``_spec`` map with one entry per original field that
says how to rebuild it:

* ``0``: a plain JSON value (str, int, float, bool, None, or a list/dict of those), kept as is;
* ``{"nd": dtype, "shape": [...], "inf": [...], "ninf": [...]}``: a numpy array; NaN is written
  as ``null``, and the flat indices of +inf / -inf are listed (absent when there are none);
* ``{"np": dtype}`` (+ ``"f"``: "nan"|"inf"|"-inf" when not finite): a numpy scalar;
* ``{"f": "nan"|"inf"|"-inf"}``: a non-finite Python float (written as ``null``);
* ``{"d": {key: spec}}``: a dict whose members are not all plain;
* ``{"l": [spec, ...], "tuple": bool}``: a list or tuple whose items are not all plain (walked only
  on the cold path, ``deep=True``: run config, road, meta, metrics, extra frame keys).

orjson (a dependency of tensordict) serialises C-contiguous numeric arrays natively and writes
float32 in its shortest round-tripping form; without it the stdlib ``json`` is used.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

try:  # pragma: no cover - exercised whichever way the environment is
    import orjson as _orjson
except Exception:  # pragma: no cover
    _orjson = None

ACTIONS = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")

_NUMERIC = frozenset("biuf")

if _orjson is not None:
    _OPTS = _orjson.OPT_SERIALIZE_NUMPY | _orjson.OPT_NON_STR_KEYS

    def dumps(obj: Any) -> bytes:
        try:
            return _orjson.dumps(obj, option=_OPTS)
        except TypeError:  # a numpy dtype orjson does not take (float16, ...): go through lists
            return _orjson.dumps(obj, option=_OPTS, default=_to_list)

    loads = _orjson.loads
    NATIVE_NUMPY = True
else:  # pragma: no cover
    def dumps(obj: Any) -> bytes:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()

    loads = json.loads
    NATIVE_NUMPY = False


def _to_list(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


def _nonfinite_name(v: float) -> str:
    if v != v:
        return "nan"
    return "inf" if v > 0 else "-inf"


def _encode_array(a: np.ndarray) -> tuple[Any, dict]:
    spec: dict[str, Any] = {"nd": a.dtype.str, "shape": list(a.shape)}
    kind = a.dtype.kind
    if kind == "f":
        finite = np.isfinite(a)
        if not finite.all():
            flat = a.reshape(-1)
            bad = np.flatnonzero(~finite.reshape(-1))
            vals = flat[bad]
            inf = bad[vals == np.inf]
            ninf = bad[vals == -np.inf]
            if inf.size:
                spec["inf"] = inf.tolist()
            if ninf.size:
                spec["ninf"] = ninf.tolist()
            if not NATIVE_NUMPY:
                obj = a.astype(object)
                obj[~finite] = None
                return obj.tolist(), spec
            # orjson writes null for every non-finite float
    if NATIVE_NUMPY and kind in _NUMERIC and a.flags.c_contiguous and a.dtype.isnative:
        return a, spec
    return a.tolist(), spec


def encode(v: Any, deep: bool = False) -> tuple[Any, Any]:
    """(JSON-able value, spec) for one value; spec 0 means 'plain JSON, keep as is'."""
    if isinstance(v, np.ndarray):
        return _encode_array(v)
    if isinstance(v, np.generic):
        item = v.item()
        spec: dict[str, Any] = {"np": v.dtype.str}
        if isinstance(item, float) and not math.isfinite(item):
            spec["f"] = _nonfinite_name(item)
            item = None
        return item, spec
    if isinstance(v, float):
        if math.isfinite(v):
            return v, 0
        return None, {"f": _nonfinite_name(v)}
    if isinstance(v, dict):
        return encode_dict(v, deep)
    if isinstance(v, (list, tuple)):
        if not deep:
            if isinstance(v, tuple):
                return list(v), {"l": None, "tuple": True}
            return v, 0
        out = []
        specs = []
        plain = True
        for item in v:
            e, s = encode(item, deep)
            out.append(e)
            specs.append(s)
            if s != 0:
                plain = False
        if plain and not isinstance(v, tuple):
            return out, 0
        return out, {"l": None if plain else specs, "tuple": isinstance(v, tuple)}
    return v, 0


def encode_dict(d: dict, deep: bool = False) -> tuple[dict, Any]:
    out: dict[str, Any] = {}
    specs: dict[str, Any] = {}
    plain = True
    for k, v in d.items():
        e, s = encode(v, deep)
        out[k] = e
        specs[k] = s
        if s != 0:
            plain = False
    return out, (0 if plain else {"d": specs})


def pack_fields(d: dict, deep: bool = False) -> tuple[dict, dict]:
    """Encode a dict's fields for a top-level message: (fields, spec with one entry per key)."""
    out: dict[str, Any] = {}
    specs: dict[str, Any] = {}
    for k, v in d.items():
        out[k], specs[k] = encode(v, deep)
    return out, specs


def _decode_array(v: Any, spec: dict) -> np.ndarray:
    a = np.array(v, dtype=np.dtype(spec["nd"]))  # null -> NaN for float dtypes
    a = a.reshape(tuple(spec["shape"]))
    if "inf" in spec or "ninf" in spec:
        flat = a.reshape(-1)
        if "inf" in spec:
            flat[spec["inf"]] = np.inf
        if "ninf" in spec:
            flat[spec["ninf"]] = -np.inf
    return a


def decode(v: Any, spec: Any) -> Any:
    if spec == 0 or spec is None:
        return v
    if "nd" in spec:
        return _decode_array(v, spec)
    if "np" in spec:
        dtype = np.dtype(spec["np"])
        if "f" in spec:
            return dtype.type(float(spec["f"]))
        return dtype.type(v)
    if "f" in spec:
        return float(spec["f"])
    if "d" in spec:
        sub = spec["d"]
        return {k: decode(x, sub.get(k, 0)) for k, x in v.items()}
    if "l" in spec:
        sub = spec["l"]
        items = v if sub is None else [decode(x, s) for x, s in zip(v, sub)]
        return tuple(items) if spec.get("tuple") else list(items)
    return v


def unpack_fields(msg: dict, specs: dict) -> dict:
    return {k: decode(msg.get(k), s) for k, s in specs.items()}


def to_plain(obj: Any) -> Any:
    """A JSON-able copy for cold-path dicts (config, meta, metrics): value + spec pair."""
    return encode(obj, deep=True)
