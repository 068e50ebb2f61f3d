"""`make bench`: speed figures, each next to its baseline measured in the same process.

    python -m ldpd.bench [--section env,train,...] [--steps N]
    python -m ldpd.bench.devicecheck --device cuda      # make device-check
    python -m ldpd.bench.record                         # the recorder's cost per step

Every benchmark of the platform lives in this package (none inside the library packages, which
never import it). Section modules register in SECTIONS; each prints its own table.
"""

from __future__ import annotations

SECTIONS: dict = {}


def section(name):
    def deco(fn):
        SECTIONS[name] = fn
        return fn
    return deco
