"""The simulation frame in C (``cframe.c``) for numpy states: same bits as the array code.

:func:`frame` steps a :class:`~ldpd.sim.physics.SimState` one frame in place, as
``_act_inplace`` then ``_step_inplace`` do, and :func:`apply_actions` applies the CAVs'
meta-actions, when the compiled frame is available; each returns False otherwise and the caller
runs the array code (inside ``with array_code():`` too, to check one against the other). The
library is built by :mod:`ldpd.native` (the system's compiler, first use or ``make install``).
No compiler, a failed build or ``LDPD_SIM_KERNEL=numpy`` keep the array code (one log line
says why). Torch states (``env.device=cuda``) always take the array code.

Why: at the shapes the platform runs (8 envs in training, the Safety Checker's rollouts) a
frame of the array code is ~450 numpy calls on arrays of ~100 rows, i.e. call overhead.
"""

from __future__ import annotations

import contextlib
import ctypes
import sys
from pathlib import Path

import numpy as np

from ldpd import native
from ldpd.vocab import FASTER, LANE_LEFT, LANE_RIGHT, SLOWER

SOURCE = Path(__file__).with_name("cframe.c")
kernel = native.kernel  # LDPD_SIM_KERNEL

_P = ctypes.c_void_p
_I = ctypes.c_int64
_D = ctypes.c_double


class _Frame(ctypes.Structure):
    _fields_ = ([(n, _I) for n in ("B", "N", "Mo", "L")] + [("dt", _D), ("c", _P)]
                + [(n, _P) for n in ("x0", "y0", "len", "wid", "amp", "puls", "phase",
                                     "speed_limit", "sine", "forbidden", "road", "lid", "road_n",
                                     "side_left", "side_right", "graph_order", "next_off",
                                     "road_off", "next_lanes", "road_lane")]
                + [("max_lanes", _I), ("has_sine", _I)]
                + [(n, _P) for n in ("obj_x", "obj_y", "obj_h", "obj_l", "obj_w")]
                + [(n, _P) for n in ("x", "y", "heading", "speed", "target_speed", "timer",
                                     "impact", "steering", "acceleration", "length", "width",
                                     "kind", "lane", "target_lane", "crashed", "present",
                                     "has_impact")])


# The state arrays the frame writes, and target_speed / present (read here, written in place
# by the meta-actions and the exits), live as views of three buffers (floats, ints, bools), made
# anew each frame: arrays that other code still holds (a recorded trajectory, a state copied
# before) keep their values, as with the array code, whose frame makes new arrays; and the copy
# is three memcpys while the views are intact (nothing rebound them since the last frame).
_F64 = ("x", "y", "heading", "speed", "timer", "steering", "acceleration", "target_speed")
_I64 = ("lane", "target_lane")
_BOOL = ("crashed", "has_impact", "present")
_CONST = (("length", np.float64), ("width", np.float64), ("kind", np.int8))  # not written

class _StateCache:
    """What the C frame keeps on a state between frames: its buffers, its struct, pointers to
    the arrays it only reads. Not a field: ``SimState.copy()`` starts without it."""

    __slots__ = ("buf", "ident", "fr", "const", "bound")

    def __init__(self):
        self.buf = self.ident = self.fr = self.bound = None
        self.const = {}


def _cache(st) -> _StateCache:
    c = st.__dict__.get("_cframe")
    if c is None:
        c = st._cframe = _StateCache()
    return c


_off = 0  # > 0 inside array_code(): the array code runs (to check one against the other)


@contextlib.contextmanager
def array_code():
    """Run the array code inside the block, as with ``LDPD_SIM_KERNEL=numpy``."""
    global _off
    _off += 1
    try:
        yield
    finally:
        _off -= 1


def build(dest_dir: Path | None = None) -> Path:
    """Compile ``cframe.c`` (if its library is not there yet); returns the library's path."""
    return native.build(SOURCE, dest_dir)


def _setup(lib) -> None:
    lib.ldpd_frame.argtypes = [ctypes.POINTER(_Frame), _I]
    lib.ldpd_frame.restype = ctypes.c_int
    lib.ldpd_apply_actions.argtypes = [ctypes.POINTER(_Frame)] + [_P] * 2 + [_I, _P, _I] \
        + [_P] * 2
    lib.ldpd_apply_actions.restype = None
    if lib.ldpd_frame_abi() != ctypes.sizeof(_Frame):
        raise RuntimeError("cframe.c and cframe.py disagree on the Frame layout")


def load():
    """The compiled library, or None (the reason logged once)."""
    return native.load(SOURCE, "the C simulation frame", _setup)


def _ptr(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def _static(st):
    """The lane table's, HV parameters' and obstacles' arrays for the frame (cached on the
    lane table per (hv, obstacles) key)."""
    from . import physics as P

    if P.HV != 1:  # cframe.c reads kind == 1 as an HV
        raise RuntimeError(f"cframe.c assumes HV == 1 (ldpd.envs.scene.HV is {P.HV})")
    lt, hp = st.lanes, st.hv
    key = (hp, float(st.dt), *(tuple(np.asarray(getattr(st, n), dtype=float).tolist())
                               for n in ("obj_x", "obj_y", "obj_heading", "obj_length",
                                         "obj_width")))
    cache = lt.__dict__.setdefault("_cframe", {})
    got = cache.get(key)
    if got is not None:
        return got
    consts = np.array([P.TAU_PURSUIT, P.KP_A, P.KP_HEADING, P.KP_LATERAL, P.MAX_STEERING_ANGLE,
                       P.MAX_SPEED, P.MIN_SPEED, P.LANE_VEHICLE_LENGTH, P.NEIGHBOUR_MARGIN,
                       P.NOT_ZERO_EPS, np.pi, 2 * np.pi, np.pi / 4, hp.ACC_MAX,
                       hp.COMFORT_ACC_MAX, hp.DISTANCE_WANTED, hp.TIME_WANTED, hp.DELTA,
                       hp.POLITENESS, hp.LANE_CHANGE_MIN_ACC_GAIN,
                       hp.LANE_CHANGE_MAX_BRAKING_IMPOSED, hp.LANE_CHANGE_DELAY,
                       P._two_sqrt_ab(hp)], dtype=np.float64)
    next_off, road_off, lanes = [0], [0], []
    for roads in lt.next_roads:
        for r in roads:
            lanes += [int(v) for v in r]
            road_off.append(len(lanes))
        next_off.append(len(road_off) - 1)
    i64 = lambda v: np.ascontiguousarray(v, dtype=np.int64)  # noqa: E731
    f64 = lambda v: np.ascontiguousarray(v, dtype=np.float64)  # noqa: E731
    keep = {"c": consts,
            **{n: f64(getattr(lt, a)) for n, a in (("x0", "x0"), ("y0", "y0"), ("len", "length"),
                                                   ("wid", "width"), ("amp", "amp"),
                                                   ("puls", "puls"), ("phase", "phase"),
                                                   ("speed_limit", "speed_limit"))},
            "sine": np.ascontiguousarray(lt.sine, dtype=np.uint8),
            "forbidden": np.ascontiguousarray(lt.forbidden, dtype=np.uint8),
            **{n: i64(getattr(lt, n)) for n in ("road", "lid", "road_n", "side_left",
                                                "side_right", "graph_order")},
            "next_off": i64(next_off), "road_off": i64(road_off),
            "next_lanes": i64(lanes if lanes else [0]), "road_lane": i64(lt.road_lane),
            "obj_x": f64(st.obj_x), "obj_y": f64(st.obj_y), "obj_h": f64(st.obj_heading),
            "obj_l": f64(st.obj_length), "obj_w": f64(st.obj_width)}
    fr = _Frame()
    fr.L, fr.Mo, fr.dt, fr.has_sine = lt.n, st.obj_x.shape[0], float(st.dt), int(lt.has_sine)
    fr.max_lanes = int(np.asarray(lt.road_lane).shape[1])
    for name, arr in keep.items():
        setattr(fr, name, _ptr(arr))
    got = cache[key] = (fr, keep)  # keep: the arrays the pointers point into
    return got


def _buffers(st):
    """The buffers the frame writes: the state's own while only it holds them (written in
    place), else fresh ones holding its arrays, the state rebound to views of them."""
    n = st.n
    cache = _cache(st)
    old = cache.buf
    if old is not None and all(getattr(st, f).base is old[0] for f in _F64 + ("impact",)) \
            and all(getattr(st, f).base is old[1] for f in _I64) \
            and all(getattr(st, f).base is old[2] for f in _BOOL):
        if _exclusive(st, old):
            return old  # nobody else can see the arrays change: the frame writes in place
        d, i, b = (a.copy() for a in old)
    else:
        d = np.empty(len(_F64) * n + 2 * n)
        i = np.empty(len(_I64) * n, dtype=np.int64)
        b = np.empty(len(_BOOL) * n, dtype=np.bool_)
        for k, f in enumerate(_F64):
            d[k * n:(k + 1) * n] = getattr(st, f)
        d[len(_F64) * n:] = np.asarray(getattr(st, "impact"), dtype=np.float64).reshape(-1)
        for k, f in enumerate(_I64):
            i[k * n:(k + 1) * n] = getattr(st, f)
        for k, f in enumerate(_BOOL):
            b[k * n:(k + 1) * n] = getattr(st, f)
    for k, f in enumerate(_F64):
        setattr(st, f, d[k * n:(k + 1) * n])
    st.impact = d[len(_F64) * n:].reshape(n, 2)
    for k, f in enumerate(_I64):
        setattr(st, f, i[k * n:(k + 1) * n])
    for k, f in enumerate(_BOOL):
        setattr(st, f, b[k * n:(k + 1) * n])
    cache.buf = (d, i, b)
    return d, i, b


# References to a buffer when only the state holds it: the cache's tuple, the state's views
# (impact among the floats), the local name in _exclusive and getrefcount's argument; to each
# view: the state's attribute and the argument.
_OWN = (1 + len(_F64) + 1 + 2, 1 + len(_I64) + 2, 1 + len(_BOOL) + 2)


def _exclusive(st, bufs) -> bool:
    """Whether no one but the state holds its arrays or a view of their buffers (then writing
    in place is what making new arrays would look like to every other piece of code)."""
    d_, i_, b_ = bufs
    if (sys.getrefcount(d_), sys.getrefcount(i_), sys.getrefcount(b_)) != _OWN:
        return False
    d = st.__dict__
    for f in _ALL:
        if sys.getrefcount(d[f]) != 2:
            return False
    return True


_ALL = _F64 + ("impact",) + _I64 + _BOOL


def _const(st, name: str, dtype) -> int:
    """Pointer to a state array the frame only reads (cached while the state holds it)."""
    a = getattr(st, name)
    const = _cache(st).const
    got = const.get(name)
    if got is not None and got[0] is a:
        return got[2]
    c = np.ascontiguousarray(a, dtype=dtype)
    const[name] = (a, c, _ptr(c))
    return const[name][2]


def _frame_struct(st) -> "_Frame":
    """The state's frame struct: the static tables' pointers, filled once per state (kept while
    its lanes, HV parameters and obstacles are the ones it was made for)."""
    cache = _cache(st)
    ident = (st.lanes, st.hv, st.obj_x, st.obj_y, st.obj_heading, st.obj_length, st.obj_width)
    if cache.fr is not None and all(a is b for a, b in zip(cache.ident, ident)):
        return cache.fr
    proto, _ = _static(st)
    cache.ident, cache.fr, cache.bound = ident, _Frame.from_buffer_copy(proto), None
    return cache.fr


def _bind(st, fr) -> None:
    """Point the struct at the buffers of :func:`_buffers` (unchanged when written in place)."""
    n = st.n
    cache = _cache(st)
    held = cache.buf
    d, i, b = _buffers(st)
    if cache.buf is held and cache.bound == id(d):  # in place: the struct points there already
        fr.length = _const(st, "length", np.float64)
        fr.width = _const(st, "width", np.float64)
        fr.kind = _const(st, "kind", np.int8)
        return
    cache.bound = id(d)  # not d itself: a reference would count against _exclusive
    fr.B = st.nb
    fr.N = n // st.nb
    pd, pi, pb = _ptr(d), _ptr(i), _ptr(b)
    k = 8 * n
    fr.x = pd
    fr.y = pd + k
    fr.heading = pd + 2 * k
    fr.speed = pd + 3 * k
    fr.timer = pd + 4 * k
    fr.steering = pd + 5 * k
    fr.acceleration = pd + 6 * k
    fr.target_speed = pd + 7 * k
    fr.impact = pd + 8 * k
    fr.lane = pi
    fr.target_lane = pi + k
    fr.crashed = pb
    fr.has_impact = pb + n
    fr.present = pb + 2 * n
    fr.length = _const(st, "length", np.float64)
    fr.width = _const(st, "width", np.float64)
    fr.kind = _const(st, "kind", np.int8)


def apply_actions(st, rows: np.ndarray, acts: np.ndarray) -> bool:
    """The alive agents' meta-actions (vehicle ``rows``, actions ``acts``, both int64) in
    place; False if the C frame is not available (nothing done)."""
    lib = load()
    if lib is None or _off:
        return False
    fr = _frame_struct(st)
    _bind(st, fr)
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    acts = np.ascontiguousarray(acts, dtype=np.int64)
    ts = _const(st, "target_speeds", np.float64)
    si = st.speed_index
    if not (si.dtype == np.int64 and si.flags.c_contiguous):
        si = st.speed_index = np.ascontiguousarray(si, dtype=np.int64)
    lib.ldpd_apply_actions(ctypes.byref(fr), _ptr(rows), _ptr(acts), rows.shape[0], ts,
                           st.target_speeds.shape[0], _ptr(si), _ptr(_CODES))
    return True


_CODES = np.array([FASTER, SLOWER, LANE_LEFT, LANE_RIGHT], dtype=np.int64)  # cframe.c's order


def frame(st, dt: float, n: int = 1) -> bool:
    """``n`` frames of ``st`` (a numpy SimState) in place; False if the C frame is not
    available (nothing done). ``st.t`` is the caller's."""
    lib = load()
    if lib is None or _off:
        return False
    fr = _frame_struct(st)
    fr.dt = dt
    _bind(st, fr)
    if lib.ldpd_frame(ctypes.byref(fr), n) != 0:
        raise MemoryError("the C simulation frame could not allocate its tables")
    return True
