"""The request layer against a misbehaving endpoint (issue 11): round deadline, circuit breaker,
in-round dedupe, setup errors (LLMSetupError), truncation, retries and their logging; the planner's
parse-rule counters, strict parsing and the tools-ignored warning. Real HTTP to tests/fake_llm.py."""

from __future__ import annotations

import itertools
import json
import logging
import os
import pickle
import socket
import statistics
import threading
import time

import numpy as np
import pytest

os.environ["LITELLM_LOCAL_MODEL_COST_MAP"] = "True"

from fake_llm import FakeLLMServer  # noqa: E402

from ldpd.teacher.cache import DiskCache  # noqa: E402
from ldpd.teacher.llm import LLMClient, LLMRequest, LLMSetupError, categorize_error  # noqa: E402

MODEL = "openai/fake"
IDLE, FASTER, SLOWER = 1, 3, 4


def req(text: str, tag: str = "", tools=None) -> LLMRequest:
    return LLMRequest(messages=[{"role": "system", "content": "You advise CAVs."}, {"role": "user", "content": text}],
                      tools=tools, tag=tag)


def last(body: dict) -> str:
    return body["messages"][-1]["content"]


def client(srv: FakeLLMServer, **kw) -> LLMClient:
    kw.setdefault("timeout_s", 5.0)
    kw.setdefault("num_retries", 0)
    return LLMClient(MODEL, api_base=srv.api_base, **kw)


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed again on exit: nothing listens there


def wait_until(cond, timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


@pytest.fixture(scope="module", autouse=True)
def _warm_litellm():
    """Pay litellm's lazy imports before the timed tests."""
    with FakeLLMServer() as srv:
        assert LLMClient(MODEL, api_base=srv.api_base, timeout_s=60, num_retries=0).complete(req("hi")).ok
    yield


# ------------------------------------------------------------------------------------------------
# round deadline
# ------------------------------------------------------------------------------------------------
def test_deadline_returns_on_time_and_aborts_the_stalled_request(fake_llm):
    fake_llm.responder = lambda body: {"stall": 20} if last(body) == "cav 4" else {"text": "re " + last(body)}
    c = client(fake_llm, timeout_s=30, round_timeout_s=2.0)
    t0 = time.perf_counter()
    out = c.complete_many([req(f"cav {i}", tag=f"c{i}") for i in range(9)])
    elapsed = time.perf_counter() - t0
    assert 1.9 < elapsed < 4.0, elapsed
    assert [r.error for r in out] == [None] * 4 + ["deadline"] + [None] * 4
    assert [r.content for r in out if r.ok] == [f"re cav {i}" for i in range(9) if i != 4]
    assert out[4].tag == "c4" and "round deadline" in out[4].detail
    s = c.stats
    assert s.deadlines == 1 and s.errors == {"deadline": 1} and s.timeouts == 0
    assert s.requests == 9 and s.calls == 9  # the stalled one went out
    # really aborted: the server saw the client hang up (not left running for 20 s)
    assert wait_until(lambda: fake_llm.aborted == 1 and fake_llm.active == 0, 2.0), (fake_llm.aborted, fake_llm.active)
    assert c.complete(req("after")).ok  # the client is fine afterwards


def test_deadline_queued_requests_are_not_sent_and_keep_their_budget(fake_llm):
    fake_llm.default = {"stall": 20}
    c = client(fake_llm, timeout_s=30, round_timeout_s=0.5, concurrency=2, max_requests=10, breaker_failures=None)
    t0 = time.perf_counter()
    out = c.complete_many([req(f"q{i}") for i in range(5)])
    assert time.perf_counter() - t0 < 1.5
    assert [r.error for r in out] == ["deadline"] * 5
    assert "in flight" in out[0].detail and "never sent" in out[4].detail
    assert c.stats.deadlines == 5 and c.stats.requests == 2  # only two got past concurrency=2
    assert c.requests_left == 8 and fake_llm.count == 2
    assert wait_until(lambda: fake_llm.aborted == 2, 2.0)


def test_straggler_rule_cuts_a_stall_at_a_multiple_of_the_median_latency(fake_llm):
    """No round deadline at all: a 20 s stall is cut once it has been in flight factor x the
    endpoint's median latency, as soon as STRAGGLER_WARMUP answers are known, and not before."""
    from ldpd.teacher.llm import STRAGGLER_WARMUP

    fake_llm.responder = lambda body: ({"stall": float(last(body).split()[1]), "text": "late"}
                                       if last(body).startswith("stall") else {"text": "re " + last(body)})
    # straggler_min_s=1: far above a normal answer (~0.1 s) even on a loaded machine
    c = client(fake_llm, timeout_s=30, straggler_factor=4.0, straggler_min_s=1.0)
    assert c.straggler_limit() is None
    # warm-up: 3 answers are too few to judge, so a 1.5 s answer is waited for
    t0 = time.perf_counter()
    out = c.complete_many([req("a"), req("stall 1.5"), req("b")])
    assert time.perf_counter() - t0 >= 1.5 and [r.content for r in out] == ["re a", "late", "re b"]
    assert c.stats.stragglers == 0 and c.straggler_limit() is None
    c.complete_many([req(f"w{i}") for i in range(STRAGGLER_WARMUP)])
    limit = c.straggler_limit()
    assert limit == max(1.0, 4.0 * statistics.median(c._latencies))
    t0 = time.perf_counter()
    out = c.complete_many([req("c"), req("stall 20"), req("d")])
    elapsed = time.perf_counter() - t0
    assert elapsed < 5.0, elapsed  # the stall would have held the round 20 s
    assert [r.error for r in out] == [None, "deadline", None]
    assert "straggler" in out[1].detail
    assert c.stats.stragglers == 1 and c.stats.deadlines == 1 and c.stats.errors == {"deadline": 1}
    assert c.stats_dict(prefix="teacher/")["teacher/stragglers"] == 1
    assert wait_until(lambda: fake_llm.aborted == 1 and fake_llm.active == 0, 2.0)


def test_straggler_settings_are_checked():
    with pytest.raises(ValueError, match="straggler_factor must be > 1"):
        LLMClient(MODEL, straggler_factor=0.5)
    with pytest.raises(ValueError, match="straggler_min_s must be >= 0"):
        LLMClient(MODEL, straggler_factor=3, straggler_min_s=-1)


# ------------------------------------------------------------------------------------------------
# circuit breaker
# ------------------------------------------------------------------------------------------------
def test_breaker_opens_after_exactly_n_failures_then_sends_nothing(fake_llm, caplog):
    fake_llm.default = {"status": 500}
    c = client(fake_llm, breaker_failures=3, breaker_cooldown_s=60)
    with caplog.at_level(logging.INFO, logger="ldpd.teacher.llm"):
        for i in range(2):
            assert c.complete(req(f"a{i}")).error == "http_500"
        assert c.breaker_state == "closed"
        assert c.complete(req("a2")).error == "http_500"
        assert c.breaker_state == "open" and fake_llm.count == 3
        t0 = time.perf_counter()
        out = c.complete_many([req(f"b{i}") for i in range(7)])
        assert time.perf_counter() - t0 < 0.5
        for i in range(3):
            assert c.complete(req(f"c{i}")).error == "circuit_open"
    assert [r.error for r in out] == ["circuit_open"] * 7
    assert fake_llm.count == 3  # the next 10 requests made 0 HTTP calls
    s = c.stats_dict()
    assert s["requests"] == 3 and s["circuit_open"] == 10 and s["errors/circuit_open"] == 10
    assert s["breaker_opens"] == 1 and s["breaker_open"] == 1 and s["errors/http_500"] == 3
    opened = [r for r in caplog.records if "circuit breaker open after" in r.getMessage() and "failed:" not in r.getMessage()]
    assert len(opened) == 1 and opened[0].levelno == logging.WARNING  # once per opening


def test_breaker_half_open_one_probe_then_closes_or_reopens(fake_llm):
    fake_llm.default = {"status": 503}
    c = client(fake_llm, breaker_failures=2, breaker_cooldown_s=0.3)
    c.complete_many([req("x1"), req("x2")])
    assert c.breaker_state == "open" and fake_llm.count == 2
    time.sleep(0.35)
    # half-open: one probe goes out, it fails -> open again, nothing else is sent
    out = c.complete_many([req(f"p{i}") for i in range(4)])
    assert [r.error for r in out] == ["http_503", "circuit_open", "circuit_open", "circuit_open"]
    assert fake_llm.count == 3 and c.breaker_state == "open" and c.stats.breaker_opens == 2
    assert c.complete(req("soon")).error == "circuit_open" and fake_llm.count == 3
    time.sleep(0.35)
    fake_llm.default = {"text": "back"}
    out = c.complete_many([req(f"q{i}") for i in range(4)])
    assert [r.error for r in out] == [None, "circuit_open", "circuit_open", "circuit_open"]
    assert c.breaker_state == "closed" and fake_llm.count == 4
    assert all(r.ok for r in c.complete_many([req(f"r{i}") for i in range(4)])) and fake_llm.count == 8


def test_breaker_counts_attempts_and_stops_retrying(fake_llm):
    fake_llm.default = {"status": 500}
    c = client(fake_llm, num_retries=5, retry_backoff_s=0.01, breaker_failures=3, breaker_cooldown_s=60)
    r = c.complete(req("x"))
    assert r.error == "http_500" and fake_llm.count == 3  # retries stop once the breaker opens
    assert c.stats.retries == 2 and c.stats.requests == 1 and c.breaker_state == "open"


def test_a_success_resets_the_consecutive_count(fake_llm):
    fake_llm.script = [{"status": 500}, {"status": 500}, {"text": "ok"}, {"status": 500}, {"status": 500}]
    c = client(fake_llm, breaker_failures=3)
    for _ in range(5):
        c.complete(req(f"s{fake_llm.count}"))
    assert c.breaker_state == "closed" and c.stats.breaker_opens == 0


# ------------------------------------------------------------------------------------------------
# dedupe
# ------------------------------------------------------------------------------------------------
def test_identical_prompts_in_a_round_are_sent_once(fake_llm):
    fake_llm.responder = lambda body: {"status": 500} if last(body) == "bad" else {
        "tool_calls": [{"name": "lane_query", "arguments": {"vehicle_id": 1}}], "text": "re " + last(body)}
    c = client(fake_llm)
    texts = ["a", "b", "a", "bad", "a", "bad", "b"]
    out = c.complete_many([req(t, tag=f"t{i}") for i, t in enumerate(texts)])
    assert fake_llm.count == 3  # a, b, bad
    assert [r.tag for r in out] == [f"t{i}" for i in range(7)]
    assert [r.content for r in out] == ["re a", "re b", "re a", None, "re a", None, "re b"]
    assert [r.error for r in out] == [None, None, None, "http_500", None, "http_500", None]
    assert out[0].tool_calls == out[2].tool_calls and out[0].tool_calls is not out[2].tool_calls
    s = c.stats
    assert s.deduplicated == 4 and s.calls == 7 and s.requests == 3 and s.errors == {"http_500": 2}
    # only within a round, and it can be switched off
    c.complete_many([req("a")])
    assert fake_llm.count == 4
    client(fake_llm, dedupe=False).complete_many([req("z"), req("z")])
    assert fake_llm.count == 6


# ------------------------------------------------------------------------------------------------
# setup errors
# ------------------------------------------------------------------------------------------------
def test_closed_port_raises_connection_refused_after_exactly_3_requests():
    port = closed_port()
    c = LLMClient(MODEL, api_base=f"http://127.0.0.1:{port}/v1", timeout_s=5, num_retries=2)
    t0 = time.perf_counter()
    for _ in range(2):
        r = c.complete(req("hello"))
        assert r.error == "connection_refused"
    with pytest.raises(LLMSetupError) as ei:
        c.complete(req("hello"))
    assert time.perf_counter() - t0 < 2.0  # not retried, not 94 s of fallbacks
    e = ei.value
    assert e.category == "connection_refused" and e.model == MODEL and e.failures == 3
    msg = str(e)
    assert f"127.0.0.1:{port}" in msg and MODEL in msg and "nothing is listening" in msg
    assert c.stats.calls == 3 and c.stats.requests == 0 and c.stats.client_errors == 3
    assert c.stats.retries == 0 and c.stats.setup_errors == 1
    # a whole round against it raises at the end of that one round
    c2 = LLMClient(MODEL, api_base=f"http://127.0.0.1:{port}/v1", timeout_s=5, num_retries=0)
    with pytest.raises(LLMSetupError, match="connection_refused") as ei:
        c2.complete_many([req(f"cav {i}") for i in range(9)])
    assert c2.stats.calls == 9 and c2.stats.requests == 0 and ei.value.failures == 9
    assert "9 consecutive requests" in str(ei.value)
    assert pickle.loads(pickle.dumps(e)).category == "connection_refused"


def test_no_provider_says_how_to_write_the_model(fake_llm):
    c = LLMClient("qwen2.5-7b", api_base=fake_llm.api_base, num_retries=0)
    assert c.complete(req("x")).error == "no_provider"
    assert c.complete(req("x")).error == "no_provider"
    with pytest.raises(LLMSetupError) as ei:
        c.complete(req("x"))
    assert ei.value.category == "no_provider"
    assert "openai/qwen2.5-7b" in str(ei.value) and "api_base" in str(ei.value)
    assert fake_llm.count == 0 and c.stats.requests == 0


def test_auth_401_and_missing_key(fake_llm, monkeypatch):
    fake_llm.default = {"status": 401}
    c = client(fake_llm, num_retries=2)
    assert [c.complete(req("k")).error for _ in range(2)] == ["auth", "auth"]
    with pytest.raises(LLMSetupError, match=r"\(auth\)"):
        c.complete(req("k"))
    assert fake_llm.count == 3 and c.stats.requests == 0 and c.stats.client_errors == 3  # 401s: no retries
    # a named key variable that is not set: no request at all
    monkeypatch.delenv("LDPD_ROBUST_KEY", raising=False)
    c = client(fake_llm, api_key_env="LDPD_ROBUST_KEY")
    with pytest.raises(LLMSetupError) as ei:
        c.complete_many([req(f"m{i}") for i in range(3)])
    assert ei.value.category == "auth" and "LDPD_ROBUST_KEY" in str(ei.value)
    assert fake_llm.count == 3  # unchanged
    # 403 is auth too; a success in between resets the streak
    fake_llm.default = {"text": "ok"}
    fake_llm.script = [{"status": 403}, {"status": 403}, {"text": "fine"}, {"status": 403}, {"status": 403}]
    c = client(fake_llm)
    assert [c.complete(req("s")).error for _ in range(5)] == ["auth", "auth", None, "auth", "auth"]


def test_context_overflow(fake_llm):
    fake_llm.n_ctx = 5  # llama.cpp-style 400 for prompts over 5 words
    c = client(fake_llm, num_retries=3)
    out = c.complete_many([req("one two three four five six seven")])
    assert out[0].error == "context_overflow"
    assert c.complete(req("short")).ok  # fits: resets the streak
    for _ in range(2):
        assert c.complete(req("a prompt that is far too long")).error == "context_overflow"
    with pytest.raises(LLMSetupError) as ei:
        c.complete(req("a prompt that is far too long"))
    assert ei.value.category == "context_overflow" and "--ctx-size" in str(ei.value)
    assert c.stats.requests == 1 and c.stats.client_errors == 4 and c.stats.retries == 0
    fake_llm.n_ctx = None
    fake_llm.script = [{"status": 400, "message": "This model's maximum context length is 4096 tokens. However, "
                                                  "you requested 5000 tokens (4488 in the messages, 512 in the completion)."}]
    assert client(fake_llm, setup_failures=None).complete(req("vllm")).error == "context_overflow"


def test_setup_errors_can_be_left_to_fallbacks_and_other_4xx_are_not_requests(fake_llm):
    fake_llm.default = {"status": 401}
    c = client(fake_llm, setup_failures=None)
    assert [r.error for r in c.complete_many([req(f"n{i}") for i in range(10)])] == ["auth"] * 10
    fake_llm.default = {"status": 400}
    c = client(fake_llm, max_requests=1)
    assert [c.complete(req(f"b{i}")).error for i in range(3)] == ["http_400"] * 3  # never raises
    assert c.stats.requests == 0 and c.stats.client_errors == 3 and c.requests_left == 1


def test_categories_of_litellm_exceptions():
    import litellm

    def exc(cls, msg, **kw):
        return cls(message=msg, llm_provider="openai", model="fake", **kw)

    assert categorize_error(exc(litellm.ContextWindowExceededError, "too long")) == "context_overflow"
    assert categorize_error(exc(litellm.AuthenticationError, "bad key")) == "auth"
    assert categorize_error(ValueError("Missing Gemini API key. Set the GEMINI_API_KEY")) == "auth"
    assert categorize_error(exc(litellm.InternalServerError, "Missing credentials. Please pass an `api_key`")) == "auth"
    assert categorize_error(exc(litellm.BadRequestError, "LLM Provider NOT provided. You passed model=x")) == "no_provider"


# ------------------------------------------------------------------------------------------------
# truncation, retries, logging, counters
# ------------------------------------------------------------------------------------------------
def test_finish_reason_length_is_truncated_and_not_cached(fake_llm, tmp_path):
    fake_llm.default = {"text": "Thought: the gap to the", "finish_reason": "length"}
    c = client(fake_llm, cache_dir=tmp_path)
    r = c.complete(req("x"))
    assert r.ok and r.truncated and r.finish_reason == "length" and r.content == "Thought: the gap to the"
    assert c.stats.truncated == 1 and c.stats.errors == {} and len(DiskCache(tmp_path)) == 0
    fake_llm.default = {"text": "Final Answer: IDLE"}
    r = c.complete(req("x"))
    assert not r.truncated and r.finish_reason == "stop" and len(DiskCache(tmp_path)) == 1


def test_retries_are_ours_counted_and_logged_once(fake_llm, caplog):
    fake_llm.default = {"status": 500}
    c = client(fake_llm, num_retries=2, retry_backoff_s=0.01, breaker_failures=None)
    with caplog.at_level(logging.DEBUG):  # even at DEBUG on the root logger
        out = c.complete_many([req(f"r{i}") for i in range(3)])
        fake_llm.default = {"stall": 1.0}
        assert client(fake_llm, timeout_s=0.2, num_retries=1, retry_backoff_s=0.01).complete(req("t")).error == "timeout"
    assert [r.error for r in out] == ["http_500"] * 3 and fake_llm.count == 9 + 2
    assert c.stats.retries == 6 and c.stats_dict()["retries/http_500"] == 6 and c.stats.requests == 3
    ours = [r.getMessage() for r in caplog.records if "retrying after" in r.getMessage()]
    assert len(ours) == 2 and "http_500" in ours[0] and "timeout" in ours[1]  # one per category
    noisy = [r for r in caplog.records if r.name.split(".")[0] in ("openai", "httpx", "httpcore", "LiteLLM")
             and r.levelno < logging.WARNING]
    assert noisy == [], [(r.name, r.getMessage()[:80]) for r in noisy]


def test_new_counters_have_stable_names(fake_llm):
    d = client(fake_llm).stats_dict(prefix="teacher/")
    for k in ("calls", "requests", "deadlines", "circuit_open", "breaker_opens", "breaker_open", "deduplicated",
              "truncated", "retries", "client_errors", "setup_errors", "timeouts", "budget_exhausted", "errors"):
        assert d[f"teacher/{k}"] == 0, k


# ------------------------------------------------------------------------------------------------
# planner: parse rules, strict parsing, tools ignored, the issue's misbehaving server
# ------------------------------------------------------------------------------------------------
def env_scene(cavs: int = 6, seed: int = 0):
    from ldpd.envs.merge import MergeEnv

    env = MergeEnv(config={"scenario": 1, "density": "hard", "cav_range": [cavs, cavs], "hv_range": [2, 2]})
    env.reset(seed=seed)
    return env.scene()


def ego(body: dict) -> dict:
    from ldpd.teacher.enhancer import record_from_text

    return record_from_text(body["messages"][1]["content"])


ANSWERS = {
    0: "Thought: clear.\nFinal Answer: IDLE",
    1: "I will slow down.",
    2: '```json\n{"action": "SLOWER"}\n```',
    3: "Action: speed up",
    4: "asdf qwerty",
}


def test_parse_rules_counted_and_mention_off_by_default(fake_llm, caplog):
    from ldpd.teacher.planner import Planner

    sc = env_scene(cavs=6)
    fake_llm.responder = lambda body: {"text": ANSWERS.get(ego(body)["slot"], "Final Answer: 1")}
    with caplog.at_level(logging.INFO, logger="ldpd.teacher.planner"):
        strict = Planner(client(fake_llm), max_turns=1, use_tools=False)
        res = {r.slot: r for r in strict.plan(sc)}
        strict.plan(sc)
    assert res[0].parse_source == "final_answer" and res[0].action == IDLE
    assert res[1].action is None and res[1].error == "unparseable"
    assert res[2].parse_source == "json" and res[2].action == SLOWER
    assert res[3].parse_source == "action_line" and res[3].action == FASTER
    assert res[4].error == "unparseable" and res[5].parse_source == "final_answer" and res[5].action == IDLE
    st = strict.stats_dict(prefix="teacher/planner/")
    assert st["teacher/planner/parse/final_answer"] == 4 and st["teacher/planner/parse/json"] == 2
    assert st["teacher/planner/parse/action_line"] == 2 and st["teacher/planner/parse/mention"] == 0
    assert st["teacher/planner/parse/unparseable"] == 4 and st["teacher/planner/parse/mention_rejected"] == 2
    assert sum("loose_parse" in r.getMessage() for r in caplog.records) == 1  # logged once
    loose = Planner(client(fake_llm), max_turns=1, use_tools=False, loose_parse=True)
    res = {r.slot: r for r in loose.plan(sc)}
    assert res[1].action == SLOWER and res[1].parse_source == "mention" and res[4].error == "unparseable"
    assert loose.stats["parse/mention"] == 1 and loose.stats["parse/mention_rejected"] == 0
    assert Planner(client(fake_llm), loose_parse="true").loose_parse is True  # config strings


def test_truncated_answer_is_its_own_category(fake_llm):
    from ldpd.teacher.planner import Planner

    sc = env_scene(cavs=2)
    fake_llm.responder = lambda body: (
        {"text": "Thought: the merge gap is too small to SLOWER", "finish_reason": "length"}
        if ego(body)["slot"] == 0
        else {"text": "Thought: fine.\nFinal Answer: IDLE", "finish_reason": "length"})
    p = Planner(client(fake_llm), max_turns=1, use_tools=False)
    res = p.plan(sc)
    assert res[0].error == "truncated" and res[1].action == IDLE
    assert p.stats["parse/truncated"] == 1 and p.stats["parse/unparseable"] == 0
    # the cut answer mentions an action: still truncated, not a rejected mention
    assert p.stats["parse/mention_rejected"] == 0


def test_tools_ignored_warning_and_json_tool_calls(fake_llm, caplog):
    from ldpd.teacher.planner import Planner

    sc = env_scene(cavs=6)

    def responder(body):
        if len(body["messages"]) == 2:
            return {"text": '<tool_call>\n{"name": "lane_query", "arguments": {"vehicle_id": %d}}\n</tool_call>'
                            % ego(body)["vehicle_id"]}
        assert body["messages"][-1]["content"].startswith("Observation:")
        return {"text": "Final Answer: IDLE"}

    fake_llm.responder = responder
    p = Planner(client(fake_llm, supports_tools=True), max_turns=3, use_tools=True, tools_warn_after=20)
    with caplog.at_level(logging.WARNING, logger="ldpd.teacher.planner"):
        res = p.plan(sc)
        assert all(r.action == IDLE and r.turns == 2 and r.tool_calls[0]["name"] == "lane_query" for r in res)
        assert p.stats["tools/offered"] == 12 and p.stats["tools/ignored_warning"] == 0  # 12 answers < 20
        p.plan(sc)
        assert p.stats["tools/ignored_warning"] == 1  # 24 answers with tools=, no native tool call
        p.plan(sc)
    assert p.stats["tools/offered"] == 36 and p.stats["tool_answers/native"] == 0
    assert p.stats["tool_answers/json"] == 18 and p.stats["tools/ignored_warning"] == 1
    warned = [r.getMessage() for r in caplog.records if "chat template" in r.getMessage()]
    assert len(warned) == 1 and "use_tools=false" in warned[0] and "as text" in warned[0]
    p.plan(sc)
    assert sum("chat template" in r.getMessage() for r in caplog.records) == 1


def test_expert_parses_strictly_and_never_warns(caplog):
    from ldpd.teacher.expert import expert_action, register_expert
    from ldpd.teacher.planner import Planner

    register_expert("ldpd_expert")
    sc = env_scene(cavs=6, seed=3)
    for use_tools in (True, False):
        p = Planner(LLMClient("ldpd_expert/v1", supports_tools=True), use_tools=use_tools, tools_warn_after=1)
        with caplog.at_level(logging.INFO, logger="ldpd.teacher.planner"):
            res = p.plan(sc)
        for r in res:
            assert r.ok and r.turns == 2 and r.parse_source == "final_answer"
            assert r.action == expert_action(sc, r.vehicle_id)[0]
        assert p.stats["parse/final_answer"] == 6 and p.stats["parse/mention_rejected"] == 0
        assert p.client.stats.requests == 12 and p.client.stats.deduplicated == 0
        assert p.stats["tool_answers/native" if use_tools else "tool_answers/action_line"] == 6
    assert not [r for r in caplog.records if r.name == "ldpd.teacher.planner"]


def test_issue_11_misbehaving_server_cannot_hold_the_steps(fake_llm):
    """1 answer in 9 stalls 20 s; the others: HTTP 500, garbage, an action that does not exist, a
    tool that does not exist, JSON, or a proper answer."""
    from ldpd.teacher.planner import Planner

    n = itertools.count()
    lock = threading.Lock()
    kinds = [{"status": 500}, {"garbage": True}, {"text": "Final Answer: fly away"},
             None, {"text": '{"action": "IDLE"}'}, {"text": "Final Answer: SLOWER"},
             {"text": "Thought: ok.\nFinal Answer: IDLE"}, {"status": 500}]

    def responder(body):
        with lock:
            k = next(n)
        if k % 9 == 8:
            return {"stall": 20}
        b = kinds[k % 9]
        return b or {"tool_calls": [{"name": "teleport", "arguments": {"vehicle_id": ego(body)["vehicle_id"]}}]}

    fake_llm.responder = responder
    c = client(fake_llm, supports_tools=True, timeout_s=30, num_retries=1, retry_backoff_s=0.01, round_timeout_s=1.0)
    p = Planner(c, max_turns=2, use_tools=True)
    sc = env_scene(cavs=6)
    t0 = time.perf_counter()
    errors: list = []
    for _ in range(3):
        errors += [r.error for r in p.plan(sc)]
    elapsed = time.perf_counter() - t0
    assert elapsed < 3 * 2 * 1.0 + 2.0, elapsed  # at most one deadline per round, 2 rounds per step
    assert "deadline" in errors and c.stats.deadlines == errors.count("deadline")
    assert p.stats["tool_errors"] >= 1  # the tool that does not exist came back as an error
    assert set(errors) <= {None, "deadline", "http_500", "bad_response", "unparseable", "max_turns"}
    assert wait_until(lambda: fake_llm.active == 0, 2.0)  # nothing left running at the server
