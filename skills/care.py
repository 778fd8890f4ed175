"""Care motions on the mapped surface: plan comb lanes or pat points, comb along a lane and
pat, in contact under a closed loop on the contact force.

The force is the more cautious (larger) of the wrist sensor's and the one estimated from the
fingers' deformation (when perception gives it and it is fresh), as the force guard takes it.
`stroke` and `pat` touch the person: a tree runs them in a parallel beside `check_force`, and
with a perception loop (capture, estimate_shape, estimate_contact) beside them for the
deformation force and the contacts, which keep conditioning the surface model as they go.
"""

from __future__ import annotations

from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from py_trees.common import Status

from moecare_tasks.rigs.interfaces import MotionRefused
from perception.care_paths import covered_fraction, densified, lane_paths, spread_points
from perception.service import ProbeTarget
from skills import keys
from skills.base import Param, Skill, register
from skills.motion import ACCEL, transit_legs
from skills.perception import BackgroundSkill
from skills.poses import approach_pose, finger_axis_points

IN_BAND = 0.5
"""A contact force within this fraction of the target counts as held."""
PATH_STEP_M = 0.002
"""Spacing of the recorded contact paths, m."""


@dataclass
class Lane:
    """A stroke lane (or, with one point, a pat point) on the surface estimate, base frame.

    Attributes:
        index: its number in the plan (from 1).
        points_m: (K, 3) points in stroke order, m.
        normals: (K, 3) unit outward normals.
    """

    index: int
    points_m: np.ndarray
    normals: np.ndarray

    def __post_init__(self) -> None:
        steps = np.linalg.norm(np.diff(self.points_m, axis=0), axis=1)
        self.arc_m = np.concatenate([[0.0], np.cumsum(steps)])

    @property
    def length_m(self) -> float:
        return float(self.arc_m[-1])

    def at(self, s_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Point and unit normal at arc length `s_m` (clamped to the lane)."""
        if len(self.points_m) == 1:
            return self.points_m[0], self.normals[0]
        s = float(np.clip(s_m, 0.0, self.length_m))
        i = int(np.clip(np.searchsorted(self.arc_m, s, side="right") - 1, 0, len(self.arc_m) - 2))
        span = self.arc_m[i + 1] - self.arc_m[i]
        f = 0.0 if span < 1e-12 else (s - self.arc_m[i]) / span
        point = (1 - f) * self.points_m[i] + f * self.points_m[i + 1]
        normal = (1 - f) * self.normals[i] + f * self.normals[i + 1]
        return point, normal / np.linalg.norm(normal)

    def progress(self, point_m: np.ndarray, near_s_m: float, window_m: float = 0.03) -> float:
        """Arc length of the point of the lane nearest `point_m`, searched within `window_m`
        ahead of and a third of it behind `near_s_m` (so the search cannot jump lanes of a
        curved path)."""
        if len(self.points_m) == 1:
            return 0.0
        a, b = self.points_m[:-1], self.points_m[1:]
        d = b - a
        t = np.clip(((point_m - a) * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
        s = self.arc_m[:-1] + t * np.diff(self.arc_m)
        gap = np.linalg.norm(a + t[:, None] * d - point_m, axis=1)
        near = (s >= near_s_m - window_m / 3) & (s <= near_s_m + window_m)
        if not near.any():
            return near_s_m
        gap[~near] = np.inf
        return float(s[int(np.argmin(gap))])


@dataclass
class CarePlan:
    """The care motions of a session: what is left to do, what was dropped, what was done.

    Attributes:
        kind: 'stroke' or 'pat'.
        lanes: lanes (or pat points) still to do, in order.
        dropped: {index, reason} of each planned lane dropped before or instead of running.
        surface_m: (S, 3) samples of the task region on the estimate when planned (for the
            covered area).
        finger_width_m: the width a contact path covers on each side, m.
        records: one record per stroke (or pat) run.
        current: the lane the last `next_lane` handed out, until its motion records it.
    """

    kind: str
    lanes: list[Lane]
    dropped: list[dict[str, Any]]
    surface_m: np.ndarray
    finger_width_m: float
    records: list[dict[str, Any]] = field(default_factory=list)
    current: Lane | None = None
    n_planned: int = 0


def contact_force(skill: Skill, max_age_s: float) -> tuple[float, str]:
    """(force, source): the larger of the wrist sensor's and the fresh deformation estimate, N."""
    rig = skill.context.rig
    force_n, source = rig.arm.wrench().force_magnitude_n, "wrist sensor"
    estimate = skill.read(keys.CONTACT_FORCE)
    if estimate is not None and rig.clock.now() - estimate[1] <= max_age_s:
        deformation_n = float(np.linalg.norm(estimate[0]))
        if deformation_n > force_n:
            force_n, source = deformation_n, "finger deformation"
    return force_n, source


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


def lane_pose(context: Any, lane: Lane, s_m: float, depth_m: float) -> np.ndarray:
    """The TCP pose with the fingertips `depth_m` below the lane's point at `s_m` (negative:
    above it), fingers along the inward normal."""
    point, normal = lane.at(s_m)
    return approach_pose(point, normal, -depth_m, context.T_tcp_moe, context.finger_length_m)


def fingertip(context: Any, T_base_tcp: np.ndarray) -> np.ndarray:
    """The fingertips' point on the MOE axis for a TCP pose, base frame, m."""
    return finger_axis_points(T_base_tcp, context.T_tcp_moe, context.finger_length_m)[-1]


class PlanSkill(BackgroundSkill):
    """Base of the planners: samples of the task region on the current estimate, kept where
    the arm can take the motion from a stand-off reached at the home height."""

    WRITES = {keys.CARE_PLAN: "the plan: lanes to do, those dropped and why"}

    def reachable(self, poses: list[np.ndarray], standoff_m: float, lane: Lane) -> tuple[int, int]:
        """(first, end): the longest run `poses[first:end]` from the first pose the arm can
        be brought to (the probe skill's transit to the stand-off above it, straight down)
        that it then takes in straight lines (binary search over the run's ends); (0, 0) if
        none."""
        context = self.context
        arm, limits = context.rig.arm, context.rig.limits
        here = arm.state().T_base_tcp
        home = np.asarray(context.home_T_base_tcp, float)
        inside = [limits.in_workspace(T[:3, 3]) for T in poses]

        def ok(first: int, end: int) -> bool:
            standoff = lane_pose(context, lane, lane.arc_m[first], -standoff_m)
            way = [(leg.pose, leg.joint) for leg in transit_legs(here, standoff, home, False)]
            moves = [*way, *((T, False) for T in poses[first:end])]
            return bool(arm.can_reach(moves[-1][0], joint=moves[-1][1], via=moves[:-1]))

        first = next((i for i in range(len(poses)) if inside[i] and ok(i, i + 1)), None)
        if first is None:
            return 0, 0
        outside = [i for i in range(first, len(poses)) if not inside[i]]
        lo, hi = first + 1, outside[0] if outside else len(poses)
        while lo < hi:
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if ok(first, mid) else (lo, mid - 1)
        return first, lo

    def finish(self, plan: CarePlan) -> Status:
        self.write(keys.CARE_PLAN, plan)
        self.context.recorder.set_result(f"{plan.kind}s_planned", plan.n_planned)
        self.context.recorder.set_result(f"{plan.kind}s_dropped", plan.dropped)
        self.context.recorder.event(
            "care_plan", motion=plan.kind, planned=plan.n_planned, kept=len(plan.lanes),
            dropped=plan.dropped,
        )  # fmt: skip
        self.feedback_message = f"{len(plan.lanes)} of {plan.n_planned} {plan.kind}s reachable" + (
            f" ({len(plan.dropped)} dropped)" if plan.dropped else ""
        )
        return Status.SUCCESS if plan.lanes else Status.FAILURE


@register
class PlanStrokes(PlanSkill):
    """Plan comb strokes over the task region of the current surface estimate: lanes from the
    front towards the crown and the nape, `spacing_m` apart (about a finger's width), each a
    path of points on the estimate with their normals, ordered side by side from the side
    nearest the arm. A lane is cut to its longest stretch from the first point the arm can
    reach (by the probe skill's transit) that it can then follow in straight lines (pressed
    `max_depth_m` in), and dropped, with the reason, when that is under `min_length_m`."""

    NAME = "plan_strokes"
    PARAMS = {
        "spacing_m": Param(float, 0.02, "m", 0.005, 0.1, doc="lane spacing (a finger's width)"),
        "step_m": Param(float, 0.005, "m", 0.001, 0.02, doc="spacing of a lane's points"),
        "direction": Param(
            list,
            [-1.0, 0.0, 0.0],
            "",
            length=3,
            doc="the way the strokes run, front to back (base frame; the default head faces +x)",
        ),
        "standoff_m": Param(float, 0.03, "m", 0.005, 0.2, doc="stand-off above a lane's start"),
        "max_depth_m": Param(
            float, 0.02, "m", 0.0, 0.05, doc="press below the estimate the arm must allow for"
        ),
        "min_length_m": Param(float, 0.03, "m", 0.005, 0.5, doc="shorter lanes are dropped"),
        "finger_width_m": Param(
            float, 0.02, "m", 0.005, 0.05, doc="width a contact path covers, for the coverage"
        ),
    }

    def start(self) -> Any:
        context, params = self.context, self.params
        here = context.rig.arm.state().T_base_tcp[:3, 3].copy()

        def work() -> CarePlan:
            surface, normals = context.perception.task_surface()
            paths = lane_paths(
                surface, normals, np.asarray(params["direction"]), params["spacing_m"],
                params["step_m"],
            )  # fmt: skip
            lanes: list[Lane] = []
            dropped: list[dict[str, Any]] = []
            for number, path in enumerate(paths, 1):
                points, lane_normals = context.perception.project_to_surface(path.points_m)
                lane = Lane(number, points, lane_normals)
                reason = self._fit(lane)
                if isinstance(reason, Lane):
                    lanes.append(reason)
                else:
                    dropped.append({"index": number, "reason": reason})
            if lanes and np.linalg.norm(lanes[-1].points_m[0] - here) < np.linalg.norm(
                lanes[0].points_m[0] - here
            ):
                lanes.reverse()
            plan = CarePlan("stroke", lanes, dropped, surface, params["finger_width_m"])
            plan.n_planned = len(paths)
            return plan

        return work

    def _fit(self, lane: Lane) -> Lane | str:
        """The lane cut to what the arm can take, or why it is dropped."""
        params = self.params
        depth = params["max_depth_m"]
        poses = [lane_pose(self.context, lane, s, depth) for s in lane.arc_m]
        first, end = self.reachable(poses, params["standoff_m"], lane)
        kept = lane.arc_m[end - 1] - lane.arc_m[first] if end else 0.0
        if kept < params["min_length_m"]:
            return (
                f"lane {lane.index}: the arm refuses the stroke but for {1e3 * kept:.0f} mm of "
                f"its {1e3 * lane.length_m:.0f} mm (out of reach, the workspace or a "
                "singularity on the straight lines)"
            )
        return Lane(lane.index, lane.points_m[first:end], lane.normals[first:end])


@register
class PlanPats(PlanSkill):
    """Plan `n_pats` pat points spread over the task region of the current estimate (farthest
    points first from the one nearest the arm), each one the arm can press `max_depth_m`
    into from its stand-off; the others are dropped with the reason."""

    NAME = "plan_pats"
    PARAMS = {
        "n_pats": Param(int, 6, "", 1, 100, doc="pats to plan"),
        "standoff_m": Param(float, 0.03, "m", 0.005, 0.2, doc="stand-off above a pat point"),
        "max_depth_m": Param(
            float, 0.02, "m", 0.0, 0.05, doc="press below the estimate the arm must allow for"
        ),
    }

    def start(self) -> Any:
        context, params = self.context, self.params
        here = context.rig.arm.state().T_base_tcp[:3, 3].copy()

        def work() -> CarePlan:
            surface, normals = context.perception.task_surface()
            order = spread_points(surface, 4 * params["n_pats"], here)
            lanes: list[Lane] = []
            dropped: list[dict[str, Any]] = []
            for i in order:
                if len(lanes) == params["n_pats"]:
                    break
                lane = Lane(len(lanes) + len(dropped) + 1, surface[i : i + 1], normals[i : i + 1])
                pressed = lane_pose(context, lane, 0.0, params["max_depth_m"])
                if self.reachable([pressed], params["standoff_m"], lane)[1]:
                    lanes.append(lane)
                else:
                    reason = "the arm refuses the press there (out of reach or a singularity)"
                    dropped.append({"index": lane.index, "reason": reason})
            plan = CarePlan("pat", lanes, dropped, surface, 0.0)
            plan.n_planned = len(lanes) + len(dropped)
            return plan

        return work


@register
class NextLane(Skill):
    """Take the next lane (or pat point) of the care plan, moved onto the latest surface
    estimate (the strokes so far have conditioned it), and make its start the probe target,
    for `probe` to bring the fingers to its stand-off; FAILURE when the plan is done. A lane
    handed out before that no motion recorded (its way there failed) is listed as dropped."""

    NAME = "next_lane"
    READS = {
        keys.CARE_PLAN: "the care plan",
        keys.PROBE_FAILURE: "why the previous lane's motion failed",
    }
    NEEDS = frozenset({keys.CARE_PLAN})
    WRITES = {
        keys.CARE_LANE: "the lane now",
        keys.PROBE_TARGET: "the lane's start and its normal",
        keys.PROBE_STANDOFF: "cleared (the probe skill sets it on arrival)",
        keys.PROBE_OK: "reset to false",
        keys.PROBE_FAILURE: "reset to ''",
        keys.SHAPE: "cleared",
        keys.CONTACT_POINTS: "cleared",
        keys.CONTACT_FORCE: "cleared",
        keys.FREE_PATH: "cleared",
    }
    CLEARS = frozenset(
        {keys.PROBE_STANDOFF, keys.SHAPE, keys.CONTACT_POINTS, keys.CONTACT_FORCE, keys.FREE_PATH}
    )

    def update(self) -> Status:
        plan: CarePlan | None = self.read(keys.CARE_PLAN)
        if plan is None:
            self.feedback_message = f"no care plan on the blackboard ({keys.CARE_PLAN})"
            return Status.FAILURE
        if plan.current is not None:
            reason = self.read(keys.PROBE_FAILURE) or "its motion did not start"
            plan.dropped.append({"index": plan.current.index, "reason": reason})
            self.context.recorder.set_result(f"{plan.kind}s_dropped", plan.dropped)
            plan.current = None
        if not plan.lanes:
            self.feedback_message = f"all {plan.kind}s done"
            return Status.FAILURE
        lane = plan.lanes.pop(0)
        points, normals = self.context.perception.project_to_surface(lane.points_m)
        lane = Lane(lane.index, points, normals)
        plan.current = lane
        self.write(keys.CARE_LANE, lane)
        self.write(keys.PROBE_TARGET, ProbeTarget(points[0].copy(), normals[0].copy(), 0.0))
        self.write(keys.PROBE_OK, False)
        self.write(keys.PROBE_FAILURE, "")
        for key in sorted(self.CLEARS):
            self.write(key, None)
        self.feedback_message = f"{plan.kind} {lane.index}: {1e3 * lane.length_m:.0f} mm"
        return Status.SUCCESS


@register
class LanesLeft(Skill):
    """Condition: SUCCESS while the care plan has lanes (or pat points) left to do."""

    NAME = "lanes_left"
    READS = {keys.CARE_PLAN: "the care plan"}
    NEEDS = frozenset({keys.CARE_PLAN})

    def update(self) -> Status:
        plan: CarePlan | None = self.read(keys.CARE_PLAN)
        left = 0 if plan is None else len(plan.lanes)
        self.feedback_message = f"{left} left"
        return Status.SUCCESS if left else Status.FAILURE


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
        self.write(
            keys.PROBE_STANDOFF, lane_pose(self.context, self.lane, s_m, -self.params["standoff_m"])
        )

    def collect_contacts(self, in_contact: bool) -> None:
        """Keep each new contact estimate made while in contact, for the surface model."""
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
STANDOFF = Param(float, 0.03, "m", 0.005, 0.2, doc="stand-off to lift to at the end")
MAX_AGE = Param(float, 0.5, "s", 0.01, 5.0, doc="an older deformation estimate is not used")


@register
class Stroke(CareMotion):
    """Comb along the current lane in contact: from the stand-off above its start, descend
    along the normal (at `descend_speed_mps` from `slow_from_m` above the estimate) until
    the fingers touch (deflection or force), then slide along the lane
    while a closed loop, every tick, moves the pressing depth (below the estimate) to hold the
    contact force at `force_n`; lift to the stand-off at the end. Contact lost (the force
    below `lost_fraction` of the target) holds the progress along the lane and presses deeper
    to re-acquire it; none within `max_depth_m` ends the stroke with the reason. The contacts
    seen while in contact condition the surface model every `update_every_m` of the stroke.
    The arm moves in short straight lines re-targeted as the depth or the progress needs."""

    NAME = "stroke"
    PHASE = "stroke"
    PARAMS = {
        "force_n": FORCE_N,
        "speed_mps": Param(float, 0.02, "m/s", 0.002, 0.05, doc="sliding speed along the lane"),
        "descend_speed_mps": Param(
            float, 0.005, "m/s", 0.0005, 0.02, doc="speed along the normal to the first contact"
        ),
        "slow_from_m": Param(
            float, 0.01, "m", 0.0, 0.2, doc="descend slowly from this far above the estimate"
        ),
        "accel_mps2": Param(
            float, 0.5, "m/s^2", 0.01, 1.5, doc="TCP acceleration (each re-target starts at rest)"
        ),
        "gain_m_per_ns": Param(
            float, 0.01, "m/(N s)", 0.0, 0.2, doc="depth rate per newton of force error"
        ),
        "max_depth_rate_mps": Param(
            float, 0.005, "m/s", 0.0005, 0.05, doc="fastest change of the pressing depth"
        ),
        "max_depth_m": Param(
            float, 0.02, "m", 0.001, 0.05, doc="deepest press below the estimate's surface"
        ),
        "lost_fraction": Param(
            float, 0.25, "", 0.0, 1.0, doc="a force below this fraction of the target is no contact"
        ),
        "contact_deflection_m": CONTACT_DEFLECTION,
        "lookahead_m": Param(float, 0.006, "m", 0.001, 0.05, doc="length of one straight move"),
        "depth_tolerance_m": Param(
            float, 3e-4, "m", 1e-5, 0.005, doc="re-target when the depth moves this far"
        ),
        "update_every_m": Param(
            float, 0.05, "m", 0.005, 1.0, doc="condition the surface after this much stroke"
        ),
        "standoff_m": STANDOFF,
        "max_age_s": MAX_AGE,
    }

    def initialise(self) -> None:
        super().initialise()
        if self.outcome is not None:
            return
        self.context.rig.arm.zero_wrench()
        lane = self.lane
        self.s = self.target_s = self.flushed_s = 0.0
        self.depth = self.target_depth = -self.params["standoff_m"]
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
        force_n, _ = contact_force(self, params["max_age_s"])
        shape = self.read(keys.SHAPE)
        deflected = shape is not None and shape.deflection_m >= params["contact_deflection_m"]
        target = params["force_n"]
        if self.stage == "descend":
            if force_n >= params["lost_fraction"] * target or deflected:
                self.stage = "slide"
                point, normal = self.lane.at(0.0)
                self.depth = float(-(fingertip(context, state.T_base_tcp) - point) @ normal)
                self.target_depth = self.depth
                self.moving = state.moving
            elif not state.moving and not self.slow_started:
                refused = self.descend_slowly()
                return self.finish(Status.FAILURE, refused) if refused else Status.RUNNING
            elif not state.moving:
                return self.finish(
                    Status.FAILURE,
                    f"no contact within {1e3 * params['max_depth_m']:.0f} mm below the estimate",
                )
            else:
                return Status.RUNNING
        if self.stage == "lift":
            return Status.RUNNING if state.moving else self.finish(Status.SUCCESS, self.summary())
        return self.slide(state, now, dt, force_n, deflected)

    def slide(self, state: Any, now: float, dt: float, force_n: float, deflected: bool) -> Status:
        context, params, lane = self.context, self.params, self.lane
        target = params["force_n"]
        in_contact = force_n >= params["lost_fraction"] * target or deflected
        tip = fingertip(context, state.T_base_tcp)
        s_before = self.s
        self.s = max(self.s, lane.progress(tip, self.s))
        if in_contact:
            self.record_step(now, force_n, self.s - s_before, tip)
        else:
            self.samples.append((now, self.s, force_n, False))
        self.collect_contacts(in_contact)
        if self.s - self.flushed_s >= params["update_every_m"]:
            self.flushed_s = self.s
            self.condition_surface(lane.at(self.s)[1])
        step = params["gain_m_per_ns"] * (target - force_n) * dt
        limit = params["max_depth_rate_mps"] * dt
        self.depth = float(np.clip(self.depth + np.clip(step, -limit, limit),
                                   -params["standoff_m"], params["max_depth_m"]))  # fmt: skip
        if self.s >= lane.length_m - 1e-3:
            return self.lift()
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
        ahead = min(lane.length_m, self.s + params["lookahead_m"]) if in_contact else self.s
        retarget = (
            not state.moving
            or abs(self.depth - self.target_depth) > params["depth_tolerance_m"]
            or (in_contact and self.target_s - self.s < 0.5 * params["lookahead_m"])
            or (not in_contact and self.target_s > self.s + 1e-3)
        )
        if retarget:
            self.target_s, self.target_depth = ahead, self.depth
            speed = params["speed_mps"] if in_contact else params["max_depth_rate_mps"]
            refused = self.go(lane_pose(context, lane, ahead, self.depth), speed)
            if refused:
                return self.finish(Status.FAILURE, f"{refused} ({1e3 * self.s:.0f} mm along)")
            self.keep_standoff(self.s)
        return Status.RUNNING

    def record_step(self, now: float, force_n: float, ds: float, tip: np.ndarray) -> None:
        self.samples.append((now, self.s, force_n, True))
        self.record["contact_length_m"] = self.record.get("contact_length_m", 0.0) + ds
        if not self.path or np.linalg.norm(tip - self.path[-1]) >= PATH_STEP_M:
            self.path.append(tip)

    def lift(self) -> Status:
        self.stage = "lift"
        self.condition_surface(self.lane.at(self.s)[1])
        self.keep_standoff(self.lane.length_m)
        refused = self.go(
            lane_pose(self.context, self.lane, self.lane.length_m, -self.params["standoff_m"]),
            self.params["speed_mps"],
        )
        return self.finish(Status.FAILURE, refused) if refused else Status.RUNNING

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
        return super().finish(status, reason)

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
            "max_force_n": float(max((f for _, _, f, _ in samples), default=0.0)),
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
        "max_depth_m": Param(
            float, 0.02, "m", 0.001, 0.05, doc="deepest press below the estimate's surface"
        ),
        "standoff_m": STANDOFF,
        "max_age_s": MAX_AGE,
    }

    def initialise(self) -> None:
        super().initialise()
        if self.outcome is not None:
            return
        self.context.rig.arm.zero_wrench()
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
