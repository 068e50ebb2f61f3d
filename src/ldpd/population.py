"""A population: several runs trained side by side in one process, each exactly as alone.

    python -m ldpd.run -m seed=0,2000,2021 algo=maa2c,mappo,maacktr,ldpd hydra/launcher=population

The runs share one batched env (``ldpd.environment.make_env(group_seeds=...)``: K groups of
``env.num_envs`` envs, group k playing the episodes run k's own env would play) and one
collector; the batch is split by run (``ldpd.trainer.train_together``, the one training loop).
Each run keeps its own students and optimisers, random streams (``RNGStreams``: swapped in
whenever it acts or learns), schedule (teacher lambda, teaching phase), teacher, evaluations,
run directory, checkpoints, metrics.csv, eval.json and MCAP recordings, and gets the numbers it
gets alone (tests/test_population.py). The gain is the simulator's: it steps K x num_envs
episodes per call (docs/population.md has the figures).

Runs of one population must agree on what shapes the shared env (``SHARED``); they may differ
in everything else (seed, algorithm and its settings, teacher, teaching schedule, evaluation).
``ldpd.hydra_launcher`` (``hydra/launcher=population``) groups a sweep's jobs by ``SHARED`` and
trains each group as one population.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from omegaconf import OmegaConf

from ldpd.config import ExperimentConfigError
from ldpd.environment import EnvGroup, teacher_transform
from ldpd.trainer import (RNGStreams, Trainer, build_env, quiet_libraries, record_settings,
                          resolve_device, run_teacher, seed_everything, train_together)

log = logging.getLogger("ldpd")

#: what the runs of a population share, so must agree on: the env, the batch, the recorder
SHARED = ("scenario", "density", "env", "device", "threads", "train.steps_per_batch",
          "train.max_minutes", "teaching.labels", "record")


def _value(cfg, path: str):
    v = OmegaConf.select(cfg, path)
    return OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v


def shared_key(cfg) -> str:
    """Runs with the same key can train in one population."""
    return json.dumps({k: _value(cfg, k) for k in SHARED}, sort_keys=True, default=str)


def check_population(cfgs) -> None:
    if not cfgs:
        raise ExperimentConfigError("a population needs at least one run")
    lead = cfgs[0]
    for cfg in cfgs[1:]:
        for k in SHARED:
            if _value(cfg, k) != _value(lead, k):
                raise ExperimentConfigError(
                    f"{k}: {_value(cfg, k)!r} and {_value(lead, k)!r} in one population; its runs "
                    f"share the env and must agree on {', '.join(SHARED)}")
    if lead.env.backend != "batched" or int(lead.env.workers) != 1:
        raise ExperimentConfigError(
            f"a population runs on env.backend=batched with env.workers=1 (got "
            f"env.backend={lead.env.backend}, env.workers={lead.env.workers}); run highway-env "
            "runs one per process")


def _train_group(overrides, resumes, dirs) -> list[dict]:
    """One population in a worker process (``processes`` > 1): the configs are composed again
    from the jobs' overrides (a structured config does not pickle)."""
    from ldpd.config import compose_config
    from ldpd.run import prepare

    logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s][%(levelname)s] - "
                        "%(message)s")
    cfgs = []
    for o, resume in zip(overrides, resumes):
        cfg = compose_config([x for x in o if not x.lstrip("+~").startswith("hydra")])
        prepare(cfg)
        cfg.resume = resume
        cfgs.append(cfg)
    return train_population(cfgs, dirs)


def run_jobs(jobs: list[dict], max_runs: int | None = None, processes: int = 1) -> list[dict]:
    """A sweep's jobs (``{"cfg", "dir"}`` each: a composed config and its run directory) as
    populations: grouped by ``shared_key``, at most ``max_runs`` runs each, trained one group
    after the other, or ``processes`` groups at a time, each in its own process (one core
    each). A run with an ``eval.json`` is done (its result is read back); one with
    ``checkpoints/last.pt`` resumes from it. Returns the results in the jobs' order."""
    from ldpd.run import prepare  # resolve_implied + check, as a single run gets them

    results: list[dict | None] = [None] * len(jobs)
    groups: dict[str, list[int]] = {}
    for i, job in enumerate(jobs):
        cfg, out = job["cfg"], Path(job["dir"])
        prepare(cfg)
        if (out / "eval.json").exists():
            log.info("%s: finished before, skipped", out.name)
            results[i] = json.loads((out / "eval.json").read_text())
            continue
        if cfg.resume is None and (out / "checkpoints" / "last.pt").exists():
            cfg.resume = str(out)  # cut short before: go on from its last checkpoint
        groups.setdefault(shared_key(cfg), []).append(i)
    parts = []
    for members in groups.values():
        size = len(members) if not max_runs else int(max_runs)
        parts += [members[start:start + size] for start in range(0, len(members), size)]
    args = [([jobs[i]["cfg"] for i in part], [jobs[i]["dir"] for i in part]) for part in parts]
    if int(processes) <= 1 or len(parts) <= 1:
        outs = [train_population(*a) for a in args]
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(int(processes),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_train_group, [jobs[i]["overrides"] for i in part],
                                   [jobs[i]["cfg"].resume for i in part],
                                   [jobs[i]["dir"] for i in part]) for part in parts]
            outs = [f.result() for f in futures]
    for part, out in zip(parts, outs):
        for i, r in zip(part, out):
            results[i] = r
    return results


def train_population(cfgs, run_dirs) -> list[dict]:
    """Train ``cfgs`` (composed, checked run configs) together, run k in ``run_dirs[k]``;
    returns each run's result (its eval.json, or ``{"stopped_at": episode}``)."""
    cfgs, run_dirs = list(cfgs), [Path(d) for d in run_dirs]
    check_population(cfgs)
    quiet_libraries()
    lead = cfgs[0]
    streams, teachers = [], []
    for cfg in cfgs:  # each run's streams as its own process would have them here
        seed_everything(int(cfg.seed), int(cfg.threads))
        teachers.append(run_teacher(cfg))
        streams.append(RNGStreams())
    n = int(lead.env.num_envs)
    records = [record_settings(c, d) for c, d in zip(cfgs, run_dirs)]
    record = None
    if records[0] is not None:
        record = {**records[0], "run_dir": [r["run_dir"] for r in records],
                  "config": [r["config"] for r in records]}
    env = build_env(lead, len(cfgs) * n, int(lead.seed),
                    teachers if any(t is not None for t in teachers) else None,
                    record=record, device=resolve_device(str(lead.device)),
                    group_seeds=[int(c.seed) for c in cfgs],
                    regional=any(c.algo.reward_type == "regional" for c in cfgs))
    log.info("population of %d run%s: %s, one env of %d x %d envs", len(cfgs),
             "" if len(cfgs) == 1 else "s", ", ".join(d.name for d in run_dirs), len(cfgs), n)
    try:
        trainers = [Trainer(c, d, shared={"env": env, "group": EnvGroup(env, k, n),
                                          "rng": streams[k]})
                    for k, (c, d) in enumerate(zip(cfgs, run_dirs))]
        return train_together(trainers)
    finally:
        advice = teacher_transform(env)
        if advice is not None:
            advice.close()
        env.close()
