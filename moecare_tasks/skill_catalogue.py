"""The catalogue of registered skills: parameters (type, unit, default, range) and keys."""

from __future__ import annotations

import inspect
import textwrap
from typing import Any

import skills
from moecare_tasks.skill_plugins import load_skill_plugins, skill_source
from moecare_tasks.tree_language import COMPOSITES, DECORATORS, KIND_DOCS
from skills.base import REQUIRED, Param

NODE_NAME_NOTE = (
    "Every node also takes `name` (a composite or decorator under its kind key, a skill or "
    "subtree beside it); a tree file has `tree`, `description`, `parameters`, `subtrees`, "
    "`config` and `root` (see the README's 'Writing trees')."
)


def _params(declared: dict[str, Param]) -> list[dict[str, Any]]:
    return [
        {
            "name": key,
            "type": spec.describe_type(),
            "unit": spec.unit,
            "default": None if spec.default is REQUIRED else spec.default,
            "required": spec.required,
            "range": spec.describe_range(),
            "doc": spec.doc,
        }
        for key, spec in declared.items()
    ]


def node_kinds() -> list[dict[str, Any]]:
    """The tree language's node kinds (composites, decorators, ensure, leaves) and settings."""
    settings = {**COMPOSITES, **DECORATORS}
    return [
        {"kind": kind, "doc": doc, "settings": _params(settings.get(kind, {}))}
        for kind, doc in KIND_DOCS.items()
    ]


def skill_doc(cls: type) -> str:
    """A skill's whole docstring as one paragraph per blank-line-separated block."""
    paragraphs = (inspect.getdoc(cls) or "").split("\n\n")
    return "\n\n".join(" ".join(p.split()) for p in paragraphs if p.strip())


def catalogue() -> list[dict[str, Any]]:
    """Every registered skill (plugins' included) as a plain dict, sorted by name."""
    load_skill_plugins()
    entries = []
    for name, cls in sorted(skills.REGISTRY.items()):
        entries.append(
            {
                "name": name,
                "doc": skill_doc(cls),
                "parameters": _params(cls.PARAMS),
                "reads": dict(cls.READS),
                "writes": dict(cls.WRITES),
                "needs": sorted(cls.NEEDS),
                "source": skill_source(name),
            }
        )
    return entries


def _format_params(params: list[dict[str, Any]]) -> list[str]:
    lines = []
    for p in params:
        unit = f" {p['unit']}" if p["unit"] else ""
        default = "required" if p["required"] else f"default {p['default']}{unit}"
        rng = f", range {p['range']}" if p["range"] else ""
        lines.append(f"    {p['name']} ({p['type']}{unit}; {default}{rng}) — {p['doc']}")
    return lines


def format_catalogue() -> str:
    """The catalogue as text for a terminal: skills, then node kinds."""
    lines = ["Skills", ""]
    for entry in catalogue():
        source = "" if entry["source"] == "moecare" else f" [{entry['source']}]"
        for i, paragraph in enumerate(entry["doc"].split("\n\n")):
            text = f"{entry['name']}{source}: {paragraph}" if i == 0 else paragraph
            first = "" if i == 0 else "  "
            lines.extend(textwrap.wrap(text, 100, initial_indent=first, subsequent_indent="  "))
        lines.extend(_format_params(entry["parameters"]))
        for key, doc in entry["reads"].items():
            needed = " (needed)" if key in entry["needs"] else ""
            lines.append(f"    reads  {key}{needed} — {doc}")
        for key, doc in entry["writes"].items():
            lines.append(f"    writes {key} — {doc}")
        lines.append("")
    lines += ["Node kinds", ""]
    for entry in node_kinds():
        lines.extend(textwrap.wrap(f"{entry['kind']}: {entry['doc']}", 100, subsequent_indent="  "))
        lines.extend(_format_params(entry["settings"]))
    lines += ["", *textwrap.wrap(NODE_NAME_NOTE, 100)]
    return "\n".join(lines).rstrip() + "\n"
