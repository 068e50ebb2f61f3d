"""Student networks: a decentralised actor per CAV (parameters shared across agent slots) and a
centralised critic on the global state (CTDE, paper section IV-C).

Shared parameters come from applying one MLP on the last dimension of ``[..., A, features]``
inputs, which also keeps every layer a plain ``nn.Linear`` (K-FAC needs that).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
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
        s, o = state.flatten(-2), obs.flatten(-2)
        first = self.net[0]
        if first._forward_hooks or first._forward_pre_hooks:
            # a hooked first layer (K-FAC's statistics read its input rows): the plain product
            # on [state, obs] rows, one per agent slot
            x = torch.cat([s.unsqueeze(-2).expand(*o.shape[:-1], -1), o], dim=-1)
            return self.net(x)
        # The same layer, W [s; o] = W_s s + W_o o: the state's part once per step instead of
        # once per agent slot (the state is ~80% of the input on hard, 8 slots). Equal to the
        # concatenated product up to float rounding.
        n_s = s.shape[-1]
        h = F.linear(o, first.weight[:, n_s:], first.bias) \
            + F.linear(s, first.weight[:, :n_s]).unsqueeze(-2)
        return self.net[1:](h)


class UnmaskedCategorical(MaskedCategorical):
    """``algo.action_masking=false`` (the lineage's ``action_masking = False``): every action
    is on offer, an unavailable one is a no-op in the env. A MaskedCategorical with an all-True
    mask, so that the masked and unmasked policies sample and score the same way."""

    def __init__(self, logits: torch.Tensor):
        super().__init__(logits=logits, mask=torch.ones_like(logits, dtype=torch.bool))


def policy_mask(mask: torch.Tensor, masked: bool) -> torch.Tensor:
    """The mask a student's distribution uses: the env's, or all True without masking."""
    return mask if masked else torch.ones_like(mask)


def masks_actions(actor) -> bool:
    """Whether a student actor (``make_actor``) samples from the env's action mask."""
    last = actor.module[-1] if isinstance(actor, ProbabilisticActor) else actor
    return getattr(last, "distribution_class", MaskedCategorical) is not UnmaskedCategorical


def actor_network(actor) -> nn.Module | None:
    """The network that computes a student actor's logits (``make_actor``'s ``ActorNet``), or
    None for another kind of policy."""
    if isinstance(actor, ProbabilisticActor):
        net = getattr(actor.module[0], "module", None)
        return net if isinstance(net, nn.Module) else None
    return None


def make_actor(obs_shape, n_actions: int, hidden: list[int],
               masked: bool = True) -> ProbabilisticActor:
    net = TensorDictModule(ActorNet(obs_shape, n_actions, hidden), in_keys=[ACTOR_KEYS["obs"]],
                           out_keys=[ACTOR_KEYS["logits"]])
    return ProbabilisticActor(
        module=net,
        in_keys=({"logits": ACTOR_KEYS["logits"], "mask": ACTOR_KEYS["mask"]} if masked
                 else {"logits": ACTOR_KEYS["logits"]}),
        out_keys=[ACTOR_KEYS["action"]],
        distribution_class=MaskedCategorical if masked else UnmaskedCategorical,
        return_log_prob=True,
        log_prob_key=ACTOR_KEYS["log_prob"],
    )


def make_critic(state_shape, obs_shape, hidden: list[int]) -> TensorDictModule:
    return TensorDictModule(CentralCritic(state_shape, obs_shape, hidden),
                            in_keys=["state", ACTOR_KEYS["obs"]], out_keys=[ACTOR_KEYS["value"]])


class StackedActors:
    """The logits of K actors of one architecture in one pass: each layer is one ``baddbmm``
    over the K weight matrices stacked (restacked only after an optimiser step changed them).
    On a CPU the per-slice products are the ones ``nn.Linear`` computes for each actor alone,
    bit for bit (a population test compares whole runs), and a population's step pays one
    call per layer instead of K."""

    def __init__(self, nets: list[ActorNet]):
        self.layers = [[seq[i] for seq in (n.net for n in nets)]
                       for i in range(len(nets[0].net))]
        self._key = None
        self._stacked: list = []
        # listed once: walking 12 actors' modules for their parameters cost ~0.4 ms a step
        self._params = [p for layer in self.layers for m in layer for p in m.parameters()]

    @staticmethod
    def compatible(nets: list[nn.Module]) -> bool:
        if not nets or not all(type(n) is ActorNet for n in nets):
            return False
        shape = [(type(m), getattr(m, "weight", torch.empty(0)).shape) for m in nets[0].net]
        return all([(type(m), getattr(m, "weight", torch.empty(0)).shape) for m in n.net] == shape
                   for n in nets[1:])

    def _weights(self) -> list:
        key = [p._version for p in self._params]  # in-place steps bump _version
        if key != self._key:
            self._stacked = [
                (torch.stack([m.weight.detach() for m in layer]).transpose(1, 2),
                 torch.stack([m.bias.detach() for m in layer]).unsqueeze(1))
                if isinstance(layer[0], nn.Linear) else None for layer in self.layers]
            self._key = key
        return self._stacked

    @torch.no_grad()
    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [K * n, A, Ko, F] (actor k's n envs in block k) -> logits [K * n, A, 5]."""
        K = len(self.layers[0])
        lead = obs.shape[:-2]
        x = obs.flatten(-2).reshape(K, -1, obs.shape[-2] * obs.shape[-1])
        for layer, w in zip(self.layers, self._weights()):
            x = torch.baddbmm(w[1], x, w[0]) if w is not None else layer[0](x)
        return x.reshape(*lead, x.shape[-1])
