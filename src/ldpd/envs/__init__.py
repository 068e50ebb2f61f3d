"""Environments: the ramp-merge scenarios on highway-env, as gymnasium and TorchRL envs."""

from .config import ACTIONS, DENSITIES, SCENARIOS, ConfigError, validate_config

__all__ = ["ACTIONS", "DENSITIES", "SCENARIOS", "ConfigError", "validate_config", "MergeEnv",
           "MergeTorchEnv"]


def __getattr__(name):  # lazy: torch/torchrl only when the TorchRL env is asked for
    if name == "MergeTorchEnv":
        from . import torchrl_env

        return getattr(torchrl_env, name)
    if name == "MergeEnv":
        from .merge import MergeEnv

        return MergeEnv
    raise AttributeError(name)
