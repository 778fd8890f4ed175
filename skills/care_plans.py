"""Planning the care motions on the mapped surface: comb lanes (`plan_strokes`) or pat points
(`plan_pats`) over the task region, the next lane re-projected onto the latest estimate
(`next_lane`), and whether any is left (`lanes_left`). The motions are in `skills.care`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from py_trees.common import Status

from perception.care_paths import (
    advancing,
    lane_paths,
    smoothed_normals,
    spread_points,
)
from perception.service import ProbeTarget
from skills import keys
from skills.base import Param, Skill, register
from skills.perception import NEW_PROBE_CLEARS, NEW_PROBE_WRITES, BackgroundSkill, start_probe
from skills.poses import approach_pose
from skills.ways import transit_legs

NORMAL_WINDOW_M = 0.03
"""A lane's normals are averaged over this much of it, so the fingers turn smoothly, m."""
APPROACH = Param(
    float, 0.1, "m", 0.0, 0.3, doc="the cycle's way in: its last leg along the approach"
)
"""As the care cycles' probe comes in (their `approach_m`)."""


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

    @property
    def across(self) -> np.ndarray | None:
        """The unit direction across the lane, one for all of it (its mean normal x its
        start-to-end direction), so the fingers set side by side across it turn only as its
        normals do; None for a single point."""
        if len(self.points_m) == 1:
            return None
        across = np.cross(self.normals.mean(axis=0), self.points_m[-1] - self.points_m[0])
        return across / np.linalg.norm(across)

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
        depth_m: how far below the estimate the arm was checked to be able to press along a
            lane (or at a pat point), m.
        records: one record per stroke (or pat) run.
        current: the lane the last `next_lane` handed out, until its motion records it.
        timed: (length m, robot s from one hand-out to the next) of each lane handed out.
        handed: (robot time s, length m) of the last lane handed out, until it is timed.
    """

    kind: str
    lanes: list[Lane]
    dropped: list[dict[str, Any]]
    surface_m: np.ndarray
    finger_width_m: float
    depth_m: float = 0.0
    records: list[dict[str, Any]] = field(default_factory=list)
    current: Lane | None = None
    n_planned: int = 0
    timed: list[tuple[float, float]] = field(default_factory=list)
    handed: tuple[float, float] | None = None


def surface_lane(index: int, points_m: np.ndarray, normals: np.ndarray, min_step_m: float) -> Lane:
    """A lane from points projected onto the estimate: those that advance over it by
    `min_step_m` (`advancing`), their normals smoothed over `NORMAL_WINDOW_M`."""
    keep = advancing(points_m, normals, min_step_m)
    points = points_m[keep]
    return Lane(index, points, smoothed_normals(points, normals[keep], NORMAL_WINDOW_M))


def lane_pose(context: Any, lane: Lane, s_m: float, depth_m: float) -> np.ndarray:
    """The TCP pose with the fingertips `depth_m` below the lane's point at `s_m` (negative:
    above it), fingers along the inward normal, side by side across the lane (so a stroke
    combs a band as wide as both fingers)."""
    point, normal = lane.at(s_m)
    return approach_pose(
        point, normal, -depth_m, context.T_tcp_moe, context.finger_length_m, lane.across
    )


class PlanSkill(BackgroundSkill):
    """Base of the planners: samples of the task region on the current estimate, kept where
    the arm can take the motion from a stand-off reached at the home height."""

    WRITES = {keys.CARE_PLAN: "the plan: lanes to do, those dropped and why"}

    def reachable(self, poses: list[np.ndarray], standoff_m: float, lane: Lane) -> tuple[int, int]:
        """(first, end): the longest run `poses[first:end]` from the first pose the arm can
        be brought to (the probe skill's transit to the stand-off above it, down and in along
        the last `approach_m` of the approach, as the care cycles come in)
        that it then takes in straight lines (binary search over the run's ends); (0, 0) if
        none."""
        context = self.context
        arm, limits = context.rig.arm, context.rig.limits
        here = arm.state().T_base_tcp
        home = np.asarray(context.home_T_base_tcp, float)
        inside = [limits.in_workspace(T[:3, 3]) for T in poses]

        def ok(first: int, end: int) -> bool:
            standoff = lane_pose(context, lane, lane.arc_m[first], -standoff_m)
            legs = transit_legs(here, standoff, home, False, self.params["approach_m"])
            way = [(leg.pose, leg.joint) for leg in legs]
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
    front towards the crown and the nape, `spacing_m` apart (the band both fingers comb), each a
    path of points on the estimate with their normals, ordered side by side from the side
    nearest the arm. A lane is cut to its longest stretch from the first point the arm can
    reach (by the probe skill's transit) that it can then follow in straight lines (pressed
    `max_depth_m` in), and dropped, with the reason, when that is under `min_length_m`."""

    NAME = "plan_strokes"
    PARAMS = {
        "spacing_m": Param(
            float, 0.04, "m", 0.005, 0.1, doc="lane spacing (the band both fingers comb)"
        ),
        "step_m": Param(float, 0.005, "m", 0.001, 0.02, doc="spacing of a lane's points"),
        "direction": Param(
            list,
            [-1.0, 0.0, 0.0],
            "",
            length=3,
            doc="the way the strokes run, front to back (base frame; the default head faces +x)",
        ),
        "standoff_m": Param(float, 0.03, "m", 0.005, 0.2, doc="stand-off above a lane's start"),
        "approach_m": APPROACH,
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
                lane = surface_lane(number, points, lane_normals, 0.5 * params["step_m"])
                reason = self._fit(lane)
                if isinstance(reason, Lane):
                    lanes.append(reason)
                else:
                    dropped.append({"index": number, "reason": reason})
            if lanes and np.linalg.norm(lanes[-1].points_m[0] - here) < np.linalg.norm(
                lanes[0].points_m[0] - here
            ):
                lanes.reverse()
            plan = CarePlan(
                "stroke", lanes, dropped, surface, params["finger_width_m"], params["max_depth_m"]
            )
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
        "approach_m": APPROACH,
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
            plan = CarePlan("pat", lanes, dropped, surface, 0.0, params["max_depth_m"])
            plan.n_planned = len(lanes) + len(dropped)
            return plan

        return work


@register
class NextLane(Skill):
    """Take the next lane (or pat point) of the care plan, moved onto the latest surface
    estimate (the strokes so far have conditioned it), and make its start the probe target,
    for `probe` to bring the fingers to its stand-off; FAILURE when the plan is done. A lane
    handed out before that no motion recorded (its way there failed) is listed as dropped.

    With a `budget_s`, a lane that would end later than `reserve_s` before it (robot time
    since the session began, the rig clock's) is dropped and the next one tried: a lane is
    expected to take its length at `speed_mps` plus the largest time beyond that of any lane
    before it (the way there, the approach, the lift, the slowing at force errors), or
    `lane_overhead_s` before any lane was timed."""

    NAME = "next_lane"
    PARAMS = {
        "budget_s": Param(
            float, 0.0, "s", 0.0, 36000.0, doc="robot time the session must end in (0: none)"
        ),
        "reserve_s": Param(
            float, 10.0, "s", 0.0, 600.0, doc="of the budget kept for what follows the lanes"
        ),
        "speed_mps": Param(float, 0.02, "m/s", 0.001, 0.25, doc="the motion's speed along a lane"),
        "lane_overhead_s": Param(
            float, 20.0, "s", 0.0, 600.0, doc="a lane's time beyond its length, until one is timed"
        ),
    }
    READS = {
        keys.CARE_PLAN: "the care plan",
        keys.PROBE_FAILURE: "why the previous lane's motion failed",
    }
    NEEDS = frozenset({keys.CARE_PLAN})
    WRITES = {
        keys.CARE_LANE: "the lane now",
        keys.PROBE_TARGET: "the lane's start and its normal",
        **NEW_PROBE_WRITES,
        keys.PROBE_THEN: "the lane's poses, pressed as deep as the plan checked",
    }
    CLEARS = NEW_PROBE_CLEARS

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
        now = self.context.rig.clock.now()
        if plan.handed is not None:
            plan.timed.append((plan.handed[1], now - plan.handed[0]))
            plan.handed = None
        lane = None
        while plan.lanes and lane is None:
            lane, start, normal = self._on_estimate(plan.lanes.pop(0))
            if not self._fits(plan, lane, now):
                plan.dropped.append({"index": lane.index, "reason": "no time left in the budget"})
                self.context.recorder.set_result(f"{plan.kind}s_dropped", plan.dropped)
                lane = None
        if lane is None:
            self.feedback_message = f"all {plan.kind}s done or out of time"
            return Status.FAILURE
        plan.current, plan.handed = lane, (now, lane.length_m)
        self.write(keys.CARE_LANE, lane)
        start_probe(self, ProbeTarget(start, normal, 0.0, lane.across))
        # The way to the lane must leave the arm in a configuration that can follow it.
        then = [lane_pose(self.context, lane, s, plan.depth_m) for s in lane.arc_m]
        self.write(keys.PROBE_THEN, then)
        self.feedback_message = f"{plan.kind} {lane.index}: {1e3 * lane.length_m:.0f} mm"
        return Status.SUCCESS

    def _on_estimate(self, lane: Lane) -> tuple[Lane, np.ndarray, np.ndarray]:
        """The lane moved onto the latest surface estimate, and its start point and normal
        there (m, unit)."""
        points, normals = self.context.perception.project_to_surface(lane.points_m)
        start = (points[0].copy(), normals[0].copy())
        if len(points) > 1:
            step = 0.5 * np.diff(lane.arc_m).mean()
            return surface_lane(lane.index, points, normals, step), *start
        return Lane(lane.index, points, normals), *start

    def _fits(self, plan: CarePlan, lane: Lane, now_s: float) -> bool:
        """Whether the lane is expected to end within the budget (always without one)."""
        budget, speed = self.params["budget_s"], self.params["speed_mps"]
        if budget <= 0:
            return True
        overhead = max(
            (seconds - length / speed for length, seconds in plan.timed),
            default=self.params["lane_overhead_s"],
        )
        return now_s + lane.length_m / speed + overhead <= budget - self.params["reserve_s"]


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
