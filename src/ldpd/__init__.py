"""ldpd: Language-Driven Policy Distillation for cooperative ramp merging.

Importing the package registers the gymnasium id ``ldpd/merge-v0``; everything heavy (torch,
torchrl, litellm, wandb, mcap) is imported lazily by the modules that need it.
"""

import os as _os
import platform as _platform

# litellm tries to download a price map at import unless told otherwise; offline that aborts the
# process at exit. Set it before anything could import litellm.
_os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

#: numpy's AVX-512 loops for exp, log, power, arctan2, arcsin, tan (Intel's SVML) round in the
#: last bit otherwise than the C library, which highway-env's scalar code and ldpd's C frame
#: use; the batched simulator is bit for bit the highway backend only with the C library's.
#: So they are off by default (a user's own NPY_DISABLE_CPU_FEATURES wins). numpy reads this
#: when it is first imported: ``ldpd.native.libm_math()`` says whether it took effect.
NUMPY_AVX512 = "X86_V4 AVX512_ICL AVX512_SPR"  # numpy 2.x's names for its AVX-512 dispatch
if _platform.machine().lower() in ("x86_64", "amd64"):
    _os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", NUMPY_AVX512)

__version__ = "0.1.0"

ENV_ID = "ldpd/merge-v0"


def _register() -> None:
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="ldpd.envs.merge:MergeEnv")


_register()
