"""Build py_trees behaviour trees from validated tree specs (moecare_tasks.tree_spec)."""

from __future__ import annotations

from collections.abc import Callable

import py_trees

import skills
from moecare_tasks.tree_nodes import Ensure, Timeout
from moecare_tasks.tree_spec import NodeSpec, TreeSpec
from skills.base import SkillContext


def build_tree(spec: TreeSpec, context: SkillContext) -> py_trees.behaviour.Behaviour:
    """The py_trees behaviour tree of a validated spec; skills get `context`.

    Timeouts measure `context.rig.clock`.
    """
    return _build(spec.root, context)


def _build(node: NodeSpec, context: SkillContext) -> py_trees.behaviour.Behaviour:
    if node.kind == "skill":
        cls = skills.REGISTRY[node.skill]
        return cls(name=node.name, context=context, **node.params)
    children = [_build(child, context) for child in node.children]
    kind, name, params = node.kind, node.name, node.params
    if kind == "sequence":
        return py_trees.composites.Sequence(name, memory=params["memory"], children=children)
    if kind == "selector":
        return py_trees.composites.Selector(name, memory=params["memory"], children=children)
    if kind == "parallel":
        policy = (
            py_trees.common.ParallelPolicy.SuccessOnAll(synchronise=params["synchronise"])
            if params["policy"] == "all"
            else py_trees.common.ParallelPolicy.SuccessOnOne()
        )
        return py_trees.composites.Parallel(name, policy=policy, children=children)
    if kind == "ensure":
        return Ensure(name, child=children[0], cleanup=children[1])
    if kind == "timeout":
        return Timeout(name, children[0], params["seconds"], clock=lambda: context.rig.clock.now())
    decorators = py_trees.decorators
    child = children[0]
    if kind == "retry":
        return decorators.Retry(name, child, num_failures=params["times"])
    if kind == "repeat":
        return decorators.Repeat(name, child, num_success=params["times"])
    simple: dict[str, Callable[..., py_trees.behaviour.Behaviour]] = {
        "invert": decorators.Inverter,
        "succeed": decorators.FailureIsSuccess,
        "fail": decorators.SuccessIsFailure,
        "running_is_failure": decorators.RunningIsFailure,
        "running_is_success": decorators.RunningIsSuccess,
    }
    return simple[kind](name=name, child=child)
