"""Train a student group: ``python -m ldpd.run algo=mappo scenario=2 density=medium``.

Sweeps: ``python -m ldpd.run -m seed=0,2000,2021 density=easy,medium,hard`` (add
``hydra/launcher=joblib`` for local parallel jobs, ``hydra/launcher=submitit_slurm`` on a
cluster). The run directory is Hydra's output dir (``hydra.run.dir=...`` places it).
"""

from __future__ import annotations

import logging
import os
import sys

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from ldpd.config import (ExperimentConfigError, check, conf_dir, register,  # noqa: E402
                         resolve_implied)
from ldpd.envs.config import ConfigError  # noqa: E402
from ldpd.teacher.llm import LLMSetupError  # noqa: E402

register()
log = logging.getLogger("ldpd")


def prepare(cfg: DictConfig) -> None:
    """Validate, and resolve what the paper's names imply (algo=ldpd brings the teacher)."""
    resolve_implied(cfg)
    check(cfg)
    # torch and torchrl load only once the config is valid, so a mistyped override is refused
    # in about a second instead of after their import.
    from ldpd.trainer import resolve_device

    resolve_device(str(cfg.device))  # device=cuda on a machine without one: say so now


def fail(err: Exception) -> None:
    print(f"ldpd: error: {err}", file=sys.stderr)
    sys.exit(2)


@hydra.main(config_path=str(conf_dir()), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    try:
        prepare(cfg)
    except (ConfigError, ExperimentConfigError) as e:
        fail(e)
    from ldpd.trainer import Trainer

    run_dir = HydraConfig.get().runtime.output_dir
    try:
        trainer = Trainer(cfg, run_dir)
    except (FileNotFoundError, ValueError) as e:
        fail(e)
    try:
        result = trainer.train()
    except LLMSetupError as e:  # every request would fail the same way: stop, say why
        trainer.close()
        fail(f"the teacher's LLM ({e.category}): {e}")
    log.info("run directory: %s", run_dir)
    log.info("result: %s", result)
    return result


if __name__ == "__main__":
    main()
