"""YAML documents that remember where every value came from.

The tree language and the config loader both read YAML through here so that every error can
name the file, line and column of the offending value. Documents are composed into PyYAML
nodes (which carry their marks) and converted to Python values only after validation.

Numbers are read as YAML 1.2's core schema reads them (`1e-7`, `1.0e12`, `5E3`, `0o17`,
`0x1F`, `.inf`); PyYAML alone follows YAML 1.1, where `1e-7` (no dot) is a string and `010` is
octal. Everything else (strings, booleans, null) is as PyYAML reads it.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from moecare_tasks.errors import InputError, Mark

_INT_12 = re.compile(r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$")
_FLOAT_12 = re.compile(
    r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
    r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$"
)
_NUMBER_TAGS = ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")


class Yaml12Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 core-schema numbers (see the module docstring)."""

    yaml_implicit_resolvers = {
        first: [(tag, regexp) for tag, regexp in resolvers if tag not in _NUMBER_TAGS]
        for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
    }

    def construct_yaml_int(self, node: yaml.Node) -> int:
        text = self.construct_scalar(node)
        if text.startswith(("0o", "0x")):
            return int(text[2:], 8 if text[1] == "o" else 16)
        return int(text, 10)

    def construct_yaml_float(self, node: yaml.Node) -> float:
        text = str(self.construct_scalar(node))
        sign = -1.0 if text.startswith("-") else 1.0
        body = text.lstrip("+-").lower()
        if body == ".inf":
            return sign * float("inf")
        if body == ".nan":
            return float("nan")
        return float(text)


Yaml12Loader.add_implicit_resolver("tag:yaml.org,2002:int", _INT_12, list("-+0123456789"))
Yaml12Loader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT_12, list("-+0123456789."))
Yaml12Loader.add_constructor("tag:yaml.org,2002:int", Yaml12Loader.construct_yaml_int)
Yaml12Loader.add_constructor("tag:yaml.org,2002:float", Yaml12Loader.construct_yaml_float)


def load_text(text: str) -> object:
    """The Python value of one YAML document in `text` (YAML 1.2 numbers).

    Raises:
        yaml.YAMLError: the text is not valid YAML.
    """
    return yaml.load(text, Loader=Yaml12Loader)


def mark_of(node: yaml.Node, file: str | Path) -> Mark:
    """The 1-based position where `node` starts in `file`, or in the source the node itself
    names: the command-line override it came from (typed_yaml.apply_overrides), the XML tree
    it was read from (subtrees are addressed as FILE.xml#ID), the config file it was merged
    from (config_source)."""
    name = node.start_mark.name
    # PyYAML names a stream it was not given a name for '<unicode string>', '<file>', ...
    source = str(file) if name.startswith("<") else name
    return Mark(source, node.start_mark.line + 1, node.start_mark.column + 1)


def load_node(path: str | Path) -> yaml.Node:
    """Compose the single YAML document in `path` into a node tree.

    Raises:
        InputError: the file is missing, empty or not valid YAML (with its position).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"file not found: {path}") from None
    except (IsADirectoryError, UnicodeDecodeError, PermissionError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None
    return compose_text(text, path)


def compose_text(text: str, file: str | Path) -> yaml.Node:
    """Compose YAML `text` (named `file` in errors) into a node tree."""
    try:
        node = yaml.compose(text, Loader=Yaml12Loader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        where = Mark(str(file), mark.line + 1, mark.column + 1) if mark else None
        raise InputError(f"invalid YAML: {exc.problem or exc.context}", where) from None
    except yaml.YAMLError as exc:
        raise InputError(f"invalid YAML in {file}: {exc}") from None
    if node is None:
        raise InputError("the file is empty", Mark(str(file), 1, 1), "write a YAML mapping")
    return node


def mapping_items(
    node: yaml.Node, file: str | Path, what: str
) -> list[tuple[str, yaml.Node, yaml.Node]]:
    """The (key, key node, value node) triples of a mapping node, in file order.

    Raises:
        InputError: `node` is not a mapping, a key is not a string, or a key repeats.
    """
    if not isinstance(node, yaml.MappingNode):
        raise InputError(f"{what} must be a mapping, got {describe(node)}", mark_of(node, file))
    items: list[tuple[str, yaml.Node, yaml.Node]] = []
    seen: dict[str, yaml.Node] = {}
    for key_node, value_node in node.value:
        if not isinstance(key_node, yaml.ScalarNode) or key_node.tag != "tag:yaml.org,2002:str":
            raise InputError(f"keys of {what} must be strings", mark_of(key_node, file))
        key = key_node.value
        if key in seen:
            first = mark_of(seen[key], file)
            raise InputError(
                f"duplicate key '{key}' in {what}",
                mark_of(key_node, file),
                f"first given at line {first.line}",
            )
        seen[key] = key_node
        items.append((key, key_node, value_node))
    return items


def sequence_items(node: yaml.Node, file: str | Path, what: str) -> list[yaml.Node]:
    """The item nodes of a sequence node.

    Raises:
        InputError: `node` is not a sequence.
    """
    if not isinstance(node, yaml.SequenceNode):
        raise InputError(f"{what} must be a list, got {describe(node)}", mark_of(node, file))
    return list(node.value)


def to_python(node: yaml.Node) -> Any:
    """The plain Python value of a node (scalars typed by YAML 1.2's core schema)."""
    return Yaml12Loader(" ").construct_document(node)


def describe(node: yaml.Node) -> str:
    """A short phrase for error messages: 'a list', 'a mapping', or the scalar with its type."""
    if isinstance(node, yaml.MappingNode):
        return "a mapping"
    if isinstance(node, yaml.SequenceNode):
        return "a list"
    value = to_python(node)
    return "nothing (null)" if value is None else f"{type(value).__name__} {value!r}"
