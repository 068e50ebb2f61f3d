"""Student networks: a decentralised actor per CAV (parameters shared across agent slots) and a
centralised critic on the global state (CTDE, paper section IV-C).

Shared parameters come from applying one MLP on the last dimension of ``[..., A, features]``
inputs, which also keeps every layer a plain ``nn.Linear`` (K-FAC needs that).
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MaskedCategorical, ProbabilisticActor

ACTOR_KEYS = {
    "obs": ("agents", "observation"),
    "mask": ("agents", "action_mask"),
    "logits": ("agents", "logits"),
    "action": ("agents", "action"),
    "log_prob": ("agents", "action_log_prob"),
    "value": ("agents", "state_value"),
}


def mlp(n_in: int, n_out: int, hidden: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(n_in, h), nn.ReLU()]
        n_in = h
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


class ActorNet(nn.Module):
    """[..., A, K, F] observation -> [..., A, 5] logits."""

    def __init__(self, obs_shape: tuple[int, int], n_actions: int, hidden: list[int]):
        super().__init__()
        self.net = mlp(obs_shape[0] * obs_shape[1], n_actions, hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs.flatten(-2))


class CentralCritic(nn.Module):
    """V_i(s) from the global state plus agent i's own observation: [..., A, 1]."""

    def __init__(self, state_shape: tuple[int, int], obs_shape: tuple[int, int], hidden: list[int]):
        super().__init__()
        self.net = mlp(state_shape[0] * state_shape[1] + obs_shape[0] * obs_shape[1], 1, hidden)

    def forward(self, state: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        n_agents = obs.shape[-3]
        s = state.flatten(-2).unsqueeze(-2).expand(*obs.shape[:-3], n_agents, -1)
        return self.net(torch.cat([s, obs.flatten(-2)], dim=-1))


def make_actor(obs_shape, n_actions: int, hidden: list[int]) -> ProbabilisticActor:
    net = TensorDictModule(ActorNet(obs_shape, n_actions, hidden), in_keys=[ACTOR_KEYS["obs"]],
                           out_keys=[ACTOR_KEYS["logits"]])
    return ProbabilisticActor(
        module=net,
        in_keys={"logits": ACTOR_KEYS["logits"], "mask": ACTOR_KEYS["mask"]},
        out_keys=[ACTOR_KEYS["action"]],
        distribution_class=MaskedCategorical,
        return_log_prob=True,
        log_prob_key=ACTOR_KEYS["log_prob"],
    )


def make_critic(state_shape, obs_shape, hidden: list[int]) -> TensorDictModule:
    return TensorDictModule(CentralCritic(state_shape, obs_shape, hidden),
                            in_keys=["state", ACTOR_KEYS["obs"]], out_keys=[ACTOR_KEYS["value"]])
