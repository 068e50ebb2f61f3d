"""LLM request layer: real HTTP through litellm to tests/fake_llm.py (model ``openai/fake``)."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ["LITELLM_LOCAL_MODEL_COST_MAP"] = "True"

from fake_llm import FakeLLMServer  # noqa: E402

from ldpd.teacher.cache import DiskCache, cache_key  # noqa: E402
from ldpd.teacher.llm import LLMClient, LLMRequest, register_custom_provider, shutdown  # noqa: E402

MODEL = "openai/fake"
TOOLS = [
    {
        "type": "function",
        "function": {
            "name": "conflict_check",
            "description": "Check for a merge conflict between two vehicles.",
            "parameters": {
                "type": "object",
                "properties": {"ego": {"type": "integer"}, "other": {"type": "integer"}},
                "required": ["ego", "other"],
            },
        },
    }
]


def msg(text: str) -> list[dict]:
    return [{"role": "system", "content": "You advise CAVs."}, {"role": "user", "content": text}]


def req(text: str, tools=None, tag: str = "") -> LLMRequest:
    return LLMRequest(messages=msg(text), tools=tools, tag=tag)


@pytest.fixture(autouse=True)
def _loopback_only(monkeypatch):
    """Any TCP connect to a non-loopback address fails the test (no internet in tests)."""
    real_connect = socket.socket.connect
    real_connect_ex = socket.socket.connect_ex

    def check(addr):
        if isinstance(addr, tuple) and addr and isinstance(addr[0], str):
            host = addr[0]
            if not (host.startswith("127.") or host in ("::1", "localhost")):
                raise AssertionError(f"test tried to reach {addr!r}")

    def connect(self, addr):
        check(addr)
        return real_connect(self, addr)

    def connect_ex(self, addr):
        check(addr)
        return real_connect_ex(self, addr)

    monkeypatch.setattr(socket.socket, "connect", connect)
    monkeypatch.setattr(socket.socket, "connect_ex", connect_ex)


def client(srv: FakeLLMServer, **kw) -> LLMClient:
    kw.setdefault("timeout_s", 5.0)
    kw.setdefault("num_retries", 0)
    return LLMClient(MODEL, api_base=srv.api_base, **kw)


# ------------------------------------------------------------------------------------------------
def test_text_answer(fake_llm):
    fake_llm.script = [{"text": "slow down and yield to the ramp vehicle"}]
    c = client(fake_llm)
    r = c.complete(req("vehicle 3 is merging", tag="cav1"))
    assert r.ok and r.error is None
    assert r.content == "slow down and yield to the ramp vehicle"
    assert r.tool_calls == []
    assert r.prompt_tokens > 0 and r.completion_tokens == 8
    assert r.latency_s > 0 and not r.cached and r.tag == "cav1"
    assert fake_llm.count == 1
    body = fake_llm.requests[0]
    assert body["model"] == "fake" and body["messages"] == msg("vehicle 3 is merging")
    assert body["temperature"] == 0.0 and body["max_tokens"] == 512
    s = c.stats
    assert (s.calls, s.requests, s.cache_hits, s.errors) == (1, 1, 0, {})
    assert s.prompt_tokens == r.prompt_tokens and s.completion_tokens == 8 and s.latency_s > 0
    assert s.cost == 0.0 and s.cost_unknown == 1 and not s.cost_complete  # unknown local model


def test_tool_call_parsed(fake_llm):
    fake_llm.script = [{"tool_calls": [{"name": "conflict_check", "arguments": {"ego": 1, "other": 4}}]}]
    c = client(fake_llm, supports_tools=True)
    r = c.complete(req("any conflict?", tools=TOOLS))
    assert r.ok and r.content is None
    assert r.tool_calls == [{"id": "call_1", "name": "conflict_check", "arguments": {"ego": 1, "other": 4}}]
    assert fake_llm.requests[0]["tools"] == TOOLS
    assert c.tools_supported
    am = r.assistant_message()
    assert am["tool_calls"][0]["function"] == {"name": "conflict_check", "arguments": '{"ego": 1, "other": 4}'}


def test_tool_call_raw_string_arguments(fake_llm):
    fake_llm.script = [{"tool_calls": [{"name": "conflict_check", "arguments": "ego=1 other=4"}]}]
    r = client(fake_llm).complete(req("x", tools=TOOLS))
    assert r.ok and r.tool_calls[0]["arguments"] == "ego=1 other=4"


@pytest.mark.parametrize("garbage", [True, "nochoices"])
def test_garbage_is_an_error_not_an_exception(fake_llm, garbage):
    fake_llm.script = [{"garbage": garbage}]
    c = client(fake_llm)
    r = c.complete(req("hello"))
    assert not r.ok and r.error == "bad_response"
    assert r.content is None and r.tool_calls == []
    assert "Traceback" not in (r.detail or "")
    assert c.stats.errors == {"bad_response": 1}


def test_http_500_without_retries(fake_llm):
    fake_llm.default = {"status": 500}
    c = client(fake_llm, num_retries=0)
    r = c.complete(req("hello"))
    assert r.error == "http_500"
    assert fake_llm.count == 1
    assert c.stats.requests == 1 and c.stats.errors == {"http_500": 1}


def test_http_500_with_two_retries(fake_llm):
    fake_llm.default = {"status": 500}
    c = client(fake_llm, num_retries=2)
    r = c.complete(req("hello"))
    assert r.error == "http_500"
    assert fake_llm.count == 3  # 1 attempt + 2 retries
    assert c.stats.requests == 1  # one logical real call


def test_retry_then_success(fake_llm):
    fake_llm.script = [{"status": 500}, {"text": "second time lucky"}]
    r = client(fake_llm, num_retries=1).complete(req("hello"))
    assert r.ok and r.content == "second time lucky" and fake_llm.count == 2


def test_stall_times_out_within_bound(fake_llm):
    fake_llm.default = {"stall": 5}
    c = client(fake_llm, timeout_s=0.4, num_retries=1)
    t0 = time.perf_counter()
    r = c.complete(req("hello"))
    elapsed = time.perf_counter() - t0
    assert r.error == "timeout"
    assert elapsed < 0.4 * (1 + 1) + 1.0
    assert c.stats.timeouts == 1 and c.stats.errors == {"timeout": 1}


def test_round_is_concurrent_and_ordered(fake_llm):
    fake_llm.responder = lambda body: {"stall": 0.3, "text": "re: " + body["messages"][-1]["content"]}
    c = client(fake_llm)
    reqs = [req(f"vehicle {i}", tag=f"cav{i}") for i in range(8)]
    t0 = time.perf_counter()
    out = c.complete_many(reqs)
    elapsed = time.perf_counter() - t0
    assert elapsed < 1.5, elapsed  # serial would be >= 2.4 s
    assert [r.content for r in out] == [f"re: vehicle {i}" for i in range(8)]
    assert [r.tag for r in out] == [f"cav{i}" for i in range(8)]
    assert fake_llm.count == 8


def test_mixed_failures_keep_order_and_never_raise(fake_llm):
    def responder(body):
        text = body["messages"][-1]["content"]
        return {"status": 500} if "bad" in text else {"garbage": True} if "junk" in text else {"text": text.upper()}

    fake_llm.responder = responder
    c = client(fake_llm)
    out = c.complete_many([req("good a"), req("bad b"), req("junk c"), req("good d")])
    assert [r.error for r in out] == [None, "http_500", "bad_response", None]
    assert out[0].content == "GOOD A" and out[3].content == "GOOD D"
    d = c.stats_dict(prefix="teacher/")
    assert d["teacher/requests"] == 4 and d["teacher/errors"] == 2
    assert d["teacher/errors/http_500"] == 1 and d["teacher/errors/bad_response"] == 1
    assert all(k.startswith("teacher/") for k in d)
    assert all(isinstance(v, (int, float)) for v in d.values())


def test_connection_refused_is_a_category():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    c = LLMClient(MODEL, api_base=f"http://127.0.0.1:{port}/v1", timeout_s=2, num_retries=0)
    r = c.complete(req("hello"))
    assert r.error == "connection_refused"  # a setup error: nothing listens there
    assert c.stats.requests == 0 and c.stats.client_errors == 1  # nothing was served


# --- cache ----------------------------------------------------------------------------------------
def test_cache_second_run_makes_no_requests(fake_llm, tmp_path):
    fake_llm.responder = lambda body: {"text": "answer to " + body["messages"][-1]["content"]}
    reqs = [req("a"), req("b", tools=TOOLS)]
    first = client(fake_llm, cache_dir=tmp_path).complete_many(reqs)
    assert fake_llm.count == 2 and not any(r.cached for r in first)
    assert len(DiskCache(tmp_path)) == 2
    c2 = client(fake_llm, cache_dir=tmp_path)
    second = c2.complete_many(reqs)
    assert fake_llm.count == 2  # nothing new reached the server
    assert [r.content for r in second] == [r.content for r in first]
    assert all(r.cached and r.ok for r in second)
    assert c2.stats.cache_hits == 2 and c2.stats.requests == 0
    # a different sampling parameter is a different key
    client(fake_llm, cache_dir=tmp_path, temperature=0.7).complete(req("a"))
    assert fake_llm.count == 3


def test_cache_layout_and_key(tmp_path, fake_llm):
    c = client(fake_llm, cache_dir=tmp_path)
    r = req("layout")
    c.complete(r)
    key = c.cache_key(r)
    path = tmp_path / key[:2] / f"{key}.json"
    assert path.is_file()
    assert json.loads(path.read_text())["content"] == "ok"
    # the key is content addressed: independent of dict ordering, and of api_base
    m1 = {"model": "m", "messages": [{"role": "user", "content": "x"}], "temperature": 0.0}
    m2 = {"temperature": 0.0, "messages": [{"content": "x", "role": "user"}], "model": "m"}
    assert cache_key(m1) == cache_key(m2)
    other = LLMClient(MODEL, api_base="http://127.0.0.1:1/v1", cache_dir=tmp_path)
    assert other.cache_key(r) == key


def test_errors_are_not_cached(fake_llm, tmp_path):
    fake_llm.script = [{"status": 500}]
    assert client(fake_llm, cache_dir=tmp_path).complete(req("x")).error == "http_500"
    assert len(DiskCache(tmp_path)) == 0
    assert client(fake_llm, cache_dir=tmp_path).complete(req("x")).ok
    assert fake_llm.count == 2


def test_replay_with_empty_cache(fake_llm, tmp_path):
    c = client(fake_llm, cache_dir=tmp_path / "empty", cache_mode="replay")
    out = c.complete_many([req("a"), req("b")])
    assert [r.error for r in out] == ["replay_miss", "replay_miss"]
    assert fake_llm.count == 0 and c.stats.requests == 0
    assert c.stats.errors == {"replay_miss": 2}


def test_replay_serves_hits(fake_llm, tmp_path):
    client(fake_llm, cache_dir=tmp_path).complete(req("a"))
    out = client(fake_llm, cache_dir=tmp_path, cache_mode="replay").complete_many([req("a"), req("zzz")])
    assert out[0].cached and out[0].content == "ok" and out[1].error == "replay_miss"
    assert fake_llm.count == 1


def test_read_mode_does_not_write(fake_llm, tmp_path):
    client(fake_llm, cache_dir=tmp_path, cache_mode="read").complete(req("a"))
    assert len(DiskCache(tmp_path)) == 0


def test_corrupt_cache_entry_is_a_miss(fake_llm, tmp_path, caplog):
    c = client(fake_llm, cache_dir=tmp_path)
    r = req("a")
    c.complete(r)
    key = c.cache_key(r)
    path = tmp_path / key[:2] / f"{key}.json"
    for junk in ('{"content": "trunc', '[1, 2]', '{"content": 5, "tool_calls": []}'):
        path.write_text(junk)
        c2 = client(fake_llm, cache_dir=tmp_path)
        with caplog.at_level("WARNING"):
            out = c2.complete(r)
        assert out.ok and not out.cached  # re-fetched from the server
        assert "cache" in caplog.text
        caplog.clear()
    assert fake_llm.count == 4
    assert json.loads(path.read_text())["content"] == "ok"  # repaired by the last write


def test_disk_cache_concurrent_writers(tmp_path):
    dc = DiskCache(tmp_path)
    key = cache_key({"x": 1})
    errors = []

    def writer(i):
        try:
            for _ in range(20):
                assert dc.put(key, {"content": "same", "writer": i})
                v = dc.get(key)
                assert v is not None and v["content"] == "same"
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert list(tmp_path.rglob("*.tmp")) == []
    assert len(dc) == 1


# --- budget, keys -----------------------------------------------------------------------------------
def test_budget(fake_llm, tmp_path):
    c = client(fake_llm, max_requests=2, cache_dir=tmp_path)
    out = c.complete_many([req("a"), req("b"), req("c")])
    assert [r.error for r in out] == [None, None, "budget"]
    assert fake_llm.count == 2
    assert c.stats.budget_exhausted == 1 and c.stats.errors == {"budget": 1}
    assert c.requests_left == 0
    # cache hits stay free after the budget is spent
    again = c.complete(req("a"))
    assert again.ok and again.cached and fake_llm.count == 2


def test_api_key_only_from_env_and_never_stored(fake_llm, tmp_path, monkeypatch):
    secret = "sk-ldpd-TEST-0123456789-secret"
    monkeypatch.setenv("LDPD_TEST_LLM_KEY", secret)
    c = client(fake_llm, api_key_env="LDPD_TEST_LLM_KEY", cache_dir=tmp_path)
    fake_llm.script = [{"text": "fine"}, {"status": 401}]
    assert c.complete(req("a")).ok
    bad = c.complete(req("b"))
    assert bad.error == "auth"  # a 401 is a setup error (and not a request served)
    assert c.stats.requests == 1 and c.stats.client_errors == 1
    # the key was really used ...
    assert fake_llm.request_headers[0].get("authorization") == f"Bearer {secret}"
    # ... but is nowhere we keep things
    for f in tmp_path.rglob("*"):
        if f.is_file():
            assert secret not in f.read_text(errors="replace")
    assert secret not in repr(c) and repr(c) == f"LLMClient(model={MODEL!r}, api_base={fake_llm.api_base!r})"
    assert secret not in json.dumps(c.stats_dict()) and secret not in str(c.stats)
    assert secret not in (bad.detail or "") and secret not in str(bad)
    assert secret not in json.dumps(vars(c), default=str)
    with pytest.raises(ValueError):
        LLMClient(MODEL, extra={"api_key": secret})


# --- event loop hygiene -------------------------------------------------------------------------------
def test_repeated_sync_threads_and_async_callers(fake_llm):
    c = client(fake_llm)
    for i in range(3):
        assert c.complete(req(f"sync {i}")).ok
    out: list = []
    t = threading.Thread(target=lambda: out.extend(c.complete_many([req("from thread")])))
    t.start()
    t.join()
    assert out and out[0].ok

    async def main():
        return await c.acomplete_many([req("async a"), req("async b")])

    assert all(r.ok for r in asyncio.run(main()))
    loops = [th for th in threading.enumerate() if th.name == "ldpd-llm-loop"]
    assert len(loops) == 1
    assert fake_llm.count == 6
    assert c.complete_many([]) == []
    shutdown()  # stops the loop thread; the next call starts a fresh one
    assert not any(th.name == "ldpd-llm-loop" and th.is_alive() for th in threading.enumerate())
    assert not any(th.name.startswith("asyncio_") and th.is_alive() for th in threading.enumerate())
    assert c.complete(req("after shutdown")).ok


def test_import_does_not_import_litellm():
    code = (
        "import sys, ldpd.teacher.llm, ldpd.teacher.cache; "
        "assert 'litellm' not in sys.modules, 'litellm imported eagerly'; "
        "import os; assert os.environ['LITELLM_LOCAL_MODEL_COST_MAP'] == 'True'"
    )
    env = {k: v for k, v in os.environ.items() if k != "LITELLM_LOCAL_MODEL_COST_MAP"}
    src = str(Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=60)


# --- custom in-process provider ------------------------------------------------------------------------
def test_custom_provider_local_model_with_tool_calls(tmp_path):
    from ldpd.teacher.llm import LocalModel

    class ToyExpert(LocalModel):
        """Calls conflict_check once, then answers from the tool result."""

        def respond(self, messages, tools):
            if messages[-1]["role"] == "tool":
                return {"content": f"advice: {json.loads(messages[-1]['content'])['verdict']}"}
            assert tools and tools[0]["function"]["name"] == "conflict_check"
            return {"tool_calls": [{"name": "conflict_check", "arguments": {"ego": 1, "other": 2}}]}

    handler = ToyExpert()
    assert register_custom_provider("ldpdtoy", handler) is handler
    assert register_custom_provider("ldpdtoy", handler) is handler  # idempotent
    import litellm

    assert sum(it["provider"] == "ldpdtoy" for it in litellm.custom_provider_map) == 1

    c = LLMClient("ldpdtoy/expert-v1", timeout_s=5, num_retries=0, cache_dir=tmp_path, supports_tools=True)
    conv = [msg("merge now?"), msg("other vehicle?")]
    first = c.complete_many([LLMRequest(messages=m, tools=TOOLS) for m in conv])
    for r in first:
        assert r.ok, r
        assert r.tool_calls == [{"id": "call_2_0", "name": "conflict_check", "arguments": {"ego": 1, "other": 2}}]
        assert r.prompt_tokens == 5 and r.completion_tokens > 0  # whitespace words
    # second ReAct turn: feed the tool result back
    m = conv[0] + [first[0].assistant_message(), {"role": "tool", "tool_call_id": "call_2_0", "content": '{"verdict": "yield"}'}]
    second = c.complete(LLMRequest(messages=m, tools=TOOLS))
    assert second.ok and second.content == "advice: yield" and second.tool_calls == []
    assert c.stats.requests == 3 and c.stats.errors == {}
    # served from the shared cache next time
    again = LLMClient("ldpdtoy/expert-v1", cache_dir=tmp_path).complete(LLMRequest(messages=m, tools=TOOLS))
    assert again.cached and again.content == "advice: yield"


def test_custom_provider_failure_and_timeout():
    from ldpd.teacher.llm import LocalModel

    class Flaky(LocalModel):
        def respond(self, messages, tools):
            text = messages[-1]["content"]
            if text == "boom":
                raise RuntimeError("planner crashed")
            if text == "slow":
                time.sleep(1.5)
            return text

    register_custom_provider("ldpdflaky", Flaky())
    c = LLMClient("ldpdflaky/x", timeout_s=0.3, num_retries=0)
    t0 = time.perf_counter()
    out = c.complete_many([req("boom"), req("slow"), req("fine")])
    assert time.perf_counter() - t0 < 0.3 + 1.0
    assert out[0].error == "exception:RuntimeError" and "Traceback" not in (out[0].detail or "")
    assert out[1].error == "timeout"
    assert out[2].ok and out[2].content == "fine"
