"""`make bench --section population`: a population of K runs against one run alone.

    python -m ldpd.bench --section population [--population-k 1,12] [--episodes 160]

The same paper settings as a training run (``experiment=paper env.num_envs=8``, evaluation
every 200 episodes and its MCAP recording included; MAA2C), each run ``--episodes`` long; the
K runs differ by seed. Prints wall time, training frames/s and the ratio
``K x wall(alone) / wall(population)``: how many separate runs' time a population saves.
``--device cuda`` puts students and simulator on the GPU (``bench.devicecheck`` runs this too).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from ldpd.config import compose_config

from . import section


def population_wall(k: int, episodes: int, device: str = "cpu", algo: str = "maa2c",
                    extra: tuple[str, ...] = ()) -> tuple[float, int]:
    """(wall seconds, training frames of all runs) of a population of ``k`` runs."""
    from ldpd.population import train_population

    with tempfile.TemporaryDirectory() as tmp:
        cfgs = [compose_config(["experiment=paper", f"algo={algo}", "env.num_envs=8",
                                f"train.episodes={episodes}", "train.progress=none",
                                "eval.seeds=[0,20,40]", f"device={device}", f"seed={1000 + i}",
                                *extra]) for i in range(k)]
        dirs = [Path(tmp) / f"run{i}" for i in range(k)]
        t0 = time.perf_counter()
        train_population(cfgs, dirs)
        wall = time.perf_counter() - t0
    frames = k * 8 * 100 * -(-episodes // 8)
    return wall, frames


@section("population")
def bench_population(args) -> None:
    ks = [int(x) for x in str(getattr(args, "population_k", "1,12")).split(",")]
    episodes = int(getattr(args, "episodes", 160))
    device = str(getattr(args, "device", "cpu"))
    print(f"population: MAA2C, experiment=paper env.num_envs=8, {episodes} episodes per run, "
          f"device={device}")
    print(f"{'K':>4} {'wall s':>8} {'frames/s':>9} {'x alone':>8}")
    base = None
    for k in ks:
        wall, frames = population_wall(k, episodes, device)
        if base is None:
            base = wall / k
        print(f"{k:>4} {wall:8.1f} {frames / wall:9.0f} {k * base / wall:8.2f}")
