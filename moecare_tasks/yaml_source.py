"""YAML documents that remember where every value came from.

The tree language and the config loader both read YAML through here so that every error can
name the file, line and column of the offending value. Documents are composed into PyYAML
nodes (which carry their marks) and converted to Python values only after validation.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from moecare_tasks.errors import InputError, Mark


def mark_of(node: yaml.Node, file: str | Path) -> Mark:
    """The 1-based position where `node` starts in `file` (or in the command-line override
    it came from, see typed_yaml.apply_overrides)."""
    name = node.start_mark.name
    # An XML tree's nodes carry their own file (its subtrees are addressed as FILE.xml#ID).
    source = name if name.startswith("--set ") or name.lower().endswith(".xml") else str(file)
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
        node = yaml.compose(text, Loader=yaml.SafeLoader)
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
    """The plain Python value of a node (scalars typed by YAML's core schema)."""
    return yaml.SafeLoader(" ").construct_document(node)


def describe(node: yaml.Node) -> str:
    """A short phrase for error messages: 'a list', 'a mapping', or the scalar with its type."""
    if isinstance(node, yaml.MappingNode):
        return "a mapping"
    if isinstance(node, yaml.SequenceNode):
        return "a list"
    value = to_python(node)
    return "nothing (null)" if value is None else f"{type(value).__name__} {value!r}"
