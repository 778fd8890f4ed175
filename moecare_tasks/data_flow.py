"""Blackboard data flow of a resolved tree, checked at load time.

Every skill declares the blackboard keys it cannot run without (`Skill.NEEDS`, a subset of
its `READS`), the keys it writes (`WRITES`) and the ones it resets to nothing (`CLEARS`:
`select_probe` clears the previous probe's shape and contacts). The check walks the tree
once, carrying the set of keys that are certainly set when a node starts, on every path
through the tree, and reports each skill that may start without one of its needed keys.

The sets follow the composites' semantics, for each node both on success and on failure:

- a sequence starts each child with what its predecessor left on success; a selector with
  what its predecessor left on failure;
- the children of a parallel all start with what the parallel started with (a sibling's
  writes may come later in the same tick, or never), and only keys that every child (policy
  one) or some child (policy all) leaves on success count after it;
- an ensure runs its cleanup after either outcome of its child;
- repeat and retry run their child again on what it left, until nothing changes;
- a timeout, a `running_is_*` decorator or a failed parallel can stop a child halfway, so
  only what held before it (or on the child's failure) counts.

`None` stands for "this outcome cannot happen" (a `succeed` never fails), which every set
absorbs.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

import skills
from moecare_tasks.errors import InputError

if TYPE_CHECKING:
    from moecare_tasks.tree_spec import NodeSpec, TreeSpec

Keys = frozenset[str] | None
"""Keys certainly set at a point of the tree; None where the point is unreachable."""


def check_data_flow(spec: TreeSpec, provided: Iterable[str] = ()) -> list[InputError]:
    """An error for every skill of `spec` that may start without a key it needs.

    Args:
        spec: the resolved tree.
        provided: keys set on the blackboard before the tree starts (the runner sets none;
            a test may preset some).
    """
    flow = _Flow()
    flow.node(spec.root, frozenset(provided))
    return list(flow.errors.values())


def writers_of(key: str) -> list[str]:
    """The registered skills that write `key` (not just clear it), sorted."""
    return sorted(
        name for name, cls in skills.REGISTRY.items() if key in cls.WRITES and key not in cls.CLEARS
    )


def _meet(*sets: Keys) -> Keys:
    """Keys set on every one of the reachable outcomes (None if none is reachable)."""
    reachable = [s for s in sets if s is not None]
    return frozenset.intersection(*reachable) if reachable else None


class _Flow:
    def __init__(self) -> None:
        self.errors: dict[tuple[str, str], InputError] = {}

    def node(self, node: NodeSpec, before: Keys) -> tuple[Keys, Keys]:
        """(keys set after `node` succeeds, after it fails), given the keys set before it."""
        if before is None:
            return None, None
        kind = node.kind
        if kind == "skill":
            return self.skill(node, before)
        children = node.children
        if kind == "sequence":
            failures: list[Keys] = []
            state: Keys = before
            for child in children:
                state, failed = self.node(child, state)
                failures.append(failed)
            return state, _meet(*failures)
        if kind == "selector":
            successes: list[Keys] = []
            state = before
            for child in children:
                succeeded, state = self.node(child, state)
                successes.append(succeeded)
            return _meet(*successes), state
        if kind == "parallel":
            outcomes = [self.node(child, before) for child in children]
            successes = [s for s, _ in outcomes]
            if node.params["policy"] == "all":
                if any(s is None for s in successes):
                    success: Keys = None
                else:
                    added = frozenset().union(*(s - before for s in successes))
                    success = _meet(*successes) | added
            else:
                success = _meet(*successes)
            return success, _meet(before, *(f for _, f in outcomes), *successes)
        if kind == "ensure":
            child, cleanup = children
            succeeded, failed = self.node(child, before)
            after_success = self.node(cleanup, succeeded)
            after_failure = self.node(cleanup, failed)
            return after_success[0], _meet(after_failure[0], after_success[1], after_failure[1])
        (child,) = children
        if kind in ("repeat", "retry"):
            # The child runs again on what its last run left (success for repeat, failure for
            # retry) until the keys certainly set no longer shrink.
            again = 0 if kind == "repeat" else 1
            state = before
            while True:
                outcome = self.node(child, state)
                narrowed = _meet(state, outcome[again])
                if narrowed == state:
                    forever = kind == "repeat" and node.params["times"] == -1
                    return (None if forever else outcome[0]), outcome[1]
                state = narrowed
        succeeded, failed = self.node(child, before)
        if kind == "invert":
            return failed, succeeded
        if kind == "succeed":
            return _meet(succeeded, failed), None
        if kind == "fail":
            return None, _meet(succeeded, failed)
        if kind == "running_is_success":
            return _meet(succeeded, before), failed
        if kind in ("running_is_failure", "timeout"):
            return succeeded, _meet(failed, before)
        raise ValueError(f"unknown node kind {kind!r}")

    def skill(self, node: NodeSpec, before: frozenset[str]) -> tuple[Keys, Keys]:
        cls = skills.REGISTRY[node.skill]
        for key in cls.NEEDS:
            if key not in before:
                self.missing(node, key)
        kept = before - cls.CLEARS
        written = frozenset(cls.WRITES) - cls.CLEARS
        return kept | written, before

    def missing(self, node: NodeSpec, key: str) -> None:
        where = f" ('{node.name}')" if node.name != node.skill else ""
        writers = writers_of(key)
        if writers:
            hint = (
                f"{key} is written by {', '.join(writers)}: put one before it on every path "
                "(e.g. earlier in a sequence with it; a parallel sibling does not count)"
            )
        else:
            hint = "no registered skill writes it"
        message = (
            f"skill '{node.skill}'{where} needs {key} on the blackboard, "
            "but not every path through the tree writes it before"
        )
        self.errors.setdefault((str(node.mark), key), InputError(message, node.mark, hint))
