"""`make bench` section "train": training frames/s of each algorithm next to raw env steps/s.

Both on the same TorchRL env (scenario 1, easy, one env, one core): the ratio is what the
learning stack (policy forward in the collector, advantage, loss, optimiser) costs.
"""

from __future__ import annotations

import time

import torch

from torchrl.collectors import Collector

from ldpd.environment import make_env
from ldpd.students.algorithms import make_algorithm
from ldpd.students.networks import make_actor, make_critic

from . import section


@section("train")
def bench_train(args) -> None:
    torch.set_num_threads(1)
    frames = max(300, args.steps)
    def run(algo_name: str | None) -> float:
        torch.manual_seed(0)
        actor = make_actor((5, 7), 5, [128, 128])
        critic = make_critic((8, 8), (5, 7), [128, 128])
        algo = None
        if algo_name:
            algo = make_algorithm(algo_name, actor, critic)
        collector = Collector(make_env(1, "easy", seed=0), actor, frames_per_batch=100,
                              total_frames=frames + 200, auto_register_policy_transforms=False)
        n, t0 = 0, time.perf_counter()
        for i, batch in enumerate(collector):
            if i == 1:  # the first batch is warm-up
                t0, n = time.perf_counter(), 0
            if algo is not None:
                algo.update(batch)
            n += batch.numel()
        collector.shutdown()
        return n / (time.perf_counter() - t0)

    raw = run(None)
    print("== train: scenario 1, easy, one env, one core, 100-step batches ==")
    print(f"{'what':<38}{'frames/s':>10}{'ratio to env':>14}")
    print(f"{'env + collector, untrained policy':<38}{raw:>10.1f}{1.0:>14.2f}")
    for name in ("maa2c", "mappo", "maacktr"):
        fps = run(name)
        print(f"{name + ' (collect + update)':<38}{fps:>10.1f}{fps / raw:>14.2f}")

