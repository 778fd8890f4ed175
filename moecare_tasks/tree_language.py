"""The YAML behaviour-tree language: load and validate a tree file, then build py_trees.

A tree file is a mapping (or BT.CPP v4 XML, read into the same nodes by
moecare_tasks.btcpp_xml)::

    tree: haircare                                    # the tree's name
    description: one line                             # optional
    parameters: {n_probes: 30, force_limit_n: 3.0}    # defaults; `--set n_probes=10`
    subtrees: {probe_cycle: subtrees/probe_cycle.yaml}  # optional, relative to this file
    config: ../configs/sim_dressing.yaml              # optional: the config it runs with
                                                      # when none is given (relative path)
    root: <node>

A node is a mapping with exactly one kind key. Composites and decorators carry their
settings in a mapping under the kind key; skills and subtrees name what they run:

    - sequence: {name: n, memory: true, children: [<node>, ...]}
    - selector: {name: n, memory: true, children: [<node>, ...]}
    - parallel: {name: n, policy: all | one, synchronise: true, children: [<node>, ...]}
    - retry: {times: 3, child: <node>}       (and repeat, timeout, invert, succeed, ...)
    - ensure: {child: <node>, cleanup: <node>}
    - skill: press
      with: {speed_mps: $press_speed_mps}
      name: press gently
    - subtree: probe_cycle
      with: {force_limit_n: $force_limit_n}

Any value may be `$param`, a parameter of the file it is written in (`$$` writes a literal
`$`). Loading checks everything (kinds, keys, skills and their parameter types and ranges,
subtrees, references, overrides), then the whole tree (moecare_tasks.tree_checks: blackboard
data flow, guards, and that every skill moving the fingers into a person runs beside a force
guard) and reports every error with its file, line and column before anything is built, so a
bad tree never moves the arm.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import py_trees
import yaml

import skills
from moecare_tasks.btcpp_xml import split_source, tree_source_exists, xml_document
from moecare_tasks.errors import InputError, InputErrors, Mark, did_you_mean
from moecare_tasks.skill_plugins import load_skill_plugins
from moecare_tasks.tree_checks import check_tree
from moecare_tasks.tree_nodes import Ensure, Timeout
from moecare_tasks.yaml_source import (
    describe,
    load_node,
    load_text,
    mapping_items,
    mark_of,
    sequence_items,
    to_python,
)
from skills.base import Param, SkillContext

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

_NODE_KEYS = {"name", "with", "children", "child", "cleanup"} | {
    key for settings in (*COMPOSITES.values(), *DECORATORS.values()) for key in settings
}
_REFERENCE = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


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


def load_tree(path: str | Path, overrides: dict[str, str] | None = None) -> TreeSpec:
    """Load, validate and resolve the tree in `path`.

    Args:
        path: the tree file.
        overrides: parameter values from `--set NAME=VALUE`, as text (parsed as YAML).

    Raises:
        InputError: the one error found; InputErrors: all of them, when several.
    """
    load_skill_plugins()
    loader = _Loader()
    spec = loader.load(Path(path), overrides or {})
    if spec is not None and not loader.errors:
        loader.errors.extend(check_tree(spec))
    if len(loader.errors) == 1:
        raise loader.errors[0]
    if loader.errors:
        raise InputErrors(loader.errors)
    assert spec is not None
    return spec


def validate_files(paths: list[str]) -> list[InputError]:
    """Every error in the given tree files (empty when all are valid)."""
    errors: list[InputError] = []
    for path in paths:
        try:
            load_tree(path)
        except InputErrors as exc:
            errors.extend(exc.errors)
        except InputError as exc:
            errors.append(exc)
    return errors


def iter_skills(spec: TreeSpec) -> Iterator[NodeSpec]:
    """Every skill node of the tree, depth first in file order."""
    return (node for node in iter_nodes(spec.root) if node.kind == "skill")


def iter_nodes(node: NodeSpec) -> Iterator[NodeSpec]:
    """`node` and all nodes below it, depth first in file order."""
    yield node
    for child in node.children:
        yield from iter_nodes(child)


def build_tree(spec: TreeSpec, context: SkillContext) -> py_trees.behaviour.Behaviour:
    """The py_trees behaviour tree of a validated spec; skills get `context`.

    Timeouts measure `context.rig.clock`.
    """
    return _build(spec.root, context)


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


# ---- building ----------------------------------------------------------------------------


def _build(node: NodeSpec, context: SkillContext) -> py_trees.behaviour.Behaviour:
    if node.kind == "skill":
        cls = skills.REGISTRY[node.skill]
        return cls(name=node.name, context=context, **node.params)
    children = [_build(child, context) for child in node.children]
    kind, name, params = node.kind, node.name, node.params
    if kind == "sequence":
        return py_trees.composites.Sequence(name, memory=params["memory"], children=children)
    if kind == "selector":
        return py_trees.composites.Selector(name, memory=params["memory"], children=children)
    if kind == "parallel":
        policy = (
            py_trees.common.ParallelPolicy.SuccessOnAll(synchronise=params["synchronise"])
            if params["policy"] == "all"
            else py_trees.common.ParallelPolicy.SuccessOnOne()
        )
        return py_trees.composites.Parallel(name, policy=policy, children=children)
    if kind == "ensure":
        return Ensure(name, child=children[0], cleanup=children[1])
    if kind == "timeout":
        return Timeout(name, children[0], params["seconds"], clock=lambda: context.rig.clock.now())
    decorators = py_trees.decorators
    child = children[0]
    if kind == "retry":
        return decorators.Retry(name, child, num_failures=params["times"])
    if kind == "repeat":
        return decorators.Repeat(name, child, num_success=params["times"])
    simple: dict[str, Callable[..., py_trees.behaviour.Behaviour]] = {
        "invert": decorators.Inverter,
        "succeed": decorators.FailureIsSuccess,
        "fail": decorators.SuccessIsFailure,
        "running_is_failure": decorators.RunningIsFailure,
        "running_is_success": decorators.RunningIsSuccess,
    }
    return simple[kind](name=name, child=child)


# ---- dumping -----------------------------------------------------------------------------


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


# ---- loading -----------------------------------------------------------------------------


@dataclass(frozen=True)
class _Bound:
    """A parameter's value and where it came from (for hints)."""

    value: Any
    source: str


@dataclass
class _Doc:
    """A parsed tree file, before its nodes are resolved."""

    file: Path
    mark: Mark
    name: str
    description: str
    parameters: dict[str, tuple[Any, Mark]]
    subtrees: dict[str, tuple[Path, Mark]]
    root: yaml.Node | None
    config: Path | None = None


@dataclass(frozen=True)
class _Scope:
    """Where a node is resolved: its file, parameters, origin and the subtree files above."""

    doc: _Doc
    params: dict[str, _Bound]
    origin: str
    stack: tuple[Path, ...]

    @property
    def file(self) -> Path:
        return self.doc.file


class _Skip(Exception):
    """An error was recorded; skip the rest of this node or value."""


class _Loader:
    """One load: parses files once, resolves nodes, collects errors."""

    def __init__(self) -> None:
        self.errors: list[InputError] = []
        self.seen: set[tuple[str, str]] = set()
        self.docs: dict[Path, _Doc | None] = {}

    def error(self, message: str, mark: Mark | None = None, hint: str | None = None) -> _Skip:
        """Record an error (once) and return the exception that skips the rest."""
        self.add(InputError(message, mark, hint))
        return _Skip()

    def add(self, error: InputError) -> None:
        key = (str(error.mark), error.message)
        if key not in self.seen:
            self.seen.add(key)
            self.errors.append(error)

    def load(self, path: Path, overrides: dict[str, str]) -> TreeSpec | None:
        doc = self.doc(path, must_exist=True)
        if doc is None:
            return None
        params = self.top_parameters(doc, overrides)
        scope = _Scope(doc, params, "", (path.resolve(),))
        root = self.root(scope, doc.name)
        if root is None or self.errors:
            return None
        values = {key: bound.value for key, bound in params.items()}
        return TreeSpec(doc.name, path, values, root, doc.description, doc.config)

    def root(self, scope: _Scope, default_name: str) -> NodeSpec | None:
        if scope.doc.root is None:
            return None
        try:
            return self.node(scope.doc.root, scope, default_name)
        except _Skip:
            return None

    # ---- files and parameters

    def doc(self, path: Path, must_exist: bool = False) -> _Doc | None:
        """The parsed file (cached); None if it could not be read (errors recorded)."""
        key = path.resolve()
        if key not in self.docs:
            if not must_exist and not tree_source_exists(path):
                self.docs[key] = None  # reported where the subtree is declared
            else:
                try:
                    self.docs[key] = self.parse(path)
                except InputError as exc:
                    self.add(exc)
                    self.docs[key] = None
                except _Skip:
                    self.docs[key] = None
        return self.docs[key]

    def parse(self, path: Path) -> _Doc:
        node = xml_document(path) if split_source(path) else load_node(path)
        mark = mark_of(node, path)
        doc = _Doc(path, mark, path.stem, "", {}, {}, None)
        items = mapping_items(node, path, "a tree file")
        for key, key_node, value in items:
            try:
                if key == "tree":
                    doc.name = self.text(value, path, "the tree's name")
                elif key == "description":
                    doc.description = self.text(value, path, "description")
                elif key == "parameters":
                    doc.parameters = self.declared_parameters(value, path)
                elif key == "subtrees":
                    doc.subtrees = self.declared_subtrees(value, path)
                elif key == "config":
                    doc.config = self.declared_config(value, path)
                elif key == "root":
                    doc.root = value
                else:
                    self.error(
                        f"unknown key '{key}' in a tree file",
                        mark_of(key_node, path),
                        did_you_mean(key, TOP_KEYS),
                    )
            except _Skip:
                pass
        if not any(key == "tree" for key, _, _ in items):
            self.error("the tree file has no 'tree' key", mark, "add 'tree: NAME' at the top")
        if doc.root is None:
            self.error(
                "the tree file has no 'root' key", mark, "add 'root:' with the tree's top node"
            )
        return doc

    def text(self, node: yaml.Node, file: Path, what: str) -> str:
        value = to_python(node) if isinstance(node, yaml.ScalarNode) else None
        if not isinstance(value, str) or not value:
            raise self.error(f"{what} must be a string, got {describe(node)}", mark_of(node, file))
        return value

    def declared_parameters(self, node: yaml.Node, file: Path) -> dict[str, tuple[Any, Mark]]:
        declared: dict[str, tuple[Any, Mark]] = {}
        for key, key_node, value_node in self.items(node, file, "parameters"):
            mark = mark_of(value_node, file)
            try:
                if not _IDENTIFIER.fullmatch(key):
                    raise self.error(
                        f"parameter name '{key}' is not a valid name",
                        mark_of(key_node, file),
                        "use letters, digits and _, starting with a letter or _",
                    )
                value = self.literal(value_node, file)
                if isinstance(value, str) and value.startswith("$"):
                    if not value.startswith("$$"):
                        raise self.error(
                            f"the default of parameter '{key}' refers to '{value}'",
                            mark,
                            "defaults are plain values; write $$ for a literal $",
                        )
                    value = value[1:]
                declared[key] = (value, mark)
            except _Skip:
                pass
        return declared

    def declared_config(self, node: yaml.Node, file: Path) -> Path:
        relative = self.text(node, file, "the path of the tree's config")
        path = Path(os.path.normpath(file.parent / relative))
        if not path.is_file():
            raise self.error(
                f"config file not found: {path}",
                mark_of(node, file),
                f"paths are relative to the tree file ({file.parent})",
            )
        return path

    def declared_subtrees(self, node: yaml.Node, file: Path) -> dict[str, tuple[Path, Mark]]:
        declared: dict[str, tuple[Path, Mark]] = {}
        for key, key_node, value_node in self.items(node, file, "subtrees"):
            try:
                if not _IDENTIFIER.fullmatch(key):
                    raise self.error(
                        f"subtree name '{key}' is not a valid name",
                        mark_of(key_node, file),
                        "use letters, digits and _, starting with a letter or _",
                    )
                relative = self.text(value_node, file, f"the path of subtree '{key}'")
                path = Path(os.path.normpath(file.parent / relative))
                declared[key] = (path, mark_of(value_node, file))
                if not tree_source_exists(path):
                    raise self.error(
                        f"subtree file not found: {path}",
                        mark_of(value_node, file),
                        f"paths are relative to the file that declares them ({file.parent})",
                    )
            except _Skip:
                pass
        return declared

    def top_parameters(self, doc: _Doc, overrides: dict[str, str]) -> dict[str, _Bound]:
        """The tree's parameters: defaults, then `--set` overrides."""
        params = {
            key: _Bound(value, f"the default at {mark}")
            for key, (value, mark) in doc.parameters.items()
        }
        for key, text in overrides.items():
            flag = f"--set {key}={text}"
            if key not in doc.parameters:
                hint = (
                    did_you_mean(key, doc.parameters)
                    if doc.parameters
                    else f"tree '{doc.name}' declares no parameters"
                )
                self.error(f"{flag}: tree '{doc.name}' has no parameter '{key}'", None, hint)
                continue
            default = doc.parameters[key][0]
            if isinstance(default, str):
                value: Any = text  # a string parameter takes the text as it is
            else:
                try:
                    value = load_text(text)
                except yaml.YAMLError as exc:
                    self.error(f"{flag}: the value is not valid YAML ({exc})", None)
                    continue
            problem = _type_problem(default, value)
            if problem:
                self.error(f"{flag}: {problem}", None, f"the default is {default!r}")
                continue
            params[key] = _Bound(_coerce(default, value), "--set")
        for key, (value, mark) in doc.parameters.items():
            if value is None and params[key].source != "--set":
                self.error(
                    f"parameter '{key}' has no default and no value",
                    mark,
                    f"run with --set {key}=VALUE or give it a default",
                )
        return params

    # ---- values

    def items(self, node: yaml.Node, file: Path, what: str) -> list:
        try:
            return mapping_items(node, file, what)
        except InputError as exc:
            self.add(exc)
            raise _Skip() from None

    def literal(self, node: yaml.Node, file: Path) -> Any:
        """A plain value: a scalar or a list of scalars."""
        if isinstance(node, yaml.MappingNode) or (
            isinstance(node, yaml.SequenceNode)
            and not all(isinstance(item, yaml.ScalarNode) for item in node.value)
        ):
            raise self.error(
                f"expected a value (number, string, true/false or a list of numbers), "
                f"got {describe(node)}"
                + ("" if isinstance(node, yaml.MappingNode) else " of lists or mappings"),
                mark_of(node, file),
            )
        return to_python(node)

    def value(self, node: yaml.Node, scope: _Scope) -> tuple[Any, str]:
        """A value with `$param` references resolved, and a note on where it came from."""
        if isinstance(node, yaml.SequenceNode):
            self.literal(node, scope.file)
            resolved = [self.value(item, scope) for item in node.value]
            notes = "; ".join(note for _, note in resolved if note)
            return [value for value, _ in resolved], notes
        value = self.literal(node, scope.file)
        if not (isinstance(value, str) and value.startswith("$")):
            return value, ""
        if value.startswith("$$"):
            return value[1:], ""
        mark = mark_of(node, scope.file)
        match = _REFERENCE.fullmatch(value)
        if not match:
            raise self.error(
                f"'{value}' is not a parameter reference",
                mark,
                "write $NAME for a parameter of this file, or $$ for a literal $",
            )
        name = match[1]
        if name not in scope.params:
            hint = (
                did_you_mean(name, scope.params)
                if scope.params
                else f"{scope.file} declares no parameters; add '{name}' under 'parameters:'"
            )
            raise self.error(f"unknown parameter '${name}'", mark, hint)
        bound = scope.params[name]
        return bound.value, f"${name} = {bound.value!r} from {bound.source}"

    def checked(self, node: yaml.Node, scope: _Scope, param: Param, what: str) -> Any:
        """A value resolved and validated against `param` (its type and range)."""
        value, note = self.value(node, scope)
        try:
            return param.validate(value)
        except ValueError as exc:
            hint = f"valid: {_describe_param(param)}" + (f"; {note}" if note else "")
            raise self.error(f"{what}: {exc}", mark_of(node, scope.file), hint) from None

    # ---- nodes

    def node(self, node: yaml.Node, scope: _Scope, default_name: str | None = None) -> NodeSpec:
        """The resolved node written at `node`; `default_name` if the file names none."""
        file = scope.file
        mark = mark_of(node, file)
        if not isinstance(node, yaml.MappingNode):
            raise self.error(
                f"a node must be a mapping with one kind key, got {describe(node)}",
                mark,
                "valid kinds: " + ", ".join(KINDS),
            )
        items = self.items(node, file, "a node")
        kinds = [(key, key_node, value) for key, key_node, value in items if key in KINDS]
        if not kinds:
            if not items:
                raise self.error("empty node", mark, "valid kinds: " + ", ".join(KINDS))
            unknown = [(key, key_node) for key, key_node, _ in items if key not in _NODE_KEYS]
            if not unknown:
                keys = ", ".join(f"'{key}'" for key, _, _ in items)
                raise self.error(
                    f"the node has no kind key, only {keys}",
                    mark,
                    "valid kinds: " + ", ".join(KINDS),
                )
            key, key_node = unknown[0]
            raise self.error(
                f"unknown node kind '{key}'", mark_of(key_node, file), did_you_mean(key, KINDS)
            )
        if len(kinds) > 1:
            names = ", ".join(f"'{key}'" for key, _, _ in kinds)
            raise self.error(
                f"a node has exactly one kind, this one has {names}",
                mark_of(kinds[1][1], file),
                "put them in separate nodes, e.g. as children of a sequence",
            )
        kind, kind_node, body = kinds[0]
        outer = {kind, "with", "name"} if kind in LEAVES else {kind}
        for key, key_node, _ in items:
            if key not in outer:
                self.unknown_outer_key(kind, key, mark_of(key_node, file))
        kind_mark = mark_of(kind_node, file)
        if kind == "skill":
            return self.skill(items, body, scope, kind_mark, default_name)
        if kind == "subtree":
            return self.subtree(items, body, scope, kind_mark, default_name)
        return self.inner(kind, body, scope, kind_mark, default_name)

    def unknown_outer_key(self, kind: str, key: str, mark: Mark) -> None:
        if kind in LEAVES:
            hint = did_you_mean(key, (kind, "with", "name"))
        elif key in ("name", "children", "child", "cleanup", *_settings(kind)):
            hint = f"{kind}'s settings go in the mapping under '{kind}': {kind}: {{{key}: ...}}"
        else:
            hint = f"{_a(kind)} node has only the key '{kind}', with its settings under it"
        self.error(f"unknown key '{key}' beside '{kind}'", mark, hint)

    def name(self, items: list, scope: _Scope, default: str) -> str:
        for key, _, value_node in items:
            if key == "name":
                value, _ = self.value(value_node, scope)
                if not isinstance(value, str) or not value:
                    raise self.error(
                        f"a node's name must be a non-empty string, got {describe(value_node)}",
                        mark_of(value_node, scope.file),
                    )
                return value
        return default

    def skill(
        self, items: list, body: yaml.Node, scope: _Scope, mark: Mark, default_name: str | None
    ) -> NodeSpec:
        file = scope.file
        skill_name = self.text(body, file, "a skill's name")
        cls = skills.REGISTRY.get(skill_name)
        if cls is None:
            raise self.error(
                f"unknown skill '{skill_name}'",
                mark_of(body, file),
                did_you_mean(skill_name, skills.REGISTRY)
                + " (`moecare skills` lists them with their parameters)",
            )
        name = self.name(items, scope, default_name or skill_name)
        given: dict[str, Any] = {}
        failed = False
        with_node = next((value for key, _, value in items if key == "with"), None)
        with_items = self.with_items(with_node, file)
        for key, key_node, value_node in with_items:
            param = cls.PARAMS.get(key)
            if param is None:
                failed = True
                self.error(
                    f"skill '{skill_name}' has no parameter '{key}'",
                    mark_of(key_node, file),
                    did_you_mean(key, cls.PARAMS) if cls.PARAMS else "it takes no parameters",
                )
                continue
            try:
                given[key] = self.checked(value_node, scope, param, f"{skill_name}.{key}")
            except _Skip:
                failed = True
        named = {key for key, _, _ in with_items}
        missing = [key for key, param in cls.PARAMS.items() if param.required and key not in named]
        if missing:
            listing = ", ".join(f"{key} ({_describe_param(cls.PARAMS[key])})" for key in missing)
            raise self.error(
                f"skill '{skill_name}' needs parameter(s) {', '.join(missing)}",
                mark,
                f"give them under 'with': {listing}",
            )
        if failed:
            raise _Skip()
        params = {key: given.get(key, param.default) for key, param in cls.PARAMS.items()}
        return NodeSpec("skill", name, mark, params, [], skill_name, scope.origin)

    def with_items(self, node: yaml.Node | None, file: Path) -> list:
        if node is None or (isinstance(node, yaml.ScalarNode) and to_python(node) is None):
            return []
        return self.items(node, file, "'with'")

    def subtree(
        self, items: list, body: yaml.Node, scope: _Scope, mark: Mark, default_name: str | None
    ) -> NodeSpec:
        file = scope.file
        sub_name = self.text(body, file, "a subtree's name")
        declared = scope.doc.subtrees
        if sub_name not in declared:
            hint = (
                did_you_mean(sub_name, declared)
                if declared
                else f"declare it at the top of {file}: subtrees: {{{sub_name}: PATH}}"
            )
            raise self.error(f"unknown subtree '{sub_name}'", mark_of(body, file), hint)
        path = declared[sub_name][0]
        if path.resolve() in scope.stack:
            chain = " → ".join(p.name for p in (*scope.stack, path.resolve()))
            raise self.error(
                f"subtree cycle: {chain}",
                mark_of(body, file),
                "a subtree must not include itself, directly or through others",
            )
        name = self.name(items, scope, default_name or sub_name)
        doc = self.doc(path)
        if doc is None:
            raise _Skip()
        params = {
            key: _Bound(value, f"the default at {where}")
            for key, (value, where) in doc.parameters.items()
        }
        failed = False
        given: set[str] = set()
        with_node = next((value for key, _, value in items if key == "with"), None)
        for key, key_node, value_node in self.with_items(with_node, file):
            given.add(key)
            try:
                if key not in doc.parameters:
                    raise self.error(
                        f"subtree '{sub_name}' has no parameter '{key}'",
                        mark_of(key_node, file),
                        did_you_mean(key, doc.parameters)
                        if doc.parameters
                        else f"{path} declares no parameters",
                    )
                value, note = self.value(value_node, scope)
                default = doc.parameters[key][0]
                problem = _type_problem(default, value)
                value_mark = mark_of(value_node, file)
                if problem:
                    hint = f"the default in {path} is {default!r}" + (f"; {note}" if note else "")
                    raise self.error(f"{sub_name}.{key}: {problem}", value_mark, hint)
                source = f"'with' at {value_mark}" + (f" ({note})" if note else "")
                params[key] = _Bound(_coerce(default, value), source)
            except _Skip:
                failed = True
        missing = [
            key for key, (value, _) in doc.parameters.items() if value is None and key not in given
        ]
        if missing:
            raise self.error(
                f"subtree '{sub_name}' needs parameter(s) {', '.join(missing)}",
                mark,
                "give them under 'with'",
            )
        if failed:
            raise _Skip()
        origin = f"{scope.origin}/{sub_name}" if scope.origin else f"subtree {sub_name}"
        inner = _Scope(doc, params, origin, (*scope.stack, path.resolve()))
        root = self.root(inner, name)
        if root is None:
            raise _Skip()
        if any(key == "name" for key, _, _ in items):
            root.name = name
        return root

    def inner(
        self, kind: str, body: yaml.Node, scope: _Scope, mark: Mark, default_name: str | None
    ) -> NodeSpec:
        """A composite, decorator or ensure node; `body` is the mapping under the kind key."""
        file = scope.file
        structure = _structure(kind)
        if isinstance(body, yaml.ScalarNode) and to_python(body) is None:
            needs = " and ".join(_example(key) for key in structure)
            raise self.error(f"the {kind} is empty", mark, f"{_a(kind)} needs {needs}")
        if isinstance(body, yaml.SequenceNode):
            raise self.error(
                f"the settings of {_a(kind)} must be a mapping, got a list",
                mark_of(body, file),
                f"write {kind}: {{{_example(structure[0])}}}",
            )
        items = self.items(body, file, f"a {kind}")
        params, failed = self.settings(kind, items, scope, mark)
        try:
            name = self.name(items, scope, default_name or kind)
        except _Skip:
            failed, name = True, kind
        children: list[NodeSpec] = []
        by_key = {key: value for key, _, value in items}
        for key in structure:
            if key not in by_key:
                failed = True
                self.error(f"the {kind} has no '{key}'", mark, f"{_a(kind)} needs {_example(key)}")
                continue
            try:
                for child in self.child_nodes(kind, key, by_key[key], file):
                    try:
                        children.append(self.node(child, scope))
                    except _Skip:
                        failed = True
            except _Skip:
                failed = True
        if failed:
            raise _Skip()
        return NodeSpec(kind, name, mark, params, children, None, scope.origin)

    def settings(
        self, kind: str, items: list, scope: _Scope, mark: Mark
    ) -> tuple[dict[str, Any], bool]:
        """A composite's or decorator's settings, defaults filled in, and whether any failed."""
        file = scope.file
        settings = _settings(kind)
        allowed = ("name", *_structure(kind), *settings)
        params: dict[str, Any] = {}
        failed = False
        for key, key_node, value_node in items:
            try:
                if key in settings:
                    params[key] = self.checked(value_node, scope, settings[key], f"{kind}.{key}")
                    if kind == "repeat" and params[key] == 0:
                        raise self.error(
                            "repeat.times: 0 repeats nothing",
                            mark_of(value_node, file),
                            "valid: an integer >= 1, or -1 for forever",
                        )
                elif key not in allowed:
                    hint = did_you_mean(key, allowed)
                    if key == "children" and kind not in COMPOSITES:
                        hint = f"{_a(kind)} has one 'child'; wrap several in a sequence"
                    elif key == "child" and kind in COMPOSITES:
                        hint = f"{_a(kind)} has 'children: [...]'"
                    raise self.error(
                        f"unknown key '{key}' in {_a(kind)}", mark_of(key_node, file), hint
                    )
            except _Skip:
                failed = True
        given = {key for key, _, _ in items}
        for key, param in settings.items():
            if key in given:
                continue
            if param.required:
                failed = True
                self.error(f"the {kind} needs '{key}'", mark, f"{key}: {_describe_param(param)}")
            else:
                params[key] = param.default
        return params, failed

    def child_nodes(self, kind: str, key: str, node: yaml.Node, file: Path) -> list[yaml.Node]:
        """The node(s) under `children` (a non-empty list) or `child`/`cleanup` (one node)."""
        if key == "children":
            try:
                nodes = sequence_items(node, file, f"the {kind}'s children")
            except InputError as exc:
                self.add(exc)
                raise _Skip() from None
            if not nodes:
                raise self.error(
                    f"the {kind} has no children", mark_of(node, file), "give at least one node"
                )
            return nodes
        if isinstance(node, yaml.SequenceNode):
            raise self.error(
                f"'{key}' of {_a(kind)} is one node, got a list",
                mark_of(node, file),
                "wrap several nodes in a sequence",
            )
        return [node]


def _example(key: str) -> str:
    """How a child-holding key is written: 'children: [...]', 'child: <node>'."""
    return "children: [...]" if key == "children" else f"{key}: <node>"


def _structure(kind: str) -> tuple[str, ...]:
    """The keys that hold a kind's child nodes."""
    if kind in COMPOSITES:
        return ("children",)
    return ("child", "cleanup") if kind == "ensure" else ("child",)


def _settings(kind: str) -> dict[str, Param]:
    return COMPOSITES.get(kind) or DECORATORS.get(kind) or {}


def _a(kind: str) -> str:
    """'a sequence', 'an ensure'."""
    return ("an " if kind[0] in "aeiou" else "a ") + kind


def _describe_param(param: Param) -> str:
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


def _type_problem(default: Any, value: Any) -> str | None:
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


def _coerce(default: Any, value: Any) -> Any:
    """A checked override in the default's type (an int where the default is a float)."""
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value
