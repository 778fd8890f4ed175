"""Whole-tree checks at load time: blackboard data flow and guards; and what a tree without
`end_probe` records for its probes."""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from moecare_tasks.data_flow import check_data_flow, writers_of
from moecare_tasks.tree_language import load_tree
from skills import keys
from tests.conftest import REPO, load_error


def write(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "tree.yaml"
    path.write_text(textwrap.dedent(body).lstrip(), encoding="utf-8")
    return path


def line_of(path: Path, text: str) -> int:
    return next(i for i, line in enumerate(path.read_text().splitlines(), 1) if text in line)


@pytest.mark.parametrize("tree", sorted((REPO / "trees").glob("*.yaml")), ids=lambda p: p.stem)
def test_shipped_trees_pass_the_whole_tree_checks(tree: Path):
    load_tree(tree)


def test_probe_without_select_probe_names_the_key_and_its_writer(tmp_path):
    path = write(
        tmp_path,
        """
        tree: no_target
        root:
          sequence:
            children:
              - skill: move_home
              - parallel:
                  policy: one
                  children:
                    - skill: check_force
                    - skill: probe
                      name: approach
        """,
    )
    (error,) = load_error(path)
    assert error.mark.file == str(path) and error.mark.line == line_of(path, "skill: probe")
    assert "skill 'probe' ('approach') needs /probe/target" in error.message
    assert "written by next_lane, select_probe" in error.hint  # every writer, named


def test_a_writer_on_one_branch_of_a_selector_is_not_enough(tmp_path):
    path = write(
        tmp_path,
        """
        tree: branch
        root:
          sequence:
            children:
              - selector:
                  children:
                    - skill: surface_converged
                    - skill: select_probe
              - skill: probe
        """,
    )
    (error,) = load_error(path)
    assert "/probe/target" in error.message and error.mark.line == line_of(path, "skill: probe")
    # ...but writers on both of its branches are
    path.write_text(path.read_text().replace("surface_converged", "select_probe"))
    load_tree(path)


def test_a_parallel_sibling_does_not_count_and_a_clear_undoes_a_write(tmp_path):
    path = write(
        tmp_path,
        """
        tree: siblings
        root:
          sequence:
            children:
              - parallel:
                  policy: all
                  children:
                    - skill: capture
                    - skill: estimate_shape
              - skill: capture
              - skill: estimate_shape
              - skill: select_probe
              - skill: estimate_contact
        """,
    )
    errors = load_error(path)
    assert [(e.mark.line, keys.FRAME in e.message or keys.SHAPE in e.message) for e in errors] == [
        (line_of(path, "- skill: estimate_shape"), True),
        (line_of(path, "estimate_contact"), True),
    ]
    assert keys.SHAPE in errors[1].message  # select_probe cleared the shape estimate_shape wrote
    assert "select_probe" not in writers_of(keys.SHAPE)


def test_ensure_cleanup_runs_after_a_failure_too(tmp_path):
    path = write(
        tmp_path,
        """
        tree: cleanup
        root:
          ensure:
            child: {skill: select_probe}
            cleanup: {skill: probe}
        """,
    )
    (error,) = load_error(path)
    assert "/probe/target" in error.message


def test_keys_provided_before_the_tree_starts(tmp_path):
    path = write(tmp_path, "tree: t\nroot:\n  skill: estimate_shape\n")
    assert "/camera/frame" in load_error(path)[0].message
    from moecare_tasks.tree_loader import _Loader

    spec = _Loader().load(path, {})
    assert check_data_flow(spec, provided=[keys.FRAME]) == []


def test_check_force_outside_a_parallel_says_why_or_works_as_a_condition(tmp_path):
    path = write(
        tmp_path,
        """
        tree: force_ok
        root:
          sequence:
            children:
              - skill: move_home
              - skill: check_force
        """,
    )
    (error,) = load_error(path)
    assert "is a guard: it stays RUNNING" in error.message and "condition: true" in error.hint
    assert error.mark.line == line_of(path, "check_force")
    path.write_text(path.read_text() + "        with: {condition: true}\n")
    load_tree(path)
    # a parallel with policy all would wait for the guard forever, too
    all_policy = write(
        tmp_path,
        """
        tree: all
        root:
          parallel:
            policy: all
            children: [{skill: check_force}, {skill: move_home}]
        """,
    )
    assert "is a guard" in load_error(all_policy)[0].message


def test_check_force_as_a_condition_ends_at_once(mock_session, tmp_path):
    path = write(
        tmp_path,
        """
        tree: force_ok
        root:
          sequence:
            children:
              - skill: move_home
              - skill: check_force
                with: {condition: true}
        """,
    )
    outcome = mock_session(str(path)).run()
    assert outcome.status == "success"
    assert outcome.metrics["sim_time_s"] < 60.0


def test_probes_without_end_probe_are_closed_as_they_ended(mock_session, tmp_path):
    path = write(
        tmp_path,
        """
        tree: no_end_probe
        root:
          repeat:
            times: 2
            child:
              sequence:
                children:
                  - skill: select_probe
                  - parallel:
                      policy: one
                      children: [{skill: check_force}, {skill: probe}]
                  - skill: reset_tracking
                  - parallel:
                      policy: one
                      children:
                        - skill: check_force
                        - repeat:
                            times: -1
                            child:
                              sequence:
                                children:
                                  - skill: capture
                                  - skill: estimate_shape
                                  - skill: estimate_contact
                        - skill: press
                  - skill: update_surface
                  - skill: retract
        """,
    )
    outcome = mock_session(str(path)).run()
    assert outcome.status == "success"
    probes = outcome.metrics["probes"]
    assert len(probes) == 2 and outcome.metrics["n_probes_failed"] == 0
    assert all(p["ok"] and p["n_contacts"] >= 1 for p in probes)
