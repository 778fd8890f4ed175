"""Care motions on the mapped surface: comb along a lane and pat, in contact under a closed
loop on the contact force (the plans are made by `skills.care_plans`).

The force guard beside them takes the more cautious (larger) of the wrist sensor's force and
the one estimated from the fingers' deformation (when perception gives it and it is fresh);
`pat` stops at it too, and `stroke`'s loop holds the source it is told (`pressing_and_drag`).
`stroke` and `pat` touch the person: a tree runs them in a parallel beside `check_force`, and
with a perception loop (capture, estimate_shape, estimate_contact) beside them for the
deformation force and the contacts, which keep conditioning the surface model as they go.
"""

from __future__ import annotations

from concurrent.futures import Future
from typing import Any

import numpy as np
from py_trees.common import Status

from moecare_tasks.rigs.interfaces import MotionRefused
from perception.care_paths import (
    covered_fraction,
    densified,
)
from skills import keys
from skills.base import Param, Skill, register
from skills.care_plans import CarePlan, Lane, lane_pose
from skills.force import contact_force
from skills.motion import ACCEL, MARK_WRITES, mark_on_subject
from skills.poses import finger_axis_points
from skills.ways import Leg, can_take

IN_BAND = 0.5
"""A contact force within this fraction of the target counts as held."""
PATH_STEP_M = 0.002
"""Spacing of the recorded contact paths, m."""
BACK_ALONG_M = (0.01, 0.02, 0.04, 0.08, 0.16)
"""How far back along its lane a stroke looks for a stand-off the arm can reach, m."""
BACK_STEP_M = 0.01
"""The way back along a lane: poses this far apart, m."""
RELEASED = 0.5
"""A caught stroke is free again when the drag falls below this fraction of `catch_drag_n`."""


FORCE_SOURCES = ("wrist", "deformation", "larger")


def pressing_and_drag(
    skill: Skill, normal: np.ndarray, max_age_s: float, source: str = "wrist"
) -> tuple[float, float]:
    """The contact force's part along the surface's outward `normal` (pressing) and the wrist
    sensor's part across it (drag: friction, caught strands), N (the skill declares
    keys.CONTACT_FORCE in READS).

    The pressing force is the wrist sensor's (`source` wrist), the fresh deformation
    estimate's (deformation; the wrist sensor's while none is fresh) or the larger of the two
    (larger). The deformation estimate's part across the normal is its direction's error more
    than a drag (on a frictionless stroke it reads up to twice the catch threshold), and while
    the hair drags the fingers its part along the normal reads high as well, so a rig with an
    accurate wrist sensor holds that one (README: haircare care motions)."""
    wrist = np.asarray(skill.context.rig.arm.wrench().force_n, float)
    along = float(wrist @ normal)
    drag = float(np.linalg.norm(wrist - along * normal))
    estimate = skill.read(keys.CONTACT_FORCE)
    fresh = estimate is not None and skill.context.rig.clock.now() - estimate[1] <= max_age_s
    if fresh and source != "wrist":
        deformed = float(np.asarray(estimate[0], float) @ normal)
        along = deformed if source == "deformation" else max(along, deformed)
    return max(0.0, along), drag


def speed_fraction(force_n: float, target_n: float, min_fraction: float) -> float:
    """The share of the stroke's speed at a force `force_n` held to `target_n` (N): 1 on the
    target, falling in proportion to the error to `min_fraction` at an error of the whole
    target and beyond."""
    error = min(abs(force_n - target_n) / target_n, 1.0)
    return 1.0 - (1.0 - min_fraction) * error


def care_metrics(plan: CarePlan) -> dict[str, Any]:
    """The session's figures from the records so far (see README: haircare care motions)."""
    records = plan.records
    figures: dict[str, Any] = {f"n_{plan.kind}s": len(records)}
    figures[f"{plan.kind}s_dropped"] = plan.dropped
    if not records:
        return figures
    in_contact = sum(r["n_contact_steps"] for r in records)
    figures[f"{plan.kind}_max_force_n"] = max(r["max_force_n"] for r in records)
    figures[f"{plan.kind}_force_in_band_fraction"] = (
        sum(r["n_in_band_steps"] for r in records) / in_contact if in_contact else 0.0
    )
    if plan.kind == "stroke":
        length = sum(r["length_m"] for r in records)
        figures["stroke_contact_fraction"] = (
            sum(r["contact_length_m"] for r in records) / length if length else 0.0
        )
        paths = [np.asarray(r["contact_path_m"]).reshape(-1, 3) for r in records]
        figures["scalp_coverage_fraction"] = covered_fraction(
            plan.surface_m, paths, plan.finger_width_m
        )
        figures["n_catches"] = sum(r.get("n_catches", 0) for r in records)
        figures["stroke_max_drag_n"] = max(r.get("max_drag_n", 0.0) for r in records)
    return figures


def report(skill: Skill, plan: CarePlan, record: dict[str, Any]) -> None:
    """Add one motion's record to the plan and the run's metrics."""
    plan.records.append(record)
    plan.current = None
    recorder = skill.context.recorder
    recorder.set_result(f"{plan.kind}s", plan.records)
    for key, value in care_metrics(plan).items():
        recorder.set_result(key, value)
    recorder.event(f"{plan.kind}_end", **{k: v for k, v in record.items() if "path" not in k})
    recorder.flush()


def fingertip(context: Any, T_base_tcp: np.ndarray) -> np.ndarray:
    """The fingertips' point on the MOE axis for a TCP pose, base frame, m."""
    return finger_axis_points(T_base_tcp, context.T_tcp_moe, context.finger_length_m)[-1]


CARE_READS = {
    keys.CARE_PLAN: "the care plan (the motion's record goes there)",
    keys.CARE_LANE: "the lane (or pat point) on the estimate",
    keys.SHAPE: "the latest fitted finger shape (deflection from the free shape)",
    keys.CONTACT_FORCE: "force estimated from finger deformation",
    keys.CONTACT_POINTS: "the latest contact points (they condition the surface model)",
}
CARE_WRITES = {
    keys.PROBE_FAILURE: "why the motion failed",
    keys.PROBE_STANDOFF: "the stand-off above where the fingers are (retract lifts there)",
    keys.ON_SUBJECT: MARK_WRITES,
    keys.RETRACT_PATH: "the way back along the lane to a stand-off the arm can reach",
}


class CareMotion(Skill):
    """Base of `stroke` and `pat`: the force, the contacts it collects for the surface model,
    the motion it starts and stops, and the stand-off it keeps above the fingers."""

    TOUCHES_PERSON = True
    READS = CARE_READS
    NEEDS = frozenset({keys.CARE_LANE, keys.CARE_PLAN})
    WRITES = CARE_WRITES

    def initialise(self) -> None:
        self.lane: Lane | None = self.read(keys.CARE_LANE)
        self.plan: CarePlan | None = self.read(keys.CARE_PLAN)
        self.stage = "descend"
        self.moving = False
        self.outcome: Status | None = None
        self.pending: list[np.ndarray] = []
        self.last_points: Any = None
        self.update_future: Future | None = None
        self.record: dict[str, Any] = {}
        self.started_s = self.context.rig.clock.now()
        if self.lane is None or self.plan is None:
            self.outcome = self.fail_probe(f"no lane or plan on the blackboard ({keys.CARE_LANE})")
        elif self.read(keys.PROBE_FAILURE):
            self.outcome = Status.FAILURE
            self.feedback_message = f"not started: {self.read(keys.PROBE_FAILURE)}"
        else:
            self.context.rig.arm.zero_wrench()  # out of contact still: tare the wrist sensor
            mark_on_subject(self)

    def phase(self) -> str:
        return {"descend": "approach", "lift": "retract"}.get(self.stage, self.PHASE)

    def go(self, T_base_tcp: np.ndarray, speed_mps: float) -> str | None:
        """Start a straight move; the refusal's message if the arm refuses it."""
        try:
            self.context.rig.arm.move_linear(T_base_tcp, speed_mps, self.params["accel_mps2"])
        except MotionRefused as exc:
            self.moving = False
            return f"motion refused: {exc}"
        self.moving = True
        return None

    def keep_standoff(self, s_m: float) -> None:
        """The stand-off above the lane at `s_m` is where the retract lifts to."""
        self.set_standoff(lane_pose(self.context, self.lane, s_m, -self.params["standoff_m"]))

    def set_standoff(self, T_base_tcp: np.ndarray) -> None:
        self.standoff_T = T_base_tcp
        self.write(keys.PROBE_STANDOFF, T_base_tcp)

    def collect_contacts(self, in_contact: bool) -> None:
        """Keep each new contact estimate made while in contact, for the surface model
        (with `condition_surface`)."""
        if not self.params["condition_surface"]:
            return
        points = self.read(keys.CONTACT_POINTS)
        if points is self.last_points:
            return
        self.last_points = points
        if in_contact and points is not None and len(points):
            self.pending.append(np.asarray(points, float).reshape(-1, 3))

    def condition_surface(self, normal: np.ndarray) -> None:
        """Condition the surface model on the contacts kept, in the background (one update
        at a time; later contacts wait for the next)."""
        if not self.pending or (self.update_future is not None and not self.update_future.done()):
            return
        points = np.vstack(self.pending)
        self.pending = []
        perception = self.context.perception
        self.update_future = self.context.submit(perception.add_contacts, points, -normal)
        self.context.recorder.event("care_contacts", n_points=len(points))

    def finish(self, status: Status, reason: str) -> Status:
        """End with `status`, recording the motion (once)."""
        self.stop_motion()
        if self.outcome is None and self.plan is not None:
            self.record.update(
                index=self.lane.index,
                ok=status == Status.SUCCESS,
                reason=reason,
                started_s=self.started_s,
                ended_s=self.context.rig.clock.now(),
            )
            report(self, self.plan, self.record)
        self.feedback_message = reason
        if status == Status.FAILURE:
            self.fail_probe(reason)
        self.outcome = status
        return status

    def stop_motion(self) -> None:
        if self.moving:
            self.context.rig.arm.stop()
            self.moving = False

    def terminate(self, new_status: Status) -> None:
        self.stop_motion()
        if self.outcome is None and new_status == Status.INVALID and self.plan is not None:
            self.finish(Status.INVALID, self.read(keys.PROBE_FAILURE) or "stopped")


FORCE_N = Param(float, 0.5, "N", 0.05, 3.0, doc="contact force to hold")
CONTACT_DEFLECTION = Param(
    float, 0.003, "m", 0.0002, 0.02, doc="finger deflection that counts as contact"
)
MAX_DEPTH = Param(float, 0.02, "m", 0.001, 0.05, doc="deepest press below the estimate's surface")
STANDOFF = Param(float, 0.03, "m", 0.005, 0.2, doc="stand-off to lift to at the end")
MAX_AGE = Param(float, 0.5, "s", 0.01, 5.0, doc="an older deformation estimate is not used")
CONDITION = Param(bool, True, doc="condition the surface model on the contacts seen")


@register
class Stroke(CareMotion):
    """Comb along the current lane in contact: from the stand-off above its start, descend
    along the normal (at `descend_speed_mps` from `slow_from_m` above the estimate) until
    the force reaches `start_fraction` of the target (well inside the band: a slide begun at
    first touch drags the fingers along while the force still builds), then slide along the lane
    while a closed loop, every tick, moves the pressing depth (below the estimate) to hold the
    contact force's part along the normal (from `force_source`, low-passed over
    `force_filter_s`) at `force_n`, deeper at most at
    `max_depth_rate_mps` and back at most at `max_lift_rate_mps` (a force too high is undone
    faster than one too low); lift to the stand-off at
    the end. Contact lost (the force below `lost_fraction` of the target) holds the progress
    along the lane and presses deeper to re-acquire it; none within `max_depth_m` ends the
    stroke with the reason, and so does `stall_s` in contact without progress along the
    lane. The contacts seen while in contact condition the surface model every
    `update_every_m` of the stroke.

    The slide is one continuous motion: every tick the target `lookahead_m` ahead on the
    lane, at the present depth, is streamed to the arm (`servo_linear`), which carries its
    speed into it; the TCP's speed is set so the fingertips move at `speed_mps` (on a convex
    head the TCP, farther out, moves faster than the tips), within the rig's speed limit.
    Where the force is off the target the fingers slow, down to `min_speed_fraction` of the
    speed at an error of the whole target, so that the depth, within its rate limits, keeps up
    with a surface that departs from the estimate.

    The loop holds the force's part along the estimate's normal (pressing); the wrist
    sensor's part across the normal is the drag (the hair's friction, caught strands). A drag
    above `catch_drag_n` is a catch: the fingers lift (at `max_depth_rate_mps`) and slow to
    `catch_speed_fraction` of the speed until the drag falls below half of it, then go on
    for `catch_pass_m` pressing no deeper than where the catch began, before the loop
    presses to the force freely again. A drag at `max_drag_n` stops the arm in the same tick
    and ends the stroke with the reason (the tree's retract lifts the fingers straight out).

    Where the arm refuses the line on part-way (a singularity or joint limit from the joint
    configuration the way in left it in, as at the nape), the stroke ends with the reason and
    the rest of its lane goes back at the head of the plan, when both the part combed and the
    rest are at least `resume_min_m` long: the way to the rest's start may bring the arm to a
    configuration that can follow it (each retry is shorter, so it ends)."""

    NAME = "stroke"
    PHASE = "stroke"
    PARAMS = {
        "force_n": FORCE_N,
        "force_source": Param(
            str, "wrist", choices=FORCE_SOURCES, doc="the pressing force the loop holds"
        ),
        "speed_mps": Param(float, 0.02, "m/s", 0.002, 0.05, doc="fingertip speed along the lane"),
        "descend_speed_mps": Param(
            float, 0.005, "m/s", 0.0005, 0.02, doc="speed along the normal to the first contact"
        ),
        "slow_from_m": Param(
            float, 0.01, "m", 0.0, 0.2, doc="descend slowly from this far above the estimate"
        ),
        "accel_mps2": Param(float, 0.5, "m/s^2", 0.01, 1.5, doc="TCP acceleration"),
        "gain_m_per_ns": Param(
            float, 0.06, "m/(N s)", 0.0, 0.2, doc="depth rate per newton of force error"
        ),
        "max_depth_rate_mps": Param(
            float, 0.005, "m/s", 0.0005, 0.05, doc="fastest deepening of the pressing depth"
        ),
        "max_lift_rate_mps": Param(
            float, 0.02, "m/s", 0.0005, 0.05, doc="fastest lift of the pressing depth"
        ),
        "force_filter_s": Param(
            float, 0.1, "s", 0.0, 1.0, doc="time constant of the low-pass on the held force"
        ),
        "max_depth_m": MAX_DEPTH,
        "start_fraction": Param(
            float, 0.75, "", 0.1, 1.0, doc="the slide starts at this fraction of the target"
        ),
        "lost_fraction": Param(
            float, 0.5, "", 0.0, 1.0, doc="a force below this fraction of the target is no contact"
        ),
        "contact_deflection_m": CONTACT_DEFLECTION,
        "lookahead_m": Param(
            float, 0.006, "m", 0.001, 0.05, doc="how far ahead along the lane the arm is aimed"
        ),
        "update_every_m": Param(
            float, 0.05, "m", 0.005, 1.0, doc="condition the surface after this much stroke"
        ),
        "stall_s": Param(
            float, 3.0, "s", 0.1, 60.0, doc="in contact this long without progress ends it"
        ),
        "catch_drag_n": Param(
            float, 0.4, "N", 0.05, 3.0, doc="a drag across the normal above this is a catch"
        ),
        "max_drag_n": Param(
            float, 1.0, "N", 0.1, 3.0, doc="largest drag: the stroke stops and ends there"
        ),
        "catch_speed_fraction": Param(
            float, 0.25, "", 0.05, 1.0, doc="fraction of speed_mps while caught"
        ),
        "catch_pass_m": Param(
            float,
            0.01,
            "m",
            0.0,
            0.05,
            doc="after a catch frees, press no deeper than where it began for this far",
        ),
        "min_speed_fraction": Param(
            float, 0.5, "", 0.05, 1.0, doc="fraction of speed_mps at a force error of the target"
        ),
        "resume_min_m": Param(
            float, 0.03, "m", 0.0, 0.5, doc="comb the rest of a lane refused part-way (0: never)"
        ),
        "standoff_m": STANDOFF,
        "max_age_s": MAX_AGE,
        "condition_surface": CONDITION,
    }

    def initialise(self) -> None:
        super().initialise()
        if self.outcome is not None:
            return
        if self.params["catch_drag_n"] >= self.params["max_drag_n"]:
            self.finish(
                Status.FAILURE,
                f"catch_drag_n {self.params['catch_drag_n']} N must be below max_drag_n "
                f"{self.params['max_drag_n']} N",
            )
            return
        lane = self.lane
        self.s = self.flushed_s = self.progress_s = self.progress_t = 0.0
        self.aimed: tuple[float, np.ndarray] = (0.0, np.full(3, np.inf))  # s, its fingertip
        self.depth = -self.params["standoff_m"]
        self.force_n: float | None = None  # low-passed
        self.max_force_n = self.max_drag_n = 0.0
        self.caught = False
        self.caught_depth_m = self.depth  # the pressing depth where the last catch began
        self.n_catches = 0
        self.pass_until_s = -1.0  # lane length up to which the fingers go on lifted
        self.lost_since: float | None = None
        self.last_t = self.context.rig.clock.now()
        self.samples: list[tuple[float, float, float, bool]] = []  # t, s, force, in contact
        self.path: list[np.ndarray] = []
        self.keep_standoff(0.0)
        # Down at the sliding speed to `slow_from_m` above the estimate, then slowly on.
        self.slow_started = False
        above = lane_pose(self.context, lane, 0.0, -self.params["slow_from_m"])
        refused = self.go(above, self.params["speed_mps"])
        if refused:
            self.finish(Status.FAILURE, refused)

    def descend_slowly(self) -> str | None:
        self.slow_started = True
        pressed = lane_pose(self.context, self.lane, 0.0, self.params["max_depth_m"])
        return self.go(pressed, self.params["descend_speed_mps"])

    def filtered_force(self, raw_n: float, dt: float) -> float:
        """The force low-passed over `force_filter_s` (the first reading as it is), N."""
        self.max_force_n = max(self.max_force_n, raw_n)
        tau = self.params["force_filter_s"]
        if self.force_n is None or tau <= 0:
            self.force_n = raw_n
        else:
            self.force_n += dt / (tau + dt) * (raw_n - self.force_n)
        return self.force_n

    def update(self) -> Status:
        if self.outcome is not None:
            return self.outcome
        if self.read(keys.PROBE_FAILURE):  # a guard ticked before this tripped: it stopped the arm
            return self.finish(Status.FAILURE, f"stopped: {self.read(keys.PROBE_FAILURE)}")
        context, params = self.context, self.params
        state = context.rig.arm.state()
        if state.fault:
            return self.finish(Status.FAILURE, f"arm fault: {state.fault}")
        now = context.rig.clock.now()
        dt, self.last_t = now - self.last_t, now
        normal = self.lane.at(self.s)[1]
        pressing_n, drag_n = pressing_and_drag(
            self, normal, params["max_age_s"], params["force_source"]
        )
        force_n = self.filtered_force(pressing_n, dt)
        shape = self.read(keys.SHAPE)
        deflected = shape is not None and shape.deflection_m >= params["contact_deflection_m"]
        target = params["force_n"]
        if self.stage == "descend":
            if force_n >= params["start_fraction"] * target:
                self.stage, self.progress_t = "slide", now
                point, normal = self.lane.at(0.0)
                self.depth = float(-(fingertip(context, state.T_base_tcp) - point) @ normal)
            elif not state.moving and not self.slow_started:
                refused = self.descend_slowly()
                return self.finish(Status.FAILURE, refused) if refused else Status.RUNNING
            elif not state.moving:
                return self.finish(
                    Status.FAILURE,
                    f"the force did not reach {params['start_fraction'] * target:.2f} N within "
                    f"{1e3 * params['max_depth_m']:.0f} mm below the estimate",
                )
            else:
                return Status.RUNNING
        if self.stage == "lift":
            return Status.RUNNING if state.moving else self.finish(Status.SUCCESS, self.summary())
        self.max_drag_n = max(self.max_drag_n, drag_n)
        if drag_n >= params["max_drag_n"]:
            self.stop_motion()
            # The retract lifts straight out along the normal, not back to the lane (which
            # would drag the strands along).
            lifted = state.T_base_tcp.copy()
            lifted[:3, 3] += (params["standoff_m"] + self.depth) * self.lane.at(self.s)[1]
            self.set_standoff(lifted)
            return self.finish(
                Status.FAILURE,
                f"caught: drag {drag_n:.2f} N reached the limit {params['max_drag_n']} N "
                f"{1e3 * self.s:.0f} mm along the lane",
            )
        self.notice_catch(drag_n)
        return self.slide(state, now, dt, force_n, deflected)

    def notice_catch(self, drag_n: float) -> None:
        """A drag above `catch_drag_n` starts a catch; one below half of it frees the fingers,
        which then go on lifted for `catch_pass_m`."""
        params = self.params
        if not self.caught and drag_n >= params["catch_drag_n"]:
            self.caught = True
            self.caught_depth_m = self.depth
            self.n_catches += 1
            self.context.recorder.event("stroke_catch", drag_n=drag_n, along_m=self.s)
        elif self.caught and drag_n < RELEASED * params["catch_drag_n"]:
            self.caught = False
            self.pass_until_s = self.s + params["catch_pass_m"]
            self.context.recorder.event("stroke_freed", drag_n=drag_n, along_m=self.s)

    def slide(self, state: Any, now: float, dt: float, force_n: float, deflected: bool) -> Status:
        context, params, lane = self.context, self.params, self.lane
        target = params["force_n"]
        easing = self.caught or self.s < self.pass_until_s  # lifted over a tangle: go on
        in_contact = force_n >= params["lost_fraction"] * target or deflected
        tip = fingertip(context, state.T_base_tcp)
        s_before = self.s
        self.s = max(self.s, lane.progress(tip, self.s))
        # Where the lane turns back near itself the nearest point can lag: the fingertips
        # near the streamed target's have come that far.
        ahead_s, ahead_tip = self.aimed
        near_m = np.linalg.norm(tip - ahead_tip)
        if near_m < 0.5 * params["lookahead_m"]:
            self.s = max(self.s, ahead_s - 0.5 * params["lookahead_m"])
        if ahead_s >= lane.length_m and near_m < 1e-3 and in_contact:
            self.s = lane.length_m  # at the lane's end (pressed in, it can lie nearer before it)
        if in_contact:
            self.record_step(now, force_n, self.s - s_before, tip)
        else:
            self.samples.append((now, self.s, force_n, False))
        self.collect_contacts(in_contact)
        if self.s - self.flushed_s >= params["update_every_m"]:
            self.flushed_s = self.s
            self.condition_surface(lane.at(self.s)[1])
        deeper, lift = params["max_depth_rate_mps"] * dt, params["max_lift_rate_mps"] * dt
        depth = self.depth + np.clip(
            params["gain_m_per_ns"] * (target - force_n) * dt, -lift, deeper
        )
        if self.caught:  # lift off the tangle
            depth = self.depth - deeper
        elif easing:  # past it: no deeper than where it caught
            depth = min(depth, max(self.depth, self.caught_depth_m))
        self.depth = float(np.clip(depth, -params["standoff_m"], params["max_depth_m"]))
        if self.s >= lane.length_m - 1e-3:
            return self.lift()
        if self.s - self.progress_s >= 1e-3 or not in_contact:
            self.progress_s, self.progress_t = self.s, now
        if now - self.progress_t > params["stall_s"]:
            return self.finish(
                Status.FAILURE,
                f"no progress along the lane for {params['stall_s']:.0f} s in contact, "
                f"{1e3 * self.s:.0f} mm along",
            )
        if easing:
            return self.go_on(state, params["catch_speed_fraction"] * params["speed_mps"])
        if in_contact:
            self.lost_since = None
        else:
            self.lost_since = now if self.lost_since is None else self.lost_since
            if self.depth >= params["max_depth_m"] - 1e-6:
                return self.finish(
                    Status.FAILURE,
                    f"lost contact {1e3 * self.s:.0f} mm along the lane and found none within "
                    f"{1e3 * params['max_depth_m']:.0f} mm below the estimate",
                )
        # Out of contact the progress holds and the fingers press deeper where they are.
        if in_contact:
            fraction = speed_fraction(force_n, target, params["min_speed_fraction"])
            return self.go_on(state, fraction * params["speed_mps"])
        return self.go_on(state, params["max_depth_rate_mps"], ahead_m=0.0)

    def go_on(self, state: Any, speed_mps: float, ahead_m: float | None = None) -> Status:
        """Stream the target `ahead_m` (`lookahead_m` when None) ahead along the lane at the
        present depth, the fingertips at `speed_mps`."""
        context, params, lane = self.context, self.params, self.lane
        ahead_m = params["lookahead_m"] if ahead_m is None else ahead_m
        ahead = min(lane.length_m, self.s + ahead_m)
        goal = lane_pose(context, lane, ahead, self.depth)
        self.aimed = (ahead, fingertip(context, goal))
        refused = self.stream(state.T_base_tcp, goal, speed_mps)
        if refused:
            self.resume_later()
            return self.finish(Status.FAILURE, f"{refused} ({1e3 * self.s:.0f} mm along)")
        self.keep_standoff(self.s)
        return Status.RUNNING

    def stream(self, T_now: np.ndarray, T_goal: np.ndarray, tip_speed_mps: float) -> str | None:
        """Re-target the motion under way at `T_goal`, the TCP at the speed that moves the
        fingertips at `tip_speed_mps` (within the rig's limit); the refusal's message if the
        arm refuses it."""
        context = self.context
        tip_m = np.linalg.norm(fingertip(context, T_goal) - fingertip(context, T_now))
        tcp_m = np.linalg.norm(T_goal[:3, 3] - T_now[:3, 3])
        ratio = tcp_m / tip_m if tip_m > 1e-6 else 1.0
        speed = min(tip_speed_mps * max(ratio, 1.0), context.rig.limits.speed_mps)
        try:
            context.rig.arm.servo_linear(T_goal, speed, self.params["accel_mps2"])
        except MotionRefused as exc:
            self.moving = False
            return f"motion refused: {exc}"
        self.moving = True
        return None

    def resume_later(self) -> None:
        """Put the rest of the lane, from the progress on, at the head of the plan (when the
        part combed and the rest are both `resume_min_m` long)."""
        lane, done = self.lane, self.s
        rest = lane.length_m - done
        least = self.params["resume_min_m"]
        if least <= 0 or done < least or rest < least:
            return
        point, normal = lane.at(done)
        after = lane.arc_m > done
        points = np.vstack([point, lane.points_m[after]])
        normals = np.vstack([normal, lane.normals[after]])
        self.plan.lanes.insert(0, Lane(lane.index, points, normals))
        self.context.recorder.event("lane_resumed", index=lane.index, from_m=done, rest_m=rest)

    def record_step(self, now: float, force_n: float, ds: float, tip: np.ndarray) -> None:
        self.samples.append((now, self.s, force_n, True))
        self.record["contact_length_m"] = self.record.get("contact_length_m", 0.0) + ds
        if not self.path or np.linalg.norm(tip - self.path[-1]) >= PATH_STEP_M:
            self.path.append(tip)

    def lift(self) -> Status:
        """At the lane's end: lift to the stand-off above it. Where the arm refuses that line
        (out of reach at the nape), the lane is still combed: the stroke succeeds and the
        tree's retract lifts (back along the lane, `standoff_back_along`, or off the subject
        by `ways_off`)."""
        self.stage = "lift"
        self.condition_surface(self.lane.at(self.s)[1])
        self.keep_standoff(self.lane.length_m)
        refused = self.go(
            lane_pose(self.context, self.lane, self.lane.length_m, -self.params["standoff_m"]),
            self.params["speed_mps"],
        )
        if refused:
            return self.finish(Status.SUCCESS, f"{self.summary()}; lift left to the retract")
        return Status.RUNNING

    def summary(self) -> str:
        r = self.figures()
        return (
            f"stroke {self.lane.index}: {1e3 * r['length_m']:.0f} mm, "
            f"{100 * r['contact_length_m'] / max(r['length_m'], 1e-9):.0f}% in contact, "
            f"max {r['max_force_n']:.2f} N"
        )

    def finish(self, status: Status, reason: str) -> Status:
        if self.outcome is None and self.plan is not None and self.lane is not None:
            self.condition_surface(self.lane.at(getattr(self, "s", 0.0))[1])
            self.record.update(self.figures())
            self.stop_motion()
            self.standoff_back_along()
        return super().finish(status, reason)

    def standoff_back_along(self) -> None:
        """Where the arm refuses the straight line from where it stopped to the stand-off kept
        (beside the base at the nape, where a stroke ends at a singularity, the stand-off is
        out of reach), keep the one above the nearest point `BACK_ALONG_M` back along the lane
        that the arm can reach back along the lane, the fingertips rising evenly to it (where
        the fingers stopped, beside the base, the stand-off height is what is out of reach;
        a straight line to it would cut through the curved head): the retract takes that
        way (`keys.RETRACT_PATH`)."""
        arm, standoff = self.context.rig.arm, getattr(self, "standoff_T", None)
        s = getattr(self, "s", 0.0)
        if standoff is None or s <= 0.0 or arm.can_reach(standoff):
            return  # (at the lane's start the stand-off is where the way in came)
        for back in BACK_ALONG_M:
            path = self.path_back(s, min(back, s))
            if can_take(arm, [Leg(T) for T in path]):
                self.set_standoff(path[-1])
                self.write(keys.RETRACT_PATH, path[:-1])
                self.context.recorder.event("standoff_back_along", index=self.lane.index,
                                            back_m=back, along_m=s)  # fmt: skip
                return
            if back >= s:
                return

    def path_back(self, s_m: float, back_m: float) -> list[np.ndarray]:
        """TCP poses every `BACK_STEP_M` back along the lane from `s_m` to `s_m - back_m`,
        the fingertips rising evenly from the present depth to the stand-off."""
        n = max(1, int(np.ceil(back_m / BACK_STEP_M)))
        standoff = -self.params["standoff_m"]
        poses = []
        for k in range(1, n + 1):
            d = back_m * k / n
            depth = self.depth + (standoff - self.depth) * d / back_m
            poses.append(lane_pose(self.context, self.lane, s_m - d, depth))
        return poses

    def figures(self) -> dict[str, Any]:
        samples = getattr(self, "samples", [])
        forces = np.array([f for _, _, f, c in samples if c])
        target = self.params["force_n"]
        in_band = np.abs(forces - target) <= IN_BAND * target
        times = [t for t, *_ in samples]
        return {
            "length_m": self.lane.length_m,
            "contact_length_m": self.record.get("contact_length_m", 0.0),
            "progress_m": getattr(self, "s", 0.0),
            "force_n": target,
            "n_steps": len(samples),
            "n_contact_steps": len(forces),
            "n_in_band_steps": int(in_band.sum()),
            "max_force_n": float(getattr(self, "max_force_n", 0.0)),
            "max_drag_n": float(getattr(self, "max_drag_n", 0.0)),
            "n_catches": getattr(self, "n_catches", 0),
            "slide_s": [times[0], times[-1]] if times else [],
            "contact_path_m": densified(np.array(getattr(self, "path", [])), PATH_STEP_M),
        }


@register
class Pat(CareMotion):
    """Pat the current point: from its stand-off, descend along the normal until the contact
    force reaches `force_n`, hold `hold_s`, lift back to the stand-off. Fails (and lifts, by
    the tree's retract) when no contact comes within `max_depth_m` below the estimate."""

    NAME = "pat"
    PHASE = "pat"
    PARAMS = {
        "force_n": FORCE_N,
        "speed_mps": Param(float, 0.005, "m/s", 0.0005, 0.02, doc="descent speed"),
        "lift_speed_mps": Param(float, 0.02, "m/s", 0.002, 0.1, doc="lift speed"),
        "accel_mps2": ACCEL,
        "hold_s": Param(float, 0.5, "s", 0.0, 10.0, doc="how long to rest at the force"),
        "max_depth_m": MAX_DEPTH,
        "standoff_m": STANDOFF,
        "max_age_s": MAX_AGE,
        "condition_surface": CONDITION,
    }

    def initialise(self) -> None:
        super().initialise()
        if self.outcome is not None:
            return
        self.forces: list[float] = []
        self.max_force_n = 0.0
        self.keep_standoff(0.0)
        refused = self.go(
            lane_pose(self.context, self.lane, 0.0, self.params["max_depth_m"]),
            self.params["speed_mps"],
        )
        if refused:
            self.finish(Status.FAILURE, refused)

    def update(self) -> Status:
        if self.outcome is not None:
            return self.outcome
        if self.read(keys.PROBE_FAILURE):
            return self.finish(Status.FAILURE, f"stopped: {self.read(keys.PROBE_FAILURE)}")
        params, now = self.params, self.context.rig.clock.now()
        state = self.context.rig.arm.state()
        force_n, _ = contact_force(self, params["max_age_s"])
        self.max_force_n = max(self.max_force_n, force_n)
        if self.stage == "descend":
            if force_n >= params["force_n"]:
                self.stop_motion()
                self.stage, self.hold_until_s = "hold", now + params["hold_s"]
            elif not state.moving:
                depth_mm = 1e3 * params["max_depth_m"]
                return self.finish(Status.FAILURE, f"no contact within {depth_mm:.0f} mm")
        if self.stage == "hold":
            self.forces.append(force_n)
            self.collect_contacts(True)
            if now >= self.hold_until_s:
                self.stage = "lift"
                self.condition_surface(self.lane.normals[0])
                standoff = lane_pose(self.context, self.lane, 0.0, -params["standoff_m"])
                refused = self.go(standoff, params["lift_speed_mps"])
                if refused:
                    return self.finish(Status.FAILURE, refused)
            return Status.RUNNING
        if self.stage == "lift" and not state.moving:
            return self.finish(
                Status.SUCCESS, f"pat {self.lane.index}: max {self.max_force_n:.2f} N"
            )
        return Status.RUNNING

    def finish(self, status: Status, reason: str) -> Status:
        if self.outcome is None and self.plan is not None and self.lane is not None:
            forces = np.array(getattr(self, "forces", []))
            target = self.params["force_n"]
            self.record.update(
                force_n=target,
                n_contact_steps=len(forces),
                n_in_band_steps=int((np.abs(forces - target) <= IN_BAND * target).sum()),
                max_force_n=float(getattr(self, "max_force_n", 0.0)),
                point_m=self.lane.points_m[0],
            )
        return super().finish(status, reason)
