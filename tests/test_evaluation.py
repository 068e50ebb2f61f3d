"""Sampled evaluation (eval.deterministic=false, the lineage's and the default): the policy's own
distribution, with draws that depend only on each episode's seed and step."""

import math

import pytest
import torch
from tensordict import TensorDict

from ldpd.evaluation import student_act
from ldpd.students.networks import ACTOR_KEYS, make_actor

LOGITS = torch.tensor([0.0, 1.0, 2.0, -1.0, 0.5])


def fixed_actor(masked: bool = True):
    """An actor whose logits are LOGITS whatever it sees (zero weights, LOGITS as the bias)."""
    actor = make_actor((2, 3), 5, [4], masked=masked)
    last = actor.module[0].module.net[-1]
    with torch.no_grad():
        for p in actor.parameters():
            p.zero_()
        last.bias.copy_(LOGITS)
    return actor


def batch(B: int, A: int = 2, mask=None) -> TensorDict:
    m = torch.ones(B, A, 5, dtype=torch.bool) if mask is None else mask.expand(B, A, 5).clone()
    return TensorDict({ACTOR_KEYS["obs"]: torch.zeros(B, A, 2, 3), ACTOR_KEYS["mask"]: m}, [B])


def draws(act, seeds, steps: int = 1, A: int = 2, mask=None) -> torch.Tensor:
    act.start_batch(seeds)
    return torch.stack([act(batch(len(seeds), A, mask), None).get(ACTOR_KEYS["action"])
                        for _ in range(steps)])  # [steps, B, A]


def test_sampled_actions_follow_the_masked_softmax():
    act = student_act(fixed_actor(), deterministic=False)
    mask = torch.tensor([True, True, True, False, True])  # action 3 unavailable
    a = draws(act, list(range(4000)), A=2, mask=mask).reshape(-1)  # 8 000 draws
    p = torch.softmax(LOGITS.masked_fill(~mask, -math.inf), 0)  # 0.078 0.212 0.576 0 0.129
    freq = torch.bincount(a, minlength=5).double() / a.numel()
    assert freq[3] == 0
    sd = (p * (1 - p) / a.numel()).sqrt()
    assert ((freq - p).abs() <= 4 * sd + 1e-12).all(), (freq, p)
    # without masking the unavailable action is drawn at its own probability (0.028)
    a = draws(student_act(fixed_actor(masked=False), deterministic=False), list(range(4000)),
              mask=mask).reshape(-1)
    assert 0.015 < (a == 3).double().mean() < 0.045


def test_a_seed_draws_the_same_alone_or_batched():
    act = student_act(fixed_actor(), deterministic=False)
    together = draws(act, [5, 7, 9], steps=4)
    alone = draws(act, [7], steps=4)
    assert torch.equal(together[:, 1], alone[:, 0])  # seed 7: the same 4 steps x 2 agents
    assert torch.equal(draws(act, [5, 7, 9], steps=4), together)  # and again: same seeds
    assert not torch.equal(together[:, 0], together[:, 2])  # other seeds, other draws


def test_argmax_is_the_mode():
    act = student_act(fixed_actor(), deterministic=True)
    out = act(batch(3), None).get(ACTOR_KEYS["action"])
    assert (out == 2).all()
