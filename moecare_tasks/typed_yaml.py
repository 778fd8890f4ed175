"""Build typed, frozen dataclasses from YAML nodes, with errors that point at the line.

Supported field types: bool, int, float, str, pathlib.Path, Literal[...] choices, tuples of
numbers (fixed length or `tuple[float, ...]`), `X | None`, and nested dataclasses. A
dataclass's `__post_init__` may raise ValueError; the message is reported at the mapping.
Command-line overrides (`a.b=value`) are spliced into the node tree before conversion, so they
are validated like the file and their errors name the override.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

import yaml

from moecare_tasks.errors import InputError, Mark, did_you_mean
from moecare_tasks.yaml_source import compose_text, describe, mapping_items, mark_of, to_python

T = TypeVar("T")


def build(cls: type[T], node: yaml.Node | None, file: str | Path, where: str = "") -> T:
    """An instance of dataclass `cls` from a mapping node (None: all defaults).

    Args:
        where: the dotted path of this mapping, for messages ('' at the top).

    Raises:
        InputError: unknown keys, wrong types, missing required keys, invalid values.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    values: dict[str, Any] = {}
    label = f"'{where}'" if where else "the config"
    if node is not None:
        for key, key_node, value_node in mapping_items(node, file, label):
            if key not in fields:
                raise InputError(
                    f"unknown key '{key}' in {label}",
                    mark_of(key_node, file),
                    did_you_mean(key, fields),
                )
            dotted = f"{where}.{key}" if where else key
            values[key] = convert(hints[key], value_node, file, dotted)
    missing = [
        name
        for name, f in fields.items()
        if name not in values
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        mark = mark_of(node, file) if node is not None else None
        raise InputError(f"{label} needs the key(s) {', '.join(missing)}", mark)
    try:
        return cls(**values)
    except ValueError as exc:
        raise InputError(f"invalid {label}: {exc}", _blame(node, file, str(exc))) from None


def _blame(node: yaml.Node | None, file: str | Path, message: str) -> Mark | None:
    """The mark of the key a validation message starts with, else of the whole mapping."""
    if node is None:
        return None
    for key, _, value_node in mapping_items(node, file, "mapping"):
        if message.startswith(key):
            return mark_of(value_node, file)
    return mark_of(node, file)


def convert(hint: Any, node: yaml.Node, file: str | Path, where: str) -> Any:
    """The value of `node` as type `hint`; raises InputError at the node if it does not fit."""
    origin, args = get_origin(hint), get_args(hint)
    if dataclasses.is_dataclass(hint):
        return build(hint, node, file, where)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        if type(None) in args and to_python_if_scalar(node) is None:
            return None
        return convert(options[0], node, file, where)
    value = to_python(node)
    mark = mark_of(node, file)
    if origin is Literal:
        if value not in args:
            choices = [str(a) for a in args]
            raise InputError(
                f"'{where}' must be one of {', '.join(choices)}, got {describe(node)}",
                mark,
                did_you_mean(str(value), choices),
            )
        return value
    if origin is tuple:
        if not isinstance(value, list) or not all(_is_number(v) for v in value):
            raise InputError(f"'{where}' must be a list of numbers, got {describe(node)}", mark)
        variadic = len(args) == 2 and args[1] is Ellipsis
        if not variadic and len(value) != len(args):
            raise InputError(f"'{where}' must have {len(args)} numbers, got {len(value)}", mark)
        kinds = [args[0]] * len(value) if variadic else list(args)
        if any(k is int and not isinstance(v, int) for k, v in zip(kinds, value, strict=True)):
            raise InputError(f"'{where}' must be a list of integers, got {describe(node)}", mark)
        return tuple(k(v) for k, v in zip(kinds, value, strict=True))
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(f"'{where}' must be true or false, got {describe(node)}", mark)
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"'{where}' must be an integer, got {describe(node)}", mark)
        return value
    if hint is float:
        if not _is_number(value):
            raise InputError(f"'{where}' must be a number, got {describe(node)}", mark)
        return float(value)
    if hint in (str, Path):
        if not isinstance(value, str):
            raise InputError(f"'{where}' must be a string, got {describe(node)}", mark)
        return hint(value)
    raise TypeError(f"unsupported config field type {hint!r} at {where}")


def to_python_if_scalar(node: yaml.Node) -> Any:
    """The scalar's value, or the node itself when it is a list or mapping."""
    return to_python(node) if isinstance(node, yaml.ScalarNode) else node


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def apply_overrides(node: yaml.Node, overrides: dict[str, str]) -> yaml.Node:
    """Splice `dotted.key=value` overrides into a mapping node (creating mappings as needed).

    Each value is parsed as YAML and carries the mark `--set KEY=VALUE` for error messages.
    """
    for dotted, text in overrides.items():
        source = f"--set {dotted}={text}"
        value_node = compose_text(text if text.strip() else "null", source)
        _rename_marks(value_node, source)
        parts = dotted.split(".")
        target = node
        for depth, part in enumerate(parts):
            if not isinstance(target, yaml.MappingNode):
                raise InputError(
                    f"cannot set '{dotted}': '{'.'.join(parts[:depth])}' is not a mapping"
                )
            found = next((v for k, v in target.value if k.value == part), None)
            if depth == len(parts) - 1:
                target.value = [(k, v) for k, v in target.value if k.value != part]
                key = yaml.ScalarNode(
                    "tag:yaml.org,2002:str", part, value_node.start_mark, value_node.end_mark
                )
                target.value.append((key, value_node))
            elif found is None:
                key = yaml.ScalarNode(
                    "tag:yaml.org,2002:str", part, value_node.start_mark, value_node.end_mark
                )
                found = yaml.MappingNode(
                    "tag:yaml.org,2002:map", [], value_node.start_mark, value_node.end_mark
                )
                target.value.append((key, found))
                target = found
            else:
                target = found
    return node


def _rename_marks(node: yaml.Node, name: str) -> None:
    """Make every mark under `node` name `name` (so errors point at the override)."""
    node.start_mark.name = name
    children = node.value if isinstance(node, yaml.SequenceNode | yaml.MappingNode) else []
    for child in children:
        for sub in child if isinstance(child, tuple) else (child,):
            _rename_marks(sub, name)


def parse_assignments(items: list[str]) -> dict[str, str]:
    """`['a.b=1', 'n=2']` → `{'a.b': '1', 'n': '2'}`; raises InputError on a malformed item."""
    result = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise InputError(
                f"--set needs KEY=VALUE, got '{item}'", hint="for example --set n_probes=10"
            )
        result[key.strip()] = value.strip()
    return result
