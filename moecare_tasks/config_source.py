"""Config files that extend a base: `extends: sim.yaml` (relative to the file) at the top.

The base is loaded first (it may extend another), then the file's keys are merged into it
deeply: mappings merge key by key, any other value replaces the base's. Every node keeps
the file it was written in, so an error in the merged config names the right file and line.
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml

from moecare_tasks.errors import InputError
from moecare_tasks.yaml_source import load_node, mapping_items, mark_of

EXTENDS = "extends"


def load_config_node(path: str | Path) -> yaml.Node:
    """The config in `path` as one mapping node, its bases merged in.

    Raises:
        InputError: a file is missing or invalid, a base is missing, or bases form a cycle
            (each at the file and line that names it).
    """
    return _load(Path(path), ())


def _load(path: Path, chain: tuple[Path, ...]) -> yaml.Node:
    node = load_node(path)
    _name_marks(node, str(path))
    if not isinstance(node, yaml.MappingNode):
        return node
    items = mapping_items(node, path, "the config")
    extends = next(((k, v) for key, k, v in items if key == EXTENDS), None)
    if extends is None:
        return node
    key_node, value_node = extends
    base = _base_path(path, value_node)
    here = [p.resolve() for p in (*chain, path)]
    if base.resolve() in here:
        loop = " -> ".join(p.name for p in (*chain, path, base))
        raise InputError(
            f"'extends' makes a cycle: {loop}",
            mark_of(value_node, path),
            "a config may extend a base, never itself or one that extends it",
        )
    if not base.is_file():
        raise InputError(
            f"'extends': base config not found: {base}",
            mark_of(value_node, path),
            "give a path relative to this file, e.g. extends: sim.yaml",
        )
    own = yaml.MappingNode(
        node.tag, [(k, v) for k, v in node.value if k is not key_node], node.start_mark
    )
    return merge(_load(base, (*chain, path)), own, path)


def _base_path(path: Path, value_node: yaml.Node) -> Path:
    value = value_node.value if isinstance(value_node, yaml.ScalarNode) else None
    if not isinstance(value, str) or not value.strip() or value_node.tag != "tag:yaml.org,2002:str":
        raise InputError("'extends' must be the path of a config file", mark_of(value_node, path))
    return Path(os.path.normpath(path.parent / value))


def merge(base: yaml.Node, top: yaml.Node, file: str | Path) -> yaml.Node:
    """`top` merged into `base`: mappings key by key (recursively), other values replaced."""
    if not (isinstance(base, yaml.MappingNode) and isinstance(top, yaml.MappingNode)):
        return top
    mapping_items(top, file, "a mapping")  # duplicate keys are reported in their own file
    merged = list(base.value)
    index = {k.value: i for i, (k, _) in enumerate(merged)}
    for key_node, value_node in top.value:
        i = index.get(key_node.value)
        if i is None:
            index[key_node.value] = len(merged)
            merged.append((key_node, value_node))
        else:
            merged[i] = (key_node, merge(merged[i][1], value_node, file))
    return yaml.MappingNode(top.tag, merged, top.start_mark, top.end_mark)


def _name_marks(node: yaml.Node, name: str) -> None:
    """Make every mark under `node` name the file `name` (kept through merging)."""
    node.start_mark.name = name
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            _name_marks(key_node, name)
            _name_marks(value_node, name)
    elif isinstance(node, yaml.SequenceNode):
        for item in node.value:
            _name_marks(item, name)
