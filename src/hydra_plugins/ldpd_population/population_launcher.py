"""``hydra/launcher=population``: a sweep's runs trained side by side, one population per
group of runs that can share an env (``ldpd.population``).

    python -m ldpd.run -m seed=0,2000,2021 algo=maa2c,mappo,maacktr,ldpd hydra/launcher=population

Each job gets its usual run directory (``hydra.sweep.dir``/``hydra.sweep.subdir``, with
``.hydra/config.yaml``, ``hydra.yaml`` and ``overrides.yaml``); the jobs are grouped by
``ldpd.population.shared_key`` (scenario, density, env, ...), and the groups are trained one
after the other, each as one population (``hydra.launcher.max_runs`` splits a large group;
``hydra.launcher.processes=2`` trains two populations at once, one per core).
Rerun the same command with the same ``hydra.sweep.dir`` after an interruption: a run with an
``eval.json`` is skipped, a run with ``checkpoints/last.pt`` resumes from it.
"""

# No `from __future__ import annotations`: Hydra's plugin scan builds this module's dataclass
# before the module is in sys.modules, and string annotations then fail to resolve.
import copy
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.core.utils import JobReturn, JobStatus, configure_log, filter_overrides, setup_globals
from hydra.plugins.launcher import Launcher
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf, open_dict, read_write

log = logging.getLogger("ldpd")


@dataclass
class PopulationLauncherConf:
    _target_: str = "hydra_plugins.ldpd_population.population_launcher.PopulationLauncher"
    max_runs: Optional[int] = None  # at most this many runs per population (None: no limit)
    processes: int = 1  # populations trained at once, each in its own process (one core each)


ConfigStore.instance().store(group="hydra/launcher", name="population",
                             node=PopulationLauncherConf, provider="ldpd")


class PopulationLauncher(Launcher):
    def __init__(self, max_runs: Optional[int] = None, processes: int = 1) -> None:
        super().__init__()
        self.max_runs = max_runs
        self.processes = int(processes)
        self.config: Optional[DictConfig] = None
        self.hydra_context: Optional[HydraContext] = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction,
              config: DictConfig) -> None:
        self.config, self.hydra_context = config, hydra_context

    def _job(self, idx: int, overrides: Sequence[str]) -> Dict[str, Any]:
        """One job's composed config and run directory, written as ``run_job`` writes them."""
        sc = self.hydra_context.config_loader.load_sweep_config(self.config, list(overrides))
        with open_dict(sc):
            sc.hydra.job.id = idx
            sc.hydra.job.num = idx
        HydraConfig.instance().set_config(sc)
        out = Path(str(self.config.hydra.sweep.dir)) / str(OmegaConf.select(sc, "hydra.sweep.subdir"))
        with read_write(sc.hydra.runtime), open_dict(sc.hydra.runtime):
            sc.hydra.runtime.output_dir = str(out.resolve())
        HydraConfig.instance().set_config(sc)
        task = copy.deepcopy(sc)
        with read_write(task), open_dict(task):
            del task["hydra"]
        hydra_dir = out / ".hydra"
        hydra_dir.mkdir(parents=True, exist_ok=True)
        (hydra_dir / "config.yaml").write_text(OmegaConf.to_yaml(task))
        (hydra_dir / "hydra.yaml").write_text(OmegaConf.to_yaml(HydraConfig.instance().cfg))
        (hydra_dir / "overrides.yaml").write_text(OmegaConf.to_yaml(sc.hydra.overrides.task))
        return {"idx": idx, "overrides": list(overrides), "cfg": task, "dir": out,
                "hydra_cfg": copy.deepcopy(HydraConfig.instance().cfg)}

    def launch(self, job_overrides: Sequence[Sequence[str]],
               initial_job_idx: int) -> Sequence[JobReturn]:
        from ldpd.config import ExperimentConfigError
        from ldpd.envs.config import ConfigError
        from ldpd.population import run_jobs

        setup_globals()
        configure_log(self.config.hydra.hydra_logging, self.config.hydra.verbose)
        Path(str(self.config.hydra.sweep.dir)).mkdir(parents=True, exist_ok=True)
        jobs = []
        for i, overrides in enumerate(job_overrides):
            jobs.append(self._job(initial_job_idx + i, overrides))
            log.info("#%d : %s", initial_job_idx + i, " ".join(filter_overrides(overrides)))
        configure_log(jobs[0]["hydra_cfg"].hydra.job_logging, self.config.hydra.verbose)
        try:
            results = run_jobs(jobs, max_runs=self.max_runs, processes=self.processes)
        except (ConfigError, ExperimentConfigError, FileNotFoundError, ValueError) as e:
            print(f"ldpd: error: {e}", file=sys.stderr)
            sys.exit(2)
        returns = []
        for job, result in zip(jobs, results):
            ret = JobReturn(overrides=job["overrides"], cfg=job["cfg"],
                            hydra_cfg=job["hydra_cfg"], working_dir=str(Path.cwd()),
                            task_name=str(job["hydra_cfg"].hydra.job.name))
            ret.return_value = result
            ret.status = JobStatus.COMPLETED
            returns.append(ret)
        return returns
