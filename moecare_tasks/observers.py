"""What the runner tells a run's observers: a recording, a progress display, the report sheet.

An observer watches a `runner.Session` through its public attributes (rig, folder, tree,
context, config); it must not move the rig or change the tree. The runner calls `started`
once the session is built, `ticked` after every control step (tree tick and rig step) and
`finished` once the run folder holds its final metrics, before the rig is closed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from moecare_tasks.runner import Session


class RunObserver(Protocol):
    """Watches one run (see the module docstring)."""

    def started(self, session: Session) -> None:
        """The session is built; nothing has ticked yet."""
        ...

    def ticked(self, session: Session) -> None:
        """One control period has passed (the tree ticked, the rig stepped)."""
        ...

    def finished(self, session: Session) -> None:
        """The run is over and its folder written (`session.folder.metrics` is final)."""
        ...
