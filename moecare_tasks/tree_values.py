"""Parameter values in tree files: whether a value fits a parameter, in which type it is
kept, and how a parameter is described in hints."""

from __future__ import annotations

from typing import Any

from skills.base import Param


def describe_param(param: Param) -> str:
    """'float in m/s, [0.0005, 0.02]'-style description for hints."""
    if param.choices:
        return " | ".join(param.choices)
    text = param.describe_type()
    if param.unit:
        text += f" in {param.unit}"
    if param.describe_range():
        text += f", {param.describe_range()}"
    if not param.required:
        text += f" (default {param.default!r})"
    return text


def type_problem(default: Any, value: Any) -> str | None:
    """Why `value` cannot replace a parameter whose default is `default` (None if it can).

    Numbers replace numbers (the skill that uses one checks int against float); a default of
    None (a required parameter) takes any value.
    """

    def number(v: Any) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool)

    if isinstance(value, dict):
        return "expected a value, got a mapping"
    if isinstance(value, list) and not all(number(v) for v in value):
        return "expected a list of numbers"
    if value is None:
        return "expected a value, got nothing (null)"
    if default is None:
        return None
    if isinstance(default, bool):
        ok, expected = isinstance(value, bool), "true or false"
    elif number(default):
        ok, expected = number(value), "a number"
    elif isinstance(default, str):
        ok, expected = isinstance(value, str), "a string"
    else:
        ok, expected = isinstance(value, list), "a list"
    return None if ok else f"expected {expected}, got {type(value).__name__} {value!r}"


def coerce(default: Any, value: Any) -> Any:
    """A checked override in the default's type (an int where the default is a float)."""
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value
