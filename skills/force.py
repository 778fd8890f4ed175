"""The force guard that runs beside every press."""

from __future__ import annotations

import numpy as np
from py_trees.common import Status

from skills import keys
from skills.base import Param, Skill, register


def contact_force(skill: Skill, max_age_s: float) -> tuple[float, str]:
    """(force, source): the larger of the wrist sensor's and the fresh deformation estimate, N
    (the skill declares keys.CONTACT_FORCE in READS)."""
    rig = skill.context.rig
    force_n, source = rig.arm.wrench().force_magnitude_n, "wrist sensor"
    estimate = skill.read(keys.CONTACT_FORCE)
    if estimate is not None and rig.clock.now() - estimate[1] <= max_age_s:
        deformation_n = float(np.linalg.norm(estimate[0]))
        if deformation_n > force_n:
            force_n, source = deformation_n, "finger deformation"
    return force_n, source


@register
class CheckForce(Skill):
    """Guard: RUNNING while the contact force is within the limit and the readings are fresh
    and valid; otherwise stops the arm in the same tick and fails. Run it in a parallel beside
    the motion it guards; with `condition: true` it checks once instead (SUCCESS at once when
    the force is fine), for use as a condition anywhere.

    The force is the more cautious (larger) of the wrist sensor's and the one estimated from
    the fingers' deformation, when perception provides it; the estimate trips it above
    `deformation_limit_n` (0: the same `force_limit_n`). While the hair drags the fingers
    along a stroke the estimate reads several times the true force (the bending of the drag
    taken for pressing), so the stroke's guard gives it a higher limit of its own; the wrist
    sensor's limit stays.
    """

    NAME = "check_force"
    PARAMS = {
        "force_limit_n": Param(float, 3.0, "N", 0.1, 20.0, doc="largest allowed contact force"),
        "max_age_s": Param(float, 0.5, "s", 0.01, 5.0, doc="readings older than this are stale"),
        "deformation_limit_n": Param(
            float, 0.0, "N", 0.0, 20.0, doc="limit on the deformation estimate (0: force_limit_n)"
        ),
        "require_camera": Param(bool, True, doc="also fail on a stale camera frame"),
        "condition": Param(bool, False, doc="check once: SUCCESS if fine (else a guard)"),
    }
    READS = {keys.CONTACT_FORCE: "force estimated from finger deformation, with its stamp"}
    WRITES = {keys.PROBE_FAILURE: "why the guard tripped"}

    def initialise(self) -> None:
        self.checked_stamp_s: float | None = None

    def update(self) -> Status:
        rig = self.context.rig
        now = rig.clock.now()
        max_age = self.params["max_age_s"]
        wrench = rig.arm.wrench()
        if now - wrench.stamp_s > max_age:
            return self._trip(f"stale wrench: {now - wrench.stamp_s:.2f} s old (limit {max_age} s)")
        if self.params["require_camera"]:
            frame = rig.camera.latest()
            if frame is None:
                return self._trip("no camera frame")
            if now - frame.stamp_s > max_age:
                return self._trip(
                    f"stale camera frame: {now - frame.stamp_s:.2f} s old (limit {max_age} s)"
                )
            if frame.stamp_s != self.checked_stamp_s:
                self.checked_stamp_s = frame.stamp_s
                if not frame.depth_is_finite():
                    return self._trip("camera frame with non-finite depth (NaN or inf)")
        limit = self.params["force_limit_n"]
        force_n, source = contact_force(self, max_age)
        self.context.recorder.event("force", force_n=force_n, source=source)
        if wrench.force_magnitude_n > limit:
            return self._trip(
                f"force {wrench.force_magnitude_n:.2f} N (wrist sensor) above the limit {limit} N"
            )
        own = self.params["deformation_limit_n"] or limit
        if source != "wrist sensor" and force_n > own:
            return self._trip(f"force {force_n:.2f} N ({source}) above the limit {own} N")
        self.feedback_message = f"{force_n:.2f} N"
        return Status.SUCCESS if self.params["condition"] else Status.RUNNING

    @classmethod
    def is_guard(cls, params: dict) -> bool:
        return not params["condition"]

    def _trip(self, message: str) -> Status:
        self.context.rig.arm.stop()
        self.context.recorder.event("guard_tripped", reason=message)
        return self.fail_probe(message)
