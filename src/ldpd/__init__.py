"""ldpd: Language-Driven Policy Distillation for cooperative ramp merging.

Importing the package registers the gymnasium id ``ldpd/merge-v0``; everything heavy (torch,
torchrl, litellm, wandb, mcap) is imported lazily by the modules that need it.
"""

import os as _os

# litellm tries to download a price map at import unless told otherwise; offline that aborts the
# process at exit. Set it before anything could import litellm.
_os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

__version__ = "0.1.0"

ENV_ID = "ldpd/merge-v0"


def _register() -> None:
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="ldpd.envs.merge:MergeEnv")


_register()
