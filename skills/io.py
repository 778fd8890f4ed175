"""Skills that report to the run folder."""

from __future__ import annotations

from py_trees.common import Status

from skills import keys
from skills.base import Skill, register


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
