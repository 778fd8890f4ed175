"""Reading BehaviorTree.CPP v4 XML trees as tree-language YAML nodes (`xml_document`), with
the XML's lines and columns as their marks; the mapping is in `btcpp_mapping`.

The XML is read with expat (the standard library's parser), which gives every element's line
and column; each attribute's column is found in the start tag's text.
"""

from __future__ import annotations

import re
import xml.parsers.expat
from dataclasses import dataclass, field
from pathlib import Path

import yaml

import skills
from moecare_tasks.btcpp_mapping import CONTROLS, DECORATORS, FRAGMENT, REFERENCE
from moecare_tasks.errors import InputError, Mark, did_you_mean
from moecare_tasks.yaml_source import compose_text
from skills.base import Param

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
    reference = REFERENCE.fullmatch(text.strip())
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
