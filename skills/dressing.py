"""Dressing skills: close the fingers on a sleeve's edge, plan its path along the mapped arm,
pull it along that path.

The path is planned on the arm the probes found under the gown (the registered, bending arm
prior and the surface estimate); `follow_path` pulls the sleeve along it with the wrist
sensor's force as the sleeve's tension: slowing where it rises, backing off and re-planning
the clearance where it passes a threshold, and stopping at its limit.

A held sleeve weighs on the fingers: `grasp_sleeve` tares the wrist sensor before closing
and weighs what the fingers then hold (nothing: it fails); `follow_path` checks the weight is
still there at the path's start, tares it away and, while pulling, takes a force that lifts
the fingers by about that weight (the weight gone) as the sleeve lost: it slipped out of the
fingers. It stops and fails with that reason rather than dressing with nothing in hand.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from py_trees.common import Status

from moecare_tasks.rigs.interfaces import MotionRefused
from perception.sleeve_path import SleevePath, plan_sleeve_path
from skills import keys
from skills.base import Param, Skill, register
from skills.motion import ACCEL
from skills.perception import BackgroundSkill
from skills.poses import approach_pose, position_error_m, transit_pose
from skills.ways import ARRIVAL_TOLERANCE_M


@register
class GraspSleeve(Skill):
    """Close the fingers on the sleeve's edge (each finger bent towards the other by
    `close_m`) and wait until the servos settle."""

    NAME = "grasp_sleeve"
    PHASE = "fingers"
    PARAMS = {
        "close_m": Param(
            float, 0.001, "m", 0.0005, 0.008, doc="tendon displacement bending each finger in"
        ),
        "tolerance_m": Param(float, 2e-4, "m", 1e-5, 0.005, doc="settled when within this"),
        "min_weight_n": Param(
            float, 0.15, "N", 0.0, 5.0, doc="a held sleeve weighs at least this (0: unchecked)"
        ),
    }
    WRITES = {keys.SLEEVE_WEIGHT_N: "the held sleeve's weight on the wrist sensor, N"}

    def initialise(self) -> None:
        close = self.params["close_m"]
        self.goal = np.array([close, 0.0, -close, 0.0])
        self.context.rig.arm.zero_wrench()  # open and at rest: nothing is held yet
        self.context.rig.tendons.set_goal(self.goal)

    def update(self) -> Status:
        state = self.context.rig.tendons.state()
        if state.errors:
            self.feedback_message = "servo errors: " + "; ".join(
                f"servo {i}: {e}" for i, e in sorted(state.errors.items())
            )
            return Status.FAILURE
        if np.max(np.abs(state.displacement_m - self.goal)) > self.params["tolerance_m"]:
            return Status.RUNNING
        weight = -float(self.context.rig.arm.wrench().force_n[2])
        self.context.recorder.event(
            "sleeve_grasped", close_m=self.params["close_m"], weight_n=weight
        )
        if weight < self.params["min_weight_n"]:
            self.feedback_message = (
                f"no sleeve between the fingers: they hold {weight:.2f} N, "
                f"below min_weight_n {self.params['min_weight_n']} N"
            )
            return Status.FAILURE
        self.write(keys.SLEEVE_WEIGHT_N, weight)
        return Status.SUCCESS


@register
class PlanSleevePath(BackgroundSkill):
    """Plan the held edge's path from beyond the hand, over the wrist, along the forearm and
    the upper arm to the shoulder, on the arm as mapped: the registered arm prior's axis and
    radii, the surface estimate's distance less `clearance_std` standard deviations, and the
    opening's clearance (perception.sleeve_path)."""

    NAME = "plan_sleeve_path"
    PARAMS = {
        "clearance_m": Param(float, 0.015, "m", 0.003, 0.08, doc="held edge's clearance"),
        "clearance_std": Param(
            float, 1.0, "", 0.0, 5.0, doc="standard deviations of the estimate allowed for"
        ),
        "beyond_hand_m": Param(float, 0.06, "m", 0.0, 0.3, doc="start this far beyond the wrist"),
        "past_shoulder_m": Param(float, 0.03, "m", 0.0, 0.1, doc="end this far past the shoulder"),
        "spacing_m": Param(float, 0.02, "m", 0.005, 0.1, doc="waypoint spacing along the arm"),
        "hand_clearance_m": Param(
            float, 0.01, "m", 0.0, 0.05, doc="extra clearance over the hand and the wrist"
        ),
    }
    WRITES = {keys.SLEEVE_PATH: "the planned path of the sleeve's held edge"}

    def start(self) -> Any:
        perception = self.context.perception
        arm = perception.arm_axis()
        if arm is None:
            self.feedback_message = "the perception service has no arm (the task is not dressing)"
            return Status.FAILURE
        axis, radii = arm
        p, n_std = self.params, self.params["clearance_std"]

        def work() -> SleevePath:
            return plan_sleeve_path(
                axis,
                radii,
                lambda points: perception.surface_clearance(points, n_std),
                p["clearance_m"],
                p["beyond_hand_m"],
                p["past_shoulder_m"],
                p["spacing_m"],
                hand_clearance_m=p["hand_clearance_m"],
            )

        return work

    def finish(self, path: SleevePath) -> Status:
        self.write(keys.SLEEVE_PATH, path)
        recorder = self.context.recorder
        recorder.event(
            "sleeve_path",
            held_points_m=np.round(path.held_points(), 4).tolist(),
            arm_length_m=path.arm_length_m,
        )
        recorder.set_result("sleeve_path_arm_length_m", path.arm_length_m)
        self.feedback_message = f"{len(path.arc_m)} waypoints over {path.arm_length_m:.2f} m of arm"
        return Status.SUCCESS


@register
class FollowPath(Skill):
    """Pull the sleeve along the planned path, waypoint by waypoint, with the wrist force as
    its tension: above `slow_force_n` at `slow_speed_mps`; above `backoff_force_n` stop, back
    off `backoff_m` along the path and re-plan its clearance (closer to the arm when the
    force pulls towards it, the opening stretched; farther when it pulls back along the path,
    the opening snagged), at most `max_backoffs` times, unless the sleeve is already past
    `done_fraction` of the arm (at the shoulder, which may be wider than the opening: it stops
    there and succeeds); above `force_limit_n` stop and fail. A sleeve whose weight the wrist
    no longer feels is lost, and one that does not drag back over the first `drag_check_m`
    past the wrist is not on the arm: stop and fail with that reason.
    It first travels (at the home height, then straight down) to the path's start."""

    NAME = "follow_path"
    PHASE = "dress"
    TOUCHES_PERSON = True
    PARAMS = {
        "speed_mps": Param(float, 0.03, "m/s", 0.001, 0.1, doc="speed along the path"),
        "slow_speed_mps": Param(float, 0.01, "m/s", 0.001, 0.05, doc="speed while tense"),
        "travel_speed_mps": Param(float, 0.05, "m/s", 0.001, 0.25, doc="speed to the start"),
        "accel_mps2": ACCEL,
        "slow_force_n": Param(float, 1.5, "N", 0.1, 10.0, doc="slow down above this force"),
        "backoff_force_n": Param(float, 2.2, "N", 0.1, 10.0, doc="back off above this force"),
        "force_limit_n": Param(float, 2.8, "N", 0.1, 10.0, doc="stop and fail above this"),
        "backoff_m": Param(float, 0.03, "m", 0.0, 0.2, doc="how far back along the path"),
        "replan_step_m": Param(float, 0.004, "m", 0.0, 0.03, doc="clearance change a back-off"),
        "min_offset_m": Param(
            float, -0.008, "m", -0.05, 0.0, doc="re-planning brings the edge at most this closer"
        ),
        "max_backoffs": Param(int, 4, "", 0, 50, doc="back-offs before giving up"),
        "done_fraction": Param(
            float, 0.95, "", 0.5, 1.0, doc="past this share of the arm a tension ends the pull"
        ),
        "lost_fraction": Param(
            float, 0.6, "", 0.1, 1.0, doc="a lift of this share of the weight: the sleeve lost"
        ),
        "lost_s": Param(float, 0.2, "s", 0.0, 2.0, doc="for this long"),
        "min_drag_n": Param(
            float, 0.08, "N", 0.0, 1.0, doc="a sleeve on the arm drags back at least this"
        ),
        "drag_check_m": Param(
            float, 0.1, "m", 0.02, 0.5, doc="judged over this much of the arm past the wrist"
        ),
    }
    READS = {
        keys.SLEEVE_PATH: "the planned path of the sleeve's held edge",
        keys.SLEEVE_WEIGHT_N: "the held sleeve's weight (unset: its loss is not watched)",
    }
    NEEDS = frozenset({keys.SLEEVE_PATH})

    def __init__(self, name: str, context: Any, **params: Any):
        super().__init__(name, context, **params)
        self.path: SleevePath | None = None
        self.moving = False

    def initialise(self) -> None:
        self.path: SleevePath | None = self.read(keys.SLEEVE_PATH)
        self.goal: np.ndarray | None = None
        self.moving, self.travel, self.backing = False, [], False
        self.index, self.offset_m, self.backoffs, self.snags = 0, 0.0, 0, 0
        self.speed_now = 0.0
        self.max_force_n, self.reached = 0.0, 0
        self.weight_n: float | None = self.read(keys.SLEEVE_WEIGHT_N)
        self.lifted_since_s: float | None = None
        self.lost = False
        self.drag_samples: list[float] | None = []
        if self.path is None:
            self.feedback_message = f"no sleeve path on the blackboard ({keys.SLEEVE_PATH})"
            return
        self.started_s = self.context.rig.clock.now()
        self.poses = self._poses()
        start = self.poses[0]
        home_z = float(np.asarray(self.context.home_T_base_tcp, float)[2, 3])
        # Straight lines: the fingers keep pointing down, only turning about their axis.
        self.travel = [(transit_pose(start, home_z), False), (start, False)]
        self._next_travel()

    def _poses(self) -> np.ndarray:
        """TCP poses putting the fingertips on the held points, fingers towards the arm."""
        context, path = self.context, self.path
        points = path.held_points(self.offset_m)
        return np.stack(
            [
                approach_pose(p, u, 0.0, context.T_tcp_moe, context.finger_length_m, t)
                for p, u, t in zip(points, path.up, path.tangents, strict=True)
            ]
        )

    def phase(self) -> str:
        """`travel` on the way to the path's start, `dress` along it."""
        return "travel" if self.travel or self.index == 0 else "dress"

    def _move(self, pose: np.ndarray, speed_mps: float, joint: bool = False) -> bool:
        arm = self.context.rig.arm
        try:
            (arm.move_joint if joint else arm.move_linear)(
                pose, speed_mps, self.params["accel_mps2"]
            )
        except MotionRefused as exc:
            self.feedback_message = f"motion refused: {exc}"
            self.goal, self.moving = None, False
            return False
        self.goal, self.moving, self.speed_now = pose, True, speed_mps
        return True

    def _next_travel(self) -> bool:
        pose, joint = self.travel.pop(0)
        return self._move(pose, self.params["travel_speed_mps"], joint)

    def _at_start(self) -> str | None:
        """At the path's start, beyond the hand where the sleeve hangs slack: the reason it
        is lost if the wrist no longer feels its weight (since the grasp's tare), else tare
        the weight away and None."""
        arm = self.context.rig.arm
        if self.weight_n is not None:
            weight = -float(arm.wrench().force_n[2])
            if weight < (1.0 - self.params["lost_fraction"]) * self.weight_n:
                self.lost = True
                return (
                    f"the sleeve is not in the fingers at the path's start: they hold "
                    f"{weight:.2f} N of its {self.weight_n:.2f} N"
                )
        arm.zero_wrench()
        return None

    def _not_on_arm(self, force_base_n: np.ndarray, moving: bool) -> str | None:
        """Over the first `drag_check_m` of the arm past the wrist a sleeve on it drags back
        along the path (the fabric sliding over the arm); the reason it is not on the arm
        when the mean pull back there is under `min_drag_n`, judged once, else None."""
        if self.weight_n is None or self.drag_samples is None or self.backing:
            return None
        i = max(self.index - 1, 0)
        arc = float(self.path.arc_m[i])
        if moving and 0.0 <= arc < self.params["drag_check_m"]:
            self.drag_samples.append(-float(force_base_n @ self.path.tangents[i]))
            return None
        if arc < self.params["drag_check_m"] or not self.drag_samples:
            return None
        drag, self.drag_samples = float(np.mean(self.drag_samples)), None
        if drag >= self.params["min_drag_n"]:
            return None
        self.lost = True
        return (
            f"the sleeve is not on the arm: it drags back {drag:.2f} N over the first "
            f"{self.params['drag_check_m']:.2f} m past the wrist, under min_drag_n "
            f"{self.params['min_drag_n']} N (the hand missed the opening)"
        )

    def _lost(self, force_base_n: np.ndarray, now_s: float) -> bool:
        """The sleeve's weight has gone (the tared force lifts the fingers by about it) for
        `lost_s`."""
        if self.weight_n is None:
            return False
        if force_base_n[2] < self.params["lost_fraction"] * self.weight_n:
            self.lifted_since_s = None
            return False
        if self.lifted_since_s is None:
            self.lifted_since_s = now_s
        return now_s - self.lifted_since_s >= self.params["lost_s"]

    def update(self) -> Status:
        if self.path is None or self.goal is None:
            return Status.FAILURE
        rig, p = self.context.rig, self.params
        state = rig.arm.state()
        if state.fault:
            return self._end(Status.FAILURE, f"arm fault: {state.fault}")
        if self.travel or (self.index == 0 and self.moving):
            if state.moving:
                return Status.RUNNING
            if position_error_m(state.T_base_tcp, self.goal) > ARRIVAL_TOLERANCE_M:
                return self._end(Status.FAILURE, "the arm stopped on its way to the path")
            if self.travel:
                return Status.RUNNING if self._next_travel() else Status.FAILURE
            self.moving = False
            lost = self._at_start()
            if lost:
                return self._end(Status.FAILURE, lost)
        wrench = rig.arm.wrench()
        force = wrench.force_n
        if self.index > 0 and self._lost(force, wrench.stamp_s):
            self.lost = True
            return self._end(
                Status.FAILURE,
                f"the sleeve slipped out of the fingers at {self.path.fraction(self.reached):.0%} "
                f"of the arm: its {self.weight_n:.2f} N weight is gone",
            )
        missed = self._not_on_arm(force, state.moving)
        if missed:
            return self._end(Status.FAILURE, missed)
        magnitude = float(np.linalg.norm(force))
        if self.index > 0:
            self.max_force_n = max(self.max_force_n, magnitude)
        if magnitude > p["force_limit_n"]:
            return self._end(
                Status.FAILURE, f"sleeve tension {magnitude:.2f} N above {p['force_limit_n']} N"
            )
        if not self.backing and magnitude > p["backoff_force_n"]:
            done = self.path.fraction(self.reached)
            if done >= p["done_fraction"]:  # the shoulder, wider than the opening: stop here
                return self._end(
                    Status.SUCCESS,
                    f"the sleeve is at the shoulder ({done:.0%} of the arm), its tension "
                    f"{magnitude:.2f} N",
                )
            return self._back_off(force)
        if state.moving:
            wanted = p["slow_speed_mps"] if magnitude > p["slow_force_n"] else p["speed_mps"]
            slow_down = not self.backing and wanted != self.speed_now
            if slow_down and not self._move(self.goal, wanted):
                return Status.FAILURE
            return Status.RUNNING
        if position_error_m(state.T_base_tcp, self.goal) > ARRIVAL_TOLERANCE_M:
            return self._end(Status.FAILURE, "the arm stopped before its waypoint")
        self.moving = False
        if not self.backing:
            self.reached = max(self.reached, self.index)
            if self.index == len(self.poses) - 1:
                return self._end(Status.SUCCESS, "the sleeve is at the shoulder")
        self.backing = False
        self.index += 1
        speed = p["slow_speed_mps"] if magnitude > p["slow_force_n"] else p["speed_mps"]
        return Status.RUNNING if self._move(self.poses[self.index], speed) else Status.FAILURE

    def _back_off(self, force_base_n: np.ndarray) -> Status:
        """Stop, re-plan the clearance from the force's direction, go back along the path."""
        p, path = self.params, self.path
        self.context.rig.arm.stop()
        self.backoffs += 1
        i = max(self.index - 1, 0)
        along = float(force_base_n @ path.tangents[i])
        towards_arm = float(-(force_base_n @ path.up[i]))
        snag = -along > towards_arm
        self.snags += int(snag)
        step = p["replan_step_m"]
        self.offset_m = (
            self.offset_m + step if snag else max(self.offset_m - step, p["min_offset_m"])
        )
        self.context.recorder.event(
            "sleeve_backoff",
            force_n=force_base_n.tolist(),
            snag=snag,
            offset_m=self.offset_m,
            fraction=path.fraction(i),
        )
        if self.backoffs > p["max_backoffs"]:
            return self._end(
                Status.FAILURE,
                f"stopped at the limit: {self.backoffs} back-offs, "
                f"{np.linalg.norm(force_base_n):.2f} N at {path.fraction(i):.0%} of the arm",
            )
        self.poses = self._poses()
        self.index = path.index_before(self.index, p["backoff_m"])
        self.backing = True
        return (
            Status.RUNNING
            if self._move(self.poses[self.index], p["slow_speed_mps"])
            else (Status.FAILURE)
        )

    def _end(self, status: Status, message: str) -> Status:
        self.feedback_message = message
        self.stop_motion()
        return status

    def stop_motion(self) -> None:
        if self.moving:
            self.context.rig.arm.stop()
            self.moving = False

    def terminate(self, new_status: Status) -> None:
        self.stop_motion()
        if self.path is None:
            return
        recorder = self.context.recorder
        fraction = self.path.fraction(self.reached)
        recorder.set_result("dressed_fraction", fraction)
        recorder.set_result("sleeve_max_tension_n", self.max_force_n)
        recorder.set_result("n_catches", self.snags)
        recorder.set_result("dress_backoffs", self.backoffs)
        recorder.set_result("sleeve_lost", self.lost)
        recorder.set_result("dress_time_s", self.context.rig.clock.now() - self.started_s)
        recorder.event(
            "dressed", fraction=fraction, max_force_n=self.max_force_n, backoffs=self.backoffs
        )
