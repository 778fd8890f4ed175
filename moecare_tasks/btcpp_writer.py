"""Writing a tree file and its subtrees as one BehaviorTree.CPP v4 XML document
(`export_btcpp`), for Groot2; the mapping is in `btcpp_mapping`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any
from xml.sax.saxutils import quoteattr

import skills
from moecare_tasks.btcpp_mapping import BTCPP_TYPES, CUSTOM_MODELS, DECORATORS
from moecare_tasks.errors import InputError
from moecare_tasks.yaml_source import load_node, to_python
from skills.base import REQUIRED, Param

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
                kind = BTCPP_TYPES.get(type(value), "std::vector<double>")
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
    kind = BTCPP_TYPES.get(param.type, "std::vector<double>")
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
