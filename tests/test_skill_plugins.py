"""Skills from other packages through the `moecare.skills` entry-point group: listed,
validated and run like the project's own."""

from __future__ import annotations

import importlib.metadata
import json

import pytest
from py_trees.common import Status

from moecare_tasks import skill_plugins
from moecare_tasks.cli import main
from moecare_tasks.errors import InputError
from moecare_tasks.tree_language import load_tree
from skills.base import REGISTRY, Param, Skill


class Wave(Skill):
    """Wave the fingers a few times (a plugin skill of a fictional package)."""

    NAME = "wave"
    PARAMS = {"times": Param(int, 2, "", 1, 10, doc="how many waves")}

    def update(self) -> Status:
        return Status.SUCCESS


class FakePress(Wave):
    """A plugin skill that takes a built-in skill's name."""

    NAME = "press"


NotASkill = object()


@pytest.fixture
def plugins(monkeypatch):
    """Install fake entry points (name → value) for one test; the registry is restored."""
    saved = dict(REGISTRY)
    monkeypatch.setattr(skill_plugins, "_SOURCES", {})
    monkeypatch.setattr(skill_plugins, "_LOADED", set())

    def install(**points: str) -> None:
        entries = [
            importlib.metadata.EntryPoint(name, value, skill_plugins.GROUP)
            for name, value in points.items()
        ]

        def entry_points(**kwargs):
            return entries if kwargs.get("group") == skill_plugins.GROUP else []

        monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)

    yield install
    REGISTRY.clear()
    REGISTRY.update(saved)


def test_a_plugin_skill_is_listed_validated_and_built(plugins, tmp_path, capsys):
    plugins(wave="tests.test_skill_plugins:Wave")
    assert main(["skills", "--json"]) == 0
    entries = {e["name"]: e for e in json.loads(capsys.readouterr().out)["skills"]}
    assert entries["wave"]["parameters"][0]["name"] == "times"
    assert entries["wave"]["source"].endswith("entry point wave")
    assert entries["press"]["source"] == "moecare"
    tree = tmp_path / "waves.yaml"
    tree.write_text("tree: waves\nroot:\n  skill: wave\n  with: {times: 3}\n", encoding="utf-8")
    assert load_tree(tree).root.params == {"times": 3}
    tree.write_text("tree: waves\nroot:\n  skill: wave\n  with: {times: 30}\n", encoding="utf-8")
    with pytest.raises(InputError, match=r"wave\.times: 30 is above the maximum 10"):
        load_tree(tree)


def test_a_broken_plugin_is_named(plugins):
    plugins(broken="tests.test_skill_plugins:NotASkill")
    with pytest.raises(
        InputError, match=r"entry point 'broken'.*neither a Skill subclass nor a module"
    ):
        skill_plugins.load_skill_plugins()
    plugins(missing="no_such_package.skills:Thing")
    with pytest.raises(InputError, match="ModuleNotFoundError"):
        skill_plugins.load_skill_plugins()


def test_a_plugin_may_not_take_a_builtin_name(plugins):
    plugins(press="tests.test_skill_plugins:FakePress")
    with pytest.raises(InputError, match="registered twice"):
        skill_plugins.load_skill_plugins()
