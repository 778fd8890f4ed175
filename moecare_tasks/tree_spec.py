"""The tree language's data: the node kinds and their settings, the validated node and
tree specs that the loader produces and the builder consumes, and the tree as run (YAML).

The language itself is described in moecare_tasks.tree_language.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from moecare_tasks.errors import Mark
from skills.base import Param

COMPOSITES: dict[str, dict[str, Param]] = {
    "sequence": {"memory": Param(bool, True, doc="resume at the running child")},
    "selector": {"memory": Param(bool, True, doc="resume at the running child")},
    "parallel": {
        "policy": Param(str, choices=("all", "one"), doc="succeed when all / one child succeeds"),
        "synchronise": Param(bool, True, doc="policy all: skip children that already succeeded"),
    },
}
"""Composite kinds and their settings (besides `name` and `children`)."""

DECORATORS: dict[str, dict[str, Param]] = {
    "retry": {"times": Param(int, min=1, doc="attempts before it fails")},
    "repeat": {"times": Param(int, min=-1, doc="successes before it succeeds; -1: forever")},
    "timeout": {"seconds": Param(float, unit="s", min=0.001, doc="rig time before it fails")},
    "invert": {},
    "succeed": {},
    "fail": {},
    "running_is_failure": {},
    "running_is_success": {},
}
"""Decorator kinds and their settings (besides `name` and `child`)."""

KIND_DOCS: dict[str, str] = {
    "sequence": "tick children in order; fail at the first failure",
    "selector": "tick children in order; succeed at the first success",
    "parallel": "tick all children every tick; fail as soon as one fails",
    "retry": "run the child again after a failure, up to `times` attempts",
    "repeat": "run the child again after a success, `times` successes in all",
    "timeout": "fail (stopping the child) after `seconds` of rig time",
    "invert": "swap success and failure",
    "succeed": "failure is success",
    "fail": "success is failure",
    "running_is_failure": "fail instead of running",
    "running_is_success": "succeed instead of running",
    "ensure": "run `child`, then always run `cleanup` to completion; ends with the child's "
    "status once the cleanup succeeded, failure if the cleanup failed",
    "skill": "a registered skill, parameters under `with`",
    "subtree": "a tree from another file, parameters under `with`",
}
"""One line per node kind, for the catalogue and for hints."""

LEAVES = ("skill", "subtree")
KINDS = (*COMPOSITES, *DECORATORS, "ensure", *LEAVES)
TOP_KEYS = ("tree", "description", "parameters", "subtrees", "config", "root")


@dataclass
class NodeSpec:
    """One validated node of a tree, parameters resolved, subtrees inlined.

    Attributes:
        kind: one of `KINDS` except 'subtree' (subtrees are inlined).
        name: the node's name (its kind or skill name unless the file names it).
        mark: where the node is written.
        params: a skill's parameters (all of them, defaults filled in) or a composite's or
            decorator's settings.
        children: the child nodes; an `ensure` has [child, cleanup].
        skill: the skill name of a skill node, else None.
        origin: '' for a node of the tree file itself, 'subtree NAME' (nested: 'subtree A/B')
            for one inlined from a subtree.
    """

    kind: str
    name: str
    mark: Mark
    params: dict[str, Any] = field(default_factory=dict)
    children: list[NodeSpec] = field(default_factory=list)
    skill: str | None = None
    origin: str = ""


@dataclass
class TreeSpec:
    """A validated tree: its name, file, resolved parameters and root node."""

    name: str
    file: Path
    parameters: dict[str, Any]
    root: NodeSpec
    description: str = ""
    config: Path | None = None
    """The config file the tree runs with when none is given (None: the default config)."""


def iter_skills(spec: TreeSpec) -> Iterator[NodeSpec]:
    """Every skill node of the tree, depth first in file order."""
    return (node for node in iter_nodes(spec.root) if node.kind == "skill")


def iter_nodes(node: NodeSpec) -> Iterator[NodeSpec]:
    """`node` and all nodes below it, depth first in file order."""
    yield node
    for child in node.children:
        yield from iter_nodes(child)


def dump_resolved(spec: TreeSpec) -> str:
    """YAML of the tree as run: subtrees inlined, parameters resolved, skill defaults
    written out. It loads again with `load_tree` to the same tree."""
    document = {
        "tree": spec.name,
        **({"description": spec.description} if spec.description else {}),
        "parameters": {key: _escape(value) for key, value in spec.parameters.items()},
        "root": _dump_node(spec.root),
    }
    header = f"# {spec.name} as run, from {spec.file}: subtrees inlined, parameters resolved\n"
    return header + yaml.safe_dump(document, sort_keys=False, default_flow_style=None, width=100)


def _escape(value: Any) -> Any:
    """A value as written in a tree file: a literal string starting with `$` gets `$$`."""
    if isinstance(value, str) and value.startswith("$"):
        return "$" + value
    if isinstance(value, list):
        return [_escape(item) for item in value]
    return value


def _dump_node(node: NodeSpec) -> dict[str, Any]:
    params = {key: _escape(value) for key, value in node.params.items()}
    if node.kind == "skill":
        return {"skill": node.skill, "name": _escape(node.name), "with": params}
    body: dict[str, Any] = {"name": _escape(node.name), **params}
    if node.kind in COMPOSITES:
        body["children"] = [_dump_node(child) for child in node.children]
    elif node.kind == "ensure":
        body["child"] = _dump_node(node.children[0])
        body["cleanup"] = _dump_node(node.children[1])
    else:
        body["child"] = _dump_node(node.children[0])
    return {node.kind: body}


def child_example(key: str) -> str:
    """How a child-holding key is written: 'children: [...]', 'child: <node>'."""
    return "children: [...]" if key == "children" else f"{key}: <node>"


def child_keys(kind: str) -> tuple[str, ...]:
    """The keys that hold a kind's child nodes."""
    if kind in COMPOSITES:
        return ("children",)
    return ("child", "cleanup") if kind == "ensure" else ("child",)


def settings_of(kind: str) -> dict[str, Param]:
    """A composite's or decorator's settings (empty for other kinds)."""
    return COMPOSITES.get(kind) or DECORATORS.get(kind) or {}


def a_kind(kind: str) -> str:
    """'a sequence', 'an ensure'."""
    return ("an " if kind[0] in "aeiou" else "a ") + kind
