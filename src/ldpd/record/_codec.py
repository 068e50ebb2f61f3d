"""JSON encoding of frames that round-trips numpy arrays exactly (dtype, shape, NaN/inf).

Each JSON message keeps its fields as plain JSON (numbers as lists, so Foxglove's Plot and Raw
Messages panels can read them) and carries a ``_spec`` map with one entry per original field that
says how to rebuild it:

* ``0``: a plain JSON value (str, int, float, bool, None, or a list/dict of those), kept as is;
* ``{"nd": dtype, "shape": [...], "inf": [...], "ninf": [...]}``: a numpy array; the flat indices
  of +inf / -inf are listed (absent when there are none), NaN is ``null``;
* ``{"np": dtype}`` (+ ``"f"``: "nan"|"inf"|"-inf" when not finite): a numpy scalar;
* ``{"f": "nan"|"inf"|"-inf"}``: a non-finite Python float;
* ``{"d": {key: spec}}``: a dict whose members are not all plain (one spec per key, in order);
* ``{"l": [spec, ...], "tuple": bool}``: a list or tuple whose items are not all plain (walked only
  on the cold path, ``deep=True``: run config, road, meta, metrics, extra frame keys).

**Non-finite values live in the spec, never in a field** (format version 2). A field or dict
member whose value holds a non-finite float (JSON has none: it would be ``null``) is left out
of the message and its spec carries the value instead: under ``"v"`` (with ``null`` for each
NaN/inf, e.g. ``{"nd": "<f8", "shape": [3], "inf": [2], "v": [1.5, null, null]}``), or, for a
lone float, implied by ``"f"``. So a number field of a message is always a finite number, which
is what the channel's JSON schema says (``ldpd.record._format``), and a Plot shows a gap where a
value was not finite. Lists are positional: a list holding a non-finite float moves whole.
Format version 1 wrote the ``null`` in place; :func:`decode` reads both (no ``"v"``: the value
is where the field is).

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


# Every encoder below returns (value, spec, finite): ``value`` is the JSON of format 1 (``null``
# for a non-finite float), ``finite`` False when ``value`` holds such a ``null`` somewhere that
# was not moved into a spec yet. Dicts move their non-finite members into the spec (_lift).

def _encode_array(a: np.ndarray) -> tuple[Any, dict, bool]:
    spec: dict[str, Any] = {"nd": a.dtype.str, "shape": list(a.shape)}
    kind = a.dtype.kind
    finite = True
    if kind == "f":
        ok = np.isfinite(a)
        if not ok.all():
            finite = False
            flat = a.reshape(-1)
            bad = np.flatnonzero(~ok.reshape(-1))
            vals = flat[bad]
            inf = bad[vals == np.inf]
            ninf = bad[vals == -np.inf]
            if inf.size:
                spec["inf"] = inf.tolist()
            if ninf.size:
                spec["ninf"] = ninf.tolist()
            if not NATIVE_NUMPY:
                obj = a.astype(object)
                obj[~ok] = None
                return obj.tolist(), spec, False
            # orjson writes null for every non-finite float
    if NATIVE_NUMPY and kind in _NUMERIC and a.flags.c_contiguous and a.dtype.isnative:
        return a, spec, finite
    return a.tolist(), spec, finite


def _encode(v: Any, deep: bool) -> tuple[Any, Any, bool]:
    if isinstance(v, np.ndarray):
        return _encode_array(v)
    if isinstance(v, np.generic):
        item = v.item()
        spec: dict[str, Any] = {"np": v.dtype.str}
        if isinstance(item, float) and not math.isfinite(item):
            spec["f"] = _nonfinite_name(item)
            return None, spec, False
        return item, spec, True
    if isinstance(v, float):
        if math.isfinite(v):
            return v, 0, True
        return None, {"f": _nonfinite_name(v)}, False
    if isinstance(v, dict):
        out, spec = encode_dict(v, deep)
        return out, spec, True
    if isinstance(v, (list, tuple)):
        if not deep:  # per-step lists are plain JSON by contract (docs/record.md): not walked
            if isinstance(v, tuple):
                return list(v), {"l": None, "tuple": True}, True
            return v, 0, True
        out = []
        specs = []
        plain = True
        finite = True
        for item in v:
            e, s, f = _encode(item, deep)
            out.append(e)
            specs.append(s)
            plain = plain and s == 0
            finite = finite and f
        if plain and not isinstance(v, tuple):
            return out, 0, True
        return out, {"l": None if plain else specs, "tuple": isinstance(v, tuple)}, finite
    return v, 0, True


def _lift(value: Any, spec: dict) -> dict:
    """The spec of a value that holds a non-finite float, carrying the value itself."""
    if "f" in spec:  # a lone float: the spec says it all
        return spec
    out = dict(spec)
    out["v"] = value
    return out


def encode(v: Any, deep: bool = False) -> tuple[Any, Any]:
    """(JSON-able value, spec) for one value; spec 0 means 'plain JSON, keep as is'.

    A value that holds a non-finite float comes back as ``(None, spec)`` with the value in the
    spec: a caller that keeps the field in a message should leave it out there (see
    :func:`pack_fields`)."""
    e, s, finite = _encode(v, deep)
    if not finite:
        return None, _lift(e, s)
    return e, s


def encode_dict(d: dict, deep: bool = False) -> tuple[dict, Any]:
    """(dict without its non-finite members, spec); the spec holds every key, in order."""
    out, specs = pack_fields(d, deep)
    return out, (0 if all(s == 0 for s in specs.values()) else {"d": specs})


def pack_fields(d: dict, deep: bool = False) -> tuple[dict, dict]:
    """Encode a dict's fields for a top-level message: (fields, spec with one entry per key).

    A field that holds a non-finite float is not among the fields: its spec carries it."""
    out: dict[str, Any] = {}
    specs: dict[str, Any] = {}
    for k, v in d.items():
        e, s, finite = _encode(v, deep)
        if finite:
            out[k] = e
        else:
            s = _lift(e, s)
        specs[k] = s
    return out, specs


def plain_json(obj: Any) -> Any:
    """A JSON-able copy, non-finite floats as ``null`` in place (for the ``ldpd.episode``
    metadata summaries, which no schema describes and readers take as they are)."""
    return _encode(obj, True)[0]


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
    if "v" in spec:  # format 2: the value was moved into its spec (it holds NaN/inf)
        v = spec["v"]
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
        v = v if isinstance(v, dict) else {}
        # the spec lists every key in the original order; members moved into it are not in v
        out = {k: decode(v.get(k), s) for k, s in sub.items()}
        for k, x in v.items():
            if k not in out:
                out[k] = x
        return out
    if "l" in spec:
        sub = spec["l"]
        items = v if sub is None else [decode(x, s) for x, s in zip(v, sub)]
        return tuple(items) if spec.get("tuple") else list(items)
    return v


def unpack_fields(msg: dict, specs: dict) -> dict:
    return {k: decode(msg.get(k), s) for k, s in specs.items()}


def to_plain(obj: Any) -> tuple[Any, Any]:
    """(JSON-able value, spec) for cold-path values (config, road, meta, metrics), walked deeply;
    non-finite members are moved into the spec as in :func:`encode_dict`."""
    return encode(obj, deep=True)
