"""Skills from other packages: the `moecare.skills` entry-point group.

A package adds skills by declaring, in its pyproject.toml,

    [project.entry-points."moecare.skills"]
    wave = "my_package.skills:Wave"          # a Skill subclass, or
    my_skills = "my_package.skills"          # a module whose classes use @skills.base.register

Loading a tree or listing the catalogue loads them first (once a process), so validation knows
their parameters and `moecare skills` lists them with the package they come from.
"""

from __future__ import annotations

import importlib.metadata
import types

import skills
from moecare_tasks.errors import InputError
from skills.base import Skill, register

GROUP = "moecare.skills"

_SOURCES: dict[str, str] = {}
"""Skill name → where it came from ('package X, entry point Y'), for every plugin skill."""
_LOADED: set[str] = set()
"""Entry points loaded so far ('name = value')."""


def load_skill_plugins() -> dict[str, str]:
    """Register the skills of every `moecare.skills` entry point not loaded yet.

    Returns:
        {skill name: its source} of all plugin skills registered so far.

    Raises:
        InputError: an entry point fails to import, is not a Skill subclass or module, or
            registers a skill name that is taken.
    """
    for entry in importlib.metadata.entry_points(group=GROUP):
        key = f"{entry.name} = {entry.value}"
        if key in _LOADED:
            continue
        _LOADED.add(key)
        package = entry.dist.name if getattr(entry, "dist", None) else "an unknown package"
        where = f"entry point '{entry.name}' ({entry.value}) of {package}"
        try:
            names = _register(entry.load())
        except Exception as exc:  # a broken plugin: say which one and why
            raise InputError(
                f"the skill plugin {where} failed to load: {type(exc).__name__}: {exc}",
                hint=f"fix or uninstall {package}; skill plugins register in the '{GROUP}' "
                "entry-point group",
            ) from None
        for name in names:
            _SOURCES[name] = f"package {package}, entry point {entry.name}"
    return dict(_SOURCES)


def _register(loaded: object) -> list[str]:
    """Register a loaded entry point's skills; their names."""
    if isinstance(loaded, type):
        if not issubclass(loaded, Skill) or not getattr(loaded, "NAME", ""):
            raise TypeError(f"{loaded.__name__} is not a Skill subclass with a NAME")
        register(loaded)
        return [loaded.NAME]
    if not isinstance(loaded, types.ModuleType):
        raise TypeError(f"{type(loaded).__name__} is neither a Skill subclass nor a module")
    names = [
        value.NAME
        for value in vars(loaded).values()
        if isinstance(value, type)
        and issubclass(value, Skill)
        and skills.REGISTRY.get(getattr(value, "NAME", "")) is value
    ]
    if not names:
        raise TypeError(f"module {loaded.__name__} registers no skill (use @skills.base.register)")
    return names


def skill_source(name: str) -> str:
    """Where the registered skill `name` comes from: 'moecare' or its plugin's package."""
    return _SOURCES.get(name, "moecare")
