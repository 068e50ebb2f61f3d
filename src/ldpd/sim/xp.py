"""Array namespace shim: the physics runs on numpy arrays or torch tensors with the same code.

``ns(a)`` returns the namespace of an array: the ``numpy`` module itself for a numpy array (so the
numpy path pays nothing: ``xp.where`` *is* ``np.where``), or a :class:`TorchNS` bound to the
tensor's device and float dtype, with numpy's names and argument conventions (``axis=``, python
scalars mixed with arrays, numpy dtypes) for the subset of functions the physics uses.

The few operations numpy spells differently from torch (copy, flip, scatter-max, int casts) are
module-level helpers here that take either kind of array.
"""

from __future__ import annotations

import functools
import sys

import numpy as np

# torch is bound on first sight of a tensor, never imported here: a tensor exists only once
# something has imported torch, and the numpy path (config checks, the CLI's errors) then starts
# in a fraction of a second instead of paying torch's import.
torch = None


def is_torch(a) -> bool:
    global torch
    if torch is None:
        torch = sys.modules.get("torch")
        if torch is None:
            return False
    return isinstance(a, torch.Tensor)


def ns(a):
    """The array namespace of ``a`` (numpy arrays and scalars -> numpy)."""
    if is_torch(a):
        return torch_ns(a.device, a.dtype if a.is_floating_point() else torch.float64)
    return np


@functools.lru_cache(maxsize=16)
def torch_ns(device, float_dtype=None) -> "TorchNS":
    global torch
    import torch as t

    torch = t
    return TorchNS(torch.device(device), float_dtype or torch.float64)


class TorchNS:
    """numpy-named wrappers over torch, bound to one device and one float dtype."""

    pi = np.pi
    inf = np.inf
    newaxis = None

    def __init__(self, device, float_dtype):
        self.device = device
        self.float = float_dtype
        self.int64 = torch.int64
        self.int8 = torch.int8
        self.bool_ = torch.bool
        # torch's own elementwise functions under numpy's names (round: half to even, as numpy)
        for name in ("abs", "sqrt", "sin", "cos", "tan", "arctan", "arcsin", "exp", "log", "isnan",
                     "isinf", "round", "hypot"):
            setattr(self, name, getattr(torch, name))

    # ---- dtypes and construction
    def dt(self, dtype):
        if dtype is None or dtype is float or dtype is np.float64 or dtype is np.float32:
            return self.float
        if dtype is bool or dtype is np.bool_:
            return torch.bool
        if dtype is int or dtype is np.int64:
            return torch.int64
        if dtype is np.int8:
            return torch.int8
        if isinstance(dtype, torch.dtype):
            return dtype
        raise TypeError(f"unsupported dtype {dtype!r}")

    def t(self, a, dtype=None):
        """``a`` as a tensor of this namespace (no copy when it already is one)."""
        if isinstance(a, torch.Tensor):
            return a if dtype is None else a.to(self.dt(dtype))
        if isinstance(a, (list, tuple)):
            a = np.asarray(a)
        if dtype is None:
            if isinstance(a, (bool, np.bool_)) or (isinstance(a, np.ndarray) and a.dtype == bool):
                dtype = bool
            elif isinstance(a, (int, np.integer)) or (isinstance(a, np.ndarray)
                                                      and np.issubdtype(a.dtype, np.integer)):
                dtype = np.int64
        return torch.as_tensor(a, dtype=self.dt(dtype), device=self.device)

    asarray = t

    def array(self, a, dtype=None):
        return self.t(a, dtype).clone()

    def zeros(self, shape, dtype=None):
        return torch.zeros(shape, dtype=self.dt(dtype), device=self.device)

    def ones(self, shape, dtype=None):
        return torch.ones(shape, dtype=self.dt(dtype), device=self.device)

    def empty(self, shape, dtype=None):
        return torch.empty(shape, dtype=self.dt(dtype), device=self.device)

    def full(self, shape, value, dtype=None):
        if dtype is None:
            dtype = (bool if isinstance(value, bool) else
                     np.int64 if isinstance(value, (int, np.integer)) else None)
        if isinstance(value, torch.Tensor):
            value = value.item()
        return torch.full(tuple(shape) if not isinstance(shape, int) else (shape,), value,
                          dtype=self.dt(dtype), device=self.device)

    def arange(self, *args, dtype=np.int64):
        return torch.arange(*args, dtype=self.dt(dtype), device=self.device)

    def shape(self, a):
        return tuple(a.shape)

    # ---- element-wise
    def where(self, c, a, b):
        if not isinstance(a, torch.Tensor) and not isinstance(b, torch.Tensor):
            a = self.t(a)
        return torch.where(c, a, b)

    def _pair(self, a, b):
        if not isinstance(a, torch.Tensor):
            a = torch.as_tensor(a, dtype=b.dtype, device=b.device)
        if not isinstance(b, torch.Tensor):
            b = torch.as_tensor(b, dtype=a.dtype, device=a.device)
        return a, b

    def maximum(self, a, b):
        return torch.maximum(*self._pair(a, b))

    def minimum(self, a, b):
        return torch.minimum(*self._pair(a, b))

    def clip(self, a, lo, hi):
        if isinstance(lo, torch.Tensor) or isinstance(hi, torch.Tensor):
            lo = self._pair(a, lo)[1] if lo is not None else None
            hi = self._pair(a, hi)[1] if hi is not None else None
        return torch.clamp(a, lo, hi)

    def mod(self, a, b):
        return torch.remainder(a, b)

    def power(self, a, p):
        return torch.pow(a, p)

    # ---- shape
    def concatenate(self, arrs, axis=0):
        return torch.cat([self.t(a) for a in arrs], dim=axis)

    def stack(self, arrs, axis=0):
        return torch.stack([self.t(a) for a in arrs], dim=axis)

    def broadcast_to(self, a, shape):
        return torch.broadcast_to(a, shape)

    def broadcast_arrays(self, *arrs):
        return torch.broadcast_tensors(*arrs)

    def tile(self, a, reps):
        return a.repeat(reps)

    def repeat(self, a, r):
        return torch.repeat_interleave(a, r)

    def atleast_1d(self, a):
        return torch.atleast_1d(self.t(a))

    # ---- reductions and search
    def flatnonzero(self, m):
        return torch.nonzero(m.reshape(-1)).squeeze(1)

    def argmin(self, a, axis=None):
        return torch.argmin(a, dim=axis)

    def argmax(self, a, axis=None):
        return torch.argmax(a, dim=axis)

    def amin(self, a, axis=None):
        return torch.amin(a, dim=axis)

    def amax(self, a, axis=None):
        return torch.amax(a, dim=axis)

    def unique(self, a):
        return torch.unique(a)

    def any(self, a):
        return bool(a.any())


# ---- helpers that take either kind of array --------------------------------------------------


def copy(a):
    return a.clone() if is_torch(a) else a.copy()


def flip_last(a):
    """``a[..., ::-1]``."""
    return torch.flip(a, dims=[-1]) if is_torch(a) else a[..., ::-1]


def as_int(a):
    return a.to(torch.int64) if is_torch(a) else a.astype(np.int64)


def to_list(a):
    return a.tolist()


def scatter_max(n: int, index, values, fill):
    """out[i] = max(values[index == i]) (``fill`` where no index hits i)."""
    if is_torch(values):
        out = torch.full((n,), fill, dtype=values.dtype, device=values.device)
        return out.scatter_reduce(0, index, values, reduce="amax")
    out = np.full(n, fill, dtype=values.dtype)
    np.maximum.at(out, index, values)
    return out


def to_numpy(a):
    if is_torch(a):
        return a.detach().cpu().numpy()
    return np.asarray(a)


def eye_mask(xp, n: int, m: int):
    """[n, m] bool, True at (i, i)."""
    if xp is np:
        return np.eye(n, m, dtype=bool)
    return torch.eye(n, m, dtype=torch.bool, device=xp.device)


def argsort_stable(a):
    """Stable argsort along the last axis."""
    if is_torch(a):
        return torch.sort(a, dim=-1, stable=True).indices
    return np.argsort(a, axis=-1, kind="stable")


def take_along(a, idx):
    if is_torch(a):
        return torch.gather(a, -1, idx)
    return np.take_along_axis(a, idx, axis=-1)
