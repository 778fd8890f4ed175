"""py_trees nodes that the tree language needs and py_trees lacks.

- `Ensure`: runs a child, then always runs a cleanup child to completion (retract after a
  press, whether the press succeeded or failed) and passes the child's status through.
- `Timeout`: py_trees' timeout measures wall time; this one measures the rig's clock, so a
  simulated rig running faster or slower than real time times out in rig seconds.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import py_trees
from py_trees.behaviour import Behaviour
from py_trees.common import Status


class Ensure(py_trees.composites.Composite):
    """Tick `child`; when it ends (success or failure) tick `cleanup` to completion.

    Returns the child's status once the cleanup has succeeded, FAILURE if the cleanup fails,
    RUNNING while either runs. The cleanup starts in the same tick the child ends. When
    preempted (stopped with INVALID) it stops whichever of the two is running and does not
    start the cleanup: a preempting caller must make the rig safe itself.

    Wrap time limits around the child, not around the guard: a timeout that stops the guard
    is a preemption and skips the cleanup.

    Args:
        name: the node's name.
        child: the main behaviour.
        cleanup: the behaviour that must run after it.
    """

    def __init__(self, name: str, child: Behaviour, cleanup: Behaviour):
        super().__init__(name=name, children=[child, cleanup])
        self.child_status: Status | None = None

    def tick(self) -> Iterator[Behaviour]:
        if self.status != Status.RUNNING:
            for node in self.children:
                if node.status != Status.INVALID:
                    node.stop(Status.INVALID)
            self.child_status = None
            self.initialise()
        child, cleanup = self.children
        if self.child_status is None:
            self.current_child = child
            yield from child.tick()
            if child.status == Status.RUNNING:
                self.status = Status.RUNNING
                self.feedback_message = f"running {child.name}"
                yield self
                return
            self.child_status = child.status
        self.current_child = cleanup
        yield from cleanup.tick()
        if cleanup.status == Status.RUNNING:
            self.status = Status.RUNNING
            self.feedback_message = f"cleaning up ({child.name} {self.child_status.value})"
            yield self
            return
        if cleanup.status == Status.SUCCESS:
            new_status = self.child_status
            self.feedback_message = f"{child.name} {new_status.value}, cleanup done"
        else:
            new_status = Status.FAILURE
            self.feedback_message = f"cleanup {cleanup.name} failed"
        self.stop(new_status)
        yield self

    def stop(self, new_status: Status = Status.INVALID) -> None:
        if new_status == Status.INVALID:
            self.child_status = None
        super().stop(new_status)


class Timeout(py_trees.decorators.Decorator):
    """Stop the child and fail when it has run for `duration_s` of rig time.

    Args:
        name: the node's name.
        child: the decorated behaviour.
        duration_s: the time limit, s.
        clock: the rig clock's `now`, s.
    """

    def __init__(self, name: str, child: Behaviour, duration_s: float, clock: Callable[[], float]):
        super().__init__(name=name, child=child)
        self.duration_s = duration_s
        self.clock = clock
        self.deadline_s = 0.0

    def initialise(self) -> None:
        self.deadline_s = self.clock() + self.duration_s
        self.feedback_message = ""

    def update(self) -> Status:
        if self.decorated.status != Status.RUNNING:
            return self.decorated.status
        remaining_s = self.deadline_s - self.clock()
        if remaining_s <= 0.0:
            self.feedback_message = f"timed out after {self.duration_s:g} s"
            self.decorated.stop(Status.INVALID)
            return Status.FAILURE
        self.feedback_message = f"{remaining_s:.1f} s left"
        return Status.RUNNING
