"""The catalogue of registered skills: parameters (type, unit, default, range) and keys."""

from __future__ import annotations

import inspect
from typing import Any

import skills
from skills.base import REQUIRED


def catalogue() -> list[dict[str, Any]]:
    """Every registered skill as a plain dict, sorted by name."""
    entries = []
    for name, cls in sorted(skills.REGISTRY.items()):
        entries.append(
            {
                "name": name,
                "doc": inspect.getdoc(cls).split("\n\n")[0].replace("\n", " "),
                "parameters": [
                    {
                        "name": key,
                        "type": spec.describe_type(),
                        "unit": spec.unit,
                        "default": None if spec.default is REQUIRED else spec.default,
                        "required": spec.required,
                        "range": spec.describe_range(),
                        "doc": spec.doc,
                    }
                    for key, spec in cls.PARAMS.items()
                ],
                "reads": dict(cls.READS),
                "writes": dict(cls.WRITES),
            }
        )
    return entries


def format_catalogue() -> str:
    """The catalogue as text for a terminal."""
    lines = []
    for entry in catalogue():
        lines.append(f"{entry['name']}: {entry['doc']}")
        for p in entry["parameters"]:
            unit = f" {p['unit']}" if p["unit"] else ""
            default = "required" if p["required"] else f"default {p['default']}{unit}"
            rng = f", range {p['range']}" if p["range"] else ""
            lines.append(f"    {p['name']} ({p['type']}{unit}; {default}{rng}) — {p['doc']}")
        for key, doc in entry["reads"].items():
            lines.append(f"    reads  {key} — {doc}")
        for key, doc in entry["writes"].items():
            lines.append(f"    writes {key} — {doc}")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"
