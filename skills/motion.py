"""Motion skills: move home, set the finger posture, go to the stand-off, press, retract.

Every motion a skill starts is stopped in `terminate()` if it is still running, whether the
skill ended on its own, failed, or was preempted.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from py_trees.common import Status

from moecare_tasks.rigs.interfaces import ArmState, MotionRefused
from skills import keys
from skills.base import Param, Skill, register
from skills.poses import (
    approach_pose,
    finger_axis_points,
    position_error_m,
    translated_along_tool_z,
)
from skills.ways import (
    ARRIVAL_TOLERANCE_M,
    Leg,
    across_clearance_m,
    backed_off,
    can_take,
    duration_s,
    followable,
    hop_legs,
    lifted_to,
    slowed_near_surface,
    transit_legs,
    ways_off,
)

SPEED = Param(float, 0.05, "m/s", 0.001, 0.25, doc="TCP speed")
ACCEL = Param(float, 0.25, "m/s^2", 0.01, 1.5, doc="TCP acceleration")
LEAVE = Param(
    float, 0.03, "m", 0.005, 0.1, doc="first back off this far where the fingers may be on it"
)
LEAVE_SPEED = Param(float, 0.01, "m/s", 0.001, 0.05, doc="speed of that back-off")
LEAVE_READS = "why the fingers may be on the subject ('' if not)"
LEAVE_WRITES = "cleared once backed off the subject"
MARK_WRITES = "set as it starts: the fingers may be on the subject until a retract"


class MotionSkill(Skill):
    """Base of skills that move the TCP through one or more legs.

    Subclasses give `motion_goal()` (one straight line) or `motion_legs()`; they may add
    per-tick checks in `check()` and decide what arrival at the last leg means in `arrived()`
    (success by default). A travel (`STARTS_CLEAR`, with `leave_m` and `leave_speed_mps` among
    its parameters) never starts on the subject: where the last press or care motion may have
    left the fingers there (`keys.ON_SUBJECT`: its retract was refused), it first backs off
    slowly (`ways_off`) and plans its legs from there; where the arm refuses every way off,
    it fails without moving.
    """

    STOPPED = "the arm stopped before reaching its goal"
    STARTS_CLEAR: ClassVar[bool] = False

    def __init__(self, name: str, context: Any, **params: Any):
        super().__init__(name, context, **params)
        self.goal: np.ndarray | None = None
        self.legs: list[Leg] = []
        self.moving = self.leaving = False

    def phase(self) -> str | None:
        """`retract` while a travel backs off the subject first, else `PHASE`."""
        return "retract" if self.leaving else self.PHASE

    def motion_goal(self) -> np.ndarray | None:
        """The TCP goal pose for this activation, or None (failure, feedback set)."""
        raise NotImplementedError

    def motion_legs(self) -> list[Leg] | None:
        """The legs of this activation, or None (failure, feedback set)."""
        goal = self.motion_goal()
        return None if goal is None else [Leg(goal)]

    def check(self, state: ArmState) -> Status | None:
        """A status to end with this tick (after stopping what must stop), or None to go on."""
        return None

    def arrived(self) -> Status:
        return Status.SUCCESS

    def failed(self, message: str) -> Status:
        self.feedback_message = message
        return Status.FAILURE

    def probe_failed(self) -> str:
        """Why the current probe has failed ('' if it has not), for skills that can fail it:
        a guard ticked before this skill may have tripped in this very tick."""
        return self.read(keys.PROBE_FAILURE) or "" if keys.PROBE_FAILURE in self.WRITES else ""

    def initialise(self) -> None:
        self.moving, self.goal, self.leaving = False, None, False
        if self.probe_failed():
            self.feedback_message = f"not started: {self.probe_failed()}"
            self.legs = []
            return
        on_subject = self.read(keys.ON_SUBJECT) if self.STARTS_CLEAR else None
        if on_subject:
            self.legs, self.leaving = self.leave_subject(on_subject), True
        else:
            self.legs = self.motion_legs() or []
        if self.legs:
            self._start_leg()

    def leave_subject(self, why: str) -> list[Leg]:
        """The slow back-off off the subject (`why` the fingers may be on it), or [] where the
        arm refuses every way off (failure, feedback set)."""
        arm = self.context.rig.arm
        here = arm.state().T_base_tcp
        ways = ways_off(self.context, here, self.params["leave_m"])
        way = next((T for T in ways if can_take(arm, [Leg(T)])), None)
        if way is None:
            self.failed(f"not started: {why}, and the arm refuses every way off it")
            return []
        self.context.recorder.event("leave_subject", skill=self.name, reason=why)
        return [Leg(way, speed_mps=self.params["leave_speed_mps"])]

    def _start_leg(self) -> Status | None:
        """Start the next leg; on refusal, the failure status (goal cleared)."""
        leg = self.legs.pop(0)
        arm = self.context.rig.arm
        move = arm.move_joint if leg.joint else arm.move_linear
        speed = self.params["speed_mps"] if leg.speed_mps is None else leg.speed_mps
        try:
            move(leg.pose, speed, self.params["accel_mps2"])
        except MotionRefused as exc:
            self.goal = None
            return self.failed(f"motion refused: {exc}")
        self.goal, self.moving = leg.pose, True
        return None

    def update(self) -> Status:
        if self.goal is None:
            return Status.FAILURE
        if self.probe_failed():
            # Stopped already by the guard that failed the probe; start no further leg.
            self.stop_motion()
            self.feedback_message = f"stopped: {self.probe_failed()}"
            return Status.FAILURE
        state = self.context.rig.arm.state()
        if state.fault:
            return self.failed(f"arm fault: {state.fault}")
        early = self.check(state)
        if early is not None:
            return early
        if state.moving:
            return Status.RUNNING
        self.moving = False
        if position_error_m(state.T_base_tcp, self.goal) > ARRIVAL_TOLERANCE_M:
            return self.failed(self.STOPPED)
        if self.leaving:  # off the subject: now the legs from here
            self.leaving = False
            self.write(keys.ON_SUBJECT, "")
            self.legs = self.motion_legs() or []
            if not self.legs:
                self.goal = None
                return Status.FAILURE
        if self.legs:
            return self._start_leg() or Status.RUNNING
        return self.arrived()

    def stop_motion(self) -> None:
        if self.moving:
            self.context.rig.arm.stop()
            self.moving = False

    def terminate(self, new_status: Status) -> None:
        self.stop_motion()


def mark_on_subject(skill: Skill) -> None:
    """Set `keys.ON_SUBJECT` as a motion into the subject starts (the skill declares it in
    WRITES, `MARK_WRITES`): until a retract arrives, travels start by backing off."""
    skill.write(keys.ON_SUBJECT, f"the last {skill.NAME} may have left the fingers on the subject")


@register
class MoveHome(MotionSkill):
    """Move the TCP to the configured home pose: first straight up to the home height (so the
    fingers leave the subject the way they came) where the arm can, then a joint-space move
    across to home."""

    NAME = "move_home"
    PHASE = "travel"
    STARTS_CLEAR = True
    PARAMS = {
        "speed_mps": SPEED,
        "accel_mps2": ACCEL,
        "lift_first": Param(bool, True, doc="rise to the home height before moving across"),
        "leave_m": LEAVE,
        "leave_speed_mps": LEAVE_SPEED,
    }
    READS = {keys.ON_SUBJECT: LEAVE_READS}
    WRITES = {keys.ON_SUBJECT: LEAVE_WRITES}

    def motion_legs(self) -> list[Leg]:
        home = np.asarray(self.context.home_T_base_tcp, float)
        here = self.context.rig.arm.state().T_base_tcp
        lift = lifted_to(here, home[2, 3]) if self.params["lift_first"] else None
        legs = [leg for leg in (lift, Leg(home, joint=True)) if leg is not None]
        # Where the arm cannot rise straight up (a stopped motion may leave it beside a
        # singularity), the joint move alone brings it home.
        if lift is not None and not can_take(self.context.rig.arm, legs):
            return legs[1:]
        return legs


@register
class Probe(MotionSkill):
    """Move to the stand-off pose above the current probe target, fingers along -normal.

    By default it travels at the home height (taken to be clear of the subject): straight up,
    joint-space moves home and across to above the stand-off (already turned to the
    approach), and straight down to it; so no straight line between probes on two sides of
    the subject cuts through it, and no turn crosses a wrist singularity (a joint move
    straight from one side to the other can swing the arm out of the workspace).

    Without `via_home`, it takes the quickest way the arm accepts (by `duration_s`, slow
    stretches included) among: the transit without the home pose, joint or straight across at
    the home height; a hop straight across (to `approach_m` back along the approach, after
    backing off as far from where it is if it must); and the transits, through the home pose
    too, after a back-off (`backed_off`: beside the subject a straight rise would skim it,
    slowly); and only ways from whose joint configuration at the stand-off the arm can go on
    through the poses on `keys.PROBE_THEN` (the press, a lane), or where none can, those from
    which it can go on through the most of them. A way straight across is taken
    only where it keeps the fingers `hop_clearance_m` clear of the estimate, less
    `clearance_std` of its standard deviations, all along: between probes on the same side of
    the subject there is no need to rise to the home height.

    Wherever a straight leg brings the fingers within `near_clearance_m` of the surface
    estimate, less `clearance_std` of its standard deviations, it slows to `near_speed_mps`:
    the estimate may be wrong (a gown hides the arm), and the force guard beside the approach
    can only stop a collision it sees coming on slowly.
    """

    NAME = "probe"
    PHASE = "travel"
    PARAMS = {
        "standoff_m": Param(
            float, 0.03, "m", 0.005, 0.2, doc="fingertip clearance above the target"
        ),
        "speed_mps": SPEED,
        "accel_mps2": ACCEL,
        "transit": Param(bool, True, doc="travel at the home height (else one straight line)"),
        "via_home": Param(
            bool, True, doc="transit through the home pose (else straight across when the arm can)"
        ),
        "approach_m": Param(
            float, 0.0, "m", 0.0, 0.3, doc="without via_home: the last leg, along the approach"
        ),
        "near_clearance_m": Param(
            float, 0.04, "m", 0.0, 0.3, doc="slow down where the fingers come this close"
        ),
        "near_speed_mps": Param(float, 0.01, "m/s", 0.001, 0.05, doc="speed near the surface"),
        "hop_clearance_m": Param(
            float, 0.03, "m", 0.0, 0.3, doc="without via_home: hop across if this clear (0: never)"
        ),
        "clearance_std": Param(
            float, 2.0, "", 0.0, 5.0, doc="standard deviations of the estimate allowed for"
        ),
        "leave_m": LEAVE,
        "leave_speed_mps": LEAVE_SPEED,
    }
    STARTS_CLEAR = True
    READS = {
        keys.PROBE_TARGET: "the point to probe and its outward normal",
        keys.PROBE_THEN: "without via_home: the moves after the stand-off a way must allow",
        keys.ON_SUBJECT: LEAVE_READS,
    }
    NEEDS = frozenset({keys.PROBE_TARGET})
    WRITES = {
        keys.PROBE_STANDOFF: "the stand-off TCP pose, once reached (retract returns here)",
        keys.PROBE_FAILURE: "why the probe failed",
        keys.ON_SUBJECT: LEAVE_WRITES,
    }

    def failed(self, message: str) -> Status:
        return self.fail_probe(message)

    def motion_legs(self) -> list[Leg] | None:
        target = self.read(keys.PROBE_TARGET)
        if target is None:
            self.feedback_message = f"no probe target on the blackboard ({keys.PROBE_TARGET})"
            return None
        standoff = approach_pose(
            target.point_base_m,
            target.normal_base,
            self.params["standoff_m"],
            self.context.T_tcp_moe,
            self.context.finger_length_m,
            target.reference_x,
        )
        here = self.context.rig.arm.state().T_base_tcp
        context, params = self.context, self.params
        n_std = params["clearance_std"]

        def clearance(points: np.ndarray) -> np.ndarray:
            return context.perception.surface_clearance(points, n_std)

        def fingers(T: np.ndarray) -> np.ndarray:
            return finger_axis_points(T, context.T_tcp_moe, context.finger_length_m)

        def slowed(legs: list[Leg]) -> list[Leg]:
            return slowed_near_surface(
                here, legs, clearance, fingers, params["near_clearance_m"], params["near_speed_mps"]
            )

        if not params["transit"]:
            return slowed([Leg(standoff)])
        home = np.asarray(context.home_T_base_tcp, float)
        through_home = transit_legs(here, standoff, home, via_home=True)
        if params["via_home"]:
            return slowed(through_home)
        approach_m = params["approach_m"]
        # Joint moves across at the home height, taken to be clear of the subject; the
        # straight ways are taken only where the estimate says they are.
        ways = [transit_legs(here, standoff, home, False, approach_m)]
        straight = hop_legs(here, standoff, approach_m) if params["hop_clearance_m"] else []
        straight.append(transit_legs(here, standoff, home, False, approach_m, True))
        # Backed off first (beside the subject a rise would skim it, slowly), then across at
        # the home height, or through the home pose where the arm refuses a move across.
        for backed in backed_off(here, approach_m):
            for via in (False, True):
                ways.append([Leg(backed), *transit_legs(backed, standoff, home, via, approach_m)])
            straight.append(
                [Leg(backed), *transit_legs(backed, standoff, home, False, approach_m, True)]
            )
        ways += [
            way
            for way in straight
            if across_clearance_m(here, way, clearance, fingers) >= params["hop_clearance_m"]
        ]
        # Ways reach the stand-off in different joint configurations: only those from which
        # the moves after it (the press, the lane) pass no singularity or joint limit; where
        # none does, those from which the arm can follow the most of them.
        arm = context.rig.arm
        then = [Leg(np.asarray(T, float)) for T in self.read(keys.PROBE_THEN) or []]
        taken = [way for way in ways if can_take(arm, way + then)]
        if not taken:
            accepted = [way for way in (*ways, through_home) if can_take(arm, way)]
            if not accepted:
                # Travelling part of a way the arm then refuses only wastes the time (a lane's
                # rest at the nape, whose stand-off the arm cannot reach from the home height).
                self.feedback_message = "the arm refuses every way to the stand-off"
                self.fail_probe(self.feedback_message)
                return None
            followed = [followable(arm, way, then) for way in accepted]
            most = max(followed)
            taken = [way for way, n in zip(accepted, followed, strict=True) if n == most > 0]
        if not taken:
            return slowed(through_home)
        return min(
            (slowed(way) for way in taken),
            key=lambda way: duration_s(here, way, params["speed_mps"], params["accel_mps2"]),
        )

    def phase(self) -> str:
        """`retract` while it backs off the subject, `approach` on the last leg (down to the
        stand-off), `travel` before it."""
        if self.leaving:
            return super().phase()
        return "approach" if self.moving and not self.legs else "travel"

    def arrived(self) -> Status:
        self.write(keys.PROBE_STANDOFF, self.goal)
        return Status.SUCCESS


@register
class Retract(MotionSkill):
    """Back off to the current probe's stand-off pose; runs after every press (through the
    poses of `keys.RETRACT_PATH` where the stroke before left a way back along its lane to a
    stand-off the arm can reach, and the arm takes them). Without a
    stand-off (the approach was stopped on its way, say by its force guard), or where the arm
    refuses the straight line to it (a joint limit or singularity on the way, as at the nape
    after a stroke), it backs off up the tool axis from where the arm is, the way the fingers
    came: as far as the stand-off is, at least `backoff_m`; where the arm refuses that too
    (under the back of the head the fingers point up, and up the axis goes down out of the
    workspace), straight off the surface estimate or level against the tool axis, or half as
    far (`ways_off`)."""

    NAME = "retract"
    PHASE = "retract"
    PARAMS = {
        "speed_mps": SPEED,
        "accel_mps2": ACCEL,
        "backoff_m": Param(
            float, 0.03, "m", 0.0, 0.1, doc="back-off up the tool axis without a stand-off"
        ),
    }
    READS = {
        keys.PROBE_STANDOFF: "the stand-off TCP pose of the current probe",
        keys.RETRACT_PATH: "the poses to pass through on the way there (else a straight line)",
        keys.ON_SUBJECT: "why the fingers may be on the subject ('' once off it)",
    }
    WRITES = {
        keys.ON_SUBJECT: "cleared on arrival: the fingers are off the subject",
        keys.RETRACT_PATH: "cleared: each path is taken once",
    }

    def __init__(self, name: str, context: Any, **params: Any):
        super().__init__(name, context, **params)
        self.path: list[np.ndarray] = []

    def initialise(self) -> None:
        self.path = [np.asarray(T, float) for T in self.read(keys.RETRACT_PATH) or []]
        self.write(keys.RETRACT_PATH, None)
        self.nothing_to_do = (
            self.read(keys.PROBE_STANDOFF) is None and self.params["backoff_m"] <= 0
        )
        if self.nothing_to_do:
            self.feedback_message = "no stand-off reached and no back-off: nothing to do"
            self.goal, self.moving = None, False
            return
        super().initialise()

    def motion_legs(self) -> list[Leg] | None:
        """Through the path to the stand-off where one is given and the arm takes it, else
        straight to the stand-off where the arm accepts that, else the back-off of
        `back_off_goal`; none (success, as it is) where the arm refuses the stand-off and the
        fingers are already off the subject (a travel that failed before leaving its last
        one: backing off again would only wander away)."""
        arm, standoff = self.context.rig.arm, self.read(keys.PROBE_STANDOFF)
        standoff = None if standoff is None else np.asarray(standoff, float)
        if self.path and standoff is not None:
            legs = [Leg(T) for T in (*self.path, standoff)]
            if can_take(arm, legs):
                return legs
        if standoff is not None and arm.can_reach(standoff):
            return [Leg(standoff)]
        if self.read(keys.ON_SUBJECT) == "":
            self.nothing_to_do = True
            self.feedback_message = "off the subject already; the stand-off is out of reach"
            return None
        return [Leg(self.back_off_goal(standoff))]

    def back_off_goal(self, standoff: np.ndarray | None) -> np.ndarray:
        """Where the arm refuses the stand-off (or there is none): the first way off the
        subject it accepts (`ways_off`), as far as the stand-off is, at least `backoff_m`."""
        arm = self.context.rig.arm
        here = arm.state().T_base_tcp
        backoff = self.params["backoff_m"]
        if standoff is not None:
            backoff = max(backoff, float(np.linalg.norm(standoff[:3, 3] - here[:3, 3])))
            self.context.recorder.event(
                "retract_backs_off", skill=self.name, backoff_m=backoff,
                reason="the arm refuses the straight line to the stand-off",
            )  # fmt: skip
        ways = ways_off(self.context, here, backoff)
        return next((T for T in ways if arm.can_reach(T)), ways[0] if ways else here)

    def update(self) -> Status:
        return Status.SUCCESS if self.nothing_to_do else super().update()

    def arrived(self) -> Status:
        self.write(keys.ON_SUBJECT, "")
        return Status.SUCCESS


@register
class Press(MotionSkill):
    """Advance along the approach (tool +z) until contact shows in the finger shape, the
    press force is reached (success), or the depth limit passes without contact (failure).
    With `free_speed_mps` above `speed_mps` it goes faster where the surface estimate leaves
    the fingers clear, and at `speed_mps` from where contact may come."""

    NAME = "press"
    PHASE = "press"
    TOUCHES_PERSON = True
    STOPPED = "the press was stopped before its depth limit"
    PARAMS = {
        "speed_mps": Param(float, 0.005, "m/s", 0.0005, 0.02, doc="approach speed"),
        "accel_mps2": ACCEL,
        "max_depth_m": Param(float, 0.04, "m", 0.001, 0.08, doc="travel limit from the start pose"),
        "press_force_n": Param(float, 1.5, "N", 0.1, 10.0, doc="force at which the press is done"),
        "contact_deflection_m": Param(
            float, 0.003, "m", 0.0002, 0.02, doc="finger deflection that counts as contact"
        ),
        "free_speed_mps": Param(
            float, 0.005, "m/s", 0.0005, 0.05, doc="speed while clear of the estimate"
        ),
        "near_clearance_m": Param(
            float, 0.01, "m", 0.0, 0.1, doc="below this clearance the press goes at speed_mps"
        ),
        "clearance_std": Param(
            float, 2.0, "", 0.0, 5.0, doc="standard deviations of the estimate allowed for"
        ),
    }
    READS = {
        keys.SHAPE: "the latest fitted finger shape (deflection from the free shape)",
        keys.CONTACT_FORCE: "force estimated from finger deformation",
    }
    WRITES = {
        keys.PROBE_FAILURE: "why the press failed",
        keys.FREE_PATH: "the fingertips' path, when the press touched nothing",
        keys.ON_SUBJECT: MARK_WRITES,
    }

    def motion_goal(self) -> np.ndarray:
        arm = self.context.rig.arm
        mark_on_subject(self)
        arm.zero_wrench()
        self.start_T_base_tcp = arm.state().T_base_tcp.copy()
        return translated_along_tool_z(self.start_T_base_tcp, self.params["max_depth_m"])

    def motion_legs(self) -> list[Leg]:
        """One straight line; where the fingers are farther from the surface estimate than
        `near_clearance_m` (less `clearance_std` of its standard deviations) it goes at
        `free_speed_mps`, nearer at `speed_mps` (the speed at which contact may come)."""
        goal = self.motion_goal()
        params, context = self.params, self.context
        if params["free_speed_mps"] <= params["speed_mps"]:
            return [Leg(goal)]
        n_std = params["clearance_std"]
        return slowed_near_surface(
            self.start_T_base_tcp,
            [Leg(goal, speed_mps=params["free_speed_mps"])],
            lambda points: context.perception.surface_clearance(points, n_std),
            lambda T: finger_axis_points(T, context.T_tcp_moe, context.finger_length_m),
            params["near_clearance_m"],
            params["speed_mps"],
            spacing_m=0.002,
        )

    def check(self, state: ArmState) -> Status | None:
        shape = self.read(keys.SHAPE)
        if shape is not None and shape.deflection_m >= self.params["contact_deflection_m"]:
            return self._done(f"contact: finger deflected {shape.deflection_m * 1e3:.1f} mm")
        force_n = self.context.rig.arm.wrench().force_magnitude_n
        estimate = self.read(keys.CONTACT_FORCE)
        if estimate is not None:
            force_n = max(force_n, float(np.linalg.norm(estimate[0])))
        if force_n >= self.params["press_force_n"]:
            return self._done(f"contact: press force {force_n:.2f} N reached")
        return None

    def arrived(self) -> Status:
        context = self.context
        ends = (self.start_T_base_tcp, context.rig.arm.state().T_base_tcp)
        # The fingertips are the last point on the MOE axis.
        path = [finger_axis_points(T, context.T_tcp_moe, context.finger_length_m)[-1] for T in ends]
        self.write(keys.FREE_PATH, np.array(path))
        return self.fail_probe(f"no contact within {self.params['max_depth_m'] * 1e3:.0f} mm")

    def failed(self, message: str) -> Status:
        return self.fail_probe(message)

    def _done(self, message: str) -> Status:
        self.feedback_message = message
        self.stop_motion()
        return Status.SUCCESS


@register
class SetFingers(Skill):
    """Command the tendon posture and wait until the servos settle."""

    NAME = "set_fingers"
    PHASE = "fingers"
    PARAMS = {
        "displacement_m": Param(
            list,
            [0.0, 0.0, 0.0, 0.0],
            "m",
            length=4,
            doc="tendon displacement per servo [f0 x, f0 y, f1 x, f1 y]",
        ),
        "tolerance_m": Param(float, 2e-4, "m", 1e-5, 0.005, doc="settled when within this"),
    }

    def initialise(self) -> None:
        self.goal = np.asarray(self.params["displacement_m"], float)
        self.context.rig.tendons.set_goal(self.goal)

    def update(self) -> Status:
        state = self.context.rig.tendons.state()
        if state.errors:
            self.feedback_message = "servo errors: " + "; ".join(
                f"servo {i}: {e}" for i, e in sorted(state.errors.items())
            )
            return Status.FAILURE
        if np.max(np.abs(state.displacement_m - self.goal)) <= self.params["tolerance_m"]:
            return Status.SUCCESS
        return Status.RUNNING


@register
class Wait(Skill):
    """Stay RUNNING for a time on the rig clock, then succeed."""

    NAME = "wait"
    PARAMS = {"seconds": Param(float, 1.0, "s", 0.0, 600.0, doc="how long to wait")}

    def initialise(self) -> None:
        self.until_s = self.context.rig.clock.now() + self.params["seconds"]

    def update(self) -> Status:
        return Status.SUCCESS if self.context.rig.clock.now() >= self.until_s else Status.RUNNING
