"""An episode's initial vehicles, drawn once for both backends (reference.md section 1).

``MergeEnv.reset(seed=s)`` and the batched backend's spawn of episode seed ``s`` both call
:func:`draw_episode` on ``np.random.default_rng(s)``: the same draws in the same order, so the
same seed gives the same episode on both (``ldpd.fidelity`` checks 1 800 whole episodes).

Draw order: the CAV count, the HV count (:func:`draw_counts`), the slots (:func:`allocate_slots`,
one ``rng.choice`` per pool and kind), then one ``rng.random(2 n)`` for the spawn noise and the
initial speed of each vehicle in spawn order. A Generator's ``uniform(a, b)`` is
``a + (b - a) * random()``, so that single call gives exactly the numbers of per-vehicle
``uniform(-noise, noise)`` then ``uniform(*initial_speed)`` calls.
"""

from __future__ import annotations

import numpy as np

from . import config as C
from .road import RoadSpec, road_spec
from .scene import CAV, HV


def draw_counts(rng: np.random.Generator, cfg: dict) -> tuple[int, int]:
    """(n_cav, n_hv), each uniform over its inclusive range (CAVs drawn first)."""
    lo, hi = C.cav_range(cfg)
    n_cav = int(rng.integers(lo, hi + 1))
    lo, hi = C.hv_range(cfg)
    n_hv = int(rng.integers(lo, hi + 1))
    return n_cav, n_hv


def allocate_slots(rng: np.random.Generator, cfg: dict, n_cav: int, n_hv: int,
                   spec: RoadSpec | None = None) -> list[tuple[int, str, float]]:
    """(kind, lane id, slot x) per vehicle in spawn order: CAVs first, split between main road
    (ceil) and ramp (floor), random slots without replacement, then HVs the same way in the
    remaining slots; a full pool spills over into the other. ``spec``: ``road_spec(cfg)``
    unless given."""
    spec = road_spec(cfg) if spec is None else spec
    main = [("a-b-0", x) for x in cfg["spawn_main_x"]]
    if spec.main_lanes == 2:
        main += [("a-b-1", x) for x in cfg["spawn_ramp_x"]]
    ramp = [("j-k-0", x) for x in cfg["spawn_ramp_x"]]
    extra = [(f"a-b-{spec.main_lanes - 1}", x) for x in cfg["spawn_extra_x"]]
    if n_cav + n_hv > len(main) + len(ramp):
        main = main + extra
    if n_cav + n_hv > len(main) + len(ramp):
        raise C.ConfigError(
            f"{n_cav} CAVs + {n_hv} HVs do not fit the {len(main) + len(ramp)} spawn slots; "
            "lower cav_range/hv_range or add spawn_*_x slots")
    pools = [main, ramp]
    out: list[tuple[int, str, float]] = []
    for kind, n in ((CAV, n_cav), (HV, n_hv)):
        want = [n - n // 2, n // 2]  # main road, ramp
        # Spill over to the other pool when one is full.
        for i in (0, 1):
            excess = want[i] - len(pools[i])
            if excess > 0:
                want[i] -= excess
                want[1 - i] += excess
        for i in (0, 1):
            idx = rng.choice(len(pools[i]), size=want[i], replace=False) if want[i] else []
            idx = sorted(int(j) for j in idx)
            out += [(kind, *pools[i][j]) for j in idx]
            pools[i] = [p for j, p in enumerate(pools[i]) if j not in set(idx)]
    return out


def draw_episode(rng: np.random.Generator, cfg: dict, spec: RoadSpec | None = None) -> dict:
    """One episode's vehicles in spawn order: ``n_cav``, ``n_hv``, ``kind`` int8 [n], ``lane``
    (lane ids), ``s`` [n] (longitudinal position on that lane: slot x + noise) and ``speed``
    [n] (m/s)."""
    spec = road_spec(cfg) if spec is None else spec
    n_cav, n_hv = draw_counts(rng, cfg)
    slots = allocate_slots(rng, cfg, n_cav, n_hv, spec)
    n = len(slots)
    u = rng.random(2 * n)
    noise = cfg["spawn_noise"]
    lo, hi = cfg["initial_speed"]
    kind = np.array([k for k, _, _ in slots], dtype=np.int8)
    px = np.array([x for _, _, x in slots], dtype=float)
    return {"n_cav": n_cav, "n_hv": n_hv, "kind": kind, "lane": [lane for _, lane, _ in slots],
            "s": px + (-noise + (noise - -noise) * u[0::2]), "speed": lo + (hi - lo) * u[1::2]}
