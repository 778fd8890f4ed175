"""BehaviorTree.CPP v4 XML both ways: export, the model Groot2 reads, loading XML through the
same validation (file:line errors), and YAML -> XML -> YAML on every shipped tree."""

from __future__ import annotations

import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from moecare_tasks.btcpp_writer import export_btcpp
from moecare_tasks.cli import main
from moecare_tasks.errors import InputError
from moecare_tasks.tree_language import dump_resolved, load_tree
from skills import REGISTRY
from tests.conftest import MOCK_CONFIG, REPO, load_error

TREES = [*sorted((REPO / "trees").glob("*.yaml")), REPO / "tests/trees_ok/probe_loop.yaml"]


def exported(tree: Path, tmp_path: Path) -> Path:
    out = tmp_path / f"{tree.stem}.xml"
    out.write_text(export_btcpp(tree, tmp_path), encoding="utf-8")
    return out


def body(spec) -> str:
    """The tree as run, without the header naming its file."""
    return dump_resolved(spec).split("\n", 1)[1]


@pytest.mark.parametrize("tree", TREES, ids=lambda p: p.stem)
def test_yaml_to_xml_to_yaml_keeps_the_tree(tree: Path, tmp_path):
    original = load_tree(tree)
    again = load_tree(exported(tree, tmp_path))
    assert body(again) == body(original)
    assert (again.name, again.parameters, again.description) == (
        original.name,
        original.parameters,
        original.description,
    )
    assert again.config == original.config or again.config.resolve() == original.config.resolve()


def test_the_export_is_btcpp_v4_with_subtrees_remapping_and_a_full_model(tmp_path):
    root = ET.parse(exported(REPO / "trees/haircare.yaml", tmp_path)).getroot()
    assert root.tag == "root" and root.attrib == {
        "BTCPP_format": "4",
        "main_tree_to_execute": "haircare",
    }
    trees = {tree.attrib["ID"]: tree for tree in root.findall("BehaviorTree")}
    assert set(trees) == {"haircare", "mapping", "probe_cycle", "stroke_cycle"}
    calls = {call.attrib["ID"]: call for call in trees["haircare"].iter("SubTree")}
    assert set(calls) == {"mapping", "stroke_cycle"}
    assert calls["mapping"].attrib["force_limit_n"] == "{force_limit_n}"
    nested = {call.attrib["ID"]: call for call in trees["mapping"].iter("SubTree")}
    assert nested["probe_cycle"].attrib["press_speed_mps"] == "{press_speed_mps}"
    press = next(trees["probe_cycle"].iter("press"))
    assert press.attrib["speed_mps"] == "{press_speed_mps}"
    model = root.find("TreeNodesModel")
    declared = {node.attrib["ID"]: node for node in model if node.tag in ("Action", "Condition")}
    assert set(declared) == set(REGISTRY)
    assert declared["surface_converged"].tag == "Condition"
    port = declared["check_force"].find("input_port[@name='force_limit_n']")
    assert port.attrib == {"name": "force_limit_n", "type": "double", "default": "3.0"}
    assert "unit N" in port.text and "range [0.1, 20]" in port.text
    assert {node.attrib["ID"] for node in model if node.tag in ("Control", "Decorator")} == {
        "Ensure",
        "RigTimeout",
        "RunningIsFailure",
        "RunningIsSuccess",
    }
    parameters = model.find("SubTree[@ID='haircare']")
    assert parameters.find("input_port[@name='n_probes']").attrib["default"] == "10"


def write(tmp_path: Path, text: str, name: str = "tree.xml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text).lstrip(), encoding="utf-8")
    return path


def test_groot_style_xml_loads_with_autoremap_action_ids_and_reactive_nodes(tmp_path):
    path = write(
        tmp_path,
        """
        <root BTCPP_format="4" main_tree_to_execute="main">
          <BehaviorTree ID="main">
            <ReactiveSequence name="top">
              <Action ID="move_home" speed_mps="0.04"/>
              <SubTree ID="sub" _autoremap="true"/>
              <RigTimeout seconds="{limit_s}">
                <wait seconds="$$"/>
              </RigTimeout>
            </ReactiveSequence>
          </BehaviorTree>
          <BehaviorTree ID="sub">
            <set_fingers displacement_m="{posture_m}"/>
          </BehaviorTree>
          <TreeNodesModel>
            <SubTree ID="main">
              <input_port name="limit_s" default="5"/>
              <input_port name="posture_m" default="0.0;0.001;0.0;-0.001"/>
            </SubTree>
            <SubTree ID="sub"><input_port name="posture_m" default="0;0;0;0"/></SubTree>
          </TreeNodesModel>
        </root>
        """,
    )
    with pytest.raises(InputError, match=r"wait\.seconds: expected a number"):
        load_tree(path)  # "$$" is a literal string here, as `$$$$` would be in YAML
    path.write_text(path.read_text().replace('seconds="$$"', 'seconds="0.5"'))
    spec = load_tree(path)
    top = spec.root
    assert (top.kind, top.name, top.params) == ("sequence", "top", {"memory": False})
    home, posture, timeout = top.children
    assert home.skill == "move_home" and home.params["speed_mps"] == 0.04
    assert posture.params["displacement_m"] == [0.0, 0.001, 0.0, -0.001]  # remapped
    assert timeout.kind == "timeout" and timeout.params["seconds"] == 5.0


def test_xml_errors_name_the_xml_file_line_and_column(tmp_path):
    path = write(
        tmp_path,
        """
        <root BTCPP_format="4" main_tree_to_execute="t">
          <BehaviorTree ID="t">
            <Sequence>
              <move_home speed_mps="0.05" lift_frist="true"/>
              <press speed_mps="1.0"/>
              <probe/>
            </Sequence>
          </BehaviorTree>
        </root>
        """,
    )
    errors = load_error(path)
    messages = {(e.mark.line, e.mark.column): e.message for e in errors}
    assert all(e.mark.file == str(path) for e in errors)
    assert "skill 'move_home' has no parameter 'lift_frist'" in messages[(4, 35)]
    assert "press.speed_mps: 1.0 m/s is above the maximum" in messages[(5, 14)]
    # once those are fixed, the whole-tree checks point at the press and the probe's elements
    path.write_text(path.read_text().replace(' lift_frist="true"', "").replace("1.0", "0.005"))
    messages = {(e.mark.line, e.mark.column): e.message for e in load_error(path)}
    assert set(messages) == {(5, 7), (6, 7)}
    assert "no force guard beside it" in messages[(5, 7)]
    assert "/probe/target" in messages[(6, 7)]
    path.write_text("<root BTCPP_format='4'>\n  <BehaviorTree ID='t'>\n</root>\n")
    (error,) = load_error(path)
    assert "invalid XML: mismatched tag" in error.message and error.mark.line == 3


def test_the_cli_exports_validates_shows_and_runs_xml(tmp_path, capsys):
    out = tmp_path / "haircare.xml"
    assert main(["tree", "export", "haircare", "--format", "btcpp", "--out", str(out)]) == 0
    assert main(["tree", "validate", str(out)]) == 0
    assert main(["tree", "show", str(out)]) == 0
    assert "subtree mapping/probe_cycle" in capsys.readouterr().out
    run = tmp_path / "run"
    args = ["run", str(out), "--config", str(MOCK_CONFIG), "--set", "n_probes=1", "--out", str(run)]
    args += ["--set", "min_contacts=1", "--set", "max_strokes=1"]
    assert main(args) == 0
    assert "haircare: success — 1 probes (0 failed)" in capsys.readouterr().out
    assert main(["tree", "export", str(out), "--format", "yaml"]) == 0
    assert capsys.readouterr().out.startswith("# haircare as run")


def test_every_node_kind_and_literal_dollars_survive_the_round_trip(tmp_path):
    tree = tmp_path / "kinds.yaml"
    tree.write_text(
        textwrap.dedent(
            """
            tree: kinds
            description: every kind once
            parameters: {limit_s: 2.5, label: $$literal, posture_m: [0.0, 0.001, 0.0, -0.001]}
            root:
              sequence:
                memory: false
                children:
                  - timeout: {seconds: $limit_s, child: {skill: wait, with: {seconds: 0.1}}}
                  - invert: {child: {fail: {child: {skill: move_home}}}}
                  - running_is_success: {child: {skill: wait}}
                  - running_is_failure: {name: quick, child: {skill: wait, with: {seconds: 0.0}}}
                  - parallel:
                      policy: all
                      synchronise: false
                      children: [{skill: set_fingers, with: {displacement_m: $posture_m}}]
                  - selector:
                      children:
                        - retry: {times: 2, child: {skill: probe_budget, with: {max_failed: 3}}}
                        - repeat: {times: 2, child: {skill: save_results, name: save}}
            """
        ).lstrip(),
        encoding="utf-8",
    )
    original = load_tree(tree)
    again = load_tree(exported(tree, tmp_path))
    assert body(again) == body(original)
    assert again.parameters["label"] == "$literal" and again.description == "every kind once"
