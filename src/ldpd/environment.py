"""A run's environment, built in one place: backend, workers, recorder, teacher, shield.

    env = make_env(scenario=2, density="hard", num_envs=8, backend="batched", seed=0,
                   record={"run_dir": RUN, "train_every": 100, "config": cfg},
                   teacher=Teacher.from_config(...))
    policy = make_policy(actor, env, execute="teacher", shield=SafetyChecker(seed=0))

What it returns is the backend env, or one ``TransformedEnv`` over it whose transforms run in
this order on every reset and step (docs/architecture.md has the picture):

1. ``RecordTransform`` (``ldpd.record.transform``): every ``train_every``-th training episode
   of each env of the batch to MCAP, with the teacher's reasoning for the state each action was
   chosen in (read through ``TeacherTransform.reasoning``, the one channel between the two);
2. ``TeacherTransform`` (``ldpd.teacher.transform``): the teacher's advice for the new state,
   written into the tensordict (``ldpd.vocab.TEACHER_KEYS``).

Backends (``backend=``), each with the per-env interface the transforms use (``num_envs``,
``scenes(envs)``, ``counts(envs)``, ``episode_end(b)``, ``scenario``, ``density``,
``spec_road``):

* ``highway``: one ``MergeTorchEnv`` (highway-env), or ``num_envs`` of them in a
  ``ParallelMergeEnv`` (worker processes; ``parallel=True``) or a ``SerialMergeEnv``
  (in-process; what a teacher or a shield gets, since they read every env's scene each step);
* ``batched``: one ``BatchedMergeEnv`` of ``num_envs`` episodes (``ldpd.sim.batched``), or a
  ``WorkerBatchedEnv`` stepping them in ``workers`` processes (``ldpd.sim.workers``).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv

from ldpd.envs import config as C
from ldpd.envs.road import road_spec
from ldpd.envs.torchrl_env import MergeTorchEnv
from ldpd.record.transform import RecordTransform
from ldpd.sim.batched import BatchedMergeEnv
from ldpd.sim.workers import WorkerBatchedEnv
from ldpd.teacher.transform import TeacherExecutor, TeacherTransform

BACKENDS = ("highway", "batched")

__all__ = ["BACKENDS", "EnvGroup", "ParallelMergeEnv", "SerialMergeEnv", "base_env", "make_env",
           "make_policy", "record_transform", "teacher_transform"]


class _HighwayBatch:
    """The per-env interface over a TorchRL batch of ``MergeTorchEnv`` workers, through the
    batch's public attribute forwarding (``batch.scene()`` asks every worker)."""

    @property
    def num_envs(self) -> int:
        return self.num_workers

    def scenes(self, envs=None) -> list:
        every = list(self.scene())
        return every if envs is None else [every[int(b)] for b in envs]

    def counts(self, envs=None) -> tuple[np.ndarray, np.ndarray]:
        infos = list(self.last_info)  # every worker's MergeTorchEnv.last_info
        idx = range(len(infos)) if envs is None else envs
        return (np.array([infos[b]["n_cav"] for b in idx], dtype=np.int64),
                np.array([infos[b]["n_hv"] for b in idx], dtype=np.int64))

    def episode_end(self, b: int, episode_td=None) -> dict:
        return dict(list(self.last_info)[int(b)]["episode"])

    @property
    def scenario(self):
        return self._ldpd_config["scenario"]

    @property
    def density(self):
        return self._ldpd_config["density"]

    @property
    def spec_road(self):
        return road_spec(self._ldpd_config)


class SerialMergeEnv(_HighwayBatch, SerialEnv):
    """``num_envs`` highway envs stepped in this process."""

    def __init__(self, num_envs: int, create_env_fn, config: dict):
        super().__init__(num_envs, create_env_fn)
        self._ldpd_config = config  # the validated env config (every key)


class ParallelMergeEnv(_HighwayBatch, ParallelEnv):
    """``num_envs`` highway envs stepped in forked worker processes."""

    def __init__(self, num_envs: int, create_env_fn, config: dict):
        super().__init__(num_envs, create_env_fn, mp_start_method="fork")
        self._ldpd_config = config


def _positive_int(name: str, v) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise C.ConfigError(f"{name}={v!r}: expected a positive integer")


def make_backend(scenario: int = 1, density: str = "easy", num_envs: int = 1,
                 seed: int | None = None, parallel: bool = True, device: str = "cpu",
                 render_mode: str | None = None, workers: int = 1, backend: str = "highway",
                 **config_overrides):
    """The bare backend env (see the module docstring); every argument checked here, in the
    caller's process, before any worker starts."""
    if backend not in BACKENDS:
        raise C.ConfigError(f"backend={backend!r}: allowed values are {', '.join(BACKENDS)}")
    _positive_int("num_envs", num_envs)
    _positive_int("workers", workers)
    config = {"scenario": scenario, "density": density, **config_overrides}
    full = C.validate_config(config)
    if workers > 1 and backend != "batched":
        raise C.ConfigError(f"workers={workers} splits the batched backend over processes; "
                            "with backend=highway use num_envs and parallel")
    if backend == "batched":
        if workers > 1:
            env = WorkerBatchedEnv(config, num_envs=num_envs, workers=workers, device=device,
                                   seed=seed)
        else:
            env = BatchedMergeEnv(config, num_envs=num_envs, device=device, seed=seed)
        return env
    if torch.device(device).type != "cpu":
        raise C.ConfigError(f"device={device!r}: the highway backend runs on the CPU "
                            "(highway-env); use backend=batched for a GPU")

    def create():
        return MergeTorchEnv(config, render_mode=render_mode)

    if num_envs == 1:
        env = create()
    else:
        cls = ParallelMergeEnv if parallel else SerialMergeEnv
        env = cls(num_envs, create, config=full)
    if seed is not None:
        env.set_seed(seed)
    return env


def make_env(scenario: int = 1, density: str = "easy", num_envs: int = 1, seed: int | None = None,
             parallel: bool = True, device: str = "cpu", render_mode: str | None = None,
             record: dict | None = None, workers: int = 1, backend: str = "highway",
             teacher=None, labels: str = "sync", group_seeds: list[int] | None = None,
             **config_overrides):
    """The env a run trains on: the backend, then the recorder and the teacher transforms.

    ``record={"run_dir", "train_every", "config", "episodes_per_file"}`` records every
    ``train_every``-th training episode of each env (env b writes ``train<b>_*.mcap``).
    ``teacher``: a ``ldpd.teacher.Teacher``; its advice is in every reset's and step's
    tensordict while ``TeacherTransform.active``; ``labels="async"`` labels in a background
    thread without holding the step (``TeacherTransform.fill``). A teacher reads every env's scene each step,
    so the highway backend's envs then stay in this process (``parallel`` is ignored).

    ``group_seeds`` (a population of runs in one batch, ``ldpd.population``): the batch is
    ``len(group_seeds)`` groups of ``num_envs // len(group_seeds)`` envs, group g playing the
    episodes of a run seeded ``group_seeds[g]``; ``teacher`` and ``record``'s ``run_dir`` and
    ``config`` are then lists, one per group (a group without a teacher: None)."""
    parallel = bool(parallel) and teacher is None
    env = make_backend(scenario, density, num_envs, seed, parallel, device, render_mode,
                       workers, backend, **config_overrides)
    size = None
    if group_seeds is not None:
        if backend != "batched" or workers != 1 or num_envs % len(group_seeds):
            raise C.ConfigError(
                f"a population of {len(group_seeds)} runs needs backend=batched, workers=1 and "
                f"num_envs a multiple of the runs (got backend={backend!r}, workers={workers}, "
                f"num_envs={num_envs})")
        size = num_envs // len(group_seeds)
        env.set_groups(group_seeds, size)
    transforms = []
    advice = None
    if teacher is not None:
        n_agents = env.observation_spec["agents", "alive"].shape[-1]
        advice = TeacherTransform(teacher, n_agents, asynchronous=str(labels) == "async",
                                  group_size=size)
    if record and record.get("train_every"):
        transforms.append(RecordTransform(
            record["run_dir"], record["train_every"], record.get("config", {}),
            record.get("episodes_per_file", 1),
            reasoning=advice.reasoning if advice is not None else None, group_size=size))
    if advice is not None:
        transforms.append(advice)
    if not transforms:
        return env
    return TransformedEnv(env, transforms[0] if len(transforms) == 1 else Compose(*transforms))


def base_env(env):
    """The backend env under the run's transforms."""
    return env.base_env if isinstance(env, TransformedEnv) else env


def _transform(env, cls):
    if not isinstance(env, TransformedEnv):
        return None
    t = env.transform
    for cand in (t if isinstance(t, Compose) else [t]):
        if isinstance(cand, cls):
            return cand
    return None


def teacher_transform(env) -> TeacherTransform | None:
    return _transform(env, TeacherTransform)


def record_transform(env) -> RecordTransform | None:
    return _transform(env, RecordTransform)


class EnvGroup:
    """Run ``index``'s part of a population's batch (``make_env(group_seeds=...)``): envs
    ``[index * size, (index + 1) * size)`` through the per-env interface, numbered from 0 as
    in the run's own env."""

    def __init__(self, env, index: int, size: int):
        self.env, self.index, self.size = base_env(env), int(index), int(size)
        self.start = self.index * self.size

    @property
    def num_envs(self) -> int:
        return self.size

    def _ids(self, envs) -> list[int]:
        return [self.start + int(e) for e in (range(self.size) if envs is None else envs)]

    def scenes(self, envs=None) -> list:
        return self.env.scenes(self._ids(envs))

    def counts(self, envs=None):
        return self.env.counts(self._ids(envs))

    def episode_end(self, b: int = 0) -> dict:
        return self.env.episode_end(self.start + int(b))

    def set_seed(self, seed: int) -> None:
        self.env.set_group_seed(self._ids(None), seed)

    @property
    def scenario(self):
        return self.env.scenario

    @property
    def density(self):
        return self.env.density

    @property
    def spec_road(self):
        return self.env.spec_road


class _GroupAdvice:
    """A population run's view of the teacher transform: whether its group is being taught."""

    def __init__(self, advice: TeacherTransform, index: int):
        self.advice, self.index = advice, index

    @property
    def active(self) -> bool:
        return self.advice.is_active(self.index)


def make_policy(actor, env, execute: str = "teacher", shield=None,
                group: EnvGroup | None = None) -> TensorDictModuleBase:
    """The collector's policy: the student ``actor`` itself, or, with a teacher on ``env`` or a
    ``shield`` (a ``SafetyChecker`` for the students' own actions), a ``TeacherExecutor``;
    with ``group``, the policy of that population run, over its envs of the batch."""
    advice = teacher_transform(env)
    if group is not None and advice is not None:  # a population run: its group's teaching
        advice = _GroupAdvice(advice, group.index) if advice.teachers[group.index] else None
    if advice is None and shield is None:
        return actor
    return TeacherExecutor(actor, base_env(env) if group is None else group, advice,
                           execute=execute, shield=shield)
