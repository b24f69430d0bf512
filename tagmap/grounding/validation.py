"""Validation of tool-call arguments before anything runs: JSON text of bounded size and nesting,
no NaN/Infinity, and the subset of JSON Schema the tool definitions use (object with properties,
required and additionalProperties, string with maxLength, number/integer with bounds, array with
items and min/maxItems, anyOf). Every problem is one sentence, returned to the model as the tool's
result, so it can correct its call."""

from __future__ import annotations

import json
import math
from typing import Any

MAX_ARGUMENT_CHARS = 4096
MAX_DEPTH = 4
MAX_STRING_CHARS = 256


class ArgumentError(ValueError):
    pass


def _depth(x: Any, limit: int = 64) -> int:
    """Nesting depth of dicts and lists, without recursion (stops counting past ``limit``)."""
    deepest, stack = 0, [(x, 0)]
    while stack:
        value, d = stack.pop()
        if isinstance(value, (dict, list, tuple)):
            d += 1
            deepest = max(deepest, d)
            if d > limit:
                return d
            stack.extend((v, d) for v in (value.values() if isinstance(value, dict) else value))
    return deepest


def _text_depth(text: str) -> int:
    """Nesting depth of JSON text (brackets outside strings), without parsing it: json.loads
    recurses and raises RecursionError on a few thousand brackets."""
    deepest = d = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            d += 1
            deepest = max(deepest, d)
        elif ch in "]}":
            d -= 1
    return deepest


def _reject_constant(name: str) -> Any:
    raise ArgumentError(f"{name} is not a number JSON allows")


def parse_arguments(name: str, arguments: str | dict | None) -> dict:
    """The arguments object of a call (JSON text as the API delivers it, a dict, or None)."""
    if arguments is None or (isinstance(arguments, str) and not arguments.strip()):
        args: Any = {}
    elif isinstance(arguments, str):
        if len(arguments) > MAX_ARGUMENT_CHARS:
            raise ArgumentError(f"arguments of {name} are {len(arguments)} characters; at most {MAX_ARGUMENT_CHARS}")
        depth = _text_depth(arguments)
        if depth > MAX_DEPTH:
            raise ArgumentError(f"arguments of {name} are nested {depth} deep; at most {MAX_DEPTH}")
        try:
            args = json.loads(arguments, parse_constant=_reject_constant)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise ArgumentError(f"arguments of {name} are not valid JSON: {str(exc)[:200]}") from None
    else:
        args = arguments
        depth = _depth(args)
        if depth > MAX_DEPTH:
            shown = "more than 64" if depth > 64 else str(depth)
            raise ArgumentError(f"arguments of {name} are nested {shown} deep; at most {MAX_DEPTH}")
        try:
            text = json.dumps(args, allow_nan=False)
        except (TypeError, ValueError, RecursionError) as exc:
            raise ArgumentError(f"arguments of {name} are not plain JSON: {str(exc)[:200]}") from None
        if len(text) > MAX_ARGUMENT_CHARS:
            raise ArgumentError(f"arguments of {name} are {len(text)} characters; at most {MAX_ARGUMENT_CHARS}")
    if not isinstance(args, dict):
        raise ArgumentError(f"arguments of {name} must be a JSON object, got {type(args).__name__}")
    if _depth(args) > MAX_DEPTH:
        raise ArgumentError(f"arguments of {name} are nested {_depth(args)} deep; at most {MAX_DEPTH}")
    return args


def _type_ok(value: Any, t: str) -> bool:
    if t == "string":
        return isinstance(value, str)
    if t == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if t == "number":
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if t == "array":
        return isinstance(value, list)
    if t == "object":
        return isinstance(value, dict)
    if t == "boolean":
        return isinstance(value, bool)
    return False


def check(value: Any, schema: dict, where: str) -> None:
    """Raise ArgumentError naming ``where`` when ``value`` does not fit ``schema``."""
    if "anyOf" in schema:
        errors = []
        for option in schema["anyOf"]:
            try:
                check(value, option, where)
                return
            except ArgumentError as exc:
                errors.append(str(exc))
        raise ArgumentError(f"{where} must be {schema.get('description') or ' or '.join(errors)}")
    t = schema.get("type")
    if t is not None and not _type_ok(value, t):
        raise ArgumentError(f"{where} must be a{'n' if t[0] in 'aeiou' else ''} {t}, got {json.dumps(value)[:80]}")
    if t == "string":
        limit = schema.get("maxLength", MAX_STRING_CHARS)
        if len(value) > limit:
            raise ArgumentError(f"{where} is {len(value)} characters; at most {limit}")
        if schema.get("minLength") and len(value) < schema["minLength"]:
            raise ArgumentError(f"{where} must not be empty")
    elif t in ("number", "integer"):
        if "minimum" in schema and value < schema["minimum"]:
            raise ArgumentError(f"{where} must be at least {schema['minimum']}")
        if "maximum" in schema and value > schema["maximum"]:
            raise ArgumentError(f"{where} must be at most {schema['maximum']}")
    elif t == "array":
        lo, hi = schema.get("minItems", 0), schema.get("maxItems", 64)
        if not lo <= len(value) <= hi:
            n = f"{lo}" if lo == hi else f"{lo} to {hi}"
            raise ArgumentError(f"{where} must have {n} items, got {len(value)}")
        for i, item in enumerate(value):
            check(item, schema.get("items", {}), f"{where}[{i}]")
    elif t == "object":
        props = schema.get("properties", {})
        missing = [k for k in schema.get("required", []) if k not in value]
        extra = [k for k in value if k not in props] if schema.get("additionalProperties") is False else []
        if missing or extra:
            raise ArgumentError(f"{where} takes {sorted(props)}; missing {missing}, unexpected {extra}")
        for k, v in value.items():
            if k in props:
                check(v, props[k], k if where == "arguments" else f"{where}.{k}")


def validate(name: str, arguments: str | dict | None, schema: dict) -> dict:
    """Parsed and checked arguments of a call to tool ``name`` (ArgumentError otherwise)."""
    args = parse_arguments(name, arguments)
    try:
        check(args, schema, "arguments")
    except ArgumentError as exc:
        raise ArgumentError(f"{name}: {exc}") from None
    return args
