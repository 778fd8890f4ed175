"""The YAML tree language: validation errors with file:line, parameters, subtrees, building
and ticking the py_trees tree it describes."""

from __future__ import annotations

from pathlib import Path

import py_trees
import pytest
from py_trees.common import Status

from moecare_tasks.errors import InputErrors
from moecare_tasks.tree_language import (
    NodeSpec,
    build_tree,
    dump_resolved,
    iter_nodes,
    iter_skills,
    load_tree,
    validate_files,
)
from moecare_tasks.tree_nodes import Ensure, Timeout
from skills.base import REGISTRY, Param, Skill, SkillContext
from tests.conftest import load_error

HERE = Path(__file__).parent
MALFORMED = HERE / "malformed_trees"
OK = HERE / "trees_ok"

LOG: list[tuple] = []
"""What the test skills did, in order: (name, hook[, status])."""


class Scripted(Skill):
    """Test skill: one status per tick from `script` (R running, S success, F failure); the
    last letter repeats."""

    NAME = "t_scripted"
    PARAMS = {
        "script": Param(str, "S", doc="statuses, one letter per tick"),
        "label": Param(str, "", doc="free text"),
    }

    def initialise(self) -> None:
        self.ticks = 0
        LOG.append((self.name, "initialise"))

    def update(self) -> Status:
        script = self.params["script"]
        letter = script[min(self.ticks, len(script) - 1)]
        self.ticks += 1
        LOG.append((self.name, "update"))
        return {"R": Status.RUNNING, "S": Status.SUCCESS, "F": Status.FAILURE}[letter]

    def terminate(self, new_status: Status) -> None:
        LOG.append((self.name, "terminate", new_status))


class Needs(Skill):
    """Test skill with a required parameter (no real skill has one)."""

    NAME = "t_needs"
    PARAMS = {
        "level": Param(int, unit="", min=1, max=5, doc="a required level"),
        "gain": Param(float, 1.0, min=0.0, doc="an optional gain"),
    }

    def update(self) -> Status:
        return Status.SUCCESS


class FakeClock:
    def __init__(self) -> None:
        self.t_s = 0.0

    def now(self) -> float:
        return self.t_s


class FakeRig:
    """Only the clock; the test skills touch nothing else."""

    def __init__(self) -> None:
        self.clock = FakeClock()


def make_context(rig: object | None = None) -> SkillContext:
    return SkillContext(
        rig=rig or FakeRig(),
        perception=None,
        recorder=None,
        submit=None,
        T_tcp_moe=None,
        finger_length_m=0.1,
        home_T_base_tcp=None,
    )


@pytest.fixture(autouse=True)
def test_skills(monkeypatch):
    """Register the test skills for one test only and start with a clean log/blackboard."""
    monkeypatch.setitem(REGISTRY, Scripted.NAME, Scripted)
    monkeypatch.setitem(REGISTRY, Needs.NAME, Needs)
    LOG.clear()
    py_trees.blackboard.Blackboard.clear()
    yield
    py_trees.blackboard.Blackboard.clear()


@pytest.fixture
def constructed(monkeypatch) -> list[str]:
    """The names of every skill constructed during the test (any registered class)."""
    made: list[str] = []
    original = Skill.__init__

    def counting(self, *args, **kwargs):
        made.append(type(self).NAME)
        original(self, *args, **kwargs)

    monkeypatch.setattr(Skill, "__init__", counting)
    return made


def write(tmp_path: Path, text: str, name: str = "tree.yaml") -> Path:
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


# ---- malformed trees: message, file, line and column, hint; nothing constructed ----------

# file stem: (message part, file of the mark relative to tests/, line, column, hint part)
CASES: dict[str, tuple[str, str | None, int, int, str | None]] = {
    "unknown_kind": ("unknown node kind 'sequense'", None, 3, 3, "did you mean 'sequence'"),
    "unknown_skill": ("unknown skill 'pres'", None, 6, 16, "did you mean 'press'"),
    "unknown_skill_param": (
        "skill 'press' has no parameter 'speed'",
        None,
        7,
        11,
        "did you mean 'speed_mps'",
    ),
    "out_of_range": (
        "press.speed_mps: 0.5 m/s is above the maximum 0.02 m/s",
        None,
        7,
        27,
        "float in m/s, [0.0005, 0.02]",
    ),
    "out_of_range_via_param": (
        "press.press_force_n: 25.0 N is above the maximum 10 N",
        None,
        7,
        20,
        "$press_force_n = 25.0 from the default at",
    ),
    "wrong_type": (
        "check_force.force_limit_n: expected a number, got str 'high'",
        None,
        5,
        20,
        "float in N",
    ),
    "wrong_list_length": (
        "set_fingers.displacement_m: expected 4 numbers, got 3",
        None,
        5,
        21,
        "list[float] of 4",
    ),
    "unresolved_param": (
        "unknown parameter '$force_limt_n'",
        None,
        5,
        25,
        "did you mean 'force_limit_n'",
    ),
    "bad_reference": ("'$speed mps' is not a parameter reference", None, 6, 16, "$$"),
    "empty_children": ("the sequence has no children", None, 5, 15, "at least one"),
    "missing_children": ("the selector has no 'children'", None, 3, 3, "needs children: [...]"),
    "two_kinds": (
        "a node has exactly one kind, this one has 'skill', 'sequence'",
        None,
        6,
        9,
        "separate nodes",
    ),
    "no_kind": ("the node has no kind key, only 'name', 'with'", None, 6, 9, "valid kinds"),
    "node_not_mapping": (
        "a node must be a mapping with one kind key, got str 'press'",
        None,
        6,
        9,
        "valid kinds",
    ),
    "composite_as_list": (
        "the settings of a sequence must be a mapping, got a list",
        None,
        4,
        5,
        "sequence: {children: [...]}",
    ),
    "unknown_skill_key": ("unknown key 'params' beside 'skill'", None, 4, 3, "with"),
    "unknown_composite_key": (
        "unknown key 'memroy' in a sequence",
        None,
        4,
        5,
        "did you mean 'memory'",
    ),
    "setting_beside_kind": (
        "unknown key 'name' beside 'sequence'",
        None,
        6,
        3,
        "sequence: {name: ...}",
    ),
    "parallel_missing_policy": ("the parallel needs 'policy'", None, 3, 3, "all | one"),
    "bad_policy": ("parallel.policy: 'any' is not one of all, one", None, 4, 13, "all | one"),
    "retry_missing_times": ("the retry needs 'times'", None, 3, 3, "int, [1, inf]"),
    "decorator_children": ("unknown key 'children' in a retry", None, 5, 5, "one 'child'"),
    "negative_timeout": (
        "timeout.seconds: -1.0 s is below the minimum 0.001 s",
        None,
        4,
        14,
        "float in s",
    ),
    "ensure_missing_cleanup": ("the ensure has no 'cleanup'", None, 3, 3, "cleanup: <node>"),
    "duplicate_key": ("duplicate key 'speed_mps' in 'with'", None, 6, 5, "first given at line 5"),
    "invalid_yaml": ("invalid YAML", None, 6, 6, None),
    "missing_root": ("the tree file has no 'root' key", None, 1, 1, "root:"),
    "unknown_top_key": (
        "unknown key 'parameter' in a tree file",
        None,
        2,
        1,
        "did you mean 'parameters'",
    ),
    "unknown_subtree": ("unknown subtree 'probe_cycl'", None, 4, 12, "did you mean 'probe_cycle'"),
    "missing_subtree_file": ("subtree file not found", None, 3, 16, "relative to the file"),
    "subtree_unknown_with": (
        "subtree 'probe_cycle' has no parameter 'force_limit'",
        None,
        5,
        10,
        "did you mean 'force_limit_n'",
    ),
    "subtree_wrong_type": (
        "probe_cycle.force_limit_n: expected a number, got str 'strong'",
        None,
        5,
        25,
        "is 3.0",
    ),
    "subtree_value_out_of_range": (
        "press.speed_mps: 0.05 m/s is above the maximum 0.02 m/s",
        "trees_ok/subtrees/probe_cycle.yaml",
        20,
        37,
        "'with' at " + str(MALFORMED / "subtree_value_out_of_range.yaml") + ":6:27",
    ),
    "subtree_cycle": (
        "subtree cycle: subtree_cycle.yaml → loop_a.yaml → loop_b.yaml → loop_a.yaml",
        "malformed_trees/subtrees/loop_b.yaml",
        6,
        22,
        "include itself",
    ),
    "missing_required_param": (
        "skill 't_needs' needs parameter(s) level",
        None,
        7,
        9,
        "level (int, [1, 5])",
    ),
}


def test_every_malformed_file_has_a_case():
    files = {path.stem for path in MALFORMED.glob("*.yaml")} - {"several_errors"}
    assert files == set(CASES)
    assert len(files) >= 15


@pytest.mark.parametrize("stem", sorted(CASES))
def test_malformed_tree(stem: str, constructed: list[str]):
    message, mark_file, line, column, hint = CASES[stem]
    path = MALFORMED / f"{stem}.yaml"
    errors = load_error(path)
    matching = [error for error in errors if message in error.message]
    assert matching, f"no error says {message!r}; got:\n" + "\n".join(e.format() for e in errors)
    error = matching[0]
    expected_file = HERE / mark_file if mark_file else path
    assert Path(error.mark.file).resolve() == expected_file.resolve()
    assert (error.mark.line, error.mark.column) == (line, column)
    if hint:
        assert hint in error.hint
    assert f":{line}:{column}: error: " in error.format()
    assert validate_files([str(path)])  # `moecare tree validate` sees it too
    assert constructed == []  # validation finished before anything was built


def test_several_errors_are_reported_in_one_pass(constructed: list[str]):
    path = MALFORMED / "several_errors.yaml"
    with pytest.raises(InputErrors) as info:
        load_tree(path)
    errors = info.value.errors
    assert [(e.mark.line, e.mark.column) for e in errors] == [(6, 16), (8, 31), (10, 27)]
    assert "unknown skill 'move_hom'" in errors[0].message
    assert "did you mean 'move_home'" in errors[0].hint
    assert "unknown parameter '$force_limit'" in errors[1].message
    assert "press.speed_mps: 1.0 m/s is above the maximum" in errors[2].message
    text = info.value.format()
    assert text.count("error:") == 3
    assert constructed == []


def test_validate_files_collects_across_files():
    good = OK / "probe_loop.yaml"
    bad = [MALFORMED / "unknown_skill.yaml", MALFORMED / "several_errors.yaml"]
    assert validate_files([str(good)]) == []
    errors = validate_files([str(good), *map(str, bad)])
    assert len(errors) == 4
    assert {Path(e.mark.file).name for e in errors} == {"unknown_skill.yaml", "several_errors.yaml"}


def test_missing_file():
    errors = validate_files(["no/such/tree.yaml"])
    assert len(errors) == 1 and "file not found" in errors[0].message


# ---- parameters, overrides, subtrees -----------------------------------------------------


def test_real_tree_loads_with_resolved_parameters_and_subtree():
    spec = load_tree(OK / "probe_loop.yaml")
    assert spec.name == "probe_loop"
    assert spec.parameters["n_probes"] == 3
    assert spec.root.kind == "sequence" and spec.root.name == "probe_loop"
    names = [node.skill for node in iter_skills(spec)]
    assert names == [
        "move_home",
        "set_fingers",
        "select_probe",
        "probe",
        "check_force",
        "press",
        "retract",
        "surface_converged",
        "wait",
        "reconstruct_surface",
        "save_results",
    ]
    by_skill = {node.skill: node for node in iter_skills(spec)}
    assert by_skill["set_fingers"].params["displacement_m"] == [0.0, 0.001, 0.0, -0.001]
    assert by_skill["press"].params == {
        "speed_mps": 0.005,
        "accel_mps2": 0.25,
        "max_depth_m": 0.04,
        "press_force_n": 1.5,
        "contact_deflection_m": 0.003,
        "free_speed_mps": 0.005,  # the defaults of what the tree does not set
        "near_clearance_m": 0.01,
        "clearance_std": 2.0,
    }
    assert by_skill["press"].origin == "subtree probe_cycle"
    assert by_skill["move_home"].origin == ""
    assert by_skill["press"].mark.file.endswith("probe_cycle.yaml")
    assert by_skill["press"].mark.line == 19
    repeat = spec.root.children[2]
    assert (repeat.kind, repeat.name, repeat.params) == ("repeat", "probes", {"times": 3})
    cycle = repeat.children[0].children[0]
    assert (cycle.kind, cycle.name) == ("ensure", "probe_cycle")  # named after the subtree
    assert [child.kind for child in cycle.children] == ["sequence", "skill"]
    guard = cycle.children[0].children[2]
    assert (guard.name, guard.params) == ("guarded press", {"policy": "one", "synchronise": True})


def test_set_overrides_replace_defaults():
    spec = load_tree(
        OK / "probe_loop.yaml",
        {
            "n_probes": "5",
            "force_limit_n": "2",
            "press_speed_mps": "0.01",
            "posture_m": "[0, 0, 0.002, 0]",
        },
    )
    assert spec.parameters["n_probes"] == 5
    assert spec.parameters["force_limit_n"] == 2.0
    assert isinstance(spec.parameters["force_limit_n"], float)
    by_skill = {node.skill: node for node in iter_skills(spec)}
    assert by_skill["check_force"].params["force_limit_n"] == 2.0
    assert by_skill["press"].params["speed_mps"] == 0.01
    assert by_skill["set_fingers"].params["displacement_m"] == [0.0, 0.0, 0.002, 0.0]
    assert spec.root.children[2].params == {"times": 5}


def test_bad_set_overrides_are_all_reported(constructed: list[str]):
    errors = load_error(
        OK / "probe_loop.yaml",
        {
            "n_probe": "5",
            "force_limit_n": "strong",
            "posture_m": "[0, 0,",
            "press_speed_mps": "0.5",
        },
    )
    messages = {error.message: error for error in errors}
    unknown = messages["--set n_probe=5: tree 'probe_loop' has no parameter 'n_probe'"]
    assert unknown.mark is None and "did you mean 'n_probes'" in unknown.hint
    wrong = messages["--set force_limit_n=strong: expected a number, got str 'strong'"]
    assert wrong.hint == "the default is 3.0"
    assert any(
        m.startswith("--set posture_m=[0, 0,: the value is not valid YAML") for m in messages
    )
    # a value of the right type but out of the skill's range is caught where it is used
    ranged = messages["press.speed_mps: 0.5 m/s is above the maximum 0.02 m/s"]
    assert ranged.mark.file.endswith("probe_cycle.yaml") and ranged.mark.line == 20
    assert "$press_speed_mps = 0.5 from --set" in ranged.hint
    assert len(errors) == 4
    assert constructed == []


def test_integer_override_that_a_skill_needs_as_int(tmp_path: Path):
    path = write(
        tmp_path,
        "tree: t\nparameters: {n: 3}\nroot:\n  repeat: {times: $n, child: {skill: t_scripted}}\n",
    )
    assert load_tree(path, {"n": "4"}).root.params == {"times": 4}
    errors = load_error(path, {"n": "2.5"})
    assert errors[0].message == "repeat.times: expected an integer, got float 2.5"
    assert errors[0].mark.line == 4 and "$n = 2.5 from --set" in errors[0].hint


def test_string_parameter_takes_override_text_verbatim(tmp_path: Path):
    path = write(
        tmp_path,
        "tree: t\nparameters: {script: RS}\nroot: {skill: t_scripted, with: {script: $script}}\n",
    )
    assert load_tree(path, {"script": "yes"}).root.params["script"] == "yes"


def test_required_tree_parameter(tmp_path: Path):
    path = write(
        tmp_path,
        "tree: t\nparameters:\n  level: null\nroot: {skill: t_needs, with: {level: $level}}\n",
    )
    errors = load_error(path)
    assert errors[0].message == "parameter 'level' has no default and no value"
    assert errors[0].mark.line == 3 and "--set level=VALUE" in errors[0].hint
    assert load_tree(path, {"level": "4"}).root.params == {"level": 4, "gain": 1.0}
    errors = load_error(path, {"level": "9"})
    assert errors[0].message == "t_needs.level: 9 is above the maximum 5"


def test_dollar_escape_is_a_literal(tmp_path: Path):
    path = write(
        tmp_path,
        "tree: t\nparameters: {price: $$5}\n"
        "root: {skill: t_scripted, with: {label: $$cash, script: $price}}\n",
    )
    spec = load_tree(path)
    assert spec.root.params == {"label": "$cash", "script": "$5"}
    again = write(tmp_path, dump_resolved(spec), "again.yaml")
    assert load_tree(again).root.params == {"label": "$cash", "script": "$5"}


SUBTREE_FILES = {
    "main.yaml": """
tree: main
parameters: {script: RS}
subtrees: {step: parts/step.yaml}
root:
  sequence:
    children:
      - subtree: step
      - subtree: step
        name: second step
        with: {script: $script, label: two}
""",
    "parts/step.yaml": """
tree: step
parameters: {script: S, label: one}
subtrees: {leaf: leaf.yaml}
root:
  sequence:
    children:
      - skill: t_scripted
        with: {script: $script, label: $label}
      - subtree: leaf
""",
    "parts/leaf.yaml": """
tree: leaf
parameters: {label: leaf}
root: {skill: t_scripted, with: {label: $label}}
""",
}


def write_subtree_files(tmp_path: Path) -> Path:
    for name, text in SUBTREE_FILES.items():
        write(tmp_path, text, name)
    return tmp_path / "main.yaml"


def test_subtree_with_overrides_defaults_and_nests(tmp_path: Path):
    spec = load_tree(write_subtree_files(tmp_path))
    first, second = spec.root.children
    assert first.name == "step" and second.name == "second step"
    assert first.children[0].params == {"script": "S", "label": "one"}
    assert second.children[0].params == {"script": "RS", "label": "two"}
    assert first.origin == "subtree step"
    leaf = first.children[1]
    assert (leaf.name, leaf.origin, leaf.params["label"]) == ("leaf", "subtree step/leaf", "leaf")
    assert leaf.mark.file.endswith("leaf.yaml") and leaf.mark.line == 4


def test_subtree_sees_only_its_own_parameters(tmp_path: Path):
    main = write_subtree_files(tmp_path)
    write(
        tmp_path,
        "tree: leaf\nparameters: {label: leaf}\n"
        "root: {skill: t_scripted, with: {script: $script}}\n",
        "parts/leaf.yaml",
    )
    errors = load_error(main)
    assert errors[0].message == "unknown parameter '$script'"
    assert errors[0].mark.file.endswith("leaf.yaml") and errors[0].mark.line == 3
    assert "did you mean" not in errors[0].hint and "label" in errors[0].hint


def test_self_including_subtree_is_a_cycle(tmp_path: Path):
    path = write(tmp_path, "tree: t\nsubtrees: {me: tree.yaml}\nroot: {subtree: me}\n")
    errors = load_error(path)
    assert errors[0].message == "subtree cycle: tree.yaml → tree.yaml"
    assert errors[0].mark.line == 3


def test_required_subtree_parameter(tmp_path: Path):
    write(
        tmp_path,
        "tree: s\nparameters: {level: null}\nroot: {skill: t_needs, with: {level: $level}}\n",
        "s.yaml",
    )
    path = write(tmp_path, "tree: t\nsubtrees: {s: s.yaml}\nroot:\n  subtree: s\n")
    errors = load_error(path)
    assert errors[0].message == "subtree 's' needs parameter(s) level"
    assert errors[0].mark.line == 4
    path = write(
        tmp_path, "tree: t\nsubtrees: {s: s.yaml}\nroot:\n  subtree: s\n  with: {level: 2}\n"
    )
    assert load_tree(path).root.params["level"] == 2


def test_config_named_by_the_tree(tmp_path: Path):
    write(tmp_path, "rig: {backend: mock}\n", "configs/mine.yaml")
    body = "tree: t\nconfig: {}\nroot: {{skill: t_scripted}}\n"
    path = write(tmp_path, body.format("../configs/mine.yaml"), "trees/t.yaml")
    assert load_tree(path).config == tmp_path / "configs" / "mine.yaml"
    path = write(tmp_path, body.format("nowhere.yaml"), "trees/u.yaml")
    (error,) = load_error(path)
    assert error.message.startswith("config file not found") and error.mark.line == 2
    assert "relative to the tree file" in error.hint
    shipped = Path(__file__).resolve().parent.parent / "trees" / "dressing.yaml"
    assert load_tree(shipped).config.name == "sim_dressing.yaml"  # `moecare run dressing`


# ---- dump_resolved ----------------------------------------------------------------------


def shape(node: NodeSpec) -> tuple:
    """What a node runs, without marks and origins."""
    return (node.kind, node.name, node.skill, node.params, [shape(c) for c in node.children])


def test_dump_resolved_round_trip(tmp_path: Path):
    spec = load_tree(OK / "probe_loop.yaml", {"n_probes": "4", "press_speed_mps": "0.008"})
    text = dump_resolved(spec)
    assert "subtree" not in text.split("\n", 1)[1]  # inlined
    assert "$" not in text  # resolved
    again = load_tree(write(tmp_path, text, "as_run.yaml"))
    assert shape(again.root) == shape(spec.root)
    assert again.parameters == spec.parameters and again.name == spec.name
    assert all(node.origin == "" for node in iter_nodes(again.root))
    assert dump_resolved(again).split("\n", 1)[1] == text.split("\n", 1)[1]


def test_dump_resolved_of_nested_subtrees(tmp_path: Path):
    spec = load_tree(write_subtree_files(tmp_path))
    again = load_tree(write(tmp_path, dump_resolved(spec), "as_run.yaml"))
    assert shape(again.root) == shape(spec.root)


# ---- building and ticking -----------------------------------------------------------------


def test_build_tree_types(tmp_path: Path):
    path = write(
        tmp_path,
        """
tree: kinds
root:
  sequence:
    memory: false
    children:
      - selector: {children: [{skill: t_scripted}]}
      - parallel: {policy: all, synchronise: false, children: [{skill: t_scripted}]}
      - parallel: {policy: one, children: [{skill: t_scripted}]}
      - retry: {times: 2, child: {skill: t_scripted}}
      - repeat: {times: -1, child: {skill: t_scripted}}
      - timeout: {seconds: 2.5, child: {skill: t_scripted}}
      - invert: {child: {skill: t_scripted}}
      - succeed: {child: {skill: t_scripted}}
      - fail: {child: {skill: t_scripted}}
      - running_is_failure: {child: {skill: t_scripted}}
      - running_is_success: {child: {skill: t_scripted}}
      - ensure: {child: {skill: t_scripted}, cleanup: {skill: t_needs, with: {level: 2}}}
""",
    )
    root = build_tree(load_tree(path), make_context())
    composites, decorators = py_trees.composites, py_trees.decorators
    assert isinstance(root, composites.Sequence) and root.memory is False
    expected = [
        composites.Selector,
        composites.Parallel,
        composites.Parallel,
        decorators.Retry,
        decorators.Repeat,
        Timeout,
        decorators.Inverter,
        decorators.FailureIsSuccess,
        decorators.SuccessIsFailure,
        decorators.RunningIsFailure,
        decorators.RunningIsSuccess,
        Ensure,
    ]
    assert [type(child) for child in root.children] == expected
    selector, all_, one, retry, repeat, timeout = root.children[:6]
    assert selector.memory is True
    assert isinstance(all_.policy, py_trees.common.ParallelPolicy.SuccessOnAll)
    assert all_.policy.synchronise is False
    assert isinstance(one.policy, py_trees.common.ParallelPolicy.SuccessOnOne)
    assert retry.num_failures == 2 and repeat.num_success == -1
    assert timeout.duration_s == 2.5
    needs = root.children[-1].children[1]
    assert isinstance(needs, Needs) and needs.params == {"level": 2, "gain": 1.0}
    assert needs.name == "t_needs"


def test_build_real_skills(constructed: list[str]):
    spec = load_tree(OK / "probe_loop.yaml")
    root = build_tree(spec, make_context())
    built = [node for node in root.iterate() if isinstance(node, Skill)]
    assert [type(node).NAME for node in built] == [n.skill for n in iter_skills(spec)]
    press = next(node for node in built if node.name == "press")
    assert press.params["speed_mps"] == 0.005
    assert sorted(constructed) == sorted(n.skill for n in iter_skills(spec))


def build(tmp_path: Path, text: str, rig: FakeRig | None = None) -> py_trees.behaviour.Behaviour:
    return build_tree(load_tree(write(tmp_path, "tree: t\nroot:\n" + text)), make_context(rig))


def statuses(root: py_trees.behaviour.Behaviour) -> dict[str, Status]:
    return {node.name: node.status for node in root.iterate()}


def test_sequence_ticks_children_in_order(tmp_path: Path):
    root = build(
        tmp_path,
        """
  sequence:
    name: seq
    children:
      - {skill: t_scripted, name: a, with: {script: RS}}
      - {skill: t_scripted, name: b, with: {script: S}}
""",
    )
    root.tick_once()
    assert statuses(root) == {"seq": Status.RUNNING, "a": Status.RUNNING, "b": Status.INVALID}
    root.tick_once()
    assert statuses(root) == {"seq": Status.SUCCESS, "a": Status.SUCCESS, "b": Status.SUCCESS}


def test_parallel_one_guard_stops_the_press_in_the_same_tick(tmp_path: Path):
    root = build(
        tmp_path,
        """
  parallel:
    name: guarded
    policy: one
    children:
      - {skill: t_scripted, name: guard, with: {script: RRF}}
      - {skill: t_scripted, name: press, with: {script: R}}
""",
    )
    root.tick_once()
    root.tick_once()
    assert statuses(root)["guarded"] == Status.RUNNING
    LOG.clear()
    root.tick_once()
    assert root.status == Status.FAILURE
    assert ("press", "terminate", Status.INVALID) in LOG
    assert LOG.index(("guard", "update")) < LOG.index(("press", "terminate", Status.INVALID))


ENSURE = """
  ensure:
    name: guard
    child: {{skill: t_scripted, name: body, with: {{script: {body}}}}}
    cleanup: {{skill: t_scripted, name: cleanup, with: {{script: {cleanup}}}}}
"""


@pytest.mark.parametrize("outcome", ["S", "F"])
def test_ensure_runs_cleanup_and_passes_status_through(tmp_path: Path, outcome: str):
    root = build(tmp_path, ENSURE.format(body="R" + outcome, cleanup="RS"))
    root.tick_once()
    assert statuses(root) == {
        "guard": Status.RUNNING,
        "body": Status.RUNNING,
        "cleanup": Status.INVALID,
    }
    root.tick_once()  # the body ends and the cleanup starts in the same tick
    child_status = Status.SUCCESS if outcome == "S" else Status.FAILURE
    assert statuses(root) == {
        "guard": Status.RUNNING,
        "body": child_status,
        "cleanup": Status.RUNNING,
    }
    root.tick_once()
    assert statuses(root) == {
        "guard": child_status,
        "body": child_status,
        "cleanup": Status.SUCCESS,
    }
    assert [entry for entry in LOG if entry[1] == "initialise"] == [
        ("body", "initialise"),
        ("cleanup", "initialise"),
    ]


def test_ensure_fails_when_cleanup_fails(tmp_path: Path):
    root = build(tmp_path, ENSURE.format(body="S", cleanup="F"))
    root.tick_once()
    assert statuses(root) == {
        "guard": Status.FAILURE,
        "body": Status.SUCCESS,
        "cleanup": Status.FAILURE,
    }


def test_ensure_preempted_stops_the_running_child(tmp_path: Path):
    root = build(tmp_path, ENSURE.format(body="R", cleanup="S"))
    root.tick_once()
    root.stop(Status.INVALID)
    assert ("body", "terminate", Status.INVALID) in LOG
    assert ("cleanup", "initialise") not in LOG
    assert statuses(root) == {
        "guard": Status.INVALID,
        "body": Status.INVALID,
        "cleanup": Status.INVALID,
    }
    root.tick_once()  # a fresh start runs the body again
    assert LOG.count(("body", "initialise")) == 2


def test_ensure_runs_again_inside_repeat(tmp_path: Path):
    root = build(
        tmp_path,
        """
  repeat:
    times: 2
    child:
      ensure:
        child: {skill: t_scripted, name: body, with: {script: F}}
        cleanup: {skill: t_scripted, name: cleanup}
""",
    )
    root.tick_once()
    assert root.status == Status.FAILURE  # repeat stops at the first failure...
    assert LOG.count(("cleanup", "update")) == 1  # ...after the cleanup ran


def test_retry_gives_up_after_times_attempts(tmp_path: Path):
    root = build(
        tmp_path,
        "  retry: {times: 3, child: {skill: t_scripted, name: flaky, with: {script: FFS}}}\n",
    )
    root.tick_once()
    assert root.status == Status.RUNNING
    root.tick_once()
    assert root.status == Status.RUNNING
    # the retried child is re-initialised, so its script starts again: it never succeeds
    root.tick_once()
    assert root.status == Status.FAILURE
    assert LOG.count(("flaky", "initialise")) == 3


def test_timeout_measures_rig_time(tmp_path: Path):
    rig = FakeRig()
    root = build(
        tmp_path,
        "  timeout: {seconds: 1.0, child: {skill: t_scripted, name: slow, with: {script: R}}}\n",
        rig,
    )
    root.tick_once()
    rig.clock.t_s = 0.9
    root.tick_once()
    assert root.status == Status.RUNNING
    rig.clock.t_s = 1.0
    root.tick_once()
    assert root.status == Status.FAILURE
    assert ("slow", "terminate", Status.INVALID) in LOG


@pytest.mark.parametrize(
    ("kind", "script", "expected"),
    [
        ("invert", "S", Status.FAILURE),
        ("invert", "F", Status.SUCCESS),
        ("succeed", "F", Status.SUCCESS),
        ("fail", "S", Status.FAILURE),
        ("running_is_failure", "R", Status.FAILURE),
        ("running_is_success", "R", Status.SUCCESS),
    ],
)
def test_status_decorators(tmp_path: Path, kind: str, script: str, expected: Status):
    root = build(
        tmp_path, f"  {kind}: {{child: {{skill: t_scripted, with: {{script: {script}}}}}}}\n"
    )
    root.tick_once()
    assert root.status == expected


@pytest.mark.parametrize("memory", [True, False])
def test_selector_memory(tmp_path: Path, memory: bool):
    root = build(
        tmp_path,
        f"""
  selector:
    memory: {str(memory).lower()}
    children:
      - {{skill: t_scripted, name: check, with: {{script: F}}}}
      - {{skill: t_scripted, name: work, with: {{script: RS}}}}
""",
    )
    root.tick_once()
    assert statuses(root) == {
        "t": Status.RUNNING,
        "check": Status.FAILURE,
        "work": Status.RUNNING,
    }
    root.tick_once()
    assert root.status == Status.SUCCESS
    # without memory the higher-priority child is checked again on every tick
    assert LOG.count(("check", "update")) == (1 if memory else 2)
