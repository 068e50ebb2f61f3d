"""The teacher's config schemas: its own settings, the teaching schedule, the Safety Checker.

``teacher.*`` is ``TeacherConfig`` (model, LLM client, planner, and the Observation Enhancer's
and the expert model's parameters, read from their frozen dataclasses), ``teaching.*`` is
``TeachingConfig`` (how long and how the students are taught) and ``safety.*`` is
``SafetyConfig`` (the one Safety Checker config, for the teacher's checker and the students'
shield). Choices are Enums, so Hydra names the allowed values of a bad one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, List, Optional, Union

from ldpd.schema import ExperimentConfigError, settable

from .enhancer import EnhancerConfig
from .expert import ExpertConfig


class TeacherKind(StrEnum):
    none = "none"
    expert = "expert"  # the offline ReAct planner model ldpd_expert/v1
    llm = "llm"  # any litellm model


class CacheMode(StrEnum):  # ldpd.teacher.llm.CACHE_MODES
    readwrite = "readwrite"
    read = "read"
    replay = "replay"
    off = "off"


class Engine(StrEnum):
    auto = "auto"  # vectorised for the offline expert (ldpd_expert/...), react for an LLM
    vectorised = "vectorised"  # the expert's decision on arrays, all envs at once (no requests)
    react = "react"  # the ReAct loop through litellm (what a real LLM uses; the expert too)


class Query(StrEnum):
    every = "every"  # every alive CAV asks the LLM at every step
    conflict = "conflict"  # only CAVs with a non-safe conflict, or on the ramp / merge lane
    every_k = "every_k"  # a CAV asks every query_k-th step; otherwise the expert answers


class Execute(StrEnum):
    teacher = "teacher"  # the teacher's action drives the env (its demonstrations fill the buffer)
    student = "student"  # the student acts; the teacher only enters the KL term


class FollowUp(StrEnum):  # ldpd.sim.physics.FOLLOW_UPS
    idle = "idle"
    repeat = "repeat"


USE_TOOLS = ("auto", "true", "false")
# teaching.labels: sync (every step waits for the teacher's labels; deterministic) or async (the
# collector does not wait; labels missing at the update are teacher_valid=False). A plain string:
# "async" is a Python keyword, so it cannot name an Enum member for Hydra.
LABELS = ("sync", "async")
EXTRA_STEPS = ("full", "kl")


#: teacher.enhancer.*: the Observation Enhancer's parameters (``ldpd.teacher.enhancer``)
EnhancerSettings = settable(EnhancerConfig, "EnhancerSettings")
#: teacher.expert.*: the in-process expert planner model's parameters (``ldpd.teacher.expert``)
ExpertSettings = settable(ExpertConfig, "ExpertSettings")


@dataclass
class TeacherConfig:
    """The teacher's own settings (``ldpd.teacher.teacher.Teacher.from_config``)."""

    kind: TeacherKind = TeacherKind.none
    model: str = "ldpd_expert/v1"
    # how the expert decides: vectorised (the same decisions, no chat round trips) or react
    engine: Engine = Engine.auto
    # the LLM client (ldpd.teacher.llm.LLMClient)
    api_base: Optional[str] = None
    api_key_env: Optional[str] = None  # the variable holding the key (never the key itself)
    timeout_s: float = 10.0
    num_retries: int = 1
    max_requests: Optional[int] = None  # a budget of real calls; None: unlimited
    cache_dir: Optional[str] = None
    cache_mode: CacheMode = CacheMode.readwrite
    temperature: float = 0.0
    max_tokens: int = 512
    concurrency: int = 16
    supports_tools: Optional[bool] = None  # None: True for the in-process expert, else litellm's
    round_timeout_s: Optional[float] = None  # a round's deadline: stragglers fall back (deadline)
    breaker_failures: Optional[int] = 5  # consecutive endpoint failures that open the breaker
    breaker_cooldown_s: float = 30.0  # how long an open breaker answers circuit_open
    setup_failures: Optional[int] = 3  # identical setup errors that stop the run (LLMSetupError)
    retry_backoff_s: float = 0.25
    dedupe: bool = True  # identical prompts within a round are sent once
    # cut an attempt in flight > factor x the endpoint's median latency (deadline); None: off
    straggler_factor: Optional[float] = None
    straggler_min_s: float = 0.25
    # the ReAct planner
    max_turns: int = 4
    use_tools: Union[bool, str] = "auto"  # true | false | auto (USE_TOOLS)
    loose_parse: bool = False  # accept an action only mentioned in free text (no Final Answer:)
    # which CAVs ask the LLM; the others take the offline expert's action (counted)
    query: Query = Query.every
    query_k: int = 5  # query=every_k: ask on steps 0, k, 2k, ...
    tools_warn_after: int = 20  # warn once when this many tool requests got no tool call
    # the distillation target: 1 - epsilon (k - 1) on the teacher's action, epsilon elsewhere
    epsilon: float = 0.01
    enhancer: EnhancerSettings = field(default_factory=EnhancerSettings)  # type: ignore[valid-type]
    expert: ExpertSettings = field(default_factory=ExpertSettings)  # type: ignore[valid-type]


@dataclass
class TeachingConfig:
    """The teaching schedule: how long the teacher teaches, and how the students learn from it."""

    episodes: int = 2000  # the teaching phase (paper: the first 2 000 of 20 000)
    lambda0: float = 10.0  # the KL weight at episode 0, decaying linearly to 0 at `episodes`
    # Not the paper's (its students learn alone after teaching): lambda never falls below this,
    # so the teacher keeps labelling and the students keep lambda_floor x KL to the end. The
    # extra steps stay in the teaching phase; needs execute=student (else the teacher drives).
    lambda_floor: float = 0.0
    # With lambda_floor: 0 holds the floor to the end; an episode after `episodes` decays it
    # linearly to 0 there, and the teacher stops labelling from then on.
    lambda_floor_until: int = 0
    execute: Execute = Execute.teacher  # whose action drives the env while teaching
    # Gradient steps per batch while teaching (epochs x minibatches). The paper's Algorithm 2
    # updates the students inside the time-step loop of the teaching phase; one update per
    # 100-step batch is far too few to imitate the teacher before the first evaluations.
    update_epochs: int = 4
    update_minibatches: int = 4
    # What the steps beyond the algorithm's own (1 x 1 for MAA2C) minimise: full, the whole loss
    # J + lambda KL (as before); kl, only lambda KL, so the extra steps distil and the RL
    # objective keeps the algorithm's own step count. Suspect behind the collapse at the end of
    # teaching, where lambda is ~0 and 16 unclipped A2C steps per batch remain (results/README.md).
    extra_steps: str = "full"  # EXTRA_STEPS
    # With execute=student the teacher's labels only enter the KL term, so a slow LLM need not
    # hold the collector: labels=async asks in a background thread, and the update waits at most
    # label_wait_s for the labels of its batch (the rest are teacher_valid=False, counted).
    labels: str = "sync"  # LABELS
    label_wait_s: float = 0.0


@dataclass
class SafetyConfig:
    """The Safety Checker (``ldpd.teacher.safety_checker.SafetyChecker``): where it runs, and its
    parameters (the same for the teacher's checker and the students' shield)."""

    teacher: bool = True  # the teacher's checker corrects its planner's answers
    students: bool = False  # the students' own actions are shielded while they explore
    n_step: int = 5  # prediction horizon T_n in decision steps (also the planner tools' default)
    weights: List[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])  # priority a1, a2, a3
    noise_std: float = 0.001  # priority noise sigma
    margin_threshold: Optional[float] = 0.0  # m; None: predicted collisions only
    headway_time: float = 1.2
    headway_default: float = 60.0
    margin_cap: float = 60.0
    follow_up: FollowUp = FollowUp.idle
    seed: Optional[int] = None  # the priority noise's seed; None: the run's seed


def use_tools_value(v: Any) -> bool | str:
    """``teacher.use_tools`` as the planner takes it: True, False or "auto"."""
    s = str(v).strip().lower()
    if s not in USE_TOOLS:
        raise ExperimentConfigError(
            f"teacher.use_tools={v!r}: allowed values are {', '.join(USE_TOOLS)}")
    return {"true": True, "false": False}.get(s, "auto")
