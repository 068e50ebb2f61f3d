"""ReAct Planner (paper section IV-B-2): reason, call tools, observe, decide - for all CAVs at once.

``Planner(client, max_turns=4, use_tools="auto").plan(scene, records) -> list[PlanResult]``

One conversation per alive CAV: ``[system prompt, user: the enhancer's scenario text]``. Each turn
is ONE concurrent round (``LLMClient.complete_many``) over the CAVs still deliberating:

* a failed request ends that CAV's deliberation with the client's error category (``timeout``,
  ``http_500``, ``bad_response``, ``connection``, ``budget``, ``replay_miss``, ...);
* native tool calls are executed locally (:func:`ldpd.teacher.tools.run_tool`) and appended as
  ``role="tool"`` messages; so are text-protocol ``Action: <tool> {...}`` lines, whose results are
  appended as one ``user`` message ``Observation: ...``;
* so are tool calls written as JSON in the text (``{"name": "<tool>", "arguments": {...}}``,
  e.g. inside ``<tool_call>`` tags, what models write when their chat template dropped ``tools=``);
* otherwise the text is parsed for the final action, by these rules in order (each counted in
  ``stats["parse/<rule>"]``, the rule kept in ``PlanResult.parse_source``):

  1. ``final_answer``: a ``Final Answer: <ACTION>`` line (:func:`ldpd.teacher.tools.parse_react`);
  2. ``action_line``: an ``Action: <ACTION>`` line;
  3. ``json``: a JSON object with an ``"action"`` (or ``"final_answer"``, ``"decision"``) key;
  4. ``mention``: free text that names one action (``"I will slow down."``): only with
     ``loose_parse=True``; by default such an answer is ``"unparseable"`` (and counted in
     ``parse/mention_rejected``).

  No action -> ``"unparseable"`` (``"truncated"`` when the server cut the answer off,
  ``finish_reason="length"``); an action the CAV's ``action_mask`` rules out ->
  ``"unavailable_action"`` (``PlanResult.proposed`` keeps it);
* a CAV still calling tools after ``max_turns`` turns -> ``"max_turns"``.

When ``tools=`` were sent with ``tools_warn_after`` successful requests and not one answer had a
native tool call, a warning is logged once: the model's chat template probably drops ``tools=``
(set ``use_tools=false`` for the text protocol). ``Planner.stats_dict(prefix)`` gives every counter
(docs/llm.md lists them).

``use_tools``: ``True`` sends the OpenAI ``tools=`` schemas; ``False`` describes the text protocol
in the system prompt instead and sends no schemas; ``"auto"`` asks the client
(``LLMClient.tools_supported``). Either way both protocols are understood in the answers.

The negotiation round of CoDrivingLLM (one extra passing-order call per step) is folded into the
``conflict_resolution`` tool, which is deterministic and symmetric (see ``tools.py``).
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from ldpd.envs.scene import Scene
from ldpd.teacher.enhancer import ACTION_LABELS, ACTIONS, CAVRecord, Enhancer
from ldpd.teacher.llm import LLMClient, LLMRequest, LLMResponse
from ldpd.teacher.tools import TOOLS, ToolContext, action_index, parse_react, run_tool, tool_descriptions, tool_schemas

__all__ = ["Planner", "PlanResult", "system_prompt", "normalise_use_tools", "parse_answer", "AnswerParse",
           "REASON_CHARS", "PARSE_RULES"]

log = logging.getLogger(__name__)

REASON_CHARS = 400
#: the rules that turn an answer's text into an action, in the order they are tried
PARSE_RULES = ("final_answer", "action_line", "json", "mention")
_ACTION_KEYS = ("action", "final_answer", "final answer", "decision")
_ARG_KEYS = ("arguments", "parameters", "args", "input")


@dataclass
class AnswerParse:
    """What a text answer says: an ``action`` (with the ``rule`` that found it) or ``tool_calls``
    (``[(name, arguments)]``, written with the protocol ``tool_protocol``: ``"action_line"`` or
    ``"json"``). ``mention_rejected``: only the loose mention rule would have found an action."""

    action: int | None = None
    rule: str | None = None
    tool_calls: list[tuple[str, Any]] = field(default_factory=list)
    tool_protocol: str | None = None
    mention_rejected: bool = False


def _json_objects(text: str) -> list[Any]:
    """Every top-level JSON object in ``text`` (markdown fences, tags and prose around them ignored)."""
    out, dec, i = [], json.JSONDecoder(), 0
    while True:
        i = text.find("{", i)
        if i < 0:
            return out
        try:
            obj, end = dec.raw_decode(text, i)
        except json.JSONDecodeError:
            i += 1
            continue
        out.append(obj)
        i = end


def _json_tool_call(obj: Any) -> tuple[str, Any] | None:
    if not isinstance(obj, dict):
        return None
    fn = obj.get("function") if isinstance(obj.get("function"), dict) else obj  # OpenAI-shaped
    name = fn.get("name", fn.get("tool"))
    if not isinstance(name, str) or name.strip().lower() not in TOOLS:
        return None
    args: Any = {}
    for k in _ARG_KEYS:
        if k in fn:
            args = fn[k]
            break
    if isinstance(args, str):
        try:
            args = json.loads(args) if args.strip() else {}
        except json.JSONDecodeError:
            pass
    return name.strip().lower(), args


def _json_action(obj: Any) -> int | None:
    if not isinstance(obj, dict):
        return None
    for k, v in obj.items():
        if isinstance(k, str) and k.strip().lower() in _ACTION_KEYS and isinstance(v, (str, int)) and not isinstance(v, bool):
            a = action_index(v)
            if a is not None:
                return a
    return None


def parse_answer(text: str | None, loose: bool = False) -> AnswerParse:
    """Parse a text answer by :data:`PARSE_RULES` (see the module docstring); the ``mention`` rule
    only when ``loose``. Tool requests (``Action: <tool> ...`` lines, then JSON tool calls) win
    over an action unless a ``Final Answer:`` line is present."""
    text = text or ""
    p = parse_react(text, tuple(TOOLS))
    out = AnswerParse()
    if p.final_seen:  # a Final Answer line decides, even when it names nothing usable
        out.action, out.rule = p.action, ("final_answer" if p.action is not None else None)
        return out
    if p.tool_calls:
        out.tool_calls, out.tool_protocol = list(p.tool_calls), "action_line"
        return out
    if p.action is not None and p.source == "action_line":
        out.action, out.rule = p.action, "action_line"
        return out
    objs = _json_objects(text) if "{" in text else []
    calls = [c for c in (_json_tool_call(o) for o in objs) if c is not None]
    if calls:
        out.tool_calls, out.tool_protocol = calls, "json"
        return out
    for o in objs:
        a = _json_action(o)
        if a is not None:
            out.action, out.rule = a, "json"
            return out
    if p.action is not None and p.source == "mention":
        if loose:
            out.action, out.rule = p.action, "mention"
        else:
            out.mention_rejected = True
    return out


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


def _as_bool(value: object) -> bool:
    """A bool from a config value ("true", "False", "0", ... as OmegaConf str fields hand them over)."""
    v = normalise_use_tools(value)
    if v in (True, False):
        return bool(v)
    raise ValueError(f"expected a boolean, got {value!r}")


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
    parse_source: str | None = None  # the PARSE_RULES rule: "final_answer" | "action_line" | "json" | "mention"

    @property
    def ok(self) -> bool:
        return self.error is None and self.action is not None


class Planner:
    """See the module docstring."""

    def __init__(self, client: LLMClient, max_turns: int = 4, use_tools: bool | str = "auto",
                 enhancer: Enhancer | None = None, n_step: int = 5, reason_chars: int = REASON_CHARS,
                 loose_parse: bool = False, tools_warn_after: int | None = 20) -> None:
        if max_turns < 1:
            raise ValueError("max_turns must be >= 1")
        if tools_warn_after is not None and tools_warn_after < 0:
            raise ValueError("tools_warn_after must be >= 0 or None")
        use_tools = normalise_use_tools(use_tools)
        if use_tools not in (True, False, "auto"):
            raise ValueError(f"use_tools must be True, False or 'auto', got {use_tools!r}")
        self.client = client
        self.max_turns = int(max_turns)
        self.use_tools = use_tools
        self.enhancer = enhancer or Enhancer()
        self.n_step = int(n_step)
        self.reason_chars = int(reason_chars)
        self.loose_parse = _as_bool(loose_parse)
        self.tools_warn_after = int(tools_warn_after) if tools_warn_after else None
        self.stats: dict[str, int] = self._zero_stats()
        self._logged: set[str] = set()
        self._offered_tools = False

    @staticmethod
    def _zero_stats() -> dict[str, int]:
        st = {"turns": 0, "tool_calls": 0, "tool_errors": 0, "plans": 0}
        st.update({f"parse/{r}": 0 for r in PARSE_RULES})
        st.update({"parse/unparseable": 0, "parse/mention_rejected": 0, "parse/truncated": 0,
                   "tool_answers/native": 0, "tool_answers/action_line": 0, "tool_answers/json": 0,
                   "tools/offered": 0, "tools/ignored_warning": 0})
        return st

    def stats_dict(self, prefix: str = "") -> dict[str, int]:
        """Every counter (stable names, zeros included), e.g. ``prefix="teacher/planner/"``."""
        return {prefix + k: int(v) for k, v in self.stats.items()}

    def reset_stats(self) -> None:
        self.stats = self._zero_stats()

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
        return self.plan_many([scene], [records])[0]

    def plan_many(self, scenes: list[Scene],
                  records: list[list[CAVRecord] | None] | None = None) -> list[list[PlanResult]]:
        """``plan`` for several scenes (the envs of a batch) at once: each turn is ONE concurrent
        round over the CAVs of every scene, so a step waits for one round per turn, not one per
        env. Results per scene, in its records' order."""
        records = [self.enhancer.enhance(sc) if r is None else r
                   for sc, r in zip(scenes, records or [None] * len(scenes))]
        tools = tool_schemas() if self.tools_enabled else None
        self._offered_tools = tools is not None
        # one flat list of (scene index, CAV record) over all scenes
        items = [(k, r) for k, recs in enumerate(records) for r in recs]
        ctxs = [ToolContext(sc, self.enhancer, recs, n_step=self.n_step)
                for sc, recs in zip(scenes, records)]
        convs = [self.messages(r) for _, r in items]
        results = [PlanResult(slot=r.slot, vehicle_id=r.vehicle_id) for _, r in items]
        active = list(range(len(items)))
        for turn in range(self.max_turns):
            if not active:
                break
            reqs = [LLMRequest(messages=convs[i], tools=tools,
                               tag=f"step{scenes[items[i][0]].step}/cav{items[i][1].vehicle_id}/t{turn}")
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
                k, rec = items[i]
                if self._handle(scenes[k], ctxs[k], rec, convs[i], res, resp):
                    still.append(i)
            active = still
            self._check_tools_ignored()
        for i in active:
            results[i].error = "max_turns"
        self.stats["plans"] += len(items)
        out: list[list[PlanResult]] = [[] for _ in scenes]
        for (k, _), res in zip(items, results):
            out[k].append(res)
        return out

    # -- one answer --------------------------------------------------------------------------
    def _handle(self, scene: Scene, ctx: ToolContext, rec: CAVRecord, conv: list[dict], res: PlanResult,
                resp: LLMResponse) -> bool:
        """Process one answer; True when the CAV keeps deliberating (tools were called)."""
        if not resp.ok:
            res.error = resp.error or "error"
            return False
        if self._offered_tools:
            self.stats["tools/offered"] += 1
        if resp.tool_calls:
            self.stats["tool_answers/native"] += 1
            conv.append(resp.assistant_message())
            for tc in resp.tool_calls:
                out = run_tool(tc["name"], tc["arguments"], ctx)
                self._count_tool(res, tc["name"], tc["arguments"], out)
                conv.append({"role": "tool", "tool_call_id": tc["id"], "content": json.dumps(out, sort_keys=True)})
            if resp.content:
                res.reason = self._trim(resp.content)
            return True
        text = resp.content or ""
        parsed = parse_answer(text, loose=self.loose_parse)
        if parsed.tool_calls:
            self.stats[f"tool_answers/{parsed.tool_protocol}"] += 1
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
            # of the unparseable answers only: a truncated one is its own category
            if parsed.mention_rejected and not resp.truncated:
                self.stats["parse/mention_rejected"] += 1
                if "mention_rejected" not in self._logged:
                    self._logged.add("mention_rejected")
                    log.info("planner: an answer names an action only in free text (%r); strict parsing wants a "
                             "`Final Answer: <ACTION>` line, so it is unparseable (set loose_parse=true to accept "
                             "such answers; counted in parse/mention_rejected, logged once)", self._trim(text)[:120])
            if resp.truncated:
                self.stats["parse/truncated"] += 1
                res.error = "truncated"
            else:
                self.stats["parse/unparseable"] += 1
                res.error = "unparseable"
            return False
        self.stats[f"parse/{parsed.rule}"] += 1
        res.proposed = parsed.action
        res.parse_source = parsed.rule
        slot = rec.slot
        if 0 <= slot < len(scene.action_mask) and not bool(scene.action_mask[slot, parsed.action]):
            res.error = "unavailable_action"
            return False
        res.action = parsed.action
        res.action_name = ACTIONS[parsed.action]
        return False

    def _check_tools_ignored(self) -> None:
        st = self.stats
        if (self.tools_warn_after is None or st["tools/ignored_warning"] or st["tool_answers/native"]
                or st["tools/offered"] < self.tools_warn_after):
            return
        st["tools/ignored_warning"] = 1
        as_text = st["tool_answers/action_line"] + st["tool_answers/json"]
        log.warning("planner: %d answers to requests with tools= and not one native tool call%s; the model's chat "
                    "template may drop tools= (llama.cpp: start llama-server with --jinja); set use_tools=false to "
                    "use the text protocol (logged once)", st["tools/offered"],
                    f" ({as_text} answers wrote tool calls as text instead)" if as_text else "")

    def _count_tool(self, res: PlanResult, name: str, args: Any, out: dict) -> None:
        ok = "error" not in out
        res.tool_calls.append({"name": name, "arguments": args, "ok": ok})
        self.stats["tool_calls"] += 1
        if not ok:
            self.stats["tool_errors"] += 1

    def _trim(self, text: str) -> str:
        text = " ".join(str(text).split())
        return text if len(text) <= self.reason_chars else text[: self.reason_chars - 3] + "..."
