"""Pictures of a validated tree: a unicode outline, graphviz source and a PNG.

Symbols follow py_trees' display: `{-}` sequence (`[-]` without memory), `{o}` selector
(`[o]` without memory), `/_/` parallel, `-^-` decorator, `-->` skill, plus `-!-` for
`ensure`. Nodes inlined from a subtree are marked with the subtree's name (text) or drawn
in a dashed cluster (dot).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Any

import pydot

from moecare_tasks.tree_language import COMPOSITES, DECORATORS, NodeSpec, TreeSpec

_DOT_STYLE: dict[str, tuple[str, str]] = {
    "sequence": ("box", "orange"),
    "selector": ("octagon", "cyan"),
    "parallel": ("parallelogram", "gold"),
    "ensure": ("house", "lightpink"),
    "skill": ("ellipse", "gray"),
}
"""(shape, fill colour) per kind, as py_trees draws them; decorators are ghostwhite ellipses."""


def render_text(spec: TreeSpec) -> str:
    """The tree as a unicode outline with box-drawing branches, one node per line."""
    lines = [f"{spec.name}  ({spec.file})"]
    if spec.parameters:
        lines.append(
            "parameters: " + " ".join(f"{k}={_show(v)}" for k, v in spec.parameters.items())
        )
    lines.append(_label(spec.root, parent_origin=""))
    _outline(spec.root, "", lines)
    return "\n".join(lines) + "\n"


def render_dot(spec: TreeSpec) -> str:
    """Graphviz source of the tree: shapes and colours per kind, subtrees as clusters."""
    graph = pydot.Dot(spec.name, graph_type="digraph", rankdir="TB", fontname="sans")
    graph.set_graph_defaults(ordering="out")
    graph.set_node_defaults(fontname="sans", fontsize="11")
    graph.set_edge_defaults(fontname="sans", fontsize="10")
    ids = iter(range(1_000_000))
    _dot_node(spec.root, graph, "", ids)
    return graph.to_string()


def render_png(spec: TreeSpec, path: Path) -> None:
    """Draw the tree into a PNG at `path` with graphviz's `dot`.

    Raises:
        RuntimeError: `dot` is not installed, or it failed.
    """
    dot = shutil.which("dot")
    if dot is None:
        raise RuntimeError(
            "drawing a PNG needs graphviz's `dot`, which is not installed: "
            "apt-get install graphviz (or use --format dot)"
        )
    done = subprocess.run(
        [dot, "-Tpng", "-o", str(path)],
        input=render_dot(spec),
        text=True,
        capture_output=True,
        check=False,
    )
    if done.returncode != 0:
        raise RuntimeError(f"dot failed (exit {done.returncode}): {done.stderr.strip()}")


def _outline(node: NodeSpec, prefix: str, lines: list[str]) -> None:
    for i, child in enumerate(node.children):
        last = i == len(node.children) - 1
        role = "cleanup: " if node.kind == "ensure" and i == 1 else ""
        lines.append(prefix + ("└── " if last else "├── ") + role + _label(child, node.origin))
        _outline(child, prefix + ("    " if last else "│   "), lines)


def _label(node: NodeSpec, parent_origin: str) -> str:
    text = f"{_symbol(node)} {node.name}"
    what = node.skill if node.kind == "skill" else node.kind
    if node.name != what:
        text += f" ({what})"
    details = _details(node)
    if details:
        text += "  " + details
    if node.origin and node.origin != parent_origin:
        text += f"  ⟨{node.origin}⟩"
    return text


def _symbol(node: NodeSpec) -> str:
    if node.kind in ("sequence", "selector"):
        mark = "-" if node.kind == "sequence" else "o"
        return f"{{{mark}}}" if node.params["memory"] else f"[{mark}]"
    if node.kind == "parallel":
        return "/_/"
    if node.kind == "ensure":
        return "-!-"
    if node.kind in DECORATORS:
        return "-^-"
    return "-->"


def _details(node: NodeSpec) -> str:
    """The settings worth showing: skill parameters, decorator arguments, parallel policy."""
    if node.kind in ("sequence", "selector"):
        return ""  # memory is in the symbol
    params = dict(node.params)
    if node.kind == "parallel" and params["policy"] == "one":
        params.pop("synchronise")
    return " ".join(f"{key}={_show(value)}" for key, value in params.items())


def _show(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, list):
        return "[" + ", ".join(_show(item) for item in value) + "]"
    return str(value)


def _dot_node(node: NodeSpec, graph: pydot.Graph, parent_origin: str, ids) -> str:
    """Add `node` and its subtree to `graph`; a new subtree origin opens a cluster."""
    node_id = f"n{next(ids)}"
    where = graph
    if node.origin and node.origin != parent_origin:
        where = pydot.Cluster(
            f"c{node_id}", label=node.origin, style="dashed", fontname="sans", fontsize="10"
        )
        graph.add_subgraph(where)
    shape, colour = _DOT_STYLE.get(node.kind, ("ellipse", "ghostwhite"))
    label = _symbol(node) + " " + node.name
    what = node.skill if node.kind == "skill" else node.kind
    if node.name != what:
        label += f"\\n({what})"
    if node.kind in COMPOSITES or node.kind in DECORATORS or node.kind == "skill":
        details = _details(node)
        if details:
            label += "\\n" + details.replace(" ", "\\n")
    where.add_node(pydot.Node(node_id, label=label, shape=shape, style="filled", fillcolor=colour))
    for i, child in enumerate(node.children):
        child_id = _dot_node(child, where, node.origin, ids)
        cleanup = node.kind == "ensure" and i == 1
        edge = pydot.Edge(
            node_id, child_id, **({"style": "dashed", "label": "cleanup"} if cleanup else {})
        )
        graph.add_edge(edge)
    return node_id
