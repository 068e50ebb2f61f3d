"""Experiment configuration: dataclass schemas (types and defaults) in Hydra's ConfigStore.

Every key, its type and its default are defined here, once; ``conf/`` YAML picks options (which
teacher, which logger, which experiment budget) and sets what an option changes. Hydra rejects
an unknown key or a wrongly typed value (a choice outside its Enum, with the allowed values);
``check`` adds the range checks a type cannot express, before any work starts, with a message
naming the key and what is allowed.

The config tree, as a user types it (``python -m ldpd.run algo=mappo teaching.episodes=500``):

* ``algo``: one schema per algorithm (``ALGORITHMS``: name -> (config class, Algorithm class));
  ``algo=NAME`` picks it, so ``algo.kfac.lr`` exists with ``algo=maacktr`` only;
* ``teacher``: the teacher's own settings (``TeacherConfig``: model, client, planner, the
  Observation Enhancer's and the expert model's parameters);
* ``teaching``: the teaching schedule (``TeachingConfig``: episodes, lambda0, who executes,
  gradient steps while teaching);
* ``safety``: the one Safety Checker config (``SafetyConfig``), for the teacher's checker
  (``safety.teacher``) and the students' shield (``safety.students``);
* ``env``, ``train``, ``eval``, ``logger``, ``record`` and the plain top-level values.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from ldpd.envs.config import RUN_ENV_KEYS, validate_config
from ldpd.schema import ExperimentConfigError, nested_config, plain  # noqa: F401  (re-exported)
from ldpd.students.config import (ALGORITHMS, AlgoConfig, KFACConfig, LDPDConfig,  # noqa: F401
                                  MAA2CConfig, MAACKTRConfig, MAPPOConfig, REWARD_TYPES,
                                  algo_config, algo_schema)
from ldpd.teacher.config import (EXTRA_STEPS, USE_TOOLS, CacheMode, Execute, FollowUp,  # noqa: F401
                                 LABELS,
                                 SafetyConfig, TeacherConfig, TeacherKind, TeachingConfig,
                                 use_tools_value)
from ldpd.dilu import DiLuConfig
from ldpd.teacher.enhancer import EnhancerConfig
from ldpd.teacher.expert import ExpertConfig

LOGGERS = ("csv", "wandb")


def conf_dir() -> Path:
    """The ``conf/`` directory: the repository's, or the copy shipped inside the package."""
    here = Path(__file__).resolve()
    for cand in (here.parents[2] / "conf", here.parent / "conf"):
        if (cand / "config.yaml").exists():
            return cand
    raise FileNotFoundError("ldpd's conf/ directory was not found next to the package")


# ----------------------------------------------------------------------------------------------
# the rest of a run
# ----------------------------------------------------------------------------------------------
@dataclass
class EnvConfig:
    # batched: ldpd's exact simulator (ldpd.sim, the same episodes as highway-env, 1800/1800);
    # highway: highway-env itself (its renderer, and for checking)
    backend: str = "batched"
    num_envs: int = 1
    parallel: bool = True
    workers: int = 1  # batched backend: processes stepping the num_envs episodes
    # The lanes' speed limit (m/s). highway-env 1.12.1's IDM caps an HV's target speed at it;
    # the lineage's vendored highway-env did not, so its HVs kept their initial 25-27 m/s. 30
    # gives the lineage's HVs; 20 (highway-env's lane default, and ours before) holds them to
    # 20 m/s, where no CAV behind one reaches the paper's 27-28 m/s (docs/env.md).
    speed_limit: float = 30.0
    # Whether a vehicle past the road's end (x 520) leaves it. The lineage's env (MARL_CAVs'
    # merge_env_v1) never removed one: an episode runs its 100 steps unless a CAV crashes, and
    # CAVs that passed the end drive on, earning the speed reward, in the reward and the average
    # speed. So false is the lineage's episode, where the paper's figures come from; true (ours
    # before the seventh session) ends a CAV's episode at the end of the road (docs/env.md).
    remove_exited: bool = False
    # The CAV and HV counts per density: paper (the paper's text: 2-4, 4-6, 6-8 CAVs and HVs)
    # or lineage (MARL_CAVs' env: easy 1-3 + 1-3, medium 2-4 + 2-4, hard 4-6 + 3-5), where the
    # paper's figures come from: trained in lineage counts, s1 easy MAA2C and LDPD reach their
    # Table II rows (66.6 / 78.0 against 67.52 / 80.44; results/README.md).
    traffic: str = "paper"
    overrides: dict = field(default_factory=dict)  # any ldpd/merge-v0 config key


@dataclass
class TrainConfig:
    episodes: int = 20000
    steps_per_batch: int = 100  # per env: on-policy batches of one episode
    # batch: one update on the whole batch of num_envs episodes; episode: one update per env
    # of the batch, on that env's steps_per_batch steps. With one env both are the paper's one
    # update per 100-step episode. With 8, `episode` makes eight updates on data the policy of
    # before the first collected (A2C is on-policy): at the paper's budget it ended worse for
    # MAA2C and LDPD (results/README.md), and one env did no better than `batch` at 8 by
    # episode 5 000 (results/schedule_s1_easy_quarter). So `batch` is the default.
    update_schedule: str = "batch"
    eval_every: int = 200
    eval_episodes: int = 3
    max_minutes: Optional[float] = None  # stop early (the run stays resumable)
    progress: str = "auto"  # auto | bar | log | none


@dataclass
class EvalConfig:
    seeds: list = field(default_factory=lambda: list(range(0, 600, 20)))
    # false: actions sampled from the policy, as the lineage evaluates (MARL_CAVs' `action()`
    # draws with np.random.choice) and so the paper's numbers. The same final checkpoints,
    # scored both ways on the 30 final seeds, scored +3 to +62 higher sampled on 5 of 7
    # groups of results/README.md, where the argmax policy gets stuck; -1.0 and -3.3 on the
    # other 2 (LDPD s1 easy and hard). true: argmax actions (every run before this default).
    deterministic: bool = False
    interval_seed_offset: int = 100000  # evaluation during training uses other seeds
    # fixed: the same train.eval_episodes seeds at every point (the lineage's test_seeds);
    # rotating: new ones at each point (offset + eval_episodes x point), so that a window of
    # points averages many episodes, not the same few (the fixed ones rank late policies
    # differently from 300 held-out seeds, results/heldout.md)
    interval_seeds: str = "fixed"
    backend: Optional[str] = None  # highway | batched; None: the run's env.backend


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
    algo: AlgoConfig = MISSING  # the `algo` group picks one of ALGORITHMS' schemas
    env: EnvConfig = field(default_factory=EnvConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    teaching: TeachingConfig = field(default_factory=TeachingConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    scenario: int = 1
    density: str = "easy"
    seed: int = 0
    threads: int = 1
    device: str = "cpu"
    resume: Optional[str] = None
    checkpoint: Optional[str] = None  # ldpd.evaluate
    driver: Optional[str] = None  # ldpd.evaluate: expert | llm | dilu | random drives every CAV
    dilu: DiLuConfig = field(default_factory=DiLuConfig)  # ldpd.evaluate driver=dilu
    experiment: str = "paper"


def register() -> None:
    """The root schema as ``ldpd_schema``, and each algorithm's as option ``algo=NAME``."""
    cs = ConfigStore.instance()
    cs.store(name="ldpd_schema", node=Config)
    for name, (schema, _) in ALGORITHMS.items():
        cs.store(group="algo", name=name, node=schema)


# ----------------------------------------------------------------------------------------------
# checks
# ----------------------------------------------------------------------------------------------
def _get(cfg: Any, path: str) -> Any:
    v = cfg
    for part in path.split("."):
        v = getattr(v, part)
    return v


def _positive(cfg: Any, path: str, allow_zero: bool = False) -> None:
    v = _get(cfg, path)
    if v is None or isinstance(v, bool) or (v < 0 if allow_zero else v <= 0):
        raise ExperimentConfigError(f"{path}={v!r}: must be {'>= 0' if allow_zero else '> 0'}")


INTERVAL_SEEDS = ("fixed", "rotating")


def _choice(path: str, value: Any, allowed) -> None:
    if value not in allowed:
        raise ExperimentConfigError(
            f"{path}={value!r}: allowed values are {', '.join(map(str, allowed))}")


POSITIVE = ("algo.lr", "algo.critic_lr", "algo.rms_eps", "algo.max_grad_norm",
            "algo.reward_scale", "algo.epochs", "algo.minibatches", "algo.clip_epsilon",
            "algo.kfac.lr", "algo.kfac.damping", "algo.kfac.kl_clip", "algo.kfac.Ts",
            "algo.kfac.Tf", "train.episodes", "train.steps_per_batch", "train.eval_every",
            "train.eval_episodes", "env.num_envs", "env.workers", "threads",
            "teaching.update_epochs", "teaching.update_minibatches", "teacher.timeout_s",
            "teacher.max_turns", "teacher.max_tokens", "teacher.concurrency", "teacher.query_k", "safety.n_step",
            "safety.margin_cap")
NON_NEGATIVE = ("algo.entropy_coeff", "algo.critic_coeff", "teaching.episodes",
                "teaching.lambda0", "teaching.lambda_floor", "teaching.lambda_floor_until",
                "teaching.label_wait_s", "teacher.epsilon", "teacher.num_retries",
                "teacher.temperature", "safety.noise_std", "record.train_every")


def _present(cfg: Any, path: str) -> bool:
    head, _, leaf = path.rpartition(".")
    try:
        node = _get(cfg, head) if head else cfg
    except AttributeError:
        return False
    return leaf in node


def check(cfg: Any) -> None:
    """Range checks that types cannot express. ``cfg`` is the composed DictConfig."""
    unknown_keys(cfg)
    a = cfg.algo
    schema = algo_schema(a.name)
    if OmegaConf.get_type(a) is not schema:
        raise ExperimentConfigError(
            f"algo.name={a.name!r} on the {OmegaConf.get_type(a).__name__} schema: pick the "
            f"algorithm with algo=NAME ({', '.join(ALGORITHMS)}), not algo.name")
    for key in POSITIVE:
        if _present(cfg, key):
            _positive(cfg, key)
    for key in NON_NEGATIVE:
        if _present(cfg, key):
            _positive(cfg, key, allow_zero=True)
    if not 0 < a.gamma <= 1:
        raise ExperimentConfigError(f"algo.gamma={a.gamma!r}: must be in (0, 1]")
    if not 0 <= a.gae_lambda <= 1:
        raise ExperimentConfigError(f"algo.gae_lambda={a.gae_lambda!r}: must be in [0, 1]")
    if not list(a.hidden) or any(int(h) <= 0 for h in a.hidden):
        raise ExperimentConfigError(f"algo.hidden={list(a.hidden)!r}: positive layer sizes")
    _choice("algo.reward_type", a.reward_type, REWARD_TYPES)
    t = cfg.teacher
    _choice("teacher.kind", t.kind, list(TeacherKind))
    _choice("teacher.cache_mode", t.cache_mode, list(CacheMode))
    _choice("teaching.execute", cfg.teaching.execute, list(Execute))
    _choice("eval.interval_seeds", cfg.eval.interval_seeds, INTERVAL_SEEDS)
    _choice("teaching.labels", cfg.teaching.labels, LABELS)
    _choice("teaching.extra_steps", cfg.teaching.extra_steps, EXTRA_STEPS)
    if cfg.teaching.labels == "async" and cfg.teaching.execute != Execute.student:
        raise ExperimentConfigError(
            f"teaching.labels=async with teaching.execute={cfg.teaching.execute}: the teacher's "
            "action is executed at the step it labels; asynchronous labels need "
            "teaching.execute=student")
    floor = cfg.teaching.lambda_floor
    if floor > cfg.teaching.lambda0:
        raise ExperimentConfigError(
            f"teaching.lambda_floor={floor!r} above teaching.lambda0={cfg.teaching.lambda0!r}: "
            "the floor is what lambda decays to, at most lambda0")
    if floor > 0 and cfg.teaching.execute != Execute.student:
        raise ExperimentConfigError(
            f"teaching.lambda_floor={floor!r} with teaching.execute={cfg.teaching.execute}: the "
            "teacher would drive to the end and the students never act; use "
            "teaching.execute=student")
    until = cfg.teaching.lambda_floor_until
    if until and (floor <= 0 or until <= cfg.teaching.episodes):
        raise ExperimentConfigError(
            f"teaching.lambda_floor_until={until!r} needs teaching.lambda_floor > 0 (got "
            f"{floor!r}) and an episode after teaching.episodes={cfg.teaching.episodes!r}, where "
            "the floor has decayed to 0; 0 holds the floor to the end")
    use_tools_value(t.use_tools)
    from ldpd.native import kernel  # the environment's LDPD_SIM_KERNEL, before any work

    try:
        kernel()
    except ValueError as e:
        raise ExperimentConfigError(str(e)) from None
    if not t.epsilon < 1:
        raise ExperimentConfigError(f"teacher.epsilon={t.epsilon!r}: must be in [0, 1)")
    if t.max_requests is not None and t.max_requests < 0:
        raise ExperimentConfigError(f"teacher.max_requests={t.max_requests!r}: must be >= 0")
    if t.round_timeout_s is not None and not t.round_timeout_s > 0:
        raise ExperimentConfigError(f"teacher.round_timeout_s={t.round_timeout_s!r}: must be > 0 or null (no deadline)")
    if t.straggler_factor is not None and not t.straggler_factor > 1:
        raise ExperimentConfigError(f"teacher.straggler_factor={t.straggler_factor!r}: must be > 1 or null (off)")
    if not t.straggler_min_s >= 0:
        raise ExperimentConfigError(f"teacher.straggler_min_s={t.straggler_min_s!r}: must be >= 0")
    _check_nested(t.enhancer, EnhancerConfig, "teacher.enhancer")
    _check_nested(t.expert, ExpertConfig, "teacher.expert")
    s = cfg.safety
    _choice("safety.follow_up", s.follow_up, list(FollowUp))
    if len(s.weights) != 3:
        raise ExperimentConfigError(f"safety.weights={list(s.weights)!r}: three weights "
                                    "(a1, a2, a3)")
    if cfg.logger.kind not in LOGGERS:
        raise ExperimentConfigError(
            f"logger.kind={cfg.logger.kind!r}: allowed values are {', '.join(LOGGERS)}")
    _choice("train.update_schedule", cfg.train.update_schedule, ("episode", "batch"))
    if cfg.train.progress not in ("auto", "bar", "log", "none"):
        raise ExperimentConfigError(
            f"train.progress={cfg.train.progress!r}: allowed values are auto, bar, log, none")
    if not list(cfg.eval.seeds):
        raise ExperimentConfigError("eval.seeds=[]: at least one evaluation seed is needed")
    if cfg.env.backend not in ("highway", "batched"):
        raise ExperimentConfigError(
            f"env.backend={cfg.env.backend!r}: allowed values are highway, batched")
    if cfg.eval.backend not in (None, "highway", "batched"):
        raise ExperimentConfigError(
            f"eval.backend={cfg.eval.backend!r}: allowed values are highway, batched (or null: "
            "the run's env.backend)")
    if cfg.env.workers > 1 and cfg.env.backend != "batched":
        raise ExperimentConfigError(
            f"env.workers={cfg.env.workers}: splits env.backend=batched over processes; with "
            f"env.backend={cfg.env.backend} use env.num_envs and env.parallel")
    # The environment's own keys and values (scenario, density and env.overrides).
    validate_config(env_overrides(cfg))


def unknown_keys(node: Any, path: str = "") -> None:
    """Hydra's ``+key=value`` adds a key even to a typed node; a key its schema does not have
    is an error here, with the keys that node allows."""
    if not isinstance(node, DictConfig):
        return
    schema = OmegaConf.get_type(node)
    if not (dataclasses.is_dataclass(schema) and isinstance(schema, type)):
        return  # a plain dict node (env.overrides: the env checks its own keys)
    allowed = [f.name for f in dataclasses.fields(schema)]
    for key in node.keys():
        full = f"{path}{key}"
        if key not in allowed:
            raise ExperimentConfigError(
                f"{full}: not a key of {schema.__name__} ({path.rstrip('.') or 'the config'}); "
                f"allowed: {', '.join(allowed)}")
        unknown_keys(node._get_node(key), f"{full}.")


def _check_nested(node: Any, cls: type, path: str) -> None:
    """The dataclass's own checks (``__post_init__``), with the key in the message."""
    try:
        nested_config(node, cls)
    except (TypeError, ValueError) as e:
        raise ExperimentConfigError(f"{path}: {e}") from None


def env_overrides(cfg: Any) -> dict:
    over = OmegaConf.to_container(cfg.env.overrides, resolve=True) if cfg.env.overrides else {}
    own = {k: cfg.env[k] for k in RUN_ENV_KEYS}
    for k, v in own.items():
        if k in over and over[k] != v:
            # two places for one value: say which one counts rather than pick one silently
            raise ExperimentConfigError(
                f"env.overrides.{k}={over[k]} disagrees with env.{k}={v}: set "
                f"env.{k}={str(over[k]).lower() if isinstance(over[k], bool) else over[k]} "
                "instead")
    return {"scenario": cfg.scenario, "density": cfg.density, **own, **over}


def compose_config(overrides: list[str]):
    """The config ``python -m ldpd.run OVERRIDES...`` trains with, checked (Hydra's compose
    API), for scripts and benchmarks that build a ``Trainer`` themselves."""
    from hydra import compose, initialize_config_dir  # hydra's global state: only when asked
    from hydra.core.global_hydra import GlobalHydra

    register()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    resolve_implied(cfg)
    check(cfg)
    return cfg


def resolve_implied(cfg: Any) -> None:
    """What the paper's names imply: ``algo=ldpd`` brings the teacher (expert unless chosen)."""
    if cfg.algo.name == "ldpd" and cfg.teacher.kind == "none":
        cfg.teacher.kind = "expert"
