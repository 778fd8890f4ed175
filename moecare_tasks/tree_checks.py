"""Checks of a whole resolved tree that no single node can make, run when a tree loads.

- data flow: every skill's needed blackboard keys are set before it (moecare_tasks.data_flow);
- guards: a guard skill (one that stays RUNNING while all is well, `Skill.is_guard`) stands in
  a parallel with `policy: one`, where a sibling's success ends it, or under a decorator that
  ends it (`timeout`, `running_is_success`, `running_is_failure`); anywhere else (a sequence,
  a parallel with `policy: all`) the tree would never get past it;
- contact under guard: a skill that moves the fingers into a person (`Skill.TOUCHES_PERSON`:
  press, and the care motions) runs under a `parallel` with a guard as a direct child ticked
  before it, so a tripped guard stops the tick before the skill moves.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import skills
from moecare_tasks.data_flow import check_data_flow
from moecare_tasks.errors import InputError

if TYPE_CHECKING:
    from moecare_tasks.tree_spec import NodeSpec, TreeSpec

ENDS_RUNNING = ("timeout", "running_is_success", "running_is_failure")
"""Decorators that end a child which stays RUNNING."""


def check_tree(spec: TreeSpec) -> list[InputError]:
    """Every error of the whole-tree checks, in tree order."""
    errors = [*check_guards(spec.root), *check_contact_guarded(spec.root), *check_data_flow(spec)]
    return sorted(errors, key=lambda e: (e.mark.file, e.mark.line, e.mark.column))


def check_guards(root: NodeSpec) -> list[InputError]:
    """An error for each guard skill that nothing above it would ever end."""
    errors: list[InputError] = []

    def visit(node: NodeSpec, ended: bool) -> None:
        if node.kind == "skill":
            if not ended and skills.REGISTRY[node.skill].is_guard(node.params):
                errors.append(
                    InputError(
                        f"skill '{node.skill}' is a guard: it stays RUNNING while all is well, "
                        "so here the tree would never get past it",
                        node.mark,
                        "run it in a parallel (policy: one) beside the motion it guards, or "
                        "give it `condition: true` under 'with' to check once (SUCCESS or "
                        "FAILURE at once)",
                    )
                )
            return
        if node.kind == "parallel":
            ends = node.params["policy"] == "one"
        elif node.kind in ("sequence", "selector", "ensure"):
            ends = False
        else:  # a decorator passes on what is above it, unless it ends a running child itself
            ends = ended or node.kind in ENDS_RUNNING
        for child in node.children:
            visit(child, ends)

    visit(root, False)
    return errors


def check_contact_guarded(root: NodeSpec) -> list[InputError]:
    """An error for each skill that moves the fingers into a person with no guard beside it."""
    errors: list[InputError] = []

    def is_guard(node: NodeSpec) -> bool:
        return node.kind == "skill" and skills.REGISTRY[node.skill].is_guard(node.params)

    def visit(node: NodeSpec, guarded: bool) -> None:
        if node.kind == "skill":
            if skills.REGISTRY[node.skill].TOUCHES_PERSON and not guarded:
                errors.append(
                    InputError(
                        f"'{node.name}' ({node.skill}) moves the fingers into a person but has "
                        "no force guard beside it",
                        node.mark,
                        "run it under a parallel beside check_force: parallel: {policy: one, "
                        "children: [{skill: check_force, with: {force_limit_n: 3.0}}, "
                        f"{{skill: {node.skill}}}]}}",
                    )
                )
            return
        for index, child in enumerate(node.children):
            beside = node.kind == "parallel" and any(map(is_guard, node.children[:index]))
            visit(child, guarded or beside)

    visit(root, False)
    return errors
