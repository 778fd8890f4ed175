"""Skills that report to the run folder."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from py_trees.common import Status

from skills import keys
from skills.base import Param, Skill, register


def unclosed_probe_outcome(read: Callable[[str], Any]) -> tuple[bool, str, Any]:
    """(ok, reason, contacts) of a probe record that no `end_probe` closed, from the
    blackboard (`read(key)`, None when unset), when the tree has moved on from it: the next
    `select_probe` or the tree's end closes it. It succeeded if the surface took its contacts
    or if no skill recorded a failure (it touched and retracted in a tree without
    `update_surface`); a probe that a failure or the run's interruption cut short is failed."""
    failure = read(keys.PROBE_FAILURE) or ""
    ok = bool(read(keys.PROBE_OK)) or not failure
    return ok, failure, read(keys.CONTACT_POINTS)


@register
class EndProbe(Skill):
    """Close the current probe record (succeeded or failed, and why) and flush the run folder."""

    NAME = "end_probe"
    READS = {
        keys.PROBE_OK: "whether the probe conditioned the surface",
        keys.PROBE_FAILURE: "why it failed",
        keys.CONTACT_POINTS: "its contact points",
    }

    def update(self) -> Status:
        ok = bool(self.read(keys.PROBE_OK, False))
        reason = self.read(keys.PROBE_FAILURE) or ("" if ok else "probe did not finish")
        self.context.recorder.end_probe(ok, reason, self.read(keys.CONTACT_POINTS))
        return Status.SUCCESS


@register
class SaveResults(Skill):
    """Write everything measured so far to the run folder."""

    NAME = "save_results"

    def update(self) -> Status:
        self.context.recorder.flush()
        return Status.SUCCESS


@register
class ProbeBudget(Skill):
    """Condition: FAILURE once more probes have failed than allowed (the tree then aborts)."""

    NAME = "probe_budget"
    PARAMS = {"max_failed": Param(int, 10, "", 0, 1000, doc="failed probes tolerated")}

    def update(self) -> Status:
        failed = self.context.recorder.failed_probes()
        self.feedback_message = f"{failed} failed probe(s)"
        return Status.SUCCESS if failed <= self.params["max_failed"] else Status.FAILURE
