"""The catalogue of registered skills: parameters (type, unit, default, range) and keys."""

from __future__ import annotations

import inspect
from typing import Any

import skills
from moecare_tasks.tree_language import COMPOSITES, DECORATORS, KIND_DOCS
from skills.base import REQUIRED, Param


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


def catalogue() -> list[dict[str, Any]]:
    """Every registered skill as a plain dict, sorted by name."""
    entries = []
    for name, cls in sorted(skills.REGISTRY.items()):
        entries.append(
            {
                "name": name,
                "doc": inspect.getdoc(cls).split("\n\n")[0].replace("\n", " "),
                "parameters": _params(cls.PARAMS),
                "reads": dict(cls.READS),
                "writes": dict(cls.WRITES),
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
        lines.append(f"{entry['name']}: {entry['doc']}")
        lines.extend(_format_params(entry["parameters"]))
        for key, doc in entry["reads"].items():
            lines.append(f"    reads  {key} — {doc}")
        for key, doc in entry["writes"].items():
            lines.append(f"    writes {key} — {doc}")
        lines.append("")
    lines += ["Node kinds", ""]
    for entry in node_kinds():
        lines.append(f"{entry['kind']}: {entry['doc']}")
        lines.extend(_format_params(entry["settings"]))
    return "\n".join(lines).rstrip() + "\n"
