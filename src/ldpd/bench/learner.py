"""`make bench` section "learner": what one update of each algorithm costs on a paper-sized batch.

Scenario 1 hard (8 agent slots), 8 envs x 100 steps (one batch of ``experiment=paper``), the
2 x 128 networks, one core. Next to it, in the same run and on the same batches, the plain
path the update replaced (``plain_torchrl_path``): ``MultiAgentGAE`` with the critic as its
value network (two full critic passes, root and next), a separate actor forward for the policy
diagnostics and for K-FAC's Fisher pass, and the critic's first layer on the concatenated
[state, obs] rows. Both start from the same weights and generator state; the largest weight
difference after the updates is printed (float rounding: ~1e-8).
"""

from __future__ import annotations

import time
from contextlib import contextmanager

import torch
from torchrl.collectors import Collector
from torchrl.objectives.value import MultiAgentGAE

from ldpd.environment import make_env
from ldpd.students.algorithms import LOSS_KEYS, make_algorithm
from ldpd.students.networks import make_actor, make_critic

from . import section


def plain_torchrl_path(algo):
    """``algo`` with the update's shortcuts undone (the baseline of this section): TorchRL's
    two-pass GAE, no outputs of the loss's forward reused, the critic's concatenated product.
    Leaving ``next`` out of the minibatches is in the shared loop and stays."""
    gae = MultiAgentGAE(gamma=algo.cfg.gamma, lmbda=algo.cfg.gae_lambda,
                        value_network=algo.critic, average_gae=False)
    gae.set_keys(**{k: LOSS_KEYS[k] for k in ("value", "reward", "done", "terminated",
                                               "advantage", "value_target")})

    @torch.no_grad()
    def advantage(batch):
        return gae(batch)

    @contextmanager
    def no_outputs():
        yield {}  # nothing seen: the diagnostics and the Fisher pass run the networks

    algo.advantage, algo._outputs_seen = advantage, no_outputs
    # a hooked first layer makes CentralCritic take the concatenated product (as K-FAC's does)
    algo.critic.module.net[0].register_forward_hook(lambda module, inputs, output: None)
    return algo


@section("learner")
def bench_learner(args) -> None:
    torch.set_num_threads(1)
    env = make_env(1, "hard", num_envs=8, seed=0, backend="batched")
    obs = tuple(env.observation_spec["agents", "observation"].shape[-2:])
    state = tuple(env.observation_spec["state"].shape[-2:])
    torch.manual_seed(0)
    collector = Collector(env, make_actor(obs, 5, [128, 128]), frames_per_batch=800,
                          total_frames=800 * 4, auto_register_policy_transforms=False)
    batches = [b.clone() for b in collector]
    collector.shutdown()

    def build(name, plain):
        torch.manual_seed(0)
        algo = make_algorithm(name, make_actor(obs, 5, [128, 128]),
                              make_critic(state, obs, [128, 128]))
        return plain_torchrl_path(algo) if plain else algo

    def timed(algo) -> float:
        torch.manual_seed(1)
        t0 = time.process_time()  # this process's CPU time: the machine is shared
        for b in batches:
            algo.update(b.clone())
        return (time.process_time() - t0) / len(batches)

    print("== learner: one update, scenario 1 hard, 8 envs x 100 steps, 2 x 128, one core ==")
    print(f"{'algo':<10}{'plain path (ms)':>17}{'ldpd (ms)':>11}{'ratio':>8}"
          f"{'max |w - w_plain|':>20}")
    for name in ("maa2c", "mappo", "maacktr"):
        best = {True: float("inf"), False: float("inf")}
        for _ in range(3):  # alternating, best of three: the machine is shared
            for plain in (True, False):
                best[plain] = min(best[plain], timed(build(name, plain)))
        a, b = build(name, True), build(name, False)
        timed(a), timed(b)
        diff = max(float((x - y).abs().max()) for net in ("actor", "critic")
                   for x, y in zip(getattr(a, net).state_dict().values(),
                                   getattr(b, net).state_dict().values()))
        print(f"{name:<10}{best[True] * 1e3:>17.1f}{best[False] * 1e3:>11.1f}"
              f"{best[True] / best[False]:>8.2f}{diff:>20.1e}")
