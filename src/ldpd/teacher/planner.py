"""ReAct Planner (paper section IV-B-2): reason, call tools, observe, decide - for all CAVs at once.

``Planner(client, max_turns=4, use_tools="auto").plan(scene, records) -> list[PlanResult]``

One conversation per alive CAV: ``[system prompt, user: the enhancer's scenario text]``. Each turn
is ONE concurrent round (``LLMClient.complete_many``) over the CAVs still deliberating:

* a failed request ends that CAV's deliberation with the client's error category (``timeout``,
  ``http_500``, ``bad_response``, ``connection``, ``budget``, ``replay_miss``, ...);
* native tool calls are executed locally (:func:`ldpd.teacher.tools.run_tool`) and appended as
  ``role="tool"`` messages; so are text-protocol ``Action: <tool> {...}`` lines, whose results are
  appended as one ``user`` message ``Observation: ...``;
* otherwise the text is parsed for the final action (:func:`ldpd.teacher.tools.parse_react`):
  no action -> ``"unparseable"``; an action the CAV's ``action_mask`` rules out ->
  ``"unavailable_action"`` (``PlanResult.proposed`` keeps it);
* a CAV still calling tools after ``max_turns`` turns -> ``"max_turns"``.

``use_tools``: ``True`` sends the OpenAI ``tools=`` schemas; ``False`` describes the text protocol
in the system prompt instead and sends no schemas; ``"auto"`` asks the client
(``LLMClient.tools_supported``). Either way both protocols are understood in the answers.

The negotiation round of CoDrivingLLM (one extra passing-order call per step) is folded into the
``conflict_resolution`` tool, which is deterministic and symmetric (see ``tools.py``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any

from ldpd.envs.scene import Scene
from ldpd.teacher.enhancer import ACTION_LABELS, ACTIONS, CAVRecord, Enhancer
from ldpd.teacher.llm import LLMClient, LLMRequest, LLMResponse
from ldpd.teacher.tools import TOOLS, ToolContext, parse_react, run_tool, tool_descriptions, tool_schemas

__all__ = ["Planner", "PlanResult", "system_prompt", "normalise_use_tools", "REASON_CHARS"]

REASON_CHARS = 400


def system_prompt(use_tools: bool) -> str:
    actions = "\n".join(f"- {name} ({label})" for name, label in zip(ACTIONS, ACTION_LABELS))
    head = (
        "You are an expert driving teacher for connected automated vehicles (CAVs) at a highway on-ramp merge. "
        "CAVs on the on-ramp must join the main road in the merge zone (x 320-420 m) before the merge lane ends "
        "at an obstacle (x = 420 m); human-driven vehicles (HVs) do not cooperate. You advise ONE CAV (the ego) "
        "per conversation. Priorities: no collision; every ramp CAV merges in time; keep a time headway of at "
        "least 1.2 s; drive efficiently (about 25 m/s).\n"
        "Actions (one per decision, 0.2 s; speeds step through the targets 10, 15, 20, 25, 30 m/s):\n"
        f"{actions}\n"
        "Conflict levels by |dTTCP| (difference of the times to the conflict point): > 8 s safe, 5-8 s careful, "
        "2-5 s the yielding vehicle must not accelerate, <= 2 s it must decelerate.\n"
        "Tools:\n"
        f"{tool_descriptions()}\n"
        "Call conflict_check (and lane_query) before deciding. "
    )
    if use_tools:
        proto = (
            "Call tools through function calling. When you have decided, reply with a short reasoning and the "
            "last line `Final Answer: <ACTION>` where <ACTION> is one of the available actions."
        )
    else:
        proto = (
            "To use a tool write a line `Action: <tool> {\"vehicle_id\": <id>}` (one line per tool) and stop; the "
            "results come back as `Observation:`. When you have decided, write a short `Thought:` and the last "
            "line `Final Answer: <ACTION>` where <ACTION> is one of the available actions."
        )
    return head + proto


def normalise_use_tools(value: object) -> bool | str | object:
    """``True``/``False``/``"auto"``; strings from config files ("true", "False", "yes", "0", ...)
    are mapped onto them (an OmegaConf ``str`` field turns ``use_tools=true`` into ``"True"``)."""
    if isinstance(value, str):
        v = value.strip().lower()
        if v in ("true", "yes", "on", "1"):
            return True
        if v in ("false", "no", "off", "0"):
            return False
        if v == "auto":
            return "auto"
    return value


@dataclass
class PlanResult:
    slot: int
    vehicle_id: int
    action: int | None = None  # the final action (None on error/fallback)
    action_name: str | None = None
    proposed: int | None = None  # what the model answered, even if unavailable
    reason: str = ""  # the model's reasoning (truncated)
    turns: int = 0
    tool_calls: list[dict] = field(default_factory=list)  # [{"name", "arguments", "ok"}]
    error: str | None = None  # fallback category; None when the action is the model's
    requests: int = 0
    latency_s: float = 0.0
    parse_source: str | None = None  # "final_answer" | "action_line" | "mention"

    @property
    def ok(self) -> bool:
        return self.error is None and self.action is not None


class Planner:
    """See the module docstring."""

    def __init__(self, client: LLMClient, max_turns: int = 4, use_tools: bool | str = "auto",
                 enhancer: Enhancer | None = None, n_step: int = 5, reason_chars: int = REASON_CHARS) -> None:
        if max_turns < 1:
            raise ValueError("max_turns must be >= 1")
        use_tools = normalise_use_tools(use_tools)
        if use_tools not in (True, False, "auto"):
            raise ValueError(f"use_tools must be True, False or 'auto', got {use_tools!r}")
        self.client = client
        self.max_turns = int(max_turns)
        self.use_tools = use_tools
        self.enhancer = enhancer or Enhancer()
        self.n_step = int(n_step)
        self.reason_chars = int(reason_chars)
        self.stats: dict[str, int] = {"turns": 0, "tool_calls": 0, "tool_errors": 0, "plans": 0}

    @property
    def tools_enabled(self) -> bool:
        if self.use_tools == "auto":
            return bool(self.client.tools_supported)
        return bool(self.use_tools)

    def messages(self, rec: CAVRecord) -> list[dict]:
        return [{"role": "system", "content": system_prompt(self.tools_enabled)}, {"role": "user", "content": rec.text}]

    def plan(self, scene: Scene, records: list[CAVRecord] | None = None) -> list[PlanResult]:
        """Decide for every CAV in ``records`` (default: ``enhancer.enhance(scene)``); results in
        the same order."""
        if records is None:
            records = self.enhancer.enhance(scene)
        ctx = ToolContext(scene, self.enhancer, records, n_step=self.n_step)
        tools = tool_schemas() if self.tools_enabled else None
        convs = [self.messages(r) for r in records]
        results = [PlanResult(slot=r.slot, vehicle_id=r.vehicle_id) for r in records]
        active = list(range(len(records)))
        for turn in range(self.max_turns):
            if not active:
                break
            reqs = [LLMRequest(messages=convs[i], tools=tools, tag=f"step{scene.step}/cav{records[i].vehicle_id}/t{turn}")
                    for i in active]
            t0 = time.perf_counter()
            resps = self.client.complete_many(reqs)
            dt = time.perf_counter() - t0
            self.stats["turns"] += 1
            still = []
            for i, resp in zip(active, resps):
                res = results[i]
                res.turns = turn + 1
                res.requests += 1
                res.latency_s += dt
                if self._handle(scene, ctx, records[i], convs[i], res, resp):
                    still.append(i)
            active = still
        for i in active:
            results[i].error = "max_turns"
        self.stats["plans"] += len(records)
        return results

    # -- one answer --------------------------------------------------------------------------
    def _handle(self, scene: Scene, ctx: ToolContext, rec: CAVRecord, conv: list[dict], res: PlanResult,
                resp: LLMResponse) -> bool:
        """Process one answer; True when the CAV keeps deliberating (tools were called)."""
        if not resp.ok:
            res.error = resp.error or "error"
            return False
        if resp.tool_calls:
            conv.append(resp.assistant_message())
            for tc in resp.tool_calls:
                out = run_tool(tc["name"], tc["arguments"], ctx)
                self._count_tool(res, tc["name"], tc["arguments"], out)
                conv.append({"role": "tool", "tool_call_id": tc["id"], "content": json.dumps(out, sort_keys=True)})
            if resp.content:
                res.reason = self._trim(resp.content)
            return True
        text = resp.content or ""
        parsed = parse_react(text, tuple(TOOLS))
        if parsed.tool_calls and parsed.action is None:
            conv.append({"role": "assistant", "content": text})
            obs = []
            for name, args in parsed.tool_calls:
                out = run_tool(name, args, ctx)
                self._count_tool(res, name, args, out)
                obs.append(f"[{name}] {json.dumps(out, sort_keys=True)}")
            conv.append({"role": "user", "content": "Observation:\n" + "\n".join(obs)})
            res.reason = self._trim(text)
            return True
        res.reason = self._trim(text)
        if parsed.action is None:
            res.error = "unparseable"
            return False
        res.proposed = parsed.action
        res.parse_source = parsed.source
        slot = rec.slot
        if 0 <= slot < len(scene.action_mask) and not bool(scene.action_mask[slot, parsed.action]):
            res.error = "unavailable_action"
            return False
        res.action = parsed.action
        res.action_name = ACTIONS[parsed.action]
        return False

    def _count_tool(self, res: PlanResult, name: str, args: Any, out: dict) -> None:
        ok = "error" not in out
        res.tool_calls.append({"name": name, "arguments": args, "ok": ok})
        self.stats["tool_calls"] += 1
        if not ok:
            self.stats["tool_errors"] += 1

    def _trim(self, text: str) -> str:
        text = " ".join(str(text).split())
        return text if len(text) <= self.reason_chars else text[: self.reason_chars - 3] + "..."
