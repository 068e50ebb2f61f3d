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
from omegaconf import DictConfig  # noqa: E402

from ldpd.config import conf_dir, register  # noqa: E402

register()
log = logging.getLogger("ldpd")


def prepare(cfg: DictConfig) -> None:
    """Validate, and resolve what the paper's names imply (algo=ldpd brings the teacher)."""
    from ldpd.config import check

    if cfg.algo.name == "ldpd" and cfg.teacher.kind == "none":
        cfg.teacher.kind = "expert"
    check(cfg)


def fail(err: Exception) -> None:
    print(f"ldpd: error: {err}", file=sys.stderr)
    sys.exit(2)


@hydra.main(config_path=str(conf_dir()), config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    from hydra.core.hydra_config import HydraConfig

    from ldpd.envs.config import ConfigError
    from ldpd.config import ExperimentConfigError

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
    result = trainer.train()
    log.info("run directory: %s", run_dir)
    log.info("result: %s", result)
    return result


if __name__ == "__main__":
    main()
