import os
import socket
import sys

import pytest

import ldpd  # (first: it turns numpy's AVX-512 math off before numpy loads)
from ldpd.native import libm_math

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def pytest_configure(config):
    # the bit-for-bit tests (C frame = array code = highway-env) need the C library's math;
    # say so once instead of failing them on a last-bit difference
    if not libm_math():
        raise pytest.UsageError(
            "numpy's AVX-512 math is on (numpy was imported before ldpd, or "
            f"NPY_DISABLE_CPU_FEATURES={os.environ.get('NPY_DISABLE_CPU_FEATURES')!r} does not "
            f"list {ldpd.NUMPY_AVX512!r}): its exp/log/power round otherwise than the C "
            "library's, and the exactness tests would fail on the last bit")


@pytest.fixture
def fake_llm():
    """A running FakeLLMServer (tests/fake_llm.py) on 127.0.0.1; stopped after the test."""
    from fake_llm import FakeLLMServer

    with FakeLLMServer() as server:
        yield server


@pytest.fixture(autouse=True)
def _loopback_only(monkeypatch):
    """Any TCP connect to a non-loopback address fails the test: no test may need the internet."""
    real_connect = socket.socket.connect

    def connect(self, addr):
        if isinstance(addr, tuple) and addr and isinstance(addr[0], str):
            if not (addr[0].startswith("127.") or addr[0] in ("::1", "localhost")):
                raise AssertionError(f"test tried to reach {addr!r}")
        return real_connect(self, addr)

    monkeypatch.setattr(socket.socket, "connect", connect)


def pytest_collection_modifyitems(config, items):
    """`make test` runs `-n 2 --dist loadgroup`: tests are spread one by one over the workers,
    except those that share a module-scoped fixture (a trained smoke run, a built env), which
    go to one worker together, so that the fixture is built once."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        shared = sorted(name for name, defs in info.name2fixturedefs.items()
                        if defs and defs[-1].scope in ("module", "package", "session")
                        and defs[-1].baseid)  # pytest's own session fixtures have no baseid
        if shared:
            item.add_marker(pytest.mark.xdist_group(f"{item.module.__name__}:{','.join(shared)}"))
