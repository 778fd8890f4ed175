"""Trees as BehaviorTree.CPP v4 XML, both ways, so that Groot2 can open and edit them.

Writing (`export_btcpp`) turns a tree file and its subtrees into one XML document::

    <root BTCPP_format="4" main_tree_to_execute="haircare">
      <BehaviorTree ID="haircare"> ... <SubTree ID="probe_cycle" force_limit_n="{force_limit_n}"/>
      <BehaviorTree ID="probe_cycle"> ... <press speed_mps="{press_speed_mps}"/>
      <TreeNodesModel> every skill and its ports; every tree's parameters as SubTree ports

Reading (`xml_document`) turns each `<BehaviorTree>` back into the YAML nodes of a tree file,
marked with the XML's lines and columns, so that an XML tree goes through the same
validation as a YAML one and its errors name the XML file, line and column.

The mapping (tree language → BT.CPP v4):

- `$param` → `{param}`: a tree's parameters are its blackboard entries (a literal `$x` is
  written `$x`); `parameters` → the tree's `<SubTree ID>` ports in `<TreeNodesModel>`, with
  their defaults;
- `subtree: S` with `with` → `<SubTree ID="S">` with port remapping (`_autoremap` is read);
- `sequence` → `Sequence` (`memory: false`: `ReactiveSequence`); `selector` → `Fallback`
  (`ReactiveFallback`); `parallel` → `Parallel` with `success_count` 1 (policy one) or -1
  (policy all) and `failure_count` 1;
- `retry` → `RetryUntilSuccessful num_attempts`; `repeat` → `Repeat num_cycles`; `invert`,
  `succeed`, `fail` → `Inverter`, `ForceSuccess`, `ForceFailure`;
- `timeout` → `RigTimeout seconds` (rig time, unlike BT.CPP's wall-clock `Timeout`),
  `ensure` → `Ensure`, `running_is_*` → `RunningIsFailure`/`RunningIsSuccess`: declared in
  `<TreeNodesModel>` as custom nodes;
- `skill: NAME` with `with` → `<NAME port="value"/>`, modelled as an Action (a Condition
  where its docstring starts so); lists → `a;b;c`, as BT.CPP writes vectors;
- `description`, `config` → attributes of the `<BehaviorTree>`.

The XML is read with expat (the standard library's parser), which gives every element's line
and column; each attribute's column is found in the start tag's text.
"""

from __future__ import annotations

import os
import re
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import yaml

import skills
from moecare_tasks.errors import InputError, Mark, did_you_mean
from moecare_tasks.yaml_source import compose_text, load_node, to_python
from skills.base import REQUIRED, Param

FRAGMENT = "#"
"""A subtree of an XML file is addressed as FILE.xml#ID."""

CONTROLS = {"Sequence", "ReactiveSequence", "Fallback", "ReactiveFallback", "Parallel", "Ensure"}
DECORATORS = {
    "RetryUntilSuccessful": ("retry", "num_attempts", "times"),
    "Repeat": ("repeat", "num_cycles", "times"),
    "RigTimeout": ("timeout", "seconds", "seconds"),
    "Inverter": ("invert", None, None),
    "ForceSuccess": ("succeed", None, None),
    "ForceFailure": ("fail", None, None),
    "RunningIsFailure": ("running_is_failure", None, None),
    "RunningIsSuccess": ("running_is_success", None, None),
}
"""BT.CPP decorator → (tree-language kind, its BT.CPP port, our setting)."""
CUSTOM_MODELS = {
    "Ensure": ("Control", {}, "runs its first child, then always its second (the cleanup)"),
    "RigTimeout": (
        "Decorator",
        {"seconds": ("double", "fails, stopping the child, after this much rig time, s")},
        "a timeout on the rig's clock (simulated rigs run faster or slower than real time)",
    ),
    "RunningIsFailure": ("Decorator", {}, "fails while the child is running"),
    "RunningIsSuccess": ("Decorator", {}, "succeeds while the child is running"),
}
"""Nodes that are not BT.CPP built-ins: (category, ports, description)."""
_BTCPP_TYPES = {float: "double", int: "int", bool: "bool", str: "std::string"}
_REFERENCE = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")


# ---- addressing ---------------------------------------------------------------------------


def split_source(path: Path) -> tuple[Path, str | None] | None:
    """(XML file, tree ID or None for the main tree) when `path` names an XML tree, else None."""
    text = str(path)
    file, _, tree_id = text.partition(FRAGMENT)
    if not file.lower().endswith(".xml"):
        return None
    return Path(file), tree_id or None


def tree_source_exists(path: Path) -> bool:
    """Whether `path` is a tree file, or FILE.xml#ID names a tree in an XML file."""
    source = split_source(path)
    if source is None or source[1] is None:
        return path.is_file()
    file, tree_id = source
    if not file.is_file():
        return False
    try:
        return tree_id in _read(file).trees
    except InputError:
        return True  # the file exists; loading it reports what is wrong


# ---- reading ------------------------------------------------------------------------------


@dataclass
class _Element:
    tag: str
    attrib: dict[str, str]
    mark: yaml.Mark
    attribute_marks: dict[str, yaml.Mark]
    children: list[_Element] = field(default_factory=list)


@dataclass
class _Document:
    file: Path
    main: str | None
    trees: dict[str, _Element]
    ports: dict[str, list[_Element]]
    """The `<SubTree ID>` port models of `<TreeNodesModel>`, by tree ID."""
    mark: yaml.Mark


_CACHE: dict[tuple[Path, int], _Document] = {}


def _read(file: Path) -> _Document:
    key = (file.resolve(), file.stat().st_mtime_ns)
    if key not in _CACHE:
        _CACHE[key] = _parse(file)
    return _CACHE[key]


def _parse(file: Path) -> _Document:
    data = file.read_bytes()
    line_starts = [0] + [m.end() for m in re.finditer(rb"\n", data)]
    parser = xml.parsers.expat.ParserCreate()
    stack: list[_Element] = []
    top: list[_Element] = []

    def mark_at(offset: int) -> yaml.Mark:
        line = _bisect(line_starts, offset)
        return yaml.Mark(str(file), offset, line, offset - line_starts[line], None, None)

    def start(tag: str, attrib: dict[str, str]) -> None:
        offset = parser.CurrentByteIndex
        element = _Element(tag, attrib, mark_at(offset), {})
        head = _start_tag(data, offset)
        for name in attrib:
            found = re.search(rb"[\s]" + re.escape(name.encode()) + rb"\s*=", head)
            element.attribute_marks[name] = (
                mark_at(offset + found.start() + 1) if found else (element.mark)
            )
        (stack[-1].children if stack else top).append(element)
        stack.append(element)

    parser.StartElementHandler = start
    parser.EndElementHandler = lambda tag: stack.pop()
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as exc:
        where = Mark(str(file), exc.lineno, exc.offset + 1)
        message = xml.parsers.expat.ErrorString(exc.code)
        raise InputError(f"invalid XML: {message}", where) from None
    root = top[0]
    where = Mark(str(file), root.mark.line + 1, root.mark.column + 1)
    if root.tag != "root":
        raise InputError(
            f"a BT.CPP file's top element is <root>, got <{root.tag}>",
            where,
            'write <root BTCPP_format="4" main_tree_to_execute="NAME">',
        )
    if root.attrib.get("BTCPP_format", "4") != "4":
        raise InputError(
            f"BTCPP_format {root.attrib['BTCPP_format']} is not supported", where, "use format 4"
        )
    trees: dict[str, _Element] = {}
    ports: dict[str, list[_Element]] = {}
    for child in root.children:
        if child.tag == "BehaviorTree":
            trees[child.attrib.get("ID", "")] = child
        elif child.tag == "TreeNodesModel":
            for model in child.children:
                if model.tag == "SubTree":
                    ports[model.attrib.get("ID", "")] = model.children
    main = root.attrib.get("main_tree_to_execute") or (
        next(iter(trees)) if len(trees) == 1 else None
    )
    return _Document(file, main, trees, ports, root.mark)


def _bisect(starts: list[int], offset: int) -> int:
    lo, hi = 0, len(starts) - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if starts[mid] <= offset:
            lo = mid
        else:
            hi = mid - 1
    return lo


def _start_tag(data: bytes, offset: int) -> bytes:
    """The start tag's bytes from `offset` ('<') to its '>' (quotes respected)."""
    quote = None
    for i in range(offset, len(data)):
        c = data[i : i + 1]
        if quote:
            quote = None if c == quote else quote
        elif c in (b'"', b"'"):
            quote = c
        elif c == b">":
            return data[offset : i + 1]
    return data[offset:]


def xml_document(path: Path) -> yaml.Node:
    """The tree named by `path` (FILE.xml: the main tree; FILE.xml#ID: a subtree) as the YAML
    nodes of a tree file, marked with the XML's positions.

    Raises:
        InputError: the XML is invalid, or the tree is not in it.
    """
    file, tree_id = split_source(path)
    try:
        document = _read(file)
    except FileNotFoundError:
        raise InputError(f"file not found: {file}") from None
    where = Mark(str(file), document.mark.line + 1, document.mark.column + 1)
    tree_id = tree_id or document.main
    if tree_id is None:
        raise InputError(
            "the file has several <BehaviorTree>s and no main_tree_to_execute",
            where,
            "valid: " + ", ".join(document.trees),
        )
    if tree_id not in document.trees:
        raise InputError(
            f'no <BehaviorTree ID="{tree_id}"> in the file',
            where,
            did_you_mean(tree_id, document.trees) if document.trees else "add one",
        )
    return _Converter(document).tree(tree_id)


class _Converter:
    def __init__(self, document: _Document):
        self.document = document
        self.subtrees: dict[str, yaml.Mark] = {}

    def tree(self, tree_id: str) -> yaml.Node:
        element = self.document.trees[tree_id]
        items: list[tuple[str, yaml.Node]] = [
            ("tree", _scalar(tree_id, element.mark, str_tag=True))
        ]
        for key in ("description", "config"):
            if key in element.attrib:
                value = element.attrib[key]
                items.append((key, _scalar(value, element.attribute_marks[key], str_tag=True)))
        params = [
            (port.attrib.get("name", ""), self.default(port))
            for port in self.document.ports.get(tree_id, [])
            if port.tag.endswith("_port")
        ]
        if params:
            items.append(("parameters", _mapping(params, element.mark)))
        if len(element.children) != 1:
            raise InputError(
                f'<BehaviorTree ID="{tree_id}"> must have exactly one root node, '
                f"got {len(element.children)}",
                _mark(element.mark),
            )
        root = self.node(element.children[0])
        if self.subtrees:
            declared = [
                (name, _scalar(f"{self.document.file.name}{FRAGMENT}{name}", mark, str_tag=True))
                for name, mark in self.subtrees.items()
            ]
            items.append(("subtrees", _mapping(declared, element.mark)))
        items.append(("root", root))
        return _mapping(items, element.mark)

    def default(self, port: _Element) -> yaml.Node:
        if "default" not in port.attrib:
            return _scalar("", port.mark, null=True)
        return _value(port.attrib["default"], port.attribute_marks["default"])

    def node(self, element: _Element) -> yaml.Node:
        tag, attrib = element.tag, dict(element.attrib)
        settings: list[tuple[str, yaml.Node]] = []
        if "name" in attrib:
            settings.append(("name", _value(attrib.pop("name"), element.attribute_marks["name"])))
        if tag in ("Action", "Condition"):
            tag = attrib.pop("ID", tag)
        if tag == "SubTree":
            return self.subtree(element, attrib, settings)
        if tag in CONTROLS:
            return self.control(element, tag, attrib, settings)
        if tag in DECORATORS:
            kind, port, setting = DECORATORS[tag]
            for key, text in attrib.items():
                name = setting if key == port else key
                settings.append((name, _value(text, element.attribute_marks[key])))
            settings.append(("child", self.only_child(element)))
            return _mapping([(kind, _mapping(settings, element.mark))], element.mark)
        if element.children:
            raise InputError(f"<{tag}> is a skill and has no children", _mark(element.mark))
        with_items = [
            (key, _value(text, element.attribute_marks[key], self.param(tag, key)))
            for key, text in attrib.items()
        ]
        items = [("skill", _scalar(tag, element.mark, str_tag=True)), *settings]
        if with_items:
            items.append(("with", _mapping(with_items, element.mark)))
        return _mapping(items, element.mark)

    def param(self, skill: str, key: str) -> Param | None:
        cls = skills.REGISTRY.get(skill)
        return cls.PARAMS.get(key) if cls else None

    def only_child(self, element: _Element) -> yaml.Node:
        if len(element.children) != 1:
            raise InputError(
                f"<{element.tag}> has one child, got {len(element.children)}",
                _mark(element.mark),
                "wrap several nodes in a <Sequence>",
            )
        return self.node(element.children[0])

    def control(
        self, element: _Element, tag: str, attrib: dict[str, str], settings: list
    ) -> yaml.Node:
        marks = element.attribute_marks
        children = [self.node(child) for child in element.children]
        if tag == "Ensure":
            if len(children) != 2:
                raise InputError(
                    f"<Ensure> has two children (the child and its cleanup), got {len(children)}",
                    _mark(element.mark),
                )
            settings += [("child", children[0]), ("cleanup", children[1])]
            return _mapping([("ensure", _mapping(settings, element.mark))], element.mark)
        if tag == "Parallel":
            kind = "parallel"
            success = attrib.pop("success_count", "-1").strip()
            failure = attrib.pop("failure_count", "1").strip()
            policies = {"1": "one", "-1": "all"}
            if success not in policies or failure != "1":
                raise InputError(
                    f'<Parallel success_count="{success}" failure_count="{failure}"> has no '
                    "equivalent here",
                    _mark(element.mark),
                    "valid: success_count 1 (policy one) or -1 (policy all), failure_count 1",
                )
            settings.append(("policy", _scalar(policies[success], element.mark, str_tag=True)))
        else:
            kind = "sequence" if "Sequence" in tag else "selector"
            memory = "false" if tag.startswith("Reactive") else "true"
            settings.append(("memory", _scalar(memory, element.mark)))
        for key, text in attrib.items():
            settings.append((key, _value(text, marks[key])))
        settings.append(
            (
                "children",
                yaml.SequenceNode("tag:yaml.org,2002:seq", children, element.mark, element.mark),
            )
        )
        return _mapping([(kind, _mapping(settings, element.mark))], element.mark)

    def subtree(self, element: _Element, attrib: dict[str, str], settings: list) -> yaml.Node:
        marks = element.attribute_marks
        tree_id = attrib.pop("ID", "")
        self.subtrees.setdefault(tree_id, marks.get("ID", element.mark))
        with_items = []
        if attrib.pop("_autoremap", "false").lower() == "true":
            ports = self.document.ports.get(tree_id, [])
            remapped = {p.attrib.get("name", "") for p in ports} - set(attrib)
            with_items += [
                (name, _scalar(f"${name}", element.mark, str_tag=True)) for name in sorted(remapped)
            ]
        with_items += [(key, _value(text, marks[key])) for key, text in attrib.items()]
        items = [
            ("subtree", _scalar(tree_id, marks.get("ID", element.mark), str_tag=True)),
            *settings,
        ]
        if with_items:
            items.append(("with", _mapping(with_items, element.mark)))
        return _mapping(items, element.mark)


def _mark(mark: yaml.Mark) -> Mark:
    return Mark(mark.name, mark.line + 1, mark.column + 1)


def _mapping(items: list[tuple[str, yaml.Node]], mark: yaml.Mark) -> yaml.MappingNode:
    # A key stands where its value does (an attribute's name, or its element).
    pairs = [(_scalar(key, value.start_mark, str_tag=True), value) for key, value in items]
    return yaml.MappingNode("tag:yaml.org,2002:map", pairs, mark, mark)


def _scalar(text: str, mark: yaml.Mark, str_tag: bool = False, null: bool = False) -> yaml.Node:
    if null:
        return yaml.ScalarNode("tag:yaml.org,2002:null", "", mark, mark)
    if str_tag:
        return yaml.ScalarNode("tag:yaml.org,2002:str", text, mark, mark)
    try:
        node = compose_text(text, mark.name)  # typed as YAML would type it
    except InputError:
        node = None
    if not isinstance(node, yaml.ScalarNode):
        return yaml.ScalarNode("tag:yaml.org,2002:str", text, mark, mark)
    return yaml.ScalarNode(node.tag, node.value, mark, mark)


def _value(text: str, mark: yaml.Mark, param: Param | None = None) -> yaml.Node:
    """An attribute's value: `{x}` a parameter reference, `a;b` a list, else a scalar."""
    reference = _REFERENCE.fullmatch(text.strip())
    if reference:
        return _scalar(f"${reference.group(1)}", mark, str_tag=True)
    if ";" in text or (param is not None and param.type is list):
        items = [_scalar(part.strip(), mark) for part in text.split(";") if part.strip()]
        return yaml.SequenceNode("tag:yaml.org,2002:seq", items, mark, mark)
    if text.startswith("$"):
        return _scalar("$" + text, mark, str_tag=True)  # a literal $ in the tree language
    if param is not None and param.type is str:
        return _scalar(text, mark, str_tag=True)
    return _scalar(text, mark)


# ---- writing ------------------------------------------------------------------------------


def export_btcpp(path: Path, out_dir: Path | None = None) -> str:
    """The BT.CPP v4 XML of the tree file `path` and its subtrees (validate it first).

    Args:
        path: the tree file (YAML).
        out_dir: where the XML will be written; the tree's `config` path is made relative to
            it (default: the current directory).

    Raises:
        InputError: two subtrees share a name but not a file, or a setting given by a
            parameter has no BT.CPP form (a sequence's `memory`, a parallel's `policy`).
    """
    writer = _Writer(Path(out_dir) if out_dir else Path.cwd())
    main = writer.add_tree(Path(path), None)
    lines = [f'<root BTCPP_format="4" main_tree_to_execute={quoteattr(main)}>']
    for tree_lines in writer.trees.values():
        lines += tree_lines
    lines += writer.models()
    lines.append("</root>")
    return "\n".join(lines) + "\n"


class _Writer:
    def __init__(self, out_dir: Path):
        self.out_dir = out_dir
        self.trees: dict[str, list[str]] = {}
        self.files: dict[str, Path] = {}
        self.parameters: dict[str, dict[str, Any]] = {}

    def add_tree(self, path: Path, tree_id: str | None) -> str:
        document = to_python(load_node(path))
        tree_id = tree_id or str(document.get("tree", path.stem))
        if tree_id in self.files:
            if self.files[tree_id].resolve() != path.resolve():
                raise InputError(
                    f"two trees are called '{tree_id}' ({self.files[tree_id]} and {path}); "
                    "BT.CPP needs one ID per tree",
                    hint="rename one of the subtrees where it is declared",
                )
            return tree_id
        self.files[tree_id] = path
        self.trees[tree_id] = []  # keeps the main tree first
        self.parameters[tree_id] = dict(document.get("parameters") or {})
        for name, relative in (document.get("subtrees") or {}).items():
            self.add_tree(Path(os.path.normpath(path.parent / relative)), name)
        attributes = f"ID={quoteattr(tree_id)}"
        if document.get("description"):
            attributes += f" description={quoteattr(str(document['description']))}"
        if document.get("config"):
            config = Path(os.path.normpath(path.parent / document["config"]))
            relative = os.path.relpath(config.resolve(), self.out_dir.resolve())
            attributes += f" config={quoteattr(relative)}"
        lines = [f"  <BehaviorTree {attributes}>"]
        lines += self.node(document["root"], 2, path)
        lines.append("  </BehaviorTree>")
        self.trees[tree_id] = lines
        return tree_id

    def node(self, node: dict[str, Any], depth: int, path: Path) -> list[str]:
        pad = "  " * depth
        if "skill" in node or "subtree" in node:
            leaf = "skill" if "skill" in node else "subtree"
            tag = node[leaf] if leaf == "skill" else "SubTree"
            attributes = [] if leaf == "skill" else [("ID", node[leaf])]
            if "name" in node:
                attributes.append(("name", node["name"]))
            attributes += list((node.get("with") or {}).items())
            return [f"{pad}<{tag}{_attributes(attributes)}/>"]
        ((kind, body),) = node.items()
        body = dict(body or {})
        attributes = [("name", body.pop("name"))] if "name" in body else []
        children = body.pop("children", None) or []
        if "child" in body:
            children = [body.pop("child")] + ([body.pop("cleanup")] if "cleanup" in body else [])
        if kind in ("sequence", "selector"):
            memory = body.pop("memory", True)
            if not isinstance(memory, bool):
                raise InputError(
                    f"{path}: a {kind}'s memory given by a parameter ({memory}) has no BT.CPP form",
                    hint="write true or false",
                )
            base = "Sequence" if kind == "sequence" else "Fallback"
            tag = base if memory else f"Reactive{base}"
        elif kind == "parallel":
            policy = body.pop("policy")
            if policy not in ("one", "all"):
                raise InputError(
                    f"{path}: a parallel's policy given by a parameter ({policy}) has no BT.CPP "
                    "form",
                    hint="write one or all",
                )
            tag = "Parallel"
            attributes += [("success_count", 1 if policy == "one" else -1), ("failure_count", 1)]
        elif kind == "ensure":
            tag = "Ensure"
        else:
            tag, port, setting = next(
                (tag, port, setting)
                for tag, (ours, port, setting) in DECORATORS.items()
                if ours == kind
            )
            if setting in body:
                attributes.append((port, body.pop(setting)))
        attributes += list(body.items())
        lines = [f"{pad}<{tag}{_attributes(attributes)}>"]
        for child in children:
            lines += self.node(child, depth + 1, path)
        lines.append(f"{pad}</{tag}>")
        return lines

    def models(self) -> list[str]:
        lines = ["  <TreeNodesModel>"]
        for name, cls in sorted(skills.REGISTRY.items()):
            doc = " ".join((cls.__doc__ or "").split())
            category = "Condition" if doc.startswith("Condition:") else "Action"
            ports = [_port(key, param) for key, param in cls.PARAMS.items()]
            lines += _model(category, name, doc, ports)
        for tag, (category, ports, doc) in CUSTOM_MODELS.items():
            lines += _model(
                category,
                tag,
                doc,
                [
                    f"<input_port name={quoteattr(key)} type={quoteattr(kind)}>"
                    f"{_text(text)}</input_port>"
                    for key, (kind, text) in ports.items()
                ],
            )
        for tree_id, parameters in self.parameters.items():
            lines.append(f"    <SubTree ID={quoteattr(tree_id)}>")
            for key, value in parameters.items():
                default = "" if value is None else f" default={quoteattr(_text_of(value))}"
                kind = _BTCPP_TYPES.get(type(value), "std::vector<double>")
                if value is None:
                    kind = "std::string"
                lines.append(
                    f"      <input_port name={quoteattr(key)} type={quoteattr(kind)}{default}/>"
                )
            lines.append("    </SubTree>")
        lines.append("  </TreeNodesModel>")
        return lines


def _model(category: str, node_id: str, doc: str, ports: list[str]) -> list[str]:
    """A node's model, its description in a comment before it (BT.CPP models have no
    description of a node, only of its ports)."""
    comment = f"    <!-- {node_id}: {doc.replace('--', '- -')} -->"
    if not ports:
        return [comment, f"    <{category} ID={quoteattr(node_id)}/>"]
    body = [f"      {port}" for port in ports]
    return [comment, f"    <{category} ID={quoteattr(node_id)}>", *body, f"    </{category}>"]


def _port(key: str, param: Param) -> str:
    kind = _BTCPP_TYPES.get(param.type, "std::vector<double>")
    default = "" if param.default is REQUIRED else f" default={quoteattr(_text_of(param.default))}"
    details = [param.doc] if param.doc else []
    if param.unit:
        details.append(f"unit {param.unit}")
    if param.describe_range():
        details.append(f"range {param.describe_range()}")
    return (
        f"<input_port name={quoteattr(key)} type={quoteattr(kind)}{default}>"
        f"{_text('; '.join(details))}</input_port>"
    )


def _attributes(pairs: list[tuple[str, Any]]) -> str:
    return "".join(f" {key}={quoteattr(_text_of(value))}" for key, value in pairs)


def _text(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def _text_of(value: Any) -> str:
    """A YAML value as BT.CPP attribute text: `$x` → `{x}`, `$$x` → `$x`, lists `a;b`."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return _float_text(value)
    if isinstance(value, list):
        return ";".join(_text_of(item) for item in value)
    text = str(value)
    if text.startswith("$$"):
        return text[1:]
    if text.startswith("$"):
        return "{" + text[1:] + "}"
    return text


def _float_text(value: float) -> str:
    """Shortest text that YAML reads back as this float ('1.0e-06', not '1e-06')."""
    text = repr(value)
    mantissa, e, exponent = text.partition("e")
    if e:
        if "." not in mantissa:
            mantissa += ".0"
        if exponent[0] not in "+-":
            exponent = "+" + exponent
        return f"{mantissa}e{exponent}"
    return text
