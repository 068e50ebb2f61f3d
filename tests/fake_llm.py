"""A fake OpenAI-compatible chat server for tests (stdlib only, 127.0.0.1 only).

Usage::

    from fake_llm import FakeLLMServer

    with FakeLLMServer() as srv:
        srv.script = [{"text": "hello"}, {"status": 500}]
        client = LLMClient("openai/fake", api_base=srv.api_base)
        ...
        assert srv.count == 2

Behaviours (one per received ``POST /v1/chat/completions``):

* ``{"text": "..."}``                                   assistant content, finish_reason "stop"
* ``{"tool_calls": [{"name": ..., "arguments": {...}}]}`` finish_reason "tool_calls", ids
  ``call_1``, ``call_2``... (numbered across the server's lifetime); ``arguments`` may be a dict
  (JSON-encoded on the wire) or a raw string (sent as is); ``"text"`` may accompany it
* ``{"garbage": True}``                                 200 with a non-JSON body
* ``{"garbage": "nochoices"}``                          200 with JSON lacking ``choices``
* ``{"status": 500}`` (any code)                       that status with an OpenAI error body
* ``{"status": 400, "message": "..."}``                  that status with this error message (and
  ``"error_type"`` if given), e.g. a context-overflow 400
* ``{"stall": seconds}``                                sleep, then answer (``text`` if given,
  else ``"stalled"``); combine with other keys, e.g. ``{"stall": 1, "status": 500}``. While it
  sleeps the handler watches its socket: a client that hangs up (a cancelled request) ends the
  stall at once and is counted in ``server.aborted`` (no answer is sent)
* ``{"drop": True}``                                    close the connection without answering
* ``{"finish_reason": "length"}``                       overrides the finish reason (a server that
  truncated the answer at ``max_tokens`` or at its context)
* ``{"usage": {"prompt_tokens": P, "completion_tokens": C}}`` overrides token counts (by default
  prompt tokens = whitespace words of all message contents, completion = words of the answer)

``server.n_ctx`` (default ``None``): when set, a request whose prompt has more whitespace words
than that is answered like llama.cpp's server answers a prompt over its context: HTTP 400,
``"the request exceeds the available context size, try increasing it"``.

Selection: ``server.responder`` (callable ``body -> behaviour``) wins if set; else the next item
of ``server.script`` is consumed; once that is exhausted, ``server.default`` (``{"text": "ok"}``)
is used. ``GET /v1/models`` lists ``server.model_ids``. ``server.request_headers`` holds the HTTP headers of
each chat request (e.g. to check the ``Authorization`` a client sent). ``server.aborted`` counts
the stalled requests whose client hung up; ``server.active`` the requests being handled now.

Handler threads are daemon threads and the server never waits for them on shutdown, so a stalled
request cannot hang a test's teardown.
"""

from __future__ import annotations

import json
import select
import socket
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

Behaviour = dict[str, Any]

__all__ = ["FakeLLMServer"]


def _words(messages: Any) -> int:
    n = 0
    for m in messages or []:
        c = m.get("content") if isinstance(m, dict) else None
        if isinstance(c, str):
            n += len(c.split())
        elif isinstance(c, list):
            for part in c:
                if isinstance(part, dict) and isinstance(part.get("text"), str):
                    n += len(part["text"].split())
    return max(n, 1)


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    # Do not join handler threads on server_close(): stalled handlers must not block teardown.
    block_on_close = False
    allow_reuse_address = True
    fake: "FakeLLMServer"


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - silence stderr
        pass

    def _send(self, status: int, payload: bytes, ctype: str = "application/json") -> None:
        try:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(payload)))
            self.end_headers()
            self.wfile.write(payload)
            self.wfile.flush()
        except (BrokenPipeError, ConnectionResetError, OSError):
            pass  # the client gave up (timeout): nothing to do

    def _stall(self, seconds: float) -> bool:
        """Sleep ``seconds``; False as soon as the client hangs up (nothing to answer then)."""
        end = time.monotonic() + seconds
        conn = self.connection
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return True
            try:
                readable, _, _ = select.select([conn], [], [], min(left, 0.02))
            except (OSError, ValueError):
                return False
            if readable:
                try:
                    data = conn.recv(1, socket.MSG_PEEK)
                except OSError:
                    data = b""
                if not data:  # EOF or reset: the client gave up on this request
                    return False
                time.sleep(max(end - time.monotonic(), 0.0))  # pipelined bytes: just wait
                return True

    def do_GET(self) -> None:  # noqa: N802
        if self.path.rstrip("/").endswith("/models"):
            data = [{"id": m, "object": "model", "owned_by": "fake"} for m in self.server.fake.model_ids]
            self._send(200, json.dumps({"object": "list", "data": data}).encode())
        else:
            self._send(404, b'{"error": {"message": "not found"}}')

    def do_POST(self) -> None:  # noqa: N802
        length = int(self.headers.get("Content-Length") or 0)
        raw = self.rfile.read(length) if length else b""
        if not self.path.rstrip("/").endswith("/chat/completions"):
            self._send(404, b'{"error": {"message": "not found"}}')
            return
        try:
            body = json.loads(raw or b"{}")
        except json.JSONDecodeError:
            self._send(400, b'{"error": {"message": "bad json"}}')
            return
        fake = self.server.fake
        behaviour = fake._next_behaviour(body, {k.lower(): v for k, v in self.headers.items()})
        with fake._lock:
            fake._active += 1
        try:
            self._answer(fake, body, behaviour)
        finally:
            with fake._lock:
                fake._active -= 1

    def _answer(self, fake: "FakeLLMServer", body: dict, behaviour: Behaviour) -> None:
        stall = behaviour.get("stall")
        if stall and not self._stall(float(stall)):
            with fake._lock:
                fake._aborted += 1
            self.close_connection = True
            return
        if behaviour.get("drop"):
            self.close_connection = True
            try:
                self.connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            return
        if fake.n_ctx is not None and _words(body.get("messages")) > int(fake.n_ctx):
            behaviour = {"status": 400, "error_type": "exceed_context_size_error",
                         "message": "the request exceeds the available context size, try increasing it"}
        if "status" in behaviour and int(behaviour["status"]) != 200:
            code = int(behaviour["status"])
            message = behaviour.get("message", f"fake error {code}")
            etype = behaviour.get("error_type", "server_error" if code >= 500 else "invalid_request_error")
            err = {"error": {"message": message, "type": etype, "code": code}}
            self._send(code, json.dumps(err).encode())
            return
        garbage = behaviour.get("garbage")
        if garbage:
            if garbage == "nochoices":
                self._send(200, json.dumps({"id": "x", "object": "chat.completion"}).encode())
            else:
                self._send(200, b"<html>this is not json{{{", ctype="text/html")
            return
        self._send(200, json.dumps(fake._completion(body, behaviour)).encode())


class FakeLLMServer:
    """OpenAI-compatible fake chat server on 127.0.0.1 (random port) in a daemon thread."""

    def __init__(
        self,
        script: list[Behaviour] | None = None,
        responder: Callable[[dict], Behaviour] | None = None,
        default: Behaviour | None = None,
        model_ids: tuple[str, ...] = ("fake",),
    ) -> None:
        self.script: list[Behaviour] = list(script or [])
        self.responder = responder
        self.default: Behaviour = default if default is not None else {"text": "ok"}
        self.model_ids = model_ids
        self.n_ctx: int | None = None
        self._aborted = 0
        self._active = 0
        self._lock = threading.Lock()
        self._requests: list[dict] = []
        self._headers: list[dict[str, str]] = []
        self._call_ids = 0
        self._httpd: _Server | None = None
        self._thread: threading.Thread | None = None

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> "FakeLLMServer":
        if self._httpd is not None:
            return self
        httpd = _Server(("127.0.0.1", 0), _Handler)
        httpd.fake = self
        self._httpd = httpd
        self._thread = threading.Thread(
            target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, name="FakeLLMServer", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        httpd, self._httpd = self._httpd, None
        if httpd is None:
            return
        httpd.shutdown()  # returns once serve_forever's loop exits (handler threads not joined)
        httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=2)
            self._thread = None

    def __enter__(self) -> "FakeLLMServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- introspection -------------------------------------------------------------------------
    @property
    def port(self) -> int:
        assert self._httpd is not None, "server not started"
        return int(self._httpd.server_address[1])

    @property
    def api_base(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    @property
    def requests(self) -> list[dict]:
        """Copy of the JSON bodies received by POST /v1/chat/completions, in arrival order."""
        with self._lock:
            return list(self._requests)

    @property
    def request_headers(self) -> list[dict[str, str]]:
        """HTTP headers (lower-cased names) of each chat request (same order as ``requests``)."""
        with self._lock:
            return list(self._headers)

    @property
    def count(self) -> int:
        with self._lock:
            return len(self._requests)

    @property
    def aborted(self) -> int:
        """Stalled requests whose client hung up before the answer (cancelled requests)."""
        with self._lock:
            return self._aborted

    @property
    def active(self) -> int:
        """Requests being handled right now (stalled ones included)."""
        with self._lock:
            return self._active

    def reset(self) -> None:
        with self._lock:
            self._requests.clear()
            self._headers.clear()
            self._aborted = 0

    # -- internals -----------------------------------------------------------------------------
    def _next_behaviour(self, body: dict, headers: dict[str, str]) -> Behaviour:
        with self._lock:
            self._requests.append(body)
            self._headers.append(headers)
            if self.responder is None and self.script:
                return dict(self.script.pop(0))
        if self.responder is not None:
            return dict(self.responder(body) or self.default)
        return dict(self.default)

    def _completion(self, body: dict, behaviour: Behaviour) -> dict:
        message: dict[str, Any] = {"role": "assistant", "content": None}
        finish = "stop"
        if behaviour.get("tool_calls"):
            calls = []
            for tc in behaviour["tool_calls"]:
                with self._lock:
                    self._call_ids += 1
                    cid = f"call_{self._call_ids}"
                args = tc.get("arguments", {})
                calls.append(
                    {
                        "id": tc.get("id", cid),
                        "type": "function",
                        "function": {
                            "name": tc["name"],
                            "arguments": args if isinstance(args, str) else json.dumps(args),
                        },
                    }
                )
            message["tool_calls"] = calls
            message["content"] = behaviour.get("text")
            finish = "tool_calls"
        else:
            message["content"] = behaviour.get("text", "stalled" if behaviour.get("stall") else self.default.get("text", "ok"))
        answer_words = len((message["content"] or "").split()) + sum(
            len(c["function"]["arguments"].split()) for c in message.get("tool_calls", [])
        )
        usage = {
            "prompt_tokens": _words(body.get("messages")),
            "completion_tokens": max(answer_words, 1),
        }
        usage.update(behaviour.get("usage", {}))
        usage["total_tokens"] = usage["prompt_tokens"] + usage["completion_tokens"]
        return {
            "id": f"chatcmpl-fake-{self.count}",
            "object": "chat.completion",
            "created": int(time.time()),
            "model": body.get("model", "fake"),
            "choices": [{"index": 0, "message": message, "finish_reason": behaviour.get("finish_reason", finish),
                         "logprobs": None}],
            "usage": usage,
        }
