"""The teacher agent (paper section IV-B): Observation Enhancer -> ReAct Planner -> Safety Checker.

    teacher = Teacher({"model": "ldpd_expert/v1"})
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
  (``SafetyChecker.safe_action``; IDLE when ``safety_check`` is off) was used instead;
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
from ldpd.teacher.enhancer import ACTIONS, Enhancer, EnhancerConfig
from ldpd.teacher.llm import LLMClient
from ldpd.teacher.planner import Planner, PlanResult

__all__ = ["Teacher", "TeacherDecision", "DEFAULTS", "teacher_probs"]

log = logging.getLogger(__name__)

IDLE = 1
N_ACTIONS = len(ACTIONS)

DEFAULTS: dict[str, Any] = {
    "model": "ldpd_expert/v1",
    "api_base": None,
    "api_key_env": None,
    "timeout_s": 10.0,
    "num_retries": 1,
    "max_requests": None,
    "cache_dir": None,
    "cache_mode": "readwrite",
    "max_turns": 4,
    "use_tools": "auto",
    "supports_tools": None,  # None: True for the in-process expert, else litellm's registry
    "safety_check": True,
    "n_step": 5,
    "epsilon": 0.01,
    "temperature": 0.0,
    "max_tokens": 512,
    "concurrency": 16,
    "enhancer": {},  # EnhancerConfig fields
    "expert": {},  # ExpertConfig fields (model ldpd_expert/...)
    "safety": {},  # extra SafetyChecker keyword arguments (default seed 0)
}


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
    """See the module docstring; ``cfg`` is a plain dict over :data:`DEFAULTS`."""

    def __init__(self, cfg: dict | None = None, client: LLMClient | None = None) -> None:
        unknown = sorted(set(cfg or {}) - set(DEFAULTS))
        if unknown:
            raise ValueError(f"unknown teacher config keys {unknown}; allowed: {', '.join(DEFAULTS)}")
        self.cfg = {**DEFAULTS, **(cfg or {})}
        c = self.cfg
        if not 0.0 <= float(c["epsilon"]) < 1.0:
            raise ValueError(f"epsilon={c['epsilon']!r}: must be in [0, 1)")
        model = str(c["model"])
        supports_tools = c["supports_tools"]
        if model.split("/", 1)[0] == "ldpd_expert":
            from ldpd.teacher.expert import register_expert

            register_expert("ldpd_expert", c["expert"] or None)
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
            cache_mode=c["cache_mode"],
            temperature=float(c["temperature"]),
            max_tokens=int(c["max_tokens"]),
            concurrency=int(c["concurrency"]),
            supports_tools=supports_tools,
        )
        self.enhancer = Enhancer(EnhancerConfig(**c["enhancer"]) if c["enhancer"] else None)
        self.planner = Planner(self.client, max_turns=int(c["max_turns"]), use_tools=c["use_tools"],
                               enhancer=self.enhancer, n_step=int(c["n_step"]))
        self.checker = None
        if c["safety_check"]:
            from ldpd.teacher.safety_checker import SafetyChecker

            kw = {"seed": 0, **(c["safety"] or {})}  # seeded priority noise: reproducible runs
            self.checker = SafetyChecker(n_step=int(c["n_step"]), **kw)
        self.epsilon = float(c["epsilon"])
        self.counters: dict[str, float] = {"decisions": 0, "cav_decisions": 0, "fallbacks": 0, "corrections": 0,
                                           "tool_calls": 0, "turns": 0, "decide_s": 0.0, "planner_s": 0.0,
                                           "safety_s": 0.0}
        self.fallback_counts: dict[str, int] = {}
        self._logged: set[str] = set()

    def __repr__(self) -> str:
        return f"Teacher(model={self.client.model!r}, safety_check={self.checker is not None})"

    # ------------------------------------------------------------------------------------------
    def decide(self, scene: Scene) -> TeacherDecision:
        t0 = time.perf_counter()
        A = int(scene.agent_vehicle.shape[0])
        alive = scene.agent_vehicle >= 0
        mask = np.asarray(scene.action_mask, dtype=bool)
        records = self.enhancer.enhance(scene)
        plans = self.planner.plan(scene, records) if records else []
        t1 = time.perf_counter()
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
        self.counters["planner_s"] += t1 - t0
        self.counters["safety_s"] += t2 - t1
        self.counters["decide_s"] += time.perf_counter() - t0
        return TeacherDecision(action=action, probs=probs, valid=valid, corrected=corrected, fallback=fallback,
                               reasoning=reasoning, plans=plans, proposed=np.where(alive, proposed, -1))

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
