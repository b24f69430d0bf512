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

Bounds: tool results are capped (``TagMapTools.call_json``), a conversation keeps at most
``MAX_CONVERSATION_CHARS`` characters (older tool results are shortened first), and tool results
are data: nothing in them is executed or followed as an instruction by this code.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from tagmap.errors import TagmapError
from tagmap.llm.config import LLMConfig, safe_url

MAX_CALLS_PER_STEP = 16
MAX_CONVERSATION_CHARS = 200_000
MAX_USER_CHARS = 4_000
SHORTENED = '{"truncated": true, "message": "older tool result removed to keep the conversation short"}'

log = logging.getLogger("tagmap")


class LLMUnavailable(TagmapError):
    """The LLM server cannot be reached, does not answer in time, or keeps failing."""


class _RetryNotes(logging.Filter):
    """The openai client's 'Retrying request ...' notes, as one tagmap line each."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        if msg.startswith("Retrying request"):
            log.info("LLM server: %s", msg.rstrip("."))
        return False


def _install_retry_notes() -> None:
    olog = logging.getLogger("openai")
    if not any(isinstance(f, _RetryNotes) for f in olog.filters):
        olog.addFilter(_RetryNotes())
        olog.setLevel(logging.INFO)
        olog.propagate = False


@dataclass
class TurnResult:
    answer: str
    tool_calls: int
    steps: int
    stopped: str | None = None  # "step_limit" when the model was cut off
    calls: list[dict] = field(default_factory=list)  # {"name", "arguments", "result"} in order


def _scrub(text: str, secret: str) -> str:
    return text.replace(secret, "[redacted]") if secret and len(secret) >= 4 else text


class ChatSession:
    """A conversation with a system prompt, the map's tools and a transcript (optional)."""

    def __init__(self, tools, config: LLMConfig, system_prompt: str, transcript=None, client=None) -> None:
        self.tools = tools
        self.config = config
        self.transcript = transcript
        self.messages: list[dict] = []
        self._client = client
        self._schemas = tools.tool_schemas(include_list_tags=False, include_llm_tools=True)
        self._append({"role": "system", "content": system_prompt})

    # --- plumbing ------------------------------------------------------------------------------------------
    @property
    def client(self):
        if self._client is None:
            import openai

            _install_retry_notes()
            self._client = openai.OpenAI(
                base_url=self.config.base_url,
                api_key=self.config.api_key,
                timeout=self.config.timeout_s,
                max_retries=self.config.max_retries,
            )
        return self._client

    def _append(self, msg: dict) -> None:
        self.messages.append(msg)
        if self.transcript is not None:
            self.transcript.message(msg)
        self._bound()

    def _bound(self) -> None:
        size = sum(len(json.dumps(m)) for m in self.messages)
        for m in self.messages:
            if size <= MAX_CONVERSATION_CHARS:
                break
            if m["role"] == "tool" and m["content"] != SHORTENED:
                size -= len(m["content"]) - len(SHORTENED)
                m["content"] = SHORTENED

    def _error(self, exc: Exception) -> LLMUnavailable:
        import openai

        url = safe_url(self.config.base_url)
        tries = self.config.max_retries + 1
        if isinstance(exc, openai.APITimeoutError):
            msg = (
                f"the LLM server at {url} did not answer within {self.config.timeout_s:g} s "
                f"({tries} tries); check that it is running, or raise --timeout"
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
            again = f" after {tries} tries" if exc.status_code in (408, 409, 429) or exc.status_code >= 500 else ""
            msg = f"the LLM server at {url} answered HTTP {exc.status_code}{again}: {body}"
        else:
            msg = f"the LLM server at {url} failed: {type(exc).__name__}: {exc}"
        msg = _scrub(msg, self.config.api_key)
        if self.transcript is not None:
            self.transcript.write("error", message=msg)
        return LLMUnavailable(msg)

    def _request(self, final: bool = False):
        import openai

        kwargs: dict[str, Any] = {
            "model": self.config.model or "default",
            "messages": self.messages,
            "tools": self._schemas,
        }
        if final:
            kwargs["tool_choice"] = "none"
        try:
            return self.client.chat.completions.create(**kwargs)
        except openai.OpenAIError as exc:
            raise self._error(exc) from None

    # --- one turn -------------------------------------------------------------------------------------------
    def _run_calls(self, tool_calls, ids: list[str], result: TurnResult) -> None:
        for i, (tc, call_id) in enumerate(zip(tool_calls, ids)):
            fn = getattr(tc, "function", None)
            name = getattr(fn, "name", None)
            args = getattr(fn, "arguments", None)
            if i >= MAX_CALLS_PER_STEP:
                out = {"error": f"at most {MAX_CALLS_PER_STEP} tool calls per step; this one was not run"}
            elif fn is None or getattr(tc, "type", "function") != "function":
                out = {"error": "only function tool calls are supported"}
            else:
                t0 = time.perf_counter()
                out = self.tools.call(name, args)
                log.debug("tool %s(%s) in %.1f ms", name, args, 1000 * (time.perf_counter() - t0))
            content = self.tools.result_json(out)
            result.calls.append({"name": name, "arguments": args, "result": out})
            result.tool_calls += 1
            self._append({"role": "tool", "tool_call_id": call_id, "content": content})

    def ask(self, text: str) -> TurnResult:
        """Send one user message and run the tool loop until the model answers."""
        n_before = len(self.messages)
        try:
            return self._turn(str(text)[:MAX_USER_CHARS])
        except LLMUnavailable:
            del self.messages[n_before:]  # a failed turn leaves the conversation as it was
            raise

    def _turn(self, text: str) -> TurnResult:
        self._append({"role": "user", "content": text})
        result = TurnResult("", 0, 0)
        while True:
            final = result.steps >= self.config.max_steps
            resp = self._request(final=final)
            result.steps += 1
            choice = resp.choices[0] if getattr(resp, "choices", None) else None
            msg = getattr(choice, "message", None)
            if msg is None:
                raise self._error(RuntimeError("the answer had no message"))
            calls = list(getattr(msg, "tool_calls", None) or [])
            if calls and not final:
                ids = [str(getattr(tc, "id", None) or f"call_{len(self.messages)}_{i}") for i, tc in enumerate(calls)]
                self._append(
                    {
                        "role": "assistant",
                        "content": "",
                        "tool_calls": [
                            {
                                "id": cid,
                                "type": "function",
                                "function": {
                                    "name": str(getattr(getattr(tc, "function", None), "name", "") or ""),
                                    "arguments": str(getattr(getattr(tc, "function", None), "arguments", "") or ""),
                                },
                            }
                            for cid, tc in zip(ids, calls)
                        ],
                    }
                )
                self._run_calls(calls, ids, result)
                continue
            answer = msg.content or ""
            if calls and final:
                result.stopped = "step_limit"
                answer = answer or f"(stopped after {self.config.max_steps} steps without a final answer)"
            self._append({"role": "assistant", "content": answer})
            result.answer = answer
            return result
