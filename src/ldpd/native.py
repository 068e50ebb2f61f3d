"""ldpd's C sources (the simulation frame, the teacher's decimal rounding), compiled with the
system's C compiler on first use and loaded with ctypes.

``build(source)`` compiles one ``.c`` file into ``$LDPD_CACHE_DIR`` (default ``~/.cache/ldpd``),
keyed by the source's and the flags' hash, so an edit rebuilds it. The compiler is ``$CC``, else ``cc`` / ``gcc``. ``-ffp-contract=off``: no fused
multiply-add, so products and sums round as numpy's do (the C code gives the array code's
bits); ``make install`` builds every one (``sources()``). ``LDPD_SIM_KERNEL`` (``kernel()``): ``auto`` (the default: C where it builds, else the
array code with one warning), ``c`` (stop if it cannot be built), ``numpy`` (the array code).
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

log = logging.getLogger("ldpd")

FLAGS = ("-O2", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared")
KERNELS = ("auto", "c", "numpy")


def libm_math() -> bool:
    """Whether numpy's transcendental loops are the C library's (no AVX-512 dispatch active), as
    the exactness of the batched backend and of the C frame needs (``ldpd.NUMPY_AVX512``: off
    unless numpy was imported before ``ldpd`` or the user enabled it)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # another numpy layout: nothing to tell
        return True
    return not any(__cpu_features__.get(f) for f in __cpu_dispatch__
                   if f.startswith(("AVX512", "X86_V4")))


def kernel() -> str:
    k = os.environ.get("LDPD_SIM_KERNEL", "auto")
    if k not in KERNELS:
        raise ValueError(f"LDPD_SIM_KERNEL={k!r}: allowed values are {', '.join(KERNELS)}")
    return k


def _compiler() -> str | None:
    for cand in (os.environ.get("CC"), "cc", "gcc"):
        if cand and shutil.which(cand):
            return cand
    return None


def build(source: Path, dest_dir: Path | None = None) -> Path:
    """Compile ``source`` (if its library is not there yet); returns the library's path."""
    src = Path(source).read_bytes()
    tag = hashlib.sha256(src + " ".join(FLAGS).encode()).hexdigest()[:16]
    dest_dir = Path(dest_dir or os.environ.get("LDPD_CACHE_DIR")
                    or Path.home() / ".cache" / "ldpd")
    lib = dest_dir / f"{Path(source).stem}-{tag}.so"
    if lib.exists():
        return lib
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler (set CC, or install cc / gcc)")
    dest_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=dest_dir)
    os.close(fd)
    try:
        r = subprocess.run([cc, *FLAGS, "-o", tmp, str(source), "-lm"], capture_output=True,
                           text=True)
        if r.returncode != 0:
            raise RuntimeError(f"{cc} failed: {r.stderr.strip()[-500:]}")
        os.replace(tmp, lib)  # atomic: concurrent builds (test workers) each write their own
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


def sources() -> list[Path]:
    """Every C source of the package (what ``make install`` builds)."""
    return sorted(Path(__file__).parent.rglob("*.c"))


_loaded: dict = {}  # source -> library or None: built, loaded and declared once per process


def load(source: Path, what: str, setup=None):
    """``source``'s library (``setup(lib)`` declares its functions), or None where
    ``LDPD_SIM_KERNEL=numpy`` or it cannot be built (the reason logged once). Cached per
    process."""
    try:  # the hot path (every simulation frame): one dict lookup
        return _loaded[source]
    except KeyError:
        lib = _loaded[source] = _load(Path(source), what, setup)
        return lib


def _load(source: Path, what: str, setup):
    if kernel() == "numpy":
        return None
    try:
        lib = ctypes.CDLL(str(build(source)))
        if setup is not None:
            setup(lib)
        return lib
    except (OSError, RuntimeError, AttributeError) as e:  # AttributeError: a missing symbol
        if kernel() == "c":
            raise RuntimeError(f"LDPD_SIM_KERNEL=c: {what} cannot be built: {e}") from e
        log.warning("%s is not available (%s); the numpy code runs (same results, slower)",
                    what, e)
    return None
