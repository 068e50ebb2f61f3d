"""Experiment configuration: dataclass schemas in Hydra's ConfigStore, values in ``conf/`` YAML.

The schema types every key (Hydra rejects an unknown key or a wrongly typed value); ``check``
adds the range checks a type cannot express, before any work starts, with a message naming the
key and what is allowed.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

ALGOS = ("maa2c", "mappo", "maacktr", "ldpd")
TEACHER_KINDS = ("none", "expert", "llm")
EXECUTE = ("teacher", "student")
LOGGERS = ("csv", "wandb")


def conf_dir() -> Path:
    """The ``conf/`` directory: the repository's, or the copy shipped inside the package."""
    here = Path(__file__).resolve()
    for cand in (here.parents[2] / "conf", here.parent / "conf"):
        if (cand / "config.yaml").exists():
            return cand
    raise FileNotFoundError("ldpd's conf/ directory was not found next to the package")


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
class AlgoConfig:
    name: str = "maa2c"
    gamma: float = 0.99
    gae_lambda: float = 0.95
    lr: float = 5e-4  # actor
    critic_lr: float = 5e-4
    rms_eps: float = 1e-5
    rms_alpha: float = 0.99
    entropy_coeff: float = 0.01
    critic_coeff: float = 1.0
    max_grad_norm: float = 5.0
    hidden: list = field(default_factory=lambda: [128, 128])
    reward_scale: float = 0.05  # the lineage trains on reward / 20
    epochs: int = 1
    minibatches: int = 1
    clip_epsilon: float = 0.2
    normalize_advantage: bool = False
    kfac: KFACConfig = field(default_factory=KFACConfig)


@dataclass
class EnvConfig:
    backend: str = "highway"
    num_envs: int = 1
    parallel: bool = True
    workers: int = 1  # batched backend: processes stepping the num_envs episodes
    overrides: dict = field(default_factory=dict)  # any ldpd/merge-v0 config key


@dataclass
class TrainConfig:
    episodes: int = 20000
    steps_per_batch: int = 100  # per env: on-policy batches of one episode
    eval_every: int = 200
    eval_episodes: int = 3
    max_minutes: Optional[float] = None  # stop early (the run stays resumable)
    progress: str = "auto"  # auto | bar | log | none


@dataclass
class EvalConfig:
    seeds: list = field(default_factory=lambda: list(range(0, 600, 20)))
    deterministic: bool = True
    interval_seed_offset: int = 100000  # evaluation during training uses other seeds


@dataclass
class TeacherConfig:
    kind: str = "none"
    model: str = "ldpd_expert/v1"
    api_base: Optional[str] = None
    api_key_env: Optional[str] = None
    episodes: int = 2000  # teaching phase (paper: the first 2 000 of 20 000)
    lambda0: float = 10.0
    execute: str = "teacher"  # whose action drives the env while teaching
    # Gradient steps per batch while teaching (epochs x minibatches). The paper's Algorithm 2
    # updates the students inside the time-step loop of the teaching phase; one update per
    # 100-step batch is far too few to imitate the teacher before the first evaluations.
    update_epochs: int = 4
    update_minibatches: int = 4
    epsilon: float = 0.01
    timeout_s: float = 10.0
    num_retries: int = 1
    max_requests: Optional[int] = None
    cache_dir: Optional[str] = None
    cache_mode: str = "readwrite"
    max_turns: int = 4
    use_tools: str = "auto"
    safety_check: bool = True
    n_step: int = 5


@dataclass
class LoggerConfig:
    kind: str = "csv"
    project: str = "ldpd"
    wandb_mode: Optional[str] = None  # None: offline unless WANDB_MODE / an API key says otherwise


@dataclass
class RecordConfig:
    enabled: bool = True
    train_every: int = 100  # record every N-th training episode; 0 turns it off
    episodes_per_file: int = 1


@dataclass
class Config:
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    scenario: int = 1
    density: str = "easy"
    seed: int = 0
    threads: int = 1
    device: str = "cpu"
    safety_check: bool = False  # students use the Safety Checker while exploring
    resume: Optional[str] = None
    checkpoint: Optional[str] = None  # ldpd.evaluate
    driver: Optional[str] = None  # ldpd.evaluate: expert | llm drives every CAV itself
    experiment: str = "paper"


def register() -> None:
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="ldpd_schema", node=Config)


class ExperimentConfigError(ValueError):
    """A bad experiment setting; the message names the key and the allowed values."""


def _positive(cfg: Any, path: str, allow_zero: bool = False) -> None:
    v = cfg
    for part in path.split("."):
        v = getattr(v, part)
    if v is None or isinstance(v, bool) or (v < 0 if allow_zero else v <= 0):
        raise ExperimentConfigError(f"{path}={v!r}: must be {'>= 0' if allow_zero else '> 0'}")


def check(cfg: Any) -> None:
    """Range checks that types cannot express. ``cfg`` is the composed DictConfig."""
    from ldpd.envs.config import validate_config

    a = cfg.algo
    if a.name not in ALGOS:
        raise ExperimentConfigError(f"algo.name={a.name!r}: allowed values are {', '.join(ALGOS)}")
    for key in ("algo.lr", "algo.critic_lr", "algo.rms_eps", "algo.max_grad_norm",
                "algo.reward_scale", "algo.epochs", "algo.minibatches", "algo.clip_epsilon",
                "algo.kfac.lr", "algo.kfac.damping", "algo.kfac.kl_clip", "algo.kfac.Ts",
                "algo.kfac.Tf", "train.episodes", "train.steps_per_batch", "train.eval_every",
                "train.eval_episodes", "env.num_envs", "env.workers", "threads"):
        _positive(cfg, key)
    for key in ("teacher.update_epochs", "teacher.update_minibatches"):
        _positive(cfg, key)
    for key in ("algo.entropy_coeff", "algo.critic_coeff", "teacher.episodes",
                "teacher.lambda0", "teacher.epsilon", "record.train_every"):
        _positive(cfg, key, allow_zero=True)
    if not 0 < a.gamma <= 1:
        raise ExperimentConfigError(f"algo.gamma={a.gamma!r}: must be in (0, 1]")
    if not 0 <= a.gae_lambda <= 1:
        raise ExperimentConfigError(f"algo.gae_lambda={a.gae_lambda!r}: must be in [0, 1]")
    if not list(a.hidden) or any(int(h) <= 0 for h in a.hidden):
        raise ExperimentConfigError(f"algo.hidden={list(a.hidden)!r}: positive layer sizes")
    t = cfg.teacher
    if t.kind not in TEACHER_KINDS:
        raise ExperimentConfigError(
            f"teacher.kind={t.kind!r}: allowed values are {', '.join(TEACHER_KINDS)}")
    if t.execute not in EXECUTE:
        raise ExperimentConfigError(
            f"teacher.execute={t.execute!r}: allowed values are {', '.join(EXECUTE)}")
    if cfg.logger.kind not in LOGGERS:
        raise ExperimentConfigError(
            f"logger.kind={cfg.logger.kind!r}: allowed values are {', '.join(LOGGERS)}")
    if cfg.train.progress not in ("auto", "bar", "log", "none"):
        raise ExperimentConfigError(
            f"train.progress={cfg.train.progress!r}: allowed values are auto, bar, log, none")
    if not list(cfg.eval.seeds):
        raise ExperimentConfigError("eval.seeds=[]: at least one evaluation seed is needed")
    if cfg.env.backend not in ("highway", "batched"):
        raise ExperimentConfigError(
            f"env.backend={cfg.env.backend!r}: allowed values are highway, batched")
    if cfg.env.workers > 1 and cfg.env.backend != "batched":
        raise ExperimentConfigError(
            f"env.workers={cfg.env.workers}: splits env.backend=batched over processes; with "
            f"env.backend={cfg.env.backend} use env.num_envs and env.parallel")
    # The environment's own keys and values (scenario, density and env.overrides).
    validate_config(env_overrides(cfg))


def env_overrides(cfg: Any) -> dict:
    from omegaconf import OmegaConf

    over = OmegaConf.to_container(cfg.env.overrides, resolve=True) if cfg.env.overrides else {}
    return {"scenario": cfg.scenario, "density": cfg.density, **over}
