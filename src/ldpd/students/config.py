"""The students' config schemas: one per algorithm (BenchMARL's way), and the one registry.

``algo=NAME`` picks ``ALGORITHMS[NAME]``'s schema (``ldpd.config.register`` stores each as an
option of Hydra's ``algo`` group), so ``algo.kfac.lr`` exists with ``algo=maacktr`` only. Every
default is here, once. The registry names each algorithm's class in
``ldpd.students.algorithms`` instead of importing it, so checking a command line never imports
torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List

from omegaconf import MISSING, DictConfig, OmegaConf

from ldpd.schema import ExperimentConfigError


@dataclass
class AlgoConfig:
    """What every algorithm has: the return, the loss weights, the networks, the batch passes."""

    name: str = MISSING  # the algorithm (each schema fixes its own)
    gamma: float = 0.99
    gae_lambda: float = 0.95
    entropy_coeff: float = 0.01
    critic_coeff: float = 1.0
    max_grad_norm: float = 5.0
    hidden: List[int] = field(default_factory=lambda: [128, 128])
    reward_scale: float = 0.05  # the lineage trains on reward / 20
    epochs: int = 1
    minibatches: int = 1
    normalize_advantage: bool = False  # over alive slots only
    # What each CAV's loss trains on (MARL_CAVs' reward_type): "local", its own eq. 2 reward;
    # "global", the team's (the mean over the CAVs acting at that step: its MAPPO's global_R);
    # "regional", the mean over itself and the CAVs around it (its MAACKTR's regionalR).
    reward_type: str = "local"
    # False: the student's distribution ignores the env's action mask (MARL_CAVs'
    # action_masking = False); an unavailable action is then a no-op in the env.
    action_masking: bool = True


REWARD_TYPES = ("local", "global", "regional")


@dataclass
class RMSpropAlgoConfig(AlgoConfig):
    """An actor and a critic each stepped by RMSprop (the lineage's optimiser)."""

    lr: float = 5e-4  # actor
    critic_lr: float = 5e-4
    rms_eps: float = 1e-5
    rms_alpha: float = 0.99


@dataclass
class MAA2CConfig(RMSpropAlgoConfig):
    """Multi-agent A2C (the paper's MAA2C): one on-policy update per 100-step batch."""

    name: str = "maa2c"


@dataclass
class MAPPOConfig(RMSpropAlgoConfig):
    """MAPPO (Yu et al. 2022): clipped surrogate, several epochs over each batch."""

    name: str = "mappo"
    epochs: int = 4
    normalize_advantage: bool = True
    clip_epsilon: float = 0.2


@dataclass
class KFACConfig:
    lr: float = 0.25
    momentum: float = 0.9
    stat_decay: float = 0.99
    damping: float = 1e-2
    kl_clip: float = 1e-3
    Ts: int = 1
    Tf: int = 10


@dataclass
class MAACKTRConfig(AlgoConfig):
    """MAACKTR (Wu et al. 2017): the A2C objective stepped by K-FAC natural gradients with a KL
    trust region (``ldpd.students.kfac``); K-FAC's own learning rate, no RMSprop."""

    name: str = "maacktr"
    kfac: KFACConfig = field(default_factory=KFACConfig)


@dataclass
class LDPDConfig(MAA2CConfig):
    """LDPD, the paper's method: the MAA2C student distilled from the teacher (``algo=ldpd``
    brings ``teacher=expert`` unless another teacher is chosen)."""

    name: str = "ldpd"


#: The one registry: algorithm name -> (its config schema, the name of its Algorithm class in
#: ``ldpd.students.algorithms``; resolved there by ``algorithm_class``, so that this module and
#: the CLI's argument checks do not import torch).
ALGORITHMS: dict[str, tuple[type[AlgoConfig], str]] = {
    "maa2c": (MAA2CConfig, "MAA2C"),
    "mappo": (MAPPOConfig, "MAPPO"),
    "maacktr": (MAACKTRConfig, "MAACKTR"),
    "ldpd": (LDPDConfig, "MAA2C"),
}


def algo_schema(name: str) -> type[AlgoConfig]:
    if name not in ALGORITHMS:
        raise ExperimentConfigError(
            f"algo.name={name!r}: allowed values are {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name][0]


def algo_config(values: Any, strict: bool = False) -> DictConfig:
    """The typed ``algo`` node for ``values`` (a dict or node with ``name``, e.g. a checkpoint's
    ``config["algo"]``), on its algorithm's schema. ``strict=False`` drops keys the schema
    does not have (checkpoints written before the per-algorithm schemas carried every key)."""
    d = OmegaConf.to_container(values, resolve=True) if isinstance(values, DictConfig) \
        else dict(values)
    node = OmegaConf.structured(algo_schema(str(d.get("name"))))
    if not strict:
        d = _known(node, d)
    return OmegaConf.merge(node, d)


def _known(node: DictConfig, d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if k in node:
            sub = node[k]
            out[k] = _known(sub, v) if isinstance(sub, DictConfig) and isinstance(v, dict) else v
    return out
