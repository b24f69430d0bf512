"""The Chat Completions loop over any OpenAI-compatible server, with the map's tools.

One user turn: send the conversation with the tool definitions; when the model answers with tool
calls, run each (several per step are fine, at most ``MAX_CALLS_PER_STEP``), append one ``tool``
message per call with its JSON result, and ask again; stop at a message without tool calls (the
answer) or after ``max_steps`` model requests (then one last request with ``tool_choice="none"``
asks for an answer). Assistant messages that carry ``tool_calls`` go back with ``"content": ""``
(llama.cpp's server answers HTTP 500 to a null content).

Failures: the ``openai`` client retries 408/409/429/5xx and dropped connections with exponential
backoff (0.5 s doubling to 8 s, honouring ``Retry-After``) up to ``max_retries`` times; each retry
is one ``tagmap:`` line on stderr. A server that cannot be reached, does not answer within
``timeout_s``, or keeps failing ends the turn with ``LLMUnavailable``: one line naming the server
(without credentials) and what to do. The API key is never written anywhere.

A reply is read as JSON by this code (``with_raw_response``): a body that is not a chat
completion (HTML, a JSON list, ``tool_calls`` that is not a list, a ``content`` that is not
text) ends the turn with ``LLMUnavailable`` too, one line quoting the start of the body escaped.

Bounds (``LLMConfig``; docs/llm.md, "Bounds"): at most ``max_tool_calls`` calls run per step,
each with at most ``max_argument_bytes`` of arguments; one reply at most ``max_reply_bytes``
(``tagmap.llm.http``, which also makes ``timeout_s`` bound each whole request); the messages of a
conversation, as the transcript writes them, at most ``max_transcript_bytes``. A breach stops the
turn (``stopped: "limit"``, one ``tagmap:`` line saying which bound): the assistant message keeps
only the tool calls that ran, each with its tool message, so the conversation stays valid Chat
Completions for the next turn. ``tool_calls`` counts the calls that ran. Tool results are capped
(``TagMapTools.call_json``), a conversation sent to the server keeps at most
``MAX_CONVERSATION_CHARS`` characters (older tool results are shortened first, each message
measured once), and tool results are data: nothing in them is executed or followed as an
instruction by this code.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from tagmap.errors import TagmapError
from tagmap.llm.config import LLMConfig, safe_url
from tagmap.names import printable

MAX_CALLS_PER_STEP = 16  # the default of LLMConfig.max_tool_calls
MAX_CONVERSATION_CHARS = 200_000
MAX_USER_CHARS = 4_000
SHORTENED = '{"truncated": true, "message": "older tool result removed to keep the conversation short"}'
# what one tool message can take at most: its id, and a result of TagMapTools.result_json (at most
# MAX_RESULT_CHARS, or its truncated form, whose head of MAX_RESULT_CHARS / 2 JSON-escapes to twice that)
TOOL_MESSAGE_RESERVE = 16_000 + 1_024

log = logging.getLogger("tagmap")


class LLMUnavailable(TagmapError):
    """The LLM server cannot be reached, does not answer in time, keeps failing, or does not
    answer in Chat Completions."""


class MalformedReply(Exception):
    """A reply that is not a chat completion (the message says what is wrong with it)."""


class _Limit(Exception):
    """A bound of the conversation was reached (the message names it)."""


class _RetryNotes(logging.Filter):
    """The openai client's 'Retrying request ...' notes, as one tagmap line each."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        if msg.startswith("Retrying request"):
            log.info("LLM server: %s", msg.rstrip("."))
        return False


def _install_retry_notes() -> None:
    # the SDK logs its retries on "openai._base_client": a filter only sees the records of its own logger
    for name in ("openai", "openai._base_client"):
        olog = logging.getLogger(name)
        if not any(isinstance(f, _RetryNotes) for f in olog.filters):
            olog.addFilter(_RetryNotes())
        olog.setLevel(logging.INFO)
        olog.propagate = False


@dataclass
class TurnResult:
    answer: str
    tool_calls: int
    steps: int
    stopped: str | None = None  # "step_limit" when the model was cut off, "limit" when a bound was reached
    calls: list[dict] = field(default_factory=list)  # {"name", "arguments", "result"} in order


def _scrub(text: str, secret: str) -> str:
    return text.replace(secret, "[redacted]") if secret and len(secret) >= 4 else text


def _size(msg: dict) -> int:
    return len(json.dumps(msg))


def _text(value: Any, what: str) -> str:
    """``value`` as the text of a reply field: a string, null, or a list of text parts."""
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, list) and all(isinstance(p, dict) and isinstance(p.get("text"), str) for p in value):
        return "".join(p["text"] for p in value)
    raise MalformedReply(f"{what} is a {type(value).__name__}, not text")


def parse_reply(data: bytes) -> dict:
    """The first choice's message of a Chat Completions body, checked: ``{"content": str,
    "tool_calls": [{"id", "type", "name", "arguments"}, ...]}`` (names and arguments as text; a
    call that is not an object keeps ``None`` there and runs as an error result)."""
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        start = data[:60].decode("utf-8", "replace")
        raise MalformedReply(f"not JSON: it starts {printable(start, limit=60)}") from None
    if not isinstance(doc, dict):
        raise MalformedReply(f"a JSON {type(doc).__name__}, not an object with 'choices'")
    if doc.get("error") is not None and not doc.get("choices"):
        err = doc["error"]
        text = err.get("message") if isinstance(err, dict) else err
        raise MalformedReply(f"an error: {printable(str(text), limit=200)}")
    choices = doc.get("choices")
    if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
        raise MalformedReply("no 'choices' list")
    msg = choices[0].get("message")
    if not isinstance(msg, dict):
        raise MalformedReply("the answer had no message")
    raw_calls = msg.get("tool_calls")
    if raw_calls is not None and not isinstance(raw_calls, list):
        raise MalformedReply(f"'tool_calls' is a {type(raw_calls).__name__}, not a list")
    calls = []
    for tc in raw_calls or []:
        fn = tc.get("function") if isinstance(tc, dict) else None
        args = fn.get("arguments") if isinstance(fn, dict) else None
        if isinstance(args, (dict, list)):
            args = json.dumps(args)  # some servers send the arguments as an object
        calls.append(
            {
                "id": tc.get("id") if isinstance(tc, dict) and isinstance(tc.get("id"), str) else None,
                "type": tc.get("type", "function") if isinstance(tc, dict) else None,
                "name": fn.get("name") if isinstance(fn, dict) and isinstance(fn.get("name"), str) else None,
                "arguments": None if args is None else str(args),
                "ok": isinstance(fn, dict),
            }
        )
    return {"content": _text(msg.get("content"), "'content'"), "tool_calls": calls}


class ChatSession:
    """A conversation with a system prompt, the map's tools and a transcript (optional)."""

    def __init__(self, tools, config: LLMConfig, system_prompt: str, transcript=None, client=None) -> None:
        self.tools = tools
        self.config = config
        self.transcript = transcript
        self.messages: list[dict] = []
        self._sizes: list[int] = []  # len(json.dumps(message)) of each message, kept beside it
        self._written = 0  # bytes of every message this session appended (what its transcript holds)
        self._full = False  # the transcript bound was reached: the conversation asks nothing more
        self._client = client
        self._schemas = tools.tool_schemas(include_list_tags=False, include_llm_tools=True)
        self._append({"role": "system", "content": system_prompt})

    # --- plumbing ------------------------------------------------------------------------------------------
    @property
    def client(self):
        if self._client is None:
            import openai

            from tagmap.llm.http import BoundedHTTPClient

            _install_retry_notes()
            self._client = openai.OpenAI(
                base_url=self.config.base_url,
                api_key=self.config.api_key,
                timeout=self.config.timeout_s,
                max_retries=self.config.max_retries,
                http_client=BoundedHTTPClient(self.config.timeout_s, self.config.max_reply_bytes),
            )
        return self._client

    def _fits(self, n_bytes: int) -> bool:
        return self._written + n_bytes <= self.config.max_transcript_bytes

    def _transcript_full(self) -> _Limit:
        self._full = True
        return _Limit(
            f"the conversation reached its bound of {self.config.max_transcript_bytes:,} bytes "
            "(max_transcript_bytes); start a new conversation"
        )

    def _append(self, msg: dict, reserved: bool = False) -> None:
        """Add a message (and write it to the transcript); ``reserved``: its room was checked."""
        size = _size(msg)
        if self.messages and not reserved and not self._fits(size):  # the system prompt always goes in
            raise self._transcript_full()
        self.messages.append(msg)
        self._sizes.append(size)
        self._written += size
        if self.transcript is not None:
            self.transcript.message(msg)
        self._bound()

    def _bound(self) -> None:
        size = sum(self._sizes)
        for i, m in enumerate(self.messages):
            if size <= MAX_CONVERSATION_CHARS:
                break
            if m["role"] == "tool" and m["content"] != SHORTENED:
                m["content"] = SHORTENED
                new = _size(m)
                size -= self._sizes[i] - new
                self._sizes[i] = new

    def _error(self, exc: Exception) -> LLMUnavailable:
        import openai

        url = safe_url(self.config.base_url)
        n = self.config.max_retries + 1
        tries = f"{n} {'try' if n == 1 else 'tries'}"
        if isinstance(exc, MalformedReply):
            msg = (
                f"the LLM server at {url} did not answer in Chat Completions ({exc}); check --base-url "
                "(the API root of an OpenAI-compatible server, often ending in /v1)"
            )
        elif isinstance(exc, openai.APITimeoutError):
            msg = (
                f"the LLM server at {url} did not answer within {self.config.timeout_s:g} s "
                f"({tries}); check that it is running, or raise --timeout-s"
            )
        elif isinstance(exc, openai.APIConnectionError):
            cause = exc.__cause__ or exc
            msg = (
                f"cannot reach the LLM server at {url} ({type(cause).__name__}: {cause}); "
                "check --base-url and that the server is running"
            )
        elif isinstance(exc, openai.AuthenticationError):
            msg = f"the LLM server at {url} refused the API key (HTTP 401); set TAGMAP_LLM_API_KEY or OPENAI_API_KEY"
        elif isinstance(exc, openai.NotFoundError):
            msg = (
                f"the LLM server at {url} answered HTTP 404 for model {self.config.model!r}; check --model "
                "and that --base-url ends with the API root (often /v1)"
            )
        elif isinstance(exc, openai.APIStatusError):
            body = " ".join(str(getattr(exc, "message", exc)).split())[:200]
            again = f" after {tries}" if exc.status_code in (408, 409, 429) or exc.status_code >= 500 else ""
            msg = f"the LLM server at {url} answered HTTP {exc.status_code}{again}: {body}"
        else:
            msg = f"the LLM server at {url} failed: {type(exc).__name__}: {exc}"
        msg = printable(_scrub(msg, self.config.api_key), quote=False)
        if self.transcript is not None:
            self.transcript.write("error", message=msg)
        return LLMUnavailable(msg)

    def _request(self, final: bool = False) -> dict:
        """One model request; its first message, checked (``parse_reply``)."""
        import openai

        from tagmap.llm.http import ReplyTooLarge

        kwargs: dict[str, Any] = {
            "model": self.config.model or "default",
            "messages": self.messages,
            "tools": self._schemas,
        }
        if final:
            kwargs["tool_choice"] = "none"
        try:
            raw = self.client.chat.completions.with_raw_response.create(**kwargs)
            return parse_reply(raw.http_response.content)
        except ReplyTooLarge as exc:
            raise _Limit(f"the LLM server's reply was over its bound: {exc} (max_reply_bytes)") from None
        except (openai.OpenAIError, MalformedReply) as exc:
            raise self._error(exc) from None

    # --- one turn -------------------------------------------------------------------------------------------
    def _runnable(self, calls: list[dict]) -> tuple[list[dict], str | None]:
        """The calls of one step that run (a prefix) and, when not all, which bound stopped the rest."""
        cfg = self.config
        for i, c in enumerate(calls):
            if i >= cfg.max_tool_calls:
                return calls[:i], (
                    f"the model asked for {len(calls)} tool calls in one step; the first {i} ran "
                    f"(max_tool_calls {cfg.max_tool_calls})"
                )
            n = len((c["arguments"] or "").encode("utf-8", "surrogatepass"))
            if n > cfg.max_argument_bytes:
                return calls[:i], (
                    f"tool call {i + 1} had {n:,} bytes of arguments, over the bound of "
                    f"{cfg.max_argument_bytes:,} (max_argument_bytes)"
                )
        return calls, None

    def _run_calls(self, calls: list[dict], ids: list[str], result: TurnResult) -> None:
        for c, call_id in zip(calls, ids):
            name, args = c["name"], c["arguments"]
            if not c["ok"] or c["type"] != "function":
                out = {"error": "only function tool calls are supported"}
            else:
                t0 = time.perf_counter()
                out = self.tools.call(name, args)
                log.debug("tool %s in %.1f ms", printable(name, limit=64), 1000 * (time.perf_counter() - t0))
            content = self.tools.result_json(out)
            result.calls.append({"name": name, "arguments": args, "result": out})
            result.tool_calls += 1
            self._append({"role": "tool", "tool_call_id": call_id, "content": content}, reserved=True)

    def ask(self, text: str) -> TurnResult:
        """Send one user message and run the tool loop until the model answers (or a bound stops it)."""
        n_before = len(self.messages)
        result = TurnResult("", 0, 0)
        try:
            if self._full:
                raise self._transcript_full()
            return self._turn(str(text)[:MAX_USER_CHARS], result)
        except LLMUnavailable:
            del self.messages[n_before:]  # a failed turn leaves the conversation as it was
            del self._sizes[n_before:]
            raise
        except _Limit as exc:
            return self._stop(result, str(exc))

    def _stop(self, result: TurnResult, why: str) -> TurnResult:
        log.warning("LLM conversation stopped: %s", why)
        result.stopped = "limit"
        result.answer = f"(stopped: {why})"
        if self.transcript is not None:
            self.transcript.write("limit", message=why)
        with contextlib.suppress(_Limit):  # the transcript bound itself: nothing more is written
            self._append({"role": "assistant", "content": result.answer})
        return result

    def _turn(self, text: str, result: TurnResult) -> TurnResult:
        self._append({"role": "user", "content": text})
        while True:
            final = result.steps >= self.config.max_steps
            msg = self._request(final=final)
            result.steps += 1
            calls = msg["tool_calls"]
            if calls and not final:
                run, why = self._runnable(calls)
                ids = [c["id"] or f"call_{len(self.messages)}_{i}" for i, c in enumerate(run)]
                if run:
                    assistant = {
                        "role": "assistant",
                        "content": "",
                        "tool_calls": [
                            {
                                "id": cid,
                                "type": "function",
                                "function": {"name": c["name"] or "", "arguments": c["arguments"] or ""},
                            }
                            for cid, c in zip(ids, run)
                        ],
                    }
                    # the tool messages must fit beside it: every call that runs gets its message
                    reserve = _size(assistant) + sum(TOOL_MESSAGE_RESERVE + len(cid) for cid in ids)
                    if not self._fits(reserve):
                        raise self._transcript_full()
                    self._append(assistant)
                    self._run_calls(run, ids, result)
                if why:
                    raise _Limit(why)
                continue
            answer = msg["content"]
            if calls and final:
                result.stopped = "step_limit"
                answer = answer or f"(stopped after {self.config.max_steps} steps without a final answer)"
            self._append({"role": "assistant", "content": answer})
            result.answer = answer
            return result
