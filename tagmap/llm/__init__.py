"""LLM grounding: a map's tags in the paper's prompt, its tools over any OpenAI-compatible server
(``tagmap ask`` / ``tagmap chat``), the same tools over MCP (``tagmap mcp``), navigation goals, and
an offline baseline that needs no LLM (docs/llm.md).

``tagmap.llm.ask(map_dir, query, ...)`` returns the dict ``tagmap ask --json`` prints. Submodules
load lazily: importing this package imports neither ``openai`` nor ``mcp``.
"""

from __future__ import annotations


def ask(map_dir, query, **kwargs) -> dict:
    """See ``tagmap.llm.api.ask``."""
    from tagmap.llm.api import ask as _ask

    return _ask(map_dir, query, **kwargs)


__all__ = ["ask"]
