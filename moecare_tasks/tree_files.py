"""Where tree files are found: a path, or a name in the repository's trees/ folder.

Kept apart from the runner so that commands that only read trees (`tree show`) load no rig,
simulator or perception code.
"""

from __future__ import annotations

from pathlib import Path

from moecare_tasks.errors import InputError, did_you_mean

TREES_DIR = Path(__file__).resolve().parent.parent / "trees"


def resolve_tree(tree: str) -> Path:
    """A tree file from a path or a name in trees/ ('haircare' → trees/haircare.yaml)."""
    path = Path(tree)
    if path.is_file():
        return path
    named = TREES_DIR / f"{tree}.yaml"
    if named.is_file():
        return named
    names = [p.stem for p in TREES_DIR.glob("*.yaml")]
    raise InputError(f"no tree file or tree named '{tree}'", hint=did_you_mean(tree, names))
