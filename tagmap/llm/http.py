"""The HTTP client under the ``openai`` client: one request, from sending to the last byte of the
answer, within ``timeout_s``, and at most ``max_reply_bytes`` of answer (docs/llm.md, "Bounds").

httpx's timeouts bound each read, so a server that sends one byte every second would hold a
request for ever. Here every request (each try of the ``openai`` client's retries) gets a
deadline: a timer shuts the request's socket down when it passes, whatever phase the request is
in (connecting, sending, waiting for the headers, reading the body), and the error becomes a
timeout (``httpx2.ReadTimeout``, which the ``openai`` client retries and then reports as
``APITimeoutError``). Connections are not kept alive, so every request's socket is its own (the
``trace`` extension of httpcore names it when it connects).

The answer is read here, decoded (gzip and the like) and counted: a ``Content-Length`` over the
bound, or more decoded bytes than it, raise :class:`ReplyTooLarge` at once, before the rest
arrives.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from typing import Any

import httpx2
import openai


class ReplyTooLarge(Exception):
    """The server's answer is over the reply bound (not retried: the same request would be)."""

    def __init__(self, n_bytes: int | None, limit: int) -> None:
        self.n_bytes, self.limit = n_bytes, limit
        size = "more than" if n_bytes is None else f"{n_bytes:,} bytes,"
        super().__init__(f"the answer was {size} over the {limit:,}-byte bound of one reply")


class _Deadline:
    """Shuts the sockets of one request down when ``seconds`` have passed (``fired`` says so)."""

    def __init__(self, seconds: float) -> None:
        self.fired = False
        self._socks: list[socket.socket] = []
        self._lock = threading.Lock()
        self._timer = threading.Timer(max(seconds, 0.0), self._fire)
        self._timer.daemon = True
        self._timer.start()

    def trace(self, event: str, info: dict[str, Any]) -> None:
        """httpcore's ``trace`` extension: keep every socket the request connects."""
        if not event.endswith((".connect_tcp.complete", ".start_tls.complete", ".connect_unix_socket.complete")):
            return
        stream = info.get("return_value")
        sock = stream.get_extra_info("socket") if stream is not None else None
        if sock is None:
            return
        with self._lock:
            self._socks.append(sock)
            fired = self.fired
        if fired:
            _shutdown(sock)

    def _fire(self) -> None:
        with self._lock:
            self.fired = True
            socks = list(self._socks)
        for s in socks:
            _shutdown(s)

    def cancel(self) -> None:
        self._timer.cancel()


def _shutdown(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)


class BoundedHTTPClient(openai.DefaultHttpxClient):
    """``openai.DefaultHttpxClient`` (the SDK's defaults, proxies from the environment) with a
    deadline per request and a bound on the answer's bytes."""

    def __init__(self, timeout_s: float, max_reply_bytes: int, **kwargs: Any) -> None:
        kwargs.setdefault("limits", httpx2.Limits(max_connections=16, max_keepalive_connections=0))
        super().__init__(**kwargs)
        self.timeout_s = float(timeout_s)
        self.max_reply_bytes = int(max_reply_bytes)

    def send(self, request: httpx2.Request, *, stream: bool = False, **kwargs: Any) -> httpx2.Response:
        deadline = _Deadline(self.timeout_s)
        t0 = time.monotonic()
        request.extensions = {**request.extensions, "trace": deadline.trace}
        try:
            response = super().send(request, stream=True, **kwargs)
            try:
                return self._read(request, response)
            finally:
                response.close()
        except httpx2.HTTPError as exc:
            if deadline.fired:
                raise httpx2.ReadTimeout(
                    f"no complete answer within {self.timeout_s:g} s ({time.monotonic() - t0:.1f} s)", request=request
                ) from exc
            raise
        finally:
            deadline.cancel()

    def _read(self, request: httpx2.Request, response: httpx2.Response) -> httpx2.Response:
        """The answer read whole (decoded, at most ``max_reply_bytes``) into a plain response."""
        limit = self.max_reply_bytes
        declared = response.headers.get("content-length", "")
        if declared.strip().isdigit() and int(declared) > limit:
            raise ReplyTooLarge(int(declared), limit)
        chunks, n = [], 0
        for chunk in response.iter_bytes():
            n += len(chunk)
            if n > limit:
                raise ReplyTooLarge(None, limit)
            chunks.append(chunk)
        drop = {"content-encoding", "content-length", "transfer-encoding"}
        headers = [(k, v) for k, v in response.headers.multi_items() if k.lower() not in drop]
        return httpx2.Response(
            response.status_code,
            headers=headers,
            content=b"".join(chunks),
            request=request,
            extensions={k: v for k, v in response.extensions.items() if k != "network_stream"},
        )
