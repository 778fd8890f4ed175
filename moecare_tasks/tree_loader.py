"""Load a tree file: parse it (YAML or BT.CPP XML), resolve parameters and subtrees, validate
every node against the node tables and the skills' parameters, then check the whole tree.

Over 600 lines for a reason: `_Loader` is one walk over the document whose methods share
the error list and the parameter scopes; split, they would pass both around everywhere.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

import skills
from moecare_tasks.btcpp_reader import split_source, tree_source_exists, xml_document
from moecare_tasks.errors import InputError, InputErrors, Mark, did_you_mean
from moecare_tasks.skill_plugins import load_skill_plugins
from moecare_tasks.tree_checks import check_tree
from moecare_tasks.tree_spec import (
    COMPOSITES,
    DECORATORS,
    KINDS,
    LEAVES,
    TOP_KEYS,
    NodeSpec,
    TreeSpec,
    a_kind,
    child_example,
    child_keys,
    settings_of,
)
from moecare_tasks.tree_values import coerce, describe_param, type_problem
from moecare_tasks.yaml_source import (
    describe,
    load_node,
    load_text,
    mapping_items,
    mark_of,
    sequence_items,
    to_python,
)
from skills.base import Param

_NODE_KEYS = {"name", "with", "children", "child", "cleanup"} | {
    key for settings in (*COMPOSITES.values(), *DECORATORS.values()) for key in settings
}
_REFERENCE = re.compile(r"\$([A-Za-z_][A-Za-z0-9_]*)")
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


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
            problem = type_problem(default, value)
            if problem:
                self.error(f"{flag}: {problem}", None, f"the default is {default!r}")
                continue
            params[key] = _Bound(coerce(default, value), "--set")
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
            hint = f"valid: {describe_param(param)}" + (f"; {note}" if note else "")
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
        elif key in ("name", "children", "child", "cleanup", *settings_of(kind)):
            hint = f"{kind}'s settings go in the mapping under '{kind}': {kind}: {{{key}: ...}}"
        else:
            hint = f"{a_kind(kind)} node has only the key '{kind}', with its settings under it"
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
            listing = ", ".join(f"{key} ({describe_param(cls.PARAMS[key])})" for key in missing)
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
                problem = type_problem(default, value)
                value_mark = mark_of(value_node, file)
                if problem:
                    hint = f"the default in {path} is {default!r}" + (f"; {note}" if note else "")
                    raise self.error(f"{sub_name}.{key}: {problem}", value_mark, hint)
                source = f"'with' at {value_mark}" + (f" ({note})" if note else "")
                params[key] = _Bound(coerce(default, value), source)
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
        structure = child_keys(kind)
        if isinstance(body, yaml.ScalarNode) and to_python(body) is None:
            needs = " and ".join(child_example(key) for key in structure)
            raise self.error(f"the {kind} is empty", mark, f"{a_kind(kind)} needs {needs}")
        if isinstance(body, yaml.SequenceNode):
            raise self.error(
                f"the settings of {a_kind(kind)} must be a mapping, got a list",
                mark_of(body, file),
                f"write {kind}: {{{child_example(structure[0])}}}",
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
                self.error(
                    f"the {kind} has no '{key}'", mark, f"{a_kind(kind)} needs {child_example(key)}"
                )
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
        settings = settings_of(kind)
        allowed = ("name", *child_keys(kind), *settings)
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
                        hint = f"{a_kind(kind)} has one 'child'; wrap several in a sequence"
                    elif key == "child" and kind in COMPOSITES:
                        hint = f"{a_kind(kind)} has 'children: [...]'"
                    raise self.error(
                        f"unknown key '{key}' in {a_kind(kind)}", mark_of(key_node, file), hint
                    )
            except _Skip:
                failed = True
        given = {key for key, _, _ in items}
        for key, param in settings.items():
            if key in given:
                continue
            if param.required:
                failed = True
                self.error(f"the {kind} needs '{key}'", mark, f"{key}: {describe_param(param)}")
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
                f"'{key}' of {a_kind(kind)} is one node, got a list",
                mark_of(node, file),
                "wrap several nodes in a sequence",
            )
        return [node]
