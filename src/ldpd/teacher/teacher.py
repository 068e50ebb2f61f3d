"""The teacher agent (paper section IV-B): Observation Enhancer -> ReAct Planner -> Safety Checker.

    teacher = Teacher({"model": "ldpd_expert/v1"})   # or Teacher.from_config(cfg.teacher, cfg.safety, cfg.seed)
    d = teacher.decide(env.scene())      # TeacherDecision
    env.step(np.where(d.valid, d.action, 1))
    wandb.log(teacher.stats_dict())

``TeacherDecision`` (A = agent slots):

* ``action`` int64 [A]: the final action (-1 where the slot has no alive CAV);
* ``probs`` float32 [A, 5]: the teacher's distribution for distillation. For an alive slot with
  ``k`` available actions (``scene.action_mask``) and final action ``a``:
  ``p[a] = 1 - epsilon * (k - 1)``, ``p[b] = epsilon`` for every other available ``b``, ``p = 0``
  on masked actions (so every row sums to 1, KL(teacher || student) is finite on the support of
  the student's masked policy, and a one-action row is exactly one-hot). A slot without a CAV gets
  the uniform distribution over its (all-True) mask;
* ``valid`` bool [A]: alive and the teacher produced an action (a fallback counts as produced);
* ``corrected`` bool [A]: the Safety Checker changed the action it was given (the planner's, or
  the fallback);
* ``fallback`` bool [A]: the planner gave no usable action (unparseable, unavailable action,
  timeout, HTTP error, budget, replay miss, max turns ...) and the Safety Checker's safe action
  (``SafetyChecker.safe_action``; IDLE when ``safety.teacher`` is off) was used instead;
* ``reasoning`` list[str] [A]: the model's reasoning (truncated), with the fallback / correction
  appended; "" for empty slots.

Fallbacks are counted per category (``teacher/fallback/<category>``) and logged with the logging
module at INFO once per category per Teacher. API keys never reach stats, logs or reasoning: the
client reads them from the environment at call time only.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ldpd.envs.scene import Scene
from ldpd.schema import nested_config, plain
from ldpd.teacher.enhancer import Enhancer, EnhancerConfig
from ldpd.teacher.config import Query, SafetyConfig, TeacherConfig, use_tools_value
from ldpd.teacher.expert import PROVIDER, ExpertConfig, expert_action, register_expert
from ldpd.teacher.llm import LLMClient
from ldpd.teacher.planner import Planner, PlanResult
from ldpd.teacher.safety_checker import SafetyChecker
from ldpd.vocab import ACTIONS, IDLE

__all__ = ["Teacher", "TeacherDecision", "DEFAULTS", "make_safety_checker", "teacher_probs"]

log = logging.getLogger(__name__)
QUERIES = tuple(q.value for q in Query)


#: The Teacher's keys and defaults: ``ldpd.teacher.config.TeacherConfig``'s fields (less ``kind``, which
#: says whether a run has a teacher), derived from it; the Safety Checker's are ``SafetyConfig``'s.
DEFAULTS: dict[str, Any] = {k: v for k, v in plain(TeacherConfig()).items() if k != "kind"}
SAFETY_DEFAULTS: dict[str, Any] = plain(SafetyConfig())


def safety_settings(safety: Any = None) -> dict:
    """``SafetyConfig``'s values (a node, dataclass, dict of some of its keys, or None)."""
    d = plain(safety)
    unknown = sorted(set(d) - set(SAFETY_DEFAULTS))
    if unknown:
        raise ValueError(f"unknown safety config keys {unknown}; allowed: {', '.join(SAFETY_DEFAULTS)}")
    return {**SAFETY_DEFAULTS, **d}


def make_safety_checker(safety: Any = None, seed: int = 0) -> SafetyChecker:
    """The Safety Checker of ``safety`` (``SafetyConfig``); its priority noise is seeded with
    ``safety.seed``, or ``seed`` (the run's) where that is None."""
    s = safety_settings(safety)
    return SafetyChecker(n_step=int(s["n_step"]), weights=tuple(float(w) for w in s["weights"]),
                         noise_std=float(s["noise_std"]), margin_threshold=s["margin_threshold"],
                         seed=int(seed if s["seed"] is None else s["seed"]),
                         headway_time=float(s["headway_time"]),
                         headway_default=float(s["headway_default"]),
                         margin_cap=float(s["margin_cap"]), follow_up=str(s["follow_up"]))


@dataclass
class TeacherDecision:
    action: np.ndarray  # int64 [A]
    probs: np.ndarray  # float32 [A, 5]
    valid: np.ndarray  # bool [A]
    corrected: np.ndarray  # bool [A]
    fallback: np.ndarray  # bool [A]
    reasoning: list[str]
    plans: list[PlanResult] = field(default_factory=list)
    proposed: np.ndarray | None = None  # int64 [A] what went into the Safety Checker (-1: none)


def teacher_probs(action: np.ndarray, mask: np.ndarray, alive: np.ndarray, epsilon: float) -> np.ndarray:
    """The distillation target (see the module docstring)."""
    A = mask.shape[0]
    probs = np.zeros((A, mask.shape[1]), dtype=np.float64)
    for i in range(A):
        m = mask[i].astype(bool)
        if not m.any():
            m = np.ones_like(m)
        if not alive[i] or action[i] < 0:
            probs[i, m] = 1.0 / m.sum()
            continue
        a = int(action[i])
        if not m[a]:  # should not happen (fallbacks and checker pick available actions)
            m = m.copy()
            m[a] = True
        k = int(m.sum())
        eps = min(float(epsilon), 1.0 / k) if k > 1 else 0.0
        probs[i, m] = eps
        probs[i, a] = 1.0 - eps * (k - 1)
    return probs.astype(np.float32)


class Teacher:
    """See the module docstring. ``cfg``: the teacher's settings (``TeacherConfig``, or a dict
    of some of its keys over :data:`DEFAULTS`); ``safety``: the Safety Checker's
    (``SafetyConfig`` or a dict of some of its keys; ``safety.teacher`` turns the checker on,
    ``safety.n_step`` is also the planner tools' horizon); ``seed``: the run's, for the
    checker's priority noise unless ``safety.seed`` is set."""

    @classmethod
    def from_config(cls, teacher_cfg: Any, safety_cfg: Any = None, seed: int = 0,
                    client: LLMClient | None = None) -> "Teacher":
        """The Teacher of a run's ``teacher`` node (DictConfig or ``TeacherConfig``) and its
        ``safety`` node (None: ``SafetyConfig()``'s defaults)."""
        cfg = plain(teacher_cfg)
        cfg.pop("kind", None)
        return cls(cfg, client=client, safety=safety_cfg, seed=seed)

    def __init__(self, cfg: Any = None, client: LLMClient | None = None, safety: Any = None,
                 seed: int = 0) -> None:
        cfg = plain(cfg)
        unknown = sorted(set(cfg) - set(DEFAULTS))
        if unknown:
            raise ValueError(f"unknown teacher config keys {unknown}; allowed: {', '.join(DEFAULTS)}"
                             + ("; the Safety Checker's keys are in the safety config "
                                f"({', '.join(SAFETY_DEFAULTS)})" if set(unknown) & {
                                    "safety_check", "n_step", "safety"} else ""))
        self.cfg = c = {**DEFAULTS, **cfg}
        self.safety = s = safety_settings(safety)
        if not 0.0 <= float(c["epsilon"]) < 1.0:
            raise ValueError(f"epsilon={c['epsilon']!r}: must be in [0, 1)")
        if str(c["query"]) not in QUERIES or int(c["query_k"]) < 1:
            raise ValueError(f"query={c['query']!r}, query_k={c['query_k']!r}: query is one of "
                             f"{', '.join(QUERIES)} and query_k >= 1")
        try:
            enhancer_cfg = nested_config(c["enhancer"], EnhancerConfig)
            expert_cfg = nested_config(c["expert"], ExpertConfig)
            self.expert_cfg = expert_cfg
        except (TypeError, ValueError) as e:
            raise ValueError(f"teacher enhancer / expert config: {e}") from None
        use_tools = use_tools_value(c["use_tools"])  # True | False | "auto"
        model = str(c["model"])
        supports_tools = c["supports_tools"]
        self.is_expert = model.split("/", 1)[0] == PROVIDER
        if self.is_expert:
            register_expert("ldpd_expert", expert_cfg)
            if supports_tools is None:
                supports_tools = True
        self.client = client or LLMClient(
            model,
            api_base=c["api_base"],
            api_key_env=c["api_key_env"],
            timeout_s=float(c["timeout_s"]),
            num_retries=int(c["num_retries"]),
            max_requests=c["max_requests"],
            cache_dir=c["cache_dir"],
            cache_mode=str(c["cache_mode"]),
            temperature=float(c["temperature"]),
            max_tokens=int(c["max_tokens"]),
            concurrency=int(c["concurrency"]),
            supports_tools=supports_tools,
            round_timeout_s=c["round_timeout_s"],
            breaker_failures=c["breaker_failures"],
            breaker_cooldown_s=float(c["breaker_cooldown_s"]),
            setup_failures=c["setup_failures"],
            retry_backoff_s=float(c["retry_backoff_s"]),
            straggler_factor=c["straggler_factor"],
            straggler_min_s=float(c["straggler_min_s"]),
            dedupe=bool(c["dedupe"]),
        )
        self.enhancer = Enhancer(enhancer_cfg)
        self.planner = Planner(self.client, max_turns=int(c["max_turns"]), use_tools=use_tools,
                               enhancer=self.enhancer, n_step=int(s["n_step"]),
                               loose_parse=bool(c["loose_parse"]),
                               tools_warn_after=int(c["tools_warn_after"]))
        # seeded priority noise: reproducible runs
        self.checker = make_safety_checker(s, seed) if s["teacher"] else None
        self.epsilon = float(c["epsilon"])
        self.counters: dict[str, float] = {"decisions": 0, "cav_decisions": 0, "fallbacks": 0, "corrections": 0,
                                           "expert_answers": 0,
                                           "tool_calls": 0, "turns": 0, "decide_s": 0.0, "planner_s": 0.0,
                                           "safety_s": 0.0}
        self.fallback_counts: dict[str, int] = {}
        self._logged: set[str] = set()

    def __repr__(self) -> str:
        return f"Teacher(model={self.client.model!r}, safety_check={self.checker is not None})"

    # ------------------------------------------------------------------------------------------
    def decide(self, scene: Scene) -> TeacherDecision:
        return self.decide_many([scene])[0]

    def decide_many(self, scenes: list[Scene]) -> list[TeacherDecision]:
        """The decisions for several scenes (the envs of a batch): the planner asks about the
        CAVs of all of them in one concurrent round per turn; the Safety Checker then corrects
        each scene in order (the same noise stream as one ``decide`` after the other)."""
        t0 = time.perf_counter()
        records = [self.enhancer.enhance(sc) for sc in scenes]
        asks = [[self._asks(sc, r) for r in recs] for sc, recs in zip(scenes, records)]
        ask = [[r for r, a in zip(recs, ak) if a] for recs, ak in zip(records, asks)]
        plans = self.planner.plan_many(scenes, ask) if any(ask) else [[] for _ in scenes]
        for k, (sc, recs, ak) in enumerate(zip(scenes, records, asks)):
            plans[k] = plans[k] + [self._expert_plan(sc, r) for r, a in zip(recs, ak) if not a]
        self.counters["planner_s"] += time.perf_counter() - t0
        out = [self._finish(sc, p) for sc, p in zip(scenes, plans)]
        self.counters["decide_s"] += time.perf_counter() - t0
        return out

    def _finish(self, scene: Scene, plans: list[PlanResult]) -> TeacherDecision:
        """One scene's decision from its plans: fallbacks, the Safety Checker, the probs."""
        t1 = time.perf_counter()
        A = int(scene.agent_vehicle.shape[0])
        alive = scene.agent_vehicle >= 0
        mask = np.asarray(scene.action_mask, dtype=bool)
        proposed = np.full(A, IDLE, dtype=np.int64)
        fallback = np.zeros(A, dtype=bool)
        reasoning = [""] * A
        for p in plans:
            reasoning[p.slot] = p.reason
            self.counters["tool_calls"] += len(p.tool_calls)
            self.counters["turns"] += p.turns
            if p.ok:
                proposed[p.slot] = int(p.action)
            else:
                fallback[p.slot] = True
                self._count_fallback(p.error or "error", p)
        if fallback.any():
            safe = self._safe_actions(scene)
            proposed[fallback] = safe[fallback]
        final = proposed.copy()
        if self.checker is not None and alive.any():
            res = self.checker.check(scene, proposed.copy())
            final = np.asarray(res.actions, dtype=np.int64).reshape(-1).copy()
        t2 = time.perf_counter()
        # never hand out a masked action
        for i in np.flatnonzero(alive):
            if not mask[i, final[i]]:
                final[i] = IDLE
        corrected = alive & (final != proposed)
        for i in np.flatnonzero(alive):
            extra = []
            if fallback[i]:
                p = next((q for q in plans if q.slot == i), None)
                extra.append(f"[fallback ({p.error if p else 'no plan'}): {ACTIONS[proposed[i]]}]")
            if corrected[i]:
                extra.append(f"[Safety Checker: {ACTIONS[proposed[i]]} -> {ACTIONS[final[i]]}]")
            if extra:
                reasoning[i] = (reasoning[i] + " " + " ".join(extra)).strip()
        action = np.where(alive, final, -1).astype(np.int64)
        valid = alive.copy()
        probs = teacher_probs(action, mask, alive, self.epsilon)
        self.counters["decisions"] += 1
        self.counters["cav_decisions"] += int(alive.sum())
        self.counters["fallbacks"] += int(fallback.sum())
        self.counters["corrections"] += int(corrected.sum())
        self.counters["safety_s"] += t2 - t1
        return TeacherDecision(action=action, probs=probs, valid=valid, corrected=corrected, fallback=fallback,
                               reasoning=reasoning, plans=plans, proposed=np.where(alive, proposed, -1))

    def _asks(self, scene: Scene, rec) -> bool:
        """Does this CAV ask the LLM now (``teacher.query``)? The expert through the ReAct loop
        obeys it too: its answers equal ``expert_action``, so the labels stay the same and only
        the requests change (what a setting saves, measured on the real pipeline)."""
        q = str(self.cfg["query"])
        if q == "every":
            return True
        if q == "conflict":
            return rec.role in ("ramp", "merge") or any(c.level != "safe" for c in rec.conflicts)
        return int(scene.step) % int(self.cfg["query_k"]) == 0

    def _expert_plan(self, scene: Scene, rec) -> PlanResult:
        """The offline expert's answer for a CAV that does not ask (no request)."""
        action, thought = expert_action(scene, rec.vehicle_id, self.expert_cfg)
        self.counters["expert_answers"] += 1
        return PlanResult(slot=rec.slot, vehicle_id=rec.vehicle_id, action=int(action),
                          action_name=ACTIONS[int(action)], proposed=int(action),
                          reason=f"[expert] {thought}", parse_source="expert")

    def _safe_actions(self, scene: Scene) -> np.ndarray:
        A = int(scene.agent_vehicle.shape[0])
        if self.checker is not None:
            return np.asarray(self.checker.safe_action(scene), dtype=np.int64).reshape(-1)
        return np.full(A, IDLE, dtype=np.int64)

    def _count_fallback(self, category: str, plan: PlanResult) -> None:
        self.fallback_counts[category] = self.fallback_counts.get(category, 0) + 1
        if category not in self._logged:
            self._logged.add(category)
            log.info("teacher: planner gave no usable action (%s) for CAV #%d at the first occurrence; "
                     "falling back to the Safety Checker's safe action (logged once per category)",
                     category, plan.vehicle_id)

    # ------------------------------------------------------------------------------------------
    def stats_dict(self, prefix: str = "teacher/") -> dict[str, float]:
        """Flat metrics: the client's counters (``requests``, ``cache_hits``, ``errors/<cat>``,
        ``prompt_tokens``, ``cost``, ``latency_s``, ...), ``tokens``, ``fallbacks``,
        ``fallback/<category>``, ``corrections``, ``decisions``, ``cav_decisions``, ``tool_calls``,
        ``turns``, timings, and the Safety Checker's numeric stats under ``safety/``."""
        out: dict[str, float] = dict(self.client.stats_dict(prefix=prefix))
        out[prefix + "tokens"] = int(out.get(prefix + "prompt_tokens", 0) + out.get(prefix + "completion_tokens", 0))
        for k, v in self.counters.items():
            out[prefix + k] = float(v) if isinstance(v, float) else int(v)
        for cat, n in sorted(self.fallback_counts.items()):
            out[f"{prefix}fallback/{cat}"] = int(n)
        n = max(int(self.counters["cav_decisions"]), 1)
        out[prefix + "fallback_rate"] = self.counters["fallbacks"] / n
        out[prefix + "correction_rate"] = self.counters["corrections"] / n
        out[prefix + "requests_per_decision"] = out.get(prefix + "calls", 0) / max(int(self.counters["decisions"]), 1)
        # the planner's own counters (parse rules, tool answers) under planner/: its turns and
        # tool_calls count per request, the teacher's above per decision
        out.update(self.planner.stats_dict(prefix + "planner/"))
        stats = getattr(self.checker, "stats", None) if self.checker is not None else None
        if stats is not None and not isinstance(stats, dict):
            stats = getattr(stats, "__dict__", None)
        for k, v in (stats or {}).items():
            if isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
                out[f"{prefix}safety/{k}"] = float(v)
        return out

    def reset_stats(self) -> None:
        self.client.reset_stats()
        for k in self.counters:
            self.counters[k] = 0.0 if isinstance(self.counters[k], float) else 0
        self.fallback_counts.clear()
