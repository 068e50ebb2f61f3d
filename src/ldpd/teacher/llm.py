"""Robust, cached, budgeted LLM request layer on top of litellm.

The ReAct planner and the driving tools talk to language models only through this module::

    from ldpd.teacher.llm import LLMClient, LLMRequest

    client = LLMClient("openai/qwen2.5-7b-instruct", api_base="http://127.0.0.1:8080/v1",
                       cache_dir=".ldpd-cache/llm", timeout_s=20, num_retries=1, max_requests=5000)
    [resp] = client.complete_many([LLMRequest(messages=[{"role": "user", "content": "hi"}], tag="cav3")])
    if resp.ok:
        print(resp.content, resp.tool_calls)
    else:
        print("failed:", resp.error)          # "timeout", "http_500", "budget", "replay_miss", ...
    metrics.update(client.stats_dict(prefix="teacher/"))

Guarantees:

* ``complete_many`` is one concurrent round: all requests run at once (bounded by
  ``concurrency``), results come back in request order, and it never raises because one request
  failed; each failure is an ``LLMResponse`` with ``error`` set to a short category string.
* Every real call is bounded: litellm's ``timeout`` is per attempt, and each attempt is also
  wrapped in ``asyncio.wait_for(timeout_s + slack)``; litellm is always called with
  ``num_retries=0`` (its own default would retry twice) and this module retries itself.
* All litellm work runs on ONE private event loop in ONE daemon thread ("ldpd-llm-loop") shared
  by every client in the process, so sync callers can call ``complete_many`` repeatedly from any
  thread, no thread or loop is created per call, and litellm's cached HTTP clients stay bound to
  a live loop. Async callers use ``await client.acomplete_many(...)``. ``shutdown()`` stops it
  (it also runs at exit; the next call starts it again).
* API keys are read from the environment at call time only (``api_key_env`` or the provider's
  usual variable, which litellm reads itself); they are never stored on the client, in the cache,
  the stats, logs or ``repr``.
* litellm is imported lazily (first request, first ``LocalModel`` access), never when
  ``ldpd.teacher.llm`` is imported, and ``LITELLM_LOCAL_MODEL_COST_MAP=True`` is set before that
  import so litellm never tries to download its price map.
* Misbehaving endpoints cannot hold a round: ``round_timeout_s`` is a deadline for the whole
  round (requests still running are cancelled, their HTTP requests aborted, and they fail as
  ``deadline``); with ``straggler_factor`` a request in flight longer than that many times the
  endpoint's recent median latency is cut the same way, so a stall costs a multiple of a normal
  answer, not the whole deadline; a circuit breaker stops sending for ``breaker_cooldown_s`` after
  ``breaker_failures`` consecutive endpoint failures (``circuit_open``, no request made), then
  lets one probe through; identical prompts within a round are sent once (``deduplicated``).
* Setup errors (``connection_refused``, ``no_provider``, ``auth``, ``context_overflow``) are the
  one exception to "never raises": after ``setup_failures`` consecutive identical ones,
  ``complete_many`` raises :class:`LLMSetupError` naming the model, the api_base and the fix.
* Retries are ours (litellm and the OpenAI SDK are called with ``num_retries=0``): each retry is
  counted (``retries``, ``retries/<category>``) and logged once per category; the per-retry and
  per-request INFO lines of ``openai._base_client``, ``httpx`` and ``LiteLLM`` are silenced.

In-process models (the ReAct "expert" planner) subclass :class:`LocalModel` and are registered
with :func:`register_custom_provider`; ``model="<name>/<anything>"`` is then served in-process
through the same client, cache, budget and counters. See docs/llm.md.
"""

from __future__ import annotations

import asyncio
import atexit
import collections
import concurrent.futures
import copy
import json
import logging
import math
import os
import random
import re
import statistics
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

# Must precede every `import litellm` in this process (ours are all lazy, below).
os.environ["LITELLM_LOCAL_MODEL_COST_MAP"] = "True"

from ldpd.teacher.cache import DiskCache, cache_key  # noqa: E402  (no litellm inside)

if TYPE_CHECKING:  # pragma: no cover
    from litellm import CustomLLM

    class LocalModel(CustomLLM):  # the real class is built lazily by __getattr__ below
        run_in_thread: bool

        def respond(self, messages: list[dict], tools: list[dict] | None) -> dict | str: ...
        async def arespond(self, messages: list[dict], tools: list[dict] | None) -> dict | str: ...


__all__ = [
    "LLMClient",
    "LLMRequest",
    "LLMResponse",
    "LLMStats",
    "LLMSetupError",
    "SETUP_CATEGORIES",
    "LocalModel",
    "register_custom_provider",
    "categorize_error",
    "shutdown",
]

log = logging.getLogger(__name__)

CacheMode = Literal["readwrite", "read", "replay", "off"]
CACHE_MODES = ("readwrite", "read", "replay", "off")

#: seconds added to ``timeout_s`` for the asyncio guard of each attempt
GUARD_SLACK_S = 0.5
#: at the round deadline, how long cancelled requests get to unwind (close their connections)
CANCEL_GRACE_S = 0.5
#: successful answers the straggler rule needs before it cuts anything, and how many it keeps
STRAGGLER_WARMUP = 8
STRAGGLER_HISTORY = 64
#: cap of the exponential retry backoff (seconds)
MAX_BACKOFF_S = 8.0

#: errors that mean the run is misconfigured: the same request can never succeed
SETUP_CATEGORIES = ("connection_refused", "no_provider", "auth", "context_overflow")
# errors of the endpoint itself: counted by the circuit breaker (http_5xx matched by prefix)
_BREAKER_CATEGORIES = frozenset({"connection", "connection_refused", "timeout", "deadline", "http_429"})
# errors worth another attempt
_RETRYABLE = frozenset({"connection", "timeout", "http_408", "http_409", "http_429"})
# errors after which no request can be said to have been served: not counted in `requests`
_CLIENT_SIDE = frozenset({"connection_refused", "no_provider", "auth", "context_overflow"})

# `extra` keys that do not change the answer and so are left out of the cache key.
_TRANSPORT_KEYS = frozenset(
    {"extra_headers", "headers", "api_version", "metadata", "user", "timeout", "stream_timeout", "drop_params"}
)
# Keys a caller may not smuggle in through `extra`.
_FORBIDDEN_EXTRA = frozenset(
    {"api_key", "model", "messages", "tools", "api_base", "base_url", "num_retries", "max_retries", "stream"}
)
# Providers reached through an OpenAI-compatible client that insists on *some* key even when the
# server (llama.cpp, vLLM, the test fake) ignores it.
_OPENAI_COMPATIBLE = frozenset({"openai", "text-completion-openai"})
_DUMMY_KEY = "sk-no-key-required"


# ---------------------------------------------------------------------------------------------
# lazy litellm
# ---------------------------------------------------------------------------------------------
_litellm_mod: Any = None
_litellm_lock = threading.Lock()


def _litellm() -> Any:
    """Import litellm once (lazily), quietly, with the local cost map."""
    global _litellm_mod
    if _litellm_mod is None:
        with _litellm_lock:
            if _litellm_mod is None:
                os.environ["LITELLM_LOCAL_MODEL_COST_MAP"] = "True"
                import litellm

                litellm.suppress_debug_info = True  # no "Give Feedback / Get Help" banners
                _quiet_transport_loggers()
                _litellm_mod = litellm
    return _litellm_mod


def _quiet_transport_loggers() -> None:
    """Silence the per-request / per-retry INFO lines of litellm ("LiteLLM completion() model=
    ..."), the OpenAI SDK ("Retrying request in ...") and httpx ("HTTP Request: POST ...").

    Only loggers nobody configured (level NOTSET) are raised to WARNING, and not when the user
    asked for them with ``LITELLM_LOG`` / ``OPENAI_LOG``; warnings and errors still get through.
    """
    names = ["httpx", "httpcore"]
    if not os.environ.get("LITELLM_LOG"):
        names += ["LiteLLM", "LiteLLM Router", "LiteLLM Proxy"]
    if not os.environ.get("OPENAI_LOG"):
        names += ["openai", "openai._base_client"]
    for name in names:
        lg = logging.getLogger(name)
        if lg.level == logging.NOTSET:
            lg.setLevel(logging.WARNING)


# ---------------------------------------------------------------------------------------------
# data types
# ---------------------------------------------------------------------------------------------
@dataclass
class LLMRequest:
    """One chat request. ``messages`` are OpenAI-format dicts; ``tools`` OpenAI function specs
    (``{"type": "function", "function": {"name", "description", "parameters"}}``); ``tag`` is a
    free label (e.g. ``"ep3/cav2/step17"``) echoed into the response and logs, not sent."""

    messages: list[dict]
    tools: list[dict] | None = None
    tag: str = ""


@dataclass
class LLMResponse:
    """Outcome of one request. ``error is None`` means success (``ok``).

    ``tool_calls``: ``[{"id": str, "name": str, "arguments": dict | str}]`` — arguments are a
    dict when the model produced a JSON object, else the raw string as received.
    ``cost`` is in USD when litellm knows the model's price, else ``None`` (a cache hit reports
    0.0 when the original price was known; the original is kept in the cache file).
    ``latency_s`` is the wall time of the real call (or of the cache read when ``cached``).
    ``error`` is a short category (see :func:`categorize_error`), never a traceback; ``detail``
    is a short, key-redacted human message for logs.
    """

    content: str | None
    tool_calls: list[dict]
    prompt_tokens: int
    completion_tokens: int
    cost: float | None
    latency_s: float
    cached: bool
    error: str | None
    tag: str = ""
    detail: str | None = None
    finish_reason: str | None = None  # as the server said: "stop", "tool_calls", "length", ...

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def truncated(self) -> bool:
        """The server cut the answer off (``finish_reason="length"``: ``max_tokens`` or its
        context was reached); the answer is returned as is (``ok``) and never cached."""
        return self.finish_reason == "length"

    def assistant_message(self) -> dict:
        """This answer as an OpenAI assistant message, ready to append to the conversation
        before the ``{"role": "tool", "tool_call_id": ..., "content": ...}`` results."""
        msg: dict[str, Any] = {"role": "assistant", "content": self.content}
        if self.tool_calls:
            msg["tool_calls"] = [
                {
                    "id": tc["id"],
                    "type": "function",
                    "function": {
                        "name": tc["name"],
                        "arguments": tc["arguments"]
                        if isinstance(tc["arguments"], str)
                        else json.dumps(tc["arguments"], sort_keys=True),
                    },
                }
                for tc in self.tool_calls
            ]
        return msg

    @classmethod
    def failure(cls, error: str, *, tag: str = "", latency_s: float = 0.0, detail: str | None = None) -> "LLMResponse":
        return cls(None, [], 0, 0, None, latency_s, False, error, tag, detail)


@dataclass
class LLMStats:
    """Counters of one client (cumulative until ``reset_stats``).

    Tokens, cost and latency count real calls only (what the provider served); cache hits are
    free and counted in ``cache_hits``.
    """

    calls: int = 0  # requests handed to the client (everything, duplicates included)
    requests: int = 0  # real calls served by the endpoint (each may include retries); see docs/llm.md
    cache_hits: int = 0
    errors: dict[str, int] = field(default_factory=dict)  # failed responses by category
    timeouts: int = 0
    budget_exhausted: int = 0  # requests refused because max_requests was reached
    deadlines: int = 0  # requests still unanswered at the round deadline (cancelled)
    stragglers: int = 0  # of these, cut by the straggler rule before the deadline
    circuit_open: int = 0  # requests refused by the open circuit breaker (no call made)
    breaker_opens: int = 0  # times the circuit breaker opened
    deduplicated: int = 0  # duplicates of a prompt already in the round (answered by its one call)
    truncated: int = 0  # answers cut off by the server (finish_reason="length")
    retries: int = 0  # retry attempts (after a retryable failure)
    retry_reasons: dict[str, int] = field(default_factory=dict)  # retries by the failure's category
    client_errors: int = 0  # calls that failed without being served: 4xx, connection refused, setup
    setup_errors: int = 0  # LLMSetupError raised
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost: float = 0.0  # USD, sum over successful real calls whose price litellm knows
    cost_unknown: int = 0  # successful real calls with no known price (cost not in `cost`)
    latency_s: float = 0.0  # summed wall time of real calls

    @property
    def cost_complete(self) -> bool:
        """True when every successful real call had a known price."""
        return self.cost_unknown == 0

    def to_dict(self, prefix: str = "") -> dict[str, float]:
        flat: dict[str, float] = {}
        for k, v in asdict(self).items():
            if k in ("errors", "retry_reasons"):
                continue
            flat[prefix + k] = float(v) if isinstance(v, float) else int(v)
        flat[prefix + "errors"] = int(sum(self.errors.values()))
        for cat, n in sorted(self.errors.items()):
            flat[f"{prefix}errors/{cat}"] = int(n)
        for cat, n in sorted(self.retry_reasons.items()):
            flat[f"{prefix}retries/{cat}"] = int(n)
        flat[prefix + "cost_complete"] = int(self.cost_complete)
        real = max(self.requests, 1)
        flat[prefix + "latency_mean_s"] = self.latency_s / real if self.requests else 0.0
        return flat


def _chain(exc: BaseException) -> list[BaseException]:
    out: list[BaseException] = []
    x: BaseException | None = exc
    while x is not None and len(out) < 10 and x not in out:
        out.append(x)
        x = x.__cause__ or x.__context__
    return out


_TIMEOUT_NAMES = frozenset({"Timeout", "APITimeoutError", "TimeoutException", "ReadTimeout", "ConnectTimeout", "PoolTimeout"})
_CONNECT_NAMES = frozenset({"APIConnectionError", "ConnectError", "RemoteProtocolError", "ReadError"})
_TRANSPORT_MODULES = frozenset({"litellm", "openai", "httpx", "httpcore", "aiohttp", "anyio", "h11", "h2", "ssl", "socket"})
_AUTH_NAMES = frozenset({"AuthenticationError", "PermissionDeniedError"})
_MISSING_KEY_RE = re.compile(
    r"missing (?:[\w-]+ )?(?:api[ _-]?key|credentials)|api_key client option must be set|no api key (?:was )?(?:provided|set)",
    re.I,
)
_CONTEXT_RE = re.compile(
    r"maximum context length|context length is|context window|exceeds? (?:the )?(?:available )?context"
    r"|context_length_exceeded|exceed_context_size|prompt is too long|maximum context limit"
    r"|longer than the model's context|too many tokens in the prompt",
    re.I,
)


def categorize_error(exc: BaseException) -> str:
    """Short, stable category for an exception raised by a litellm call.

    ``"timeout"``; the setup errors ``"context_overflow"`` (the server says the prompt exceeds its
    context), ``"no_provider"`` (litellm cannot map the model name to a provider),
    ``"connection_refused"`` (nothing listens at the address), ``"auth"`` (HTTP 401/403 or a
    missing key); ``"bad_response"`` (unparseable / no choices); ``"connection"`` (reset, DNS,
    ...); ``"http_<status>"`` (e.g. ``"http_500"``, ``"http_429"``); else
    ``"exception:<TypeName>"`` of the innermost cause (e.g. a crashing ``LocalModel``).
    """
    chain = _chain(exc)
    msg = str(exc)
    texts = " | ".join(str(x) for x in chain)
    names = {type(x).__name__ for x in chain}
    for x in chain:
        if isinstance(x, (asyncio.TimeoutError, TimeoutError)) or type(x).__name__ in _TIMEOUT_NAMES:
            return "timeout"
    if "Request timed out" in msg:
        return "timeout"
    if "ContextWindowExceededError" in names or _CONTEXT_RE.search(texts):
        return "context_overflow"
    if "LLM Provider NOT provided" in texts:
        return "no_provider"
    if any(isinstance(x, ConnectionRefusedError) for x in chain) or re.search(r"connection refused|errno 111\b", texts, re.I):
        return "connection_refused"
    if names & _AUTH_NAMES or _MISSING_KEY_RE.search(texts):
        return "auth"
    if (
        any(isinstance(x, json.JSONDecodeError) for x in chain)
        or "Empty or invalid response" in msg
        or "no 'choices'" in msg
        or "Invalid response object" in msg
    ):
        return "bad_response"
    # an exception raised by user code (e.g. a LocalModel) that litellm wrapped
    foreign = [
        x
        for x in chain[1:]
        if type(x).__module__.split(".")[0] not in _TRANSPORT_MODULES and not isinstance(x, OSError)
    ]
    if foreign:
        return f"exception:{type(foreign[-1]).__name__}"
    for x in chain:
        if isinstance(x, ConnectionError) or type(x).__name__ in _CONNECT_NAMES:
            return "connection"
    # the first HTTP status in the chain that came from a real response
    code: Any = None
    for x in chain:
        c = getattr(x, "status_code", None)
        if isinstance(c, int) and 100 <= c < 600 and getattr(x, "response", None) is not None:
            code = c
            break
    if code is None:
        c = getattr(exc, "status_code", None)
        code = c if isinstance(c, int) and 100 <= c < 600 else None
    if code in (401, 403):
        return "auth"
    if code is not None:
        return f"http_{code}"
    return f"exception:{type(exc).__name__}"


def _is_breaker_failure(cat: str) -> bool:
    return cat in _BREAKER_CATEGORIES or (cat.startswith("http_5") and len(cat) == 8)


def _is_client_side(cat: str) -> bool:
    return cat in _CLIENT_SIDE or (cat.startswith("http_4") and len(cat) == 8)


class LLMSetupError(RuntimeError):
    """The run is misconfigured, so every request would fail the same way.

    Raised by ``complete_many`` / ``acomplete_many`` after ``setup_failures`` consecutive failures
    of one setup category (:data:`SETUP_CATEGORIES`): ``connection_refused``, ``no_provider``,
    ``auth``, ``context_overflow``. ``str(err)`` is one message naming the model, the api_base
    and what to do; it never contains an API key.
    """

    def __init__(self, category: str, message: str, *, model: str | None = None, api_base: str | None = None,
                 detail: str | None = None, failures: int = 0) -> None:
        super().__init__(message)
        self.category = category
        self.message = message
        self.model = model
        self.api_base = api_base
        self.detail = detail
        self.failures = failures

    def __reduce__(self) -> Any:  # picklable across worker processes
        return (_rebuild_setup_error, (self.category, self.message, self.model, self.api_base, self.detail, self.failures))


def _rebuild_setup_error(category: str, message: str, model: str | None, api_base: str | None,
                         detail: str | None, failures: int) -> LLMSetupError:
    return LLMSetupError(category, message, model=model, api_base=api_base, detail=detail, failures=failures)


def _setup_message(category: str, model: str, api_base: str | None, n: int, detail: str | None,
                   api_key_env: str | None) -> str:
    where = api_base or "(no api_base: the provider's default endpoint)"
    head = f"LLM setup error ({category}) for model {model!r} at {where}: {n} consecutive requests failed the same way"
    if category == "connection_refused":
        fix = (f"nothing is listening at {where}. Start the server (llama.cpp: `llama-server -m MODEL --port PORT`, "
               "vLLM: `vllm serve MODEL --port PORT`, Ollama: `ollama serve`) or fix api_base "
               "(e.g. teacher.api_base=http://127.0.0.1:8080/v1).")
    elif category == "no_provider":
        name = model.split("/", 1)[-1]
        fix = (f"litellm cannot map the model name {model!r} to a provider. Write it with a provider prefix: "
               f"openai/{name} with api_base=http://HOST:PORT/v1 for an OpenAI-compatible server (llama.cpp, vLLM), "
               f"ollama_chat/{name} for Ollama, or a hosted name such as gpt-4o-mini / anthropic/<model>.")
    elif category == "auth":
        var = f"the environment variable {api_key_env}" if api_key_env else             "the provider's usual variable (OPENAI_API_KEY, ANTHROPIC_API_KEY, GEMINI_API_KEY, ...) or name one with api_key_env"
        fix = f"the endpoint rejected the credentials or no API key was found. Set the key in {var}."
    elif category == "context_overflow":
        fix = ("the server says the prompt exceeds its context. Give the server a larger context (llama.cpp: -c/--ctx-size, "
               "vLLM: --max-model-len, Ollama: num_ctx) or shorten the conversation (teacher.max_turns, teacher.max_tokens).")
    else:  # pragma: no cover - only the categories above are raised
        fix = "check the model, api_base and key."
    last = f" Last error: {detail}" if detail else ""
    return f"{head}; {fix}{last}"


class _Breaker:
    """Consecutive-failure circuit breaker of one client's endpoint.

    closed -> (``threshold`` consecutive endpoint failures) -> open (refuse for ``cooldown_s``)
    -> half-open (one probe request) -> closed on its success / open again on its failure.
    """

    def __init__(self, threshold: int | None, cooldown_s: float) -> None:
        self.threshold = threshold if threshold and threshold > 0 else None
        self.cooldown_s = float(cooldown_s)
        self.state = "closed"
        self.failures = 0
        self.opened_at = 0.0
        self.probing = False
        self.last: str | None = None

    def allow(self) -> str | None:
        """``"pass"`` / ``"probe"`` to send, ``None`` to refuse (open, or a probe in flight)."""
        if self.threshold is None or self.state == "closed":
            return "pass"
        if self.state == "open" and time.monotonic() - self.opened_at >= self.cooldown_s:
            self.state, self.probing = "half_open", True
            return "probe"
        return None

    def record(self, failure: bool | None, ticket: str, cat: str | None) -> str | None:
        """Outcome of one attempt (``None``: neutral, e.g. no request reached the endpoint).
        Returns ``"opened"``, ``"reopened"`` or ``"closed"`` when the state changed."""
        if self.threshold is None:
            return None
        if ticket == "probe":
            self.probing = False
            if failure is None:  # the probe never reached the endpoint: let the next request probe
                self.state = "open"
                self.opened_at = time.monotonic() - self.cooldown_s
                return None
            if failure:
                self.state, self.opened_at, self.last = "open", time.monotonic(), cat
                return "reopened"
            self.state, self.failures = "closed", 0
            return "closed"
        if failure is None:
            return None
        if not failure:
            self.failures = 0
            if self.state != "closed" and not self.probing:  # a late answer: the endpoint is alive
                self.state = "closed"
                return "closed"
            return None
        self.failures += 1
        self.last = cat
        if self.state == "closed" and self.failures >= self.threshold:
            self.state, self.opened_at = "open", time.monotonic()
            return "opened"
        return None


# ---------------------------------------------------------------------------------------------
# the private event loop (one daemon thread per process, started lazily)
# ---------------------------------------------------------------------------------------------
class _LoopThread:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._atexit = False

    def loop(self) -> asyncio.AbstractEventLoop:
        with self._lock:
            if self._loop is None or self._thread is None or not self._thread.is_alive():
                loop = asyncio.new_event_loop()
                ready = threading.Event()

                def _run() -> None:
                    asyncio.set_event_loop(loop)
                    loop.call_soon(ready.set)
                    loop.run_forever()

                t = threading.Thread(target=_run, name="ldpd-llm-loop", daemon=True)
                t.start()
                ready.wait(5)
                self._loop, self._thread = loop, t
                if not self._atexit:
                    atexit.register(self.shutdown)
                    self._atexit = True
            return self._loop

    def in_loop_thread(self) -> bool:
        return self._thread is not None and threading.current_thread() is self._thread

    def run(self, coro: Any, timeout: float) -> Any:
        fut = asyncio.run_coroutine_threadsafe(coro, self.loop())
        try:
            return fut.result(timeout)
        except BaseException:
            fut.cancel()
            raise

    def shutdown(self, timeout: float = 2.0) -> None:
        with self._lock:
            loop, thread = self._loop, self._thread
            self._loop = self._thread = None
        if loop is None or thread is None:
            return
        if loop.is_running():

            async def _cancel_all() -> None:
                tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
                for t in tasks:
                    t.cancel()
                if tasks:
                    await asyncio.wait(tasks, timeout=timeout / 2)
                # join the worker threads of asyncio.to_thread (cache writes, LocalModel.respond)
                await asyncio.wait_for(asyncio.get_running_loop().shutdown_default_executor(), timeout / 2)

            try:
                asyncio.run_coroutine_threadsafe(_cancel_all(), loop).result(timeout)
            except BaseException:  # noqa: BLE001 - best effort at shutdown
                pass
            loop.call_soon_threadsafe(loop.stop)
        thread.join(timeout)
        if not thread.is_alive():
            try:
                loop.close()
            except Exception:  # noqa: BLE001
                pass


_RUNNER = _LoopThread()


def shutdown() -> None:
    """Stop the shared LLM event loop thread (cancels in-flight calls). Safe to call twice; the
    next request starts a fresh loop. Also runs at interpreter exit."""
    _RUNNER.shutdown()


# ---------------------------------------------------------------------------------------------
# client
# ---------------------------------------------------------------------------------------------
def _provider_of(model: str) -> str:
    return model.split("/", 1)[0] if "/" in model else ""


def _words(messages: Any) -> int:
    n = 0
    for m in messages or []:
        c = m.get("content") if isinstance(m, dict) else getattr(m, "content", None)
        if isinstance(c, str):
            n += len(c.split())
        elif isinstance(c, list):
            n += sum(len(p.get("text", "").split()) for p in c if isinstance(p, dict) and isinstance(p.get("text"), str))
    return n


def _parse_arguments(raw: Any) -> dict | str:
    if isinstance(raw, dict):
        return raw
    if raw is None:
        return {}
    if isinstance(raw, str):
        if not raw.strip():
            return {}
        try:
            val = json.loads(raw)
        except (json.JSONDecodeError, ValueError):
            return raw
        return val if isinstance(val, dict) else raw
    return str(raw)


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


@dataclass
class _Job:
    """Book-keeping of one (unique) request of a round, shared by the round and its task."""

    request: LLMRequest
    key: str
    reserved: bool = False  # holds one unit of the max_requests budget
    sent: bool = False  # passed the breaker and went out (or is about to)
    in_flight: bool = False  # an attempt is awaiting the endpoint right now
    ticket: str | None = None  # the breaker's "pass" / "probe" for this request
    deadline: bool = False  # cancelled by the round deadline (or as a straggler)
    straggler: bool = False  # cut by the straggler rule, before the round deadline
    t0: float = 0.0
    attempt_t0: float = 0.0  # start of the attempt in flight (retries and backoff excluded)
    result: LLMResponse | None = None  # set as soon as the answer is known (before the cache write)


class LLMClient:
    """Robust chat client for one model (see the module docstring and docs/llm.md).

    Args:
        model: litellm model string: ``"openai/<name>"`` (+ ``api_base``) for llama.cpp / vLLM /
            any OpenAI-compatible server, ``"ollama_chat/<name>"``, ``"gpt-4o-mini"``,
            ``"<custom provider>/<anything>"`` for an in-process :class:`LocalModel`.
        api_base: server URL, e.g. ``"http://127.0.0.1:8080/v1"``.
        api_key_env: name of the environment variable holding the key; by default litellm reads
            the provider's usual variable (``OPENAI_API_KEY``, ``ANTHROPIC_API_KEY``, ...). For an
            ``openai/`` model with ``api_base`` and no key at all, a dummy key is sent (local
            servers ignore it; the OpenAI SDK refuses to run without one). A named variable that
            is not set fails the request as ``auth`` without calling.
        timeout_s: per-attempt timeout (litellm ``timeout``; each attempt is also guarded by
            ``asyncio.wait_for(timeout_s + 0.5 s)``).
        num_retries: retries after a retryable failure (``timeout``, ``connection``, ``http_5xx``,
            ``http_408/409/429``), 0 = one attempt. Done here, not by litellm / the OpenAI SDK.
        max_requests: budget of real calls for this client's lifetime; beyond it requests return
            ``error="budget"`` without calling. Cache hits are free. ``None`` = unlimited.
        cache_dir: directory of the shared :class:`~ldpd.teacher.cache.DiskCache` (``None`` =
            no cache).
        cache_mode: ``"readwrite"`` (read hits, store new successes), ``"read"`` (read hits,
            store nothing), ``"replay"`` (never call out; a miss is ``error="replay_miss"``),
            ``"off"``.
        temperature, max_tokens: sampling parameters (part of the cache key).
        concurrency: max simultaneous real calls within a round.
        supports_tools: ``True`` registers the model with litellm as supporting function calling
            (needed for unknown local models that do tools); ``None``/``False`` leave litellm's
            registry as is. Tools are forwarded as given in every case.
        extra: further litellm kwargs (``top_p``, ``seed``, ``stop``, ``tool_choice``,
            ``response_format``, ``extra_headers``, ...). All but transport-only keys
            (``extra_headers``, ``metadata``, ...) enter the cache key. ``api_key`` is refused.
        round_timeout_s: deadline of one ``complete_many`` round in seconds (``None`` = off). At
            the deadline the requests still running are cancelled (their HTTP requests aborted)
            and fail as ``deadline``; the round returns.
        breaker_failures: consecutive endpoint failures (``connection``, ``connection_refused``,
            ``timeout``, ``deadline``, ``http_5xx``, ``http_429``; one per attempt) that open the
            circuit breaker; ``None`` or 0 = no breaker.
        breaker_cooldown_s: how long an open breaker refuses requests (``circuit_open``, no call)
            before it lets one probe request through (half-open).
        setup_failures: consecutive failures of one setup category (``connection_refused``,
            ``no_provider``, ``auth``, ``context_overflow``) after which ``complete_many`` raises
            :class:`LLMSetupError`; ``None`` or 0 = never raise.
        retry_backoff_s: wait before the first retry, doubled for each further one (capped at
            8 s, jittered down by up to 25 %).
        dedupe: send identical requests of one round (same cache key) once; every duplicate gets
            a copy of that answer (counted in ``deduplicated``).
        straggler_factor: cut an attempt that has been in flight longer than this many times the
            median latency of the endpoint's last successful answers (at least
            ``straggler_min_s``, once ``STRAGGLER_WARMUP`` answers are known): it is cancelled
            and fails as ``deadline`` (counted in ``stragglers`` too). ``None`` = off.
        straggler_min_s: the least time in flight the straggler rule cuts.
    """

    def __init__(
        self,
        model: str,
        api_base: str | None = None,
        api_key_env: str | None = None,
        timeout_s: float = 10.0,
        num_retries: int = 1,
        max_requests: int | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        cache_mode: CacheMode = "readwrite",
        temperature: float = 0.0,
        max_tokens: int = 512,
        concurrency: int = 16,
        supports_tools: bool | None = None,
        extra: dict[str, Any] | None = None,
        round_timeout_s: float | None = None,
        breaker_failures: int | None = 5,
        breaker_cooldown_s: float = 30.0,
        setup_failures: int | None = 3,
        retry_backoff_s: float = 0.25,
        dedupe: bool = True,
        straggler_factor: float | None = None,
        straggler_min_s: float = 0.25,
    ) -> None:
        if cache_mode not in CACHE_MODES:
            raise ValueError(f"cache_mode must be one of {CACHE_MODES}, got {cache_mode!r}")
        if timeout_s <= 0:
            raise ValueError("timeout_s must be > 0")
        if num_retries < 0:
            raise ValueError("num_retries must be >= 0")
        if concurrency < 1:
            raise ValueError("concurrency must be >= 1")
        if round_timeout_s is not None and round_timeout_s <= 0:
            raise ValueError("round_timeout_s must be > 0 or None")
        if breaker_failures is not None and breaker_failures < 0:
            raise ValueError("breaker_failures must be >= 0 or None")
        if breaker_cooldown_s < 0:
            raise ValueError("breaker_cooldown_s must be >= 0")
        if setup_failures is not None and setup_failures < 0:
            raise ValueError("setup_failures must be >= 0 or None")
        if retry_backoff_s < 0:
            raise ValueError("retry_backoff_s must be >= 0")
        if straggler_factor is not None and straggler_factor <= 1:
            raise ValueError(f"straggler_factor must be > 1 or None, got {straggler_factor!r}")
        if straggler_min_s < 0:
            raise ValueError(f"straggler_min_s must be >= 0, got {straggler_min_s!r}")
        extra = dict(extra or {})
        bad = sorted(_FORBIDDEN_EXTRA & extra.keys())
        if bad:
            raise ValueError(f"extra may not set {bad} (API keys come from the environment only)")
        self.model = model
        self.api_base = api_base
        self.api_key_env = api_key_env
        self.timeout_s = float(timeout_s)
        self.num_retries = int(num_retries)
        self.max_requests = max_requests
        self.cache_mode: CacheMode = cache_mode
        self.cache: DiskCache | None = (
            DiskCache(cache_dir) if cache_dir is not None and cache_mode != "off" else None
        )
        self.temperature = temperature
        self.max_tokens = max_tokens
        self.concurrency = int(concurrency)
        self.supports_tools = supports_tools
        self.extra = extra
        self.round_timeout_s = None if round_timeout_s is None else float(round_timeout_s)
        self.breaker_failures = int(breaker_failures) if breaker_failures else None
        self.breaker_cooldown_s = float(breaker_cooldown_s)
        self.setup_failures = int(setup_failures) if setup_failures else None
        self.retry_backoff_s = float(retry_backoff_s)
        self.dedupe = bool(dedupe)
        self.straggler_factor = None if straggler_factor is None else float(straggler_factor)
        self.straggler_min_s = float(straggler_min_s)
        self._latencies: collections.deque[float] = collections.deque(maxlen=STRAGGLER_HISTORY)
        self.stats = LLMStats()
        self._reserved = 0  # real calls started (budget accounting)
        self._warned: set[str] = set()
        self._registered = False
        self._breaker = _Breaker(self.breaker_failures, self.breaker_cooldown_s)
        self._setup_streak: dict[str, int] = {}  # consecutive failures per setup category
        self._setup_trip: tuple[str, int, str | None] | None = None  # (category, n, detail) to raise
        self._rng = random.Random(0)  # backoff jitter (private: never touches the global `random`)
        # litellm's first import takes seconds: pay it here, in the caller's thread, rather than
        # inside the first round (under its deadline, or in an asynchronous labelling thread)
        _litellm()

    def __repr__(self) -> str:
        return f"LLMClient(model={self.model!r}, api_base={self.api_base!r})"

    # -- public API ----------------------------------------------------------------------------
    @property
    def attempt_guard_s(self) -> float:
        """Hard wall-clock bound of one attempt: ``timeout_s + slack``."""
        return self.timeout_s + GUARD_SLACK_S

    @property
    def guard_s(self) -> float:
        """Hard wall-clock bound of one request, retries and their backoff included."""
        backoff = sum(self._backoff_base(k) for k in range(1, self.num_retries + 1))
        return (self.num_retries + 1) * self.attempt_guard_s + backoff

    @property
    def requests_left(self) -> int | None:
        return None if self.max_requests is None else max(self.max_requests - self._reserved, 0)

    @property
    def breaker_state(self) -> str:
        """``"closed"``, ``"open"`` or ``"half_open"`` (``"closed"`` when there is no breaker)."""
        return self._breaker.state

    @property
    def tools_supported(self) -> bool:
        """Whether litellm (or ``supports_tools``) says the model does function calling."""
        if self.supports_tools is not None:
            return bool(self.supports_tools)
        try:
            return bool(_litellm().supports_function_calling(model=self.model))
        except Exception:  # noqa: BLE001
            return False

    def complete(self, request: LLMRequest) -> LLMResponse:
        """One request (a round of one)."""
        return self.complete_many([request])[0]

    def complete_many(self, requests: list[LLMRequest]) -> list[LLMResponse]:
        """One concurrent round. Results are in request order; never raises per request, only
        :class:`LLMSetupError` once a setup error has repeated ``setup_failures`` times.

        Callable repeatedly from sync code in any thread (also from a thread whose own event loop
        is running, though async code should prefer :meth:`acomplete_many`). Must not be called
        from inside a :class:`LocalModel` that runs on the LLM loop (``run_in_thread=False``).
        """
        reqs = list(requests)
        if not reqs:
            return []
        if _RUNNER.in_loop_thread():
            raise RuntimeError("complete_many called on the LLM loop thread; use `await acomplete_many(...)`")
        try:
            out = _RUNNER.run(self._round(reqs), timeout=self._round_bound(len(reqs)))
        except concurrent.futures.TimeoutError:
            # Should not happen (every request has its own guard); never hang the caller.
            log.warning("llm round of %d exceeded its outer bound; reporting timeouts", len(reqs))
            for _ in reqs:
                self._count_error("timeout")
            out = [LLMResponse.failure("timeout", tag=r.tag, detail="round bound exceeded") for r in reqs]
        self._raise_setup_error()
        return out

    async def acomplete_many(self, requests: list[LLMRequest]) -> list[LLMResponse]:
        """Async twin of :meth:`complete_many`, awaitable from any event loop."""
        reqs = list(requests)
        if not reqs:
            return []
        if _RUNNER.in_loop_thread():
            out = await self._round(reqs)
        else:
            fut = asyncio.run_coroutine_threadsafe(self._round(reqs), _RUNNER.loop())
            try:
                out = await asyncio.wait_for(asyncio.wrap_future(fut), self._round_bound(len(reqs)))
            except asyncio.TimeoutError:
                fut.cancel()
                for _ in reqs:
                    self._count_error("timeout")
                out = [LLMResponse.failure("timeout", tag=r.tag, detail="round bound exceeded") for r in reqs]
        self._raise_setup_error()
        return out

    def stats_dict(self, prefix: str = "") -> dict[str, float]:
        """Flat counters, e.g. ``{"requests": 3, "errors/timeout": 1, ...}``; pass
        ``prefix="teacher/"`` for metric names like ``teacher/requests``."""
        out = self.stats.to_dict(prefix)
        out[prefix + "breaker_open"] = int(self._breaker.state != "closed")
        return out

    def reset_stats(self) -> None:
        """Zero the counters (the budget is not refilled, the breaker keeps its state)."""
        self.stats = LLMStats()

    def cache_key(self, request: LLMRequest) -> str:
        """The content address of ``request`` for this client's model and parameters."""
        return cache_key(self._key_material(request))

    # -- internals -----------------------------------------------------------------------------
    def _round_bound(self, n: int) -> float:
        if self.round_timeout_s is not None:
            return self.round_timeout_s + CANCEL_GRACE_S + 10.0
        waves = math.ceil(n / self.concurrency)
        return waves * self.guard_s + 10.0

    def _backoff_base(self, attempt: int) -> float:
        return min(self.retry_backoff_s * 2 ** (attempt - 1), MAX_BACKOFF_S)

    def _key_material(self, request: LLMRequest) -> dict[str, Any]:
        return {
            "model": self.model,
            "messages": request.messages,
            "tools": request.tools or None,
            "temperature": self.temperature,
            "max_tokens": self.max_tokens,
            "params": {k: v for k, v in self.extra.items() if k not in _TRANSPORT_KEYS},
        }

    def _missing_key(self) -> str | None:
        """Why the configured key is missing, or None."""
        if self.api_key_env and not os.environ.get(self.api_key_env):
            return f"environment variable {self.api_key_env} (api_key_env) is not set"
        return None

    def _api_key(self) -> str | None:
        key = os.environ.get(self.api_key_env) if self.api_key_env else None
        if not key and self.api_base and _provider_of(self.model) in _OPENAI_COMPATIBLE:
            if not os.environ.get("OPENAI_API_KEY"):
                key = _DUMMY_KEY
        return key or None

    def _redact(self, text: str, secret: str | None) -> str:
        text = text.split("Traceback (most recent call last)")[0]
        text = " ".join(text.split())[:300]
        for s in {secret, os.environ.get(self.api_key_env) if self.api_key_env else None}:
            if s and len(s) >= 4:
                text = text.replace(s, "***")
        return text

    def _register_tools(self) -> None:
        if self._registered or not self.supports_tools:
            return
        self._registered = True
        litellm = _litellm()
        try:
            if litellm.supports_function_calling(model=self.model):
                return
        except Exception:  # noqa: BLE001 - unknown model: register below
            pass
        entry = {
            "litellm_provider": _provider_of(self.model) or "openai",
            "mode": "chat",
            "supports_function_calling": True,
            "supports_tool_choice": True,
            "supports_parallel_function_calling": True,
        }
        try:
            litellm.register_model({self.model: entry})
        except Exception as e:  # noqa: BLE001
            log.warning("llm: could not register %s as tool-capable (%s)", self.model, type(e).__name__)

    def _count_error(self, cat: str) -> None:
        self.stats.errors[cat] = self.stats.errors.get(cat, 0) + 1
        if cat == "timeout":
            self.stats.timeouts += 1
        elif cat == "budget":
            self.stats.budget_exhausted += 1
        elif cat == "deadline":
            self.stats.deadlines += 1
        elif cat == "circuit_open":
            self.stats.circuit_open += 1

    def _fail(self, cat: str, request: LLMRequest, latency: float = 0.0, detail: str | None = None) -> LLMResponse:
        self._count_error(cat)
        level = logging.WARNING if cat not in self._warned else logging.DEBUG
        self._warned.add(cat)
        log.log(level, "llm %s [%s] failed: %s%s", self.model, request.tag, cat, f" ({detail})" if detail else "")
        return LLMResponse.failure(cat, tag=request.tag, latency_s=latency, detail=detail)

    # -- breaker, setup errors, retries ----------------------------------------------------------
    def _breaker_note(self, cat: str | None, job: _Job) -> None:
        """Feed one attempt's outcome (``None`` = success) to the circuit breaker."""
        if cat is None:
            failure: bool | None = False
        elif _is_breaker_failure(cat):
            failure = True
        elif cat in ("no_provider", "auth") or cat.startswith("exception:"):
            failure = None  # says nothing about the endpoint's health
        else:  # the endpoint answered (bad_response, a 4xx, context_overflow)
            failure = False
        ticket = job.ticket or "pass"
        change = self._breaker.record(failure, ticket, cat)
        if ticket == "probe":
            job.ticket = "pass"
        where = f"{self.model} at {self.api_base or 'the provider endpoint'}"
        if change == "opened":
            self.stats.breaker_opens += 1
            log.warning("llm %s: circuit breaker open after %d consecutive endpoint failures (last: %s); "
                        "no requests for %.0f s (they fail as circuit_open), then one probe",
                        where, self._breaker.threshold, cat, self.breaker_cooldown_s)
        elif change == "reopened":
            self.stats.breaker_opens += 1
            log.warning("llm %s: circuit breaker probe failed (%s); open again for %.0f s",
                        where, cat, self.breaker_cooldown_s)
        elif change == "closed":
            log.info("llm %s: circuit breaker closed (the endpoint answered)", where)

    def _note_setup(self, cat: str | None, detail: str | None) -> None:
        """Track consecutive setup failures of one request's final outcome (None = success)."""
        if cat is None:
            self._setup_streak.clear()
            return
        if cat not in SETUP_CATEGORIES or not self.setup_failures:
            return
        n = self._setup_streak.get(cat, 0) + 1
        self._setup_streak[cat] = n
        if n >= self.setup_failures and self._setup_trip is None:
            self._setup_trip = (cat, n, detail)

    def _raise_setup_error(self) -> None:
        trip, self._setup_trip = self._setup_trip, None
        if trip is None:
            return
        cat, n, detail = trip
        n = max(n, self._setup_streak.get(cat, 0))  # the whole round's failures, not just the threshold
        self.stats.setup_errors += 1
        msg = _setup_message(cat, self.model, self.api_base, n, self._redact(detail or "", None) or None, self.api_key_env)
        raise LLMSetupError(cat, msg, model=self.model, api_base=self.api_base, detail=detail, failures=n)

    def _retryable(self, cat: str) -> bool:
        return cat in _RETRYABLE or (cat.startswith("http_5") and len(cat) == 8)

    def _note_retry(self, cat: str, attempt: int, request: LLMRequest) -> None:
        self.stats.retries += 1
        self.stats.retry_reasons[cat] = self.stats.retry_reasons.get(cat, 0) + 1
        if f"retry:{cat}" not in self._warned:
            self._warned.add(f"retry:{cat}")
            log.info("llm %s [%s]: retrying after %s (attempt %d of %d); further retries after %s are only "
                     "counted (retries/%s)", self.model, request.tag, cat, attempt + 1, self.num_retries + 1,
                     cat, cat)

    def _settle(self, job: _Job, cat: str | None) -> None:
        """Count a request that went out: served (``requests``) or not (``client_errors``; the
        budget unit is given back)."""
        if cat is not None and _is_client_side(cat):
            self.stats.client_errors += 1
            if job.reserved:
                job.reserved = False
                self._reserved -= 1
        else:
            self.stats.requests += 1

    def _release(self, job: _Job) -> None:
        if job.reserved:
            job.reserved = False
            self._reserved -= 1

    # -- cache -----------------------------------------------------------------------------------
    def _from_cache(self, key: str, request: LLMRequest) -> LLMResponse | None:
        if self.cache is None or self.cache_mode == "off":
            return None
        t0 = time.perf_counter()
        value = self.cache.get(key)
        if value is None:
            return None
        try:
            content = value["content"]
            tool_calls = value["tool_calls"]
            if content is not None and not isinstance(content, str):
                raise TypeError("content")
            if not isinstance(tool_calls, list) or not all(
                isinstance(tc, dict) and {"id", "name", "arguments"} <= tc.keys() for tc in tool_calls
            ):
                raise TypeError("tool_calls")
            resp = LLMResponse(
                content=content,
                tool_calls=tool_calls,
                prompt_tokens=int(value.get("prompt_tokens", 0)),
                completion_tokens=int(value.get("completion_tokens", 0)),
                cost=0.0 if value.get("cost") is not None else None,  # a hit costs nothing
                latency_s=max(time.perf_counter() - t0, 1e-9),
                cached=True,
                error=None,
                tag=request.tag,
                finish_reason=value.get("finish_reason") if isinstance(value.get("finish_reason"), str) else None,
            )
        except (KeyError, TypeError, ValueError):
            log.warning("llm cache: malformed entry %s; treating as a miss", self.cache.path(key))
            return None
        self.stats.cache_hits += 1
        return resp

    def _parse(self, raw: Any, request: LLMRequest, latency: float) -> LLMResponse:
        choices = _get(raw, "choices")
        if not choices:
            raise ValueError("Invalid response object: no 'choices'")
        msg = _get(choices[0], "message")
        if msg is None:
            raise ValueError("Invalid response object: no message")
        content = _get(msg, "content")
        if content is not None and not isinstance(content, str):
            content = str(content)
        calls = []
        for i, tc in enumerate(_get(msg, "tool_calls") or []):
            fn = _get(tc, "function")
            name = _get(fn, "name")
            if not name:
                continue
            calls.append({"id": _get(tc, "id") or f"call_{i}", "name": str(name), "arguments": _parse_arguments(_get(fn, "arguments"))})
        finish = _get(choices[0], "finish_reason")
        usage = _get(raw, "usage")
        pt = int(_get(usage, "prompt_tokens", 0) or 0) if usage is not None else 0
        ct = int(_get(usage, "completion_tokens", 0) or 0) if usage is not None else 0
        return LLMResponse(content, calls, pt, ct, self._cost(raw), latency, False, None, request.tag,
                           finish_reason=str(finish) if finish is not None else None)

    def _in_process(self) -> bool:
        provider = self.model.split("/", 1)[0]
        return any(it.get("provider") == provider for it in _litellm().custom_provider_map)

    def _priced(self) -> bool:
        """litellm has a price for this model (an entry registered only for tool support has none)."""
        litellm = _litellm()
        for name in (self.model, self.model.split("/", 1)[-1]):
            entry = litellm.model_cost.get(name)
            if isinstance(entry, dict) and any("cost_per" in k and entry.get(k) is not None for k in entry):
                return True
        return False

    def _cost(self, raw: Any) -> float | None:
        if self._in_process():  # served by a LocalModel in this process: free, and known to be
            return 0.0
        try:
            if not self._priced():
                return None
        except Exception:  # noqa: BLE001 - unknown price
            return None
        hidden = getattr(raw, "_hidden_params", None) or {}
        cost = hidden.get("response_cost") if isinstance(hidden, dict) else None
        if cost is None:
            try:
                cost = _litellm().completion_cost(completion_response=raw, model=self.model)
            except Exception:  # noqa: BLE001 - unknown price
                cost = None
        return float(cost) if cost is not None else None

    def _call_kwargs(self, request: LLMRequest, api_key: str | None) -> dict[str, Any]:
        kw: dict[str, Any] = {
            "drop_params": True,
            **self.extra,
            "model": self.model,
            "messages": request.messages,
            "temperature": self.temperature,
            "max_tokens": self.max_tokens,
            "timeout": self.timeout_s,
            "num_retries": 0,  # retries are ours (_one): counted, logged once, breaker-aware
        }
        if request.tools:
            kw["tools"] = request.tools
        if self.api_base:
            kw["api_base"] = self.api_base
        if api_key:
            kw["api_key"] = api_key
        return kw

    # -- one round -------------------------------------------------------------------------------
    async def _round(self, reqs: list[LLMRequest]) -> list[LLMResponse]:
        self.stats.calls += len(reqs)
        keys = [cache_key(self._key_material(r)) for r in reqs]
        first: dict[str, int] = {}
        primary = [first.setdefault(k, i) if self.dedupe else i for i, k in enumerate(keys)]
        sem = asyncio.Semaphore(self.concurrency)
        jobs = {i: _Job(reqs[i], keys[i]) for i in range(len(reqs)) if primary[i] == i}
        # Tasks are created in order and each reads the cache / reserves budget before its first
        # await, so with a budget the first requests of the round (in list order) get the calls.
        tasks = {i: asyncio.ensure_future(self._one(job, sem)) for i, job in jobs.items()}
        t_start = time.perf_counter()
        try:
            cut = await self._wait_round(tasks, jobs, t_start)
        except asyncio.CancelledError:
            for t in tasks.values():
                t.cancel()
            raise
        if cut:
            await asyncio.wait(cut, timeout=CANCEL_GRACE_S)
        answers: dict[int, LLMResponse] = {}
        for i, t in tasks.items():
            job = jobs[i]
            if job.result is not None:  # answered (maybe still writing its cache entry)
                answers[i] = job.result
            elif job.deadline:
                answers[i] = self._deadline(job, time.perf_counter() - t_start)
            elif t.cancelled():
                answers[i] = self._fail("cancelled", job.request)
            elif t.exception() is not None:  # a bug in this module; still never raise per request
                answers[i] = self._fail(f"exception:{type(t.exception()).__name__}", job.request)
            else:
                answers[i] = t.result()
        out: list[LLMResponse] = []
        for i, r in enumerate(reqs):
            j = primary[i]
            if j == i:
                out.append(answers[i])
                continue
            self.stats.deduplicated += 1
            src = answers[j]
            if not src.ok:
                self._count_error(src.error or "error")
            out.append(replace(src, tag=r.tag, tool_calls=copy.deepcopy(src.tool_calls)))
        return out

    def straggler_limit(self) -> float | None:
        """Seconds in flight after which an attempt is a straggler (``None``: rule off or not
        enough answers seen yet)."""
        if self.straggler_factor is None or len(self._latencies) < STRAGGLER_WARMUP:
            return None
        return max(self.straggler_min_s, self.straggler_factor * statistics.median(self._latencies))

    async def _wait_round(self, tasks: dict[int, asyncio.Future], jobs: dict[int, _Job],
                          t_start: float) -> set[asyncio.Future]:
        """Wait for the round's tasks until all are done, cancelling those still running at the
        round deadline and, with the straggler rule, each attempt in flight past its limit.
        Returns the cancelled tasks."""
        end = math.inf if self.round_timeout_s is None else t_start + self.round_timeout_s
        pending = set(tasks.values())
        cut: set[asyncio.Future] = set()
        while pending:
            limit = self.straggler_limit()
            wake = end
            if limit is not None:
                for i, t in tasks.items():
                    if t in pending and jobs[i].in_flight:
                        wake = min(wake, jobs[i].attempt_t0 + limit)
            # an attempt may start later in the round: look again at least every `limit` seconds
            if limit is not None:
                wake = min(wake, time.perf_counter() + limit)
            timeout = None if wake == math.inf else max(wake - time.perf_counter(), 0.0)
            _, pending = await asyncio.wait(pending, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            now = time.perf_counter()
            for i, t in tasks.items():
                if t not in pending:
                    continue
                job = jobs[i]
                late = now >= end
                straggler = (not late and limit is not None and job.in_flight
                             and now - job.attempt_t0 >= limit)
                if late or straggler:
                    job.deadline, job.straggler = True, straggler
                    if straggler:
                        self.stats.stragglers += 1
                    t.cancel()
                    cut.add(t)
            pending -= cut
        return cut

    def _deadline(self, job: _Job, elapsed: float) -> LLMResponse:
        """A request still unanswered at the round deadline (its task was cancelled)."""
        if job.sent:
            self.stats.requests += 1  # it went out: the endpoint may have worked on it
            self.stats.latency_s += max(time.perf_counter() - job.t0, 0.0)
        else:
            self._release(job)
        if job.straggler:
            return self._fail("deadline", job.request, elapsed,
                              f"a straggler: in flight past {self.straggler_factor:g} x the endpoint's median "
                              f"latency (cut at {self.straggler_limit():.2f} s; cancelled)")
        where = "in flight" if job.sent else "queued, never sent"
        return self._fail("deadline", job.request, elapsed,
                          f"no answer within the {self.round_timeout_s:.1f} s round deadline ({where}; cancelled)")

    async def _one(self, job: _Job, sem: asyncio.Semaphore) -> LLMResponse:
        try:
            return await self._one_inner(job, sem)
        except asyncio.CancelledError:
            if job.in_flight and job.deadline:  # the attempt was aborted: an endpoint failure
                self._breaker_note("deadline", job)
            job.in_flight = False
            raise
        finally:
            if job.ticket == "probe":  # a probe that never reported: let the next request probe
                self._breaker.record(None, "probe", None)
                job.ticket = "pass"

    async def _one_inner(self, job: _Job, sem: asyncio.Semaphore) -> LLMResponse:
        request, key = job.request, job.key
        hit = self._from_cache(key, request)
        if hit is not None:  # says nothing about the endpoint: no breaker / setup bookkeeping
            job.result = hit
            return hit
        if self.cache_mode == "replay":
            return self._fail("replay_miss", request)
        if self.max_requests is not None and self._reserved >= self.max_requests:
            return self._fail("budget", request)
        missing = self._missing_key()
        if missing:
            self.stats.client_errors += 1
            self._note_setup("auth", missing)
            return self._fail("auth", request, 0.0, missing)
        self._reserved += 1
        job.reserved = True
        self._register_tools()
        litellm = _litellm()
        api_key = self._api_key()
        kwargs = self._call_kwargs(request, api_key)
        async with sem:
            ticket = self._breaker.allow()
            if ticket is None:
                self._release(job)
                return self._fail("circuit_open", request, 0.0,
                                  f"circuit breaker open after {self._breaker.threshold} consecutive endpoint failures "
                                  f"(last: {self._breaker.last}); no request made")
            job.ticket, job.sent = ticket, True
            job.t0 = t0 = time.perf_counter()
            attempt = 0
            while True:
                job.in_flight = True
                job.attempt_t0 = time.perf_counter()
                try:
                    raw = await asyncio.wait_for(litellm.acompletion(**kwargs), self.attempt_guard_s)
                    job.in_flight = False
                    self._latencies.append(time.perf_counter() - job.attempt_t0)
                    resp = self._parse(raw, request, time.perf_counter() - t0)
                    cat, detail = None, None
                except asyncio.CancelledError:
                    raise
                except asyncio.TimeoutError:
                    job.in_flight = False
                    cat, detail = "timeout", f"no answer within {self.timeout_s:.1f} s (+{GUARD_SLACK_S:.1f} s guard)"
                except Exception as e:  # noqa: BLE001 - every failure becomes a category
                    job.in_flight = False
                    cat, detail = categorize_error(e), self._redact(f"{type(e).__name__}: {e}", api_key)
                self._breaker_note(cat, job)
                if cat is None:
                    break
                if attempt < self.num_retries and self._retryable(cat) and self._breaker.state == "closed":
                    attempt += 1
                    self._note_retry(cat, attempt, request)
                    await asyncio.sleep(self._backoff_base(attempt) * (0.75 + 0.25 * self._rng.random()))
                    continue
                latency = time.perf_counter() - t0
                self.stats.latency_s += latency
                self._settle(job, cat)
                self._note_setup(cat, detail)
                return self._fail(cat, request, latency, detail)
        self.stats.latency_s += resp.latency_s
        self.stats.prompt_tokens += resp.prompt_tokens
        self.stats.completion_tokens += resp.completion_tokens
        if resp.cost is None:
            self.stats.cost_unknown += 1
        else:
            self.stats.cost += resp.cost
        if resp.truncated:
            self.stats.truncated += 1
            if "truncated" not in self._warned:
                self._warned.add("truncated")
                log.warning("llm %s [%s]: the server cut the answer off (finish_reason=length: max_tokens=%s or the "
                            "server's context reached); truncated answers are counted and never cached (logged once)",
                            self.model, request.tag, self.max_tokens)
        self._settle(job, None)
        self._note_setup(None, None)
        job.result = resp
        if self.cache is not None and self.cache_mode == "readwrite" and not resp.truncated:
            value = {
                "content": resp.content,
                "tool_calls": resp.tool_calls,
                "prompt_tokens": resp.prompt_tokens,
                "completion_tokens": resp.completion_tokens,
                "cost": resp.cost,
                "model": self.model,
                "created": time.time(),
                "finish_reason": resp.finish_reason,
            }
            await asyncio.to_thread(self.cache.put, key, value)
        return resp


# ---------------------------------------------------------------------------------------------
# custom (in-process) providers
# ---------------------------------------------------------------------------------------------
def register_custom_provider(name: str, handler: Any) -> Any:
    """Serve ``model="<name>/<anything>"`` in-process with ``handler`` (a ``litellm.CustomLLM``
    instance or subclass, typically a :class:`LocalModel`). Idempotent: registering the same
    handler again is a no-op; a different handler under the same name replaces the old one.
    Returns the handler instance."""
    litellm = _litellm()
    if isinstance(handler, type) and issubclass(handler, litellm.CustomLLM):
        handler = handler()
    if not isinstance(handler, litellm.CustomLLM):
        raise TypeError(f"handler must be a litellm.CustomLLM, got {type(handler).__name__}")
    if not name or "/" in name:
        raise ValueError(f"bad provider name {name!r}")
    if name in litellm.provider_list and name not in litellm._custom_providers:
        raise ValueError(f"{name!r} is a built-in litellm provider; pick another name")
    with _litellm_lock:
        current = list(litellm.custom_provider_map)
        if any(it["provider"] == name and it["custom_handler"] is handler for it in current):
            return handler
        litellm.custom_provider_map = [it for it in current if it["provider"] != name] + [
            {"provider": name, "custom_handler": handler}
        ]
        from litellm.utils import custom_llm_setup

        custom_llm_setup()
    return handler


def _build_local_model() -> type:
    litellm = _litellm()

    class LocalModel(litellm.CustomLLM):
        """Base class of in-process chat models served through litellm's custom providers.

        Subclasses implement ``respond(messages, tools) -> dict`` returning either
        ``{"content": str}`` or ``{"tool_calls": [{"name": str, "arguments": dict}]}`` (both keys
        may be present; a bare ``str`` means content). This base class turns that into a litellm
        ``ModelResponse`` (``finish_reason`` "tool_calls" or "stop"; tool-call ids
        ``call_<len(messages)>_<i>``, unique within a growing conversation; usage = whitespace
        word counts of the message contents and of the answer).

        ``respond`` runs in a worker thread (``run_in_thread = True``) so a slow planner does not
        block other requests or the timeout guard; set ``run_in_thread = False`` to run it on
        the LLM loop (serialised; it must then not call ``complete_many``), or override
        ``async arespond`` directly. Register with ``register_custom_provider("expert", Expert())``
        and use ``LLMClient("expert/v1")``.
        """

        run_in_thread: bool = True

        def respond(self, messages: list[dict], tools: list[dict] | None) -> dict | str:
            raise NotImplementedError

        async def arespond(self, messages: list[dict], tools: list[dict] | None) -> dict | str:
            if self.run_in_thread:
                return await asyncio.to_thread(self.respond, messages, tools)
            return self.respond(messages, tools)

        # litellm entry points (called with keyword arguments) ---------------------------------
        def completion(self, *args: Any, **kwargs: Any) -> Any:
            messages, tools, model = self._unpack(kwargs)
            return self.to_model_response(model, messages, self.respond(messages, tools))

        async def acompletion(self, *args: Any, **kwargs: Any) -> Any:
            messages, tools, model = self._unpack(kwargs)
            return self.to_model_response(model, messages, await self.arespond(messages, tools))

        @staticmethod
        def _unpack(kwargs: dict) -> tuple[list[dict], list[dict] | None, str]:
            opt = kwargs.get("optional_params") or {}
            return list(kwargs.get("messages") or []), opt.get("tools"), str(kwargs.get("model") or "local")

        @staticmethod
        def to_model_response(model: str, messages: list[dict], out: dict | str) -> Any:
            if isinstance(out, str):
                out = {"content": out}
            if not isinstance(out, dict):
                raise TypeError(f"respond() must return a dict or str, got {type(out).__name__}")
            content = out.get("content")
            calls = []
            for i, tc in enumerate(out.get("tool_calls") or []):
                args = tc.get("arguments", {})
                calls.append(
                    {
                        "id": tc.get("id") or f"call_{len(messages)}_{i}",
                        "type": "function",
                        "function": {
                            "name": tc["name"],
                            "arguments": args if isinstance(args, str) else json.dumps(args, sort_keys=True),
                        },
                    }
                )
            message: dict[str, Any] = {"role": "assistant", "content": content}
            if calls:
                message["tool_calls"] = calls
            completion_words = len((content or "").split()) + sum(len(c["function"]["arguments"].split()) for c in calls)
            prompt_words = _words(messages)
            return litellm.ModelResponse(
                model=model,
                choices=[{"index": 0, "message": message, "finish_reason": "tool_calls" if calls else "stop"}],
                usage={
                    "prompt_tokens": prompt_words,
                    "completion_tokens": completion_words,
                    "total_tokens": prompt_words + completion_words,
                },
            )

    LocalModel.__module__ = __name__
    LocalModel.__qualname__ = "LocalModel"
    return LocalModel


def __getattr__(name: str) -> Any:  # PEP 562: build LocalModel (which needs litellm) on first use
    if name == "LocalModel":
        with _litellm_lock:
            cls = globals().get("_LOCAL_MODEL_CLS")
        if cls is None:
            cls = _build_local_model()
            with _litellm_lock:
                cls = globals().setdefault("_LOCAL_MODEL_CLS", cls)
        globals()["LocalModel"] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
