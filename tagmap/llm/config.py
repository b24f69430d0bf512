"""Which LLM server, model and key: ``--base-url`` / ``--model`` flags, then the environment
(``TAGMAP_LLM_BASE_URL`` or ``OPENAI_BASE_URL``; ``TAGMAP_LLM_MODEL``), then
``$XDG_CONFIG_HOME/tagmap/config.toml`` (default ``~/.config``), section ``[llm]`` with
``base_url``, ``model``, ``api_key_env``, ``timeout_s``, ``max_retries``, ``max_steps`` and the
conversation's bounds ``max_tool_calls``, ``max_argument_bytes``, ``max_reply_bytes``,
``max_transcript_bytes`` (docs/llm.md, "Bounds").

A server is configured only by a base URL: an API key alone selects nothing (no request leaves
the machine without a base URL the user named). The key comes from ``TAGMAP_LLM_API_KEY``, else
the variable the file's ``api_key_env`` names, else ``OPENAI_API_KEY``; servers that need none
(llama.cpp, Ollama, vLLM by default) get a placeholder. The key is kept out of ``repr`` and every
record the project writes.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

from tagmap.errors import InputError

DEFAULT_TIMEOUT_S = 60.0
DEFAULT_MAX_RETRIES = 3
DEFAULT_MAX_STEPS = 8
NO_KEY = "no-key"
# the bounds of one conversation (docs/llm.md, "Bounds"); a breach stops the turn, stopped: "limit"
DEFAULT_MAX_TOOL_CALLS = 16  # tool calls run per model step
DEFAULT_MAX_ARGUMENT_BYTES = 64 * 1024  # the JSON arguments of one tool call
DEFAULT_MAX_REPLY_BYTES = 1024 * 1024  # one answer of the server (decoded)
DEFAULT_MAX_TRANSCRIPT_BYTES = 8 * 1024 * 1024  # every message of a conversation, as the transcript holds them
BOUNDS = {
    "max_tool_calls": DEFAULT_MAX_TOOL_CALLS,
    "max_argument_bytes": DEFAULT_MAX_ARGUMENT_BYTES,
    "max_reply_bytes": DEFAULT_MAX_REPLY_BYTES,
    "max_transcript_bytes": DEFAULT_MAX_TRANSCRIPT_BYTES,
}


def config_file() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME")
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".config"
    return root / "tagmap" / "config.toml"


def read_config_file(path: Path | None = None) -> dict:
    """The ``[llm]`` table of the config file ({} when there is none)."""
    p = path or config_file()
    if not p.is_file():
        return {}
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{p}: not valid TOML ({exc}); fix or remove the file") from None
    llm = doc.get("llm", {})
    if not isinstance(llm, dict):
        raise InputError(f"{p}: [llm] must be a table with base_url, model, api_key_env")
    return llm


def safe_url(url: str | None) -> str | None:
    """The URL without user info, query or fragment (what records and messages show)."""
    if not url:
        return url
    parts = urlsplit(url)
    host = parts.hostname or ""
    if parts.port:
        host = f"{host}:{parts.port}"
    return urlunsplit((parts.scheme, host, parts.path, "", ""))


@dataclass
class LLMConfig:
    base_url: str
    model: str | None
    api_key: str = field(repr=False, default=NO_KEY)
    timeout_s: float = DEFAULT_TIMEOUT_S
    max_retries: int = DEFAULT_MAX_RETRIES
    max_steps: int = DEFAULT_MAX_STEPS
    sources: dict = field(default_factory=dict)
    max_tool_calls: int = DEFAULT_MAX_TOOL_CALLS
    max_argument_bytes: int = DEFAULT_MAX_ARGUMENT_BYTES
    max_reply_bytes: int = DEFAULT_MAX_REPLY_BYTES
    max_transcript_bytes: int = DEFAULT_MAX_TRANSCRIPT_BYTES

    def public(self) -> dict:
        """What may be recorded: no key, no credentials in the URL."""
        return {
            "base_url": safe_url(self.base_url),
            "model": self.model,
            "timeout_s": self.timeout_s,
            "max_retries": self.max_retries,
            "max_steps": self.max_steps,
            **{k: getattr(self, k) for k in BOUNDS},
            "sources": dict(self.sources),
            "api_key": "set" if self.api_key != NO_KEY else "none",
        }


def _number(value, name: str, kind=float, lo: float = 0.0):
    try:
        v = kind(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} {value!r}: give a number") from None
    if not v > lo:
        raise InputError(f"{name} {value!r}: must be > {lo:g}")
    return v


def resolve(
    base_url: str | None = None,
    model: str | None = None,
    timeout_s: float | None = None,
    max_retries: int | None = None,
    max_steps: int | None = None,
    api_key: str | None = None,
    env: Mapping[str, str] | None = None,
    file: Path | None = None,
    bounds: Mapping[str, int] | None = None,
) -> LLMConfig | None:
    """The configured server (flag > environment > config file), or None when no base URL is set.
    ``bounds``: the conversation's bounds by name (``BOUNDS``), over the config file's."""
    env = dict(os.environ) if env is None else env
    conf = read_config_file(file)
    sources = {}

    def pick(name: str, flag, env_names: tuple[str, ...], key: str):
        if flag not in (None, ""):
            sources[name] = "flag"
            return flag
        for e in env_names:
            if env.get(e):
                sources[name] = f"${e}"
                return env[e]
        if conf.get(key) not in (None, ""):
            sources[name] = str(file or config_file())
            return conf[key]
        return None

    url = pick("base_url", base_url, ("TAGMAP_LLM_BASE_URL", "OPENAI_BASE_URL"), "base_url")
    if not url:
        return None
    url = str(url)
    if urlsplit(url).scheme not in ("http", "https") or not urlsplit(url).hostname:
        raise InputError(
            f"LLM base URL {safe_url(url)!r} ({sources['base_url']}): give an http(s) URL such as "
            "http://127.0.0.1:8080/v1"
        )
    mdl = pick("model", model, ("TAGMAP_LLM_MODEL",), "model")
    key = api_key or env.get("TAGMAP_LLM_API_KEY")
    if not key and conf.get("api_key_env"):
        key = env.get(str(conf["api_key_env"]))
    key = key or env.get("OPENAI_API_KEY") or NO_KEY
    t = _number(pick("timeout_s", timeout_s, ("TAGMAP_LLM_TIMEOUT",), "timeout_s") or DEFAULT_TIMEOUT_S, "--timeout")
    r = pick("max_retries", max_retries, (), "max_retries")
    r = DEFAULT_MAX_RETRIES if r is None else int(_number(r, "--max-retries", int, -1))
    s = int(_number(pick("max_steps", max_steps, (), "max_steps") or DEFAULT_MAX_STEPS, "--max-steps", int))
    given = dict(bounds or {})
    unknown = sorted(set(given) - set(BOUNDS))
    if unknown:
        raise InputError(f"unknown LLM bound {unknown[0]!r}; the bounds are {', '.join(BOUNDS)}")
    limits = {
        name: int(_number(pick(name, given.get(name), (), name) or default, name, int))
        for name, default in BOUNDS.items()
    }
    return LLMConfig(url, str(mdl) if mdl else None, str(key), float(t), r, s, sources, **limits)
