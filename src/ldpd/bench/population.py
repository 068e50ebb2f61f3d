"""`make bench --section population`: a population of K runs against one run alone.

    python -m ldpd.bench --section population [--population-k 1,12] [--episodes 160]

The same paper settings as a training run (``experiment=paper env.num_envs=8``, evaluation
every 200 episodes and its MCAP recording included; MAA2C), each run ``--episodes`` long; the
K runs differ by seed. Prints wall time, training frames/s, the ratio
``K x wall(alone) / wall(population)`` (how many separate runs' time a population saves), the
seconds of the runs' updates and the ceiling the updates put on that ratio.
``--device cuda`` puts students and simulator on the GPU (``bench.devicecheck`` runs this too).
First, the population policy's step alone (K actors x 8 envs x 5 agent slots): the per-run loop
against the stacked forward (``ldpd.students.networks.StackedActors``), in the same run.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from ldpd.config import compose_config

from . import section


class _UpdateClock:
    """Seconds spent in ``Algorithm.update`` (the learner: every run's gradient steps)."""

    def __init__(self):
        self.seconds = 0.0

    def __enter__(self):
        from ldpd.students import algorithms

        self._cls, self._orig = algorithms.Algorithm, algorithms.Algorithm.update

        def timed(algo, *a, **kw):
            t0 = time.perf_counter()
            try:
                return self._orig(algo, *a, **kw)
            finally:
                self.seconds += time.perf_counter() - t0

        self._cls.update = timed
        return self

    def __exit__(self, *exc):
        self._cls.update = self._orig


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


def policy_step_ms(k: int, stacked: bool, steps: int = 300) -> float:
    """Milliseconds per collector step of a population's policy (K MAA2C actors, 8 envs each,
    sampling), through the stacked forward or the per-run loop."""
    import torch
    from tensordict import TensorDict
    from tensordict.nn import InteractionType, set_interaction_type

    from ldpd.students.networks import make_actor
    from ldpd.trainer import PopulationPolicy, RNGStreams
    from ldpd.vocab import ACTION_MASK, OBSERVATION

    class _Run:  # what PopulationPolicy reads of a trainer
        def __init__(self):
            self.actor, self.rng = make_actor((7, 5), 5, [128, 128]), RNGStreams()
            self.device = torch.device("cpu")

        def _policy(self):
            return self.actor

        def streams(self):
            return self.rng.active()

    policy = PopulationPolicy([_Run() for _ in range(k)], 8)
    if not stacked:
        policy.stacked = None
    td = TensorDict({OBSERVATION: torch.randn(k * 8, 5, 7, 5),
                     ACTION_MASK: torch.ones(k * 8, 5, 5, dtype=torch.bool)}, [k * 8])
    with set_interaction_type(InteractionType.RANDOM):
        policy(td)
        t0 = time.perf_counter()
        for _ in range(steps):
            policy(td)
    return (time.perf_counter() - t0) / steps * 1e3


@section("population")
def bench_population(args) -> None:
    ks = [int(x) for x in str(getattr(args, "population_k", "1,12")).split(",")]
    episodes = int(getattr(args, "episodes", 160))
    device = str(getattr(args, "device", "cpu"))
    k = max(ks)
    loop, fused = policy_step_ms(k, False), policy_step_ms(k, True)
    print(f"population policy step, K={k} x 8 envs: per-run loop {loop:.2f} ms, stacked "
          f"{fused:.2f} ms ({loop / fused:.1f}x)")
    print(f"population: MAA2C, experiment=paper env.num_envs=8, {episodes} episodes per run, "
          f"device={device}")
    print(f"{'K':>4} {'wall s':>8} {'frames/s':>9} {'x alone':>8} {'updates s':>10} "
          f"{'ceiling':>8}")
    base = upd = None
    for k in ks:
        with _UpdateClock() as clock:
            wall, frames = population_wall(k, episodes, device)
        if base is None:
            base, upd = wall / k, clock.seconds / k
        # ceiling: the ratio if the K runs' updates cost K times one run's (on one CPU core
        # they are compute-bound) and all the rest (simulator, policy, evaluations) cost what
        # it costs one run alone: K x wall(alone) / (K x updates(alone) + the rest alone)
        print(f"{k:>4} {wall:8.1f} {frames / wall:9.0f} {k * base / wall:8.2f} "
              f"{clock.seconds:10.1f} {k * base / (k * upd + base - upd):8.2f}")
