"""Helpers of the LLM tests: a stub OpenAI-compatible Chat Completions server on 127.0.0.1 (real
HTTP, driven by the real ``openai`` client), a guard that fails any connection beyond 127.0.0.1,
and the synthetic query map."""

from __future__ import annotations

import ipaddress
import json
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest


# --- no network beyond 127.0.0.1 ------------------------------------------------------------------------
class NetworkUsed(AssertionError):
    pass


def _loopback(address: Any) -> bool:
    if isinstance(address, (str, bytes)):  # AF_UNIX path
        return True
    host = address[0]
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@pytest.fixture
def no_network(monkeypatch):
    """Any socket connection to an address other than loopback fails the test (and is recorded);
    the Hugging Face libraries are told to stay offline."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")
    attempts: list = []
    real_connect, real_connect_ex = socket.socket.connect, socket.socket.connect_ex

    def connect(self, address):
        if not _loopback(address):
            attempts.append(address)
            raise NetworkUsed(f"connection to {address} attempted: tests stay on 127.0.0.1")
        return real_connect(self, address)

    def connect_ex(self, address):
        if not _loopback(address):
            attempts.append(address)
            raise NetworkUsed(f"connection to {address} attempted: tests stay on 127.0.0.1")
        return real_connect_ex(self, address)

    monkeypatch.setattr(socket.socket, "connect", connect)
    monkeypatch.setattr(socket.socket, "connect_ex", connect_ex)
    yield attempts
    assert not attempts, f"network beyond 127.0.0.1 was used: {attempts}"


def offline_env(**extra: str) -> dict:
    """Environment for CLI subprocesses: offline hub, proxies to a dead loopback port (so any HTTP
    beyond 127.0.0.1 fails), no LLM server unless the test sets one."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OPENAI_", "TAGMAP_LLM_"))}
    env.update(
        HF_HUB_OFFLINE="1",
        TRANSFORMERS_OFFLINE="1",
        OMP_NUM_THREADS="1",
        HTTP_PROXY="http://127.0.0.1:9",
        HTTPS_PROXY="http://127.0.0.1:9",
        ALL_PROXY="http://127.0.0.1:9",
        NO_PROXY="127.0.0.1,localhost",
        no_proxy="127.0.0.1,localhost",
    )
    env.update(extra)
    return env


# --- the stub server -------------------------------------------------------------------------------------
def completion(content: str | None = None, tool_calls: list[dict] | None = None, model: str = "stub-model") -> dict:
    msg: dict = {"role": "assistant", "content": content}
    if tool_calls:
        msg["tool_calls"] = tool_calls
    return {
        "id": "chatcmpl-stub",
        "object": "chat.completion",
        "created": 1700000000,
        "model": model,
        "choices": [{"index": 0, "message": msg, "finish_reason": "tool_calls" if tool_calls else "stop"}],
        "usage": {"prompt_tokens": 10, "completion_tokens": 5, "total_tokens": 15},
    }


def call(call_id: str, name: str, arguments: Any) -> dict:
    args = arguments if isinstance(arguments, str) else json.dumps(arguments)
    return {"id": call_id, "type": "function", "function": {"name": name, "arguments": args}}


class Reply:
    """What the stub answers to one request: a JSON body, an HTTP error, or silence; hostile
    servers: ``raw`` bytes sent as the body whatever they are (with ``content_type``), the body
    sent ``trickle`` bytes at a time every ``trickle_s`` seconds (``trickle_headers``: the status
    line and headers too)."""

    def __init__(
        self,
        body: dict | None = None,
        status: int = 200,
        hang_s: float = 0.0,
        raw: bytes | None = None,
        content_type: str = "application/json",
        trickle_s: float = 0.0,
        trickle: int = 1,
        trickle_headers: bool = False,
        headers: dict[str, str] | None = None,
    ) -> None:
        self.body, self.status, self.hang_s = body, status, hang_s
        self.raw, self.content_type = raw, content_type
        self.trickle_s, self.trickle, self.trickle_headers = trickle_s, trickle, trickle_headers
        self.headers = headers or {}


Script = Callable[[dict], "Reply | dict"]


class StubServer:
    """Answers POST /chat/completions from a list of scripted steps (each a Reply, a dict body, or
    a function of the request body); records every request (body and headers)."""

    def __init__(self, steps: list, models: list[str] | None = None) -> None:
        self.steps = list(steps)
        self.models = models or ["stub-model"]
        self.requests: list[dict] = []
        self.errors: list[BaseException] = []
        self.headers: list[dict] = []
        self._release = threading.Event()
        stub = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *a):  # quiet
                pass

            def _send(self, status: int, body: dict) -> None:
                data = json.dumps(body).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                try:
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client stopped reading (a bound)
                    self.close_connection = True

            def _send_hostile(self, reply: Reply) -> None:
                data = reply.raw if reply.raw is not None else json.dumps(reply.body).encode()
                extra = "".join(f"{k}: {v}\r\n" for k, v in reply.headers.items())
                head = (
                    f"HTTP/1.1 {reply.status} OK\r\nContent-Type: {reply.content_type}\r\n"
                    f"Content-Length: {len(data)}\r\n{extra}Connection: close\r\n\r\n"
                ).encode()
                out = head + data if reply.trickle_headers else data
                step = reply.trickle if reply.trickle_s else max(len(out), 1)
                try:
                    if not reply.trickle_headers:
                        self.wfile.write(head)
                        self.wfile.flush()
                    for i in range(0, len(out), step):
                        self.wfile.write(out[i : i + step])
                        self.wfile.flush()
                        if reply.trickle_s and stub._release.wait(reply.trickle_s):
                            return
                except (BrokenPipeError, ConnectionResetError):  # the client gave up: what a test wants
                    pass
                self.close_connection = True

            def do_GET(self):
                if self.path.rstrip("/").endswith("/models"):
                    self._send(
                        200,
                        {
                            "object": "list",
                            "data": [
                                {"id": m, "object": "model", "created": 0, "owned_by": "stub"} for m in stub.models
                            ],
                        },
                    )
                else:
                    self._send(404, {"error": {"message": "not found"}})

            def do_POST(self):
                n = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(n) or b"{}")
                stub.requests.append(body)
                stub.headers.append({k.lower(): v for k, v in self.headers.items()})
                if not self.path.rstrip("/").endswith("/chat/completions") or not stub.steps:
                    self._send(500 if stub.steps == [] else 404, {"error": {"message": "no scripted step left"}})
                    return
                step = stub.steps.pop(0)
                try:
                    reply = step(body) if callable(step) else step
                except Exception as exc:  # an assertion of the script: fail the test, not retry
                    stub.errors.append(exc)
                    data = json.dumps({"error": {"message": f"script failed: {exc!r}"}}).encode()
                    self.send_response(400)
                    self.send_header("x-should-retry", "false")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                    return
                if isinstance(reply, dict):
                    reply = Reply(reply)
                if reply.hang_s:
                    stub._release.wait(reply.hang_s)
                    return
                if reply.raw is not None or reply.trickle_s or reply.headers:
                    self._send_hostile(reply)
                    return
                self._send(
                    reply.status,
                    reply.body if reply.body is not None else {"error": {"message": f"HTTP {reply.status}"}},
                )

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self) -> StubServer:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._release.set()
        self.httpd.shutdown()
        self.httpd.server_close()
        if self.errors:
            raise self.errors[0]


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def run_cli(*args, timeout: float = 300, **env) -> subprocess.CompletedProcess:
    """``tagmap ARGS`` in a fresh process with ``offline_env(**env)``."""
    main = "import sys; from tagmap.cli import main; sys.exit(main())"
    return subprocess.run(
        [sys.executable, "-c", main, *map(str, args)],
        capture_output=True,
        text=True,
        env=offline_env(**env),
        timeout=timeout,
    )


# --- maps ------------------------------------------------------------------------------------------------
def query_map(tmp_path_factory) -> Path:
    from tagmap.llm.synthetic import build_query_map

    return build_query_map(tmp_path_factory.mktemp("qmap") / "map", seed=0)
