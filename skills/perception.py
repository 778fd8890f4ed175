"""Perception skills: capture a frame, fit the finger shape, estimate contacts, update the
surface model, choose the next probe, reconstruct.

Each calls the perception service in the background (started in `initialise()`, polled in
`update()`), so that a tick never waits on inference.
"""

from __future__ import annotations

from concurrent.futures import Future
from typing import Any

import numpy as np
from py_trees.common import Status

from perception import poses
from perception.regions import REGION_NAMES, ProbeRegion, SphereRegion
from perception.service import ProbeTarget
from skills import keys
from skills.base import Param, Skill, register
from skills.io import unclosed_probe_outcome
from skills.poses import (
    approach_pose,
    finger_axis_points,
    gravity_in,
    poses_along,
    transit_pose,
    translated_along_tool_z,
)


def moe_gravity(context: Any) -> np.ndarray:
    """Gravity in the MOE frame at the arm's current pose, m/s^2."""
    return gravity_in(context.rig.arm.state().T_base_tcp @ context.T_tcp_moe)


class BackgroundSkill(Skill):
    """A skill whose work runs in the background; subclasses define `start()` and `finish()`."""

    def start(self) -> Any:
        """Return a callable to run in the background, or a Status to end with at once."""
        raise NotImplementedError

    def finish(self, result: Any) -> Status:
        """Turn the background result into this skill's status (writing outputs)."""
        raise NotImplementedError

    def initialise(self) -> None:
        self.future: Future | None = None
        self.early: Status | None = None
        work = self.start()
        if isinstance(work, Status):
            self.early = work
        else:
            self.future = self.context.submit(work)

    def update(self) -> Status:
        if self.early is not None:
            return self.early
        if not self.future.done():
            return Status.RUNNING
        error = self.future.exception()
        if error is not None:
            self.feedback_message = f"{type(error).__name__}: {error}"
            self.context.recorder.event("skill_error", skill=self.name, error=self.feedback_message)
            return Status.FAILURE
        return self.finish(self.future.result())

    def terminate(self, new_status: Status) -> None:
        if self.future is not None and not self.future.done():
            self.future.cancel()


@register
class Capture(Skill):
    """Take the newest wrist-camera frame; RUNNING until one newer than the last arrives."""

    NAME = "capture"
    WRITES = {keys.FRAME: "the captured RGB-D frame"}

    def __init__(self, name: str, context: Any, **params: Any):
        super().__init__(name, context, **params)
        self.last_stamp_s = -np.inf

    def update(self) -> Status:
        frame = self.context.rig.camera.latest()
        if frame is None or frame.stamp_s <= self.last_stamp_s:
            return Status.RUNNING
        self.last_stamp_s = frame.stamp_s
        self.write(keys.FRAME, frame)
        return Status.SUCCESS


@register
class ResetTracking(Skill):
    """With the fingers free (at the stand-off), restart marker tracking from the free shape."""

    NAME = "reset_tracking"

    def update(self) -> Status:
        tendon_m = self.context.rig.tendons.state().displacement_m
        self.context.perception.reset_tracking(tendon_m, moe_gravity(self.context))
        return Status.SUCCESS


@register
class EstimateShape(BackgroundSkill):
    """Find the markers in the captured frame and fit both fingers' shape (MOE frame)."""

    NAME = "estimate_shape"
    READS = {keys.FRAME: "the captured RGB-D frame"}
    NEEDS = frozenset({keys.FRAME})
    WRITES = {keys.SHAPE: "the fitted finger shape"}

    def start(self) -> Any:
        frame = self.read(keys.FRAME)
        if frame is None:
            self.feedback_message = "no captured frame"
            return Status.FAILURE
        frame.prefetch()  # the work reads its pixels
        perception = self.context.perception
        T_moe_cam = np.linalg.inv(self.context.T_tcp_moe) @ frame.T_tcp_cam
        tendon_m = self.context.rig.tendons.state().displacement_m
        gravity = moe_gravity(self.context)

        def work():
            markers = perception.find_markers(frame.color, frame.depth_m, frame.K)
            markers_moe = poses.apply(T_moe_cam, markers.positions_cam_m)
            markers_moe[~markers.visible] = np.nan
            return perception.estimate_shape(markers_moe, tendon_m, gravity)

        return work

    def finish(self, shape: Any) -> Status:
        self.write(keys.SHAPE, shape)
        self.feedback_message = f"deflection {shape.deflection_m * 1e3:.1f} mm"
        return Status.SUCCESS


@register
class EstimateContact(BackgroundSkill):
    """Infer contact points (base frame) and, where supported, the contact force."""

    NAME = "estimate_contact"
    READS = {keys.SHAPE: "the fitted finger shape", keys.FRAME: "the frame it came from"}
    NEEDS = frozenset({keys.SHAPE})
    WRITES = {
        keys.CONTACT_POINTS: "contact points in the base frame",
        keys.CONTACT_FORCE: "force from deformation (base frame) and its stamp",
    }

    def start(self) -> Any:
        shape = self.read(keys.SHAPE)
        if shape is None:
            self.feedback_message = "no fitted shape"
            return Status.FAILURE
        frame = self.read(keys.FRAME)
        self.stamp_s = frame.stamp_s if frame is not None else self.context.rig.clock.now()
        # The contacts are where the fingers were when the frame was taken.
        T_base_tcp = None if frame is None else frame.T_base_tcp
        if T_base_tcp is None:
            T_base_tcp = self.context.rig.arm.state().T_base_tcp
        self.T_base_moe = T_base_tcp @ self.context.T_tcp_moe
        perception = self.context.perception
        return lambda: perception.estimate_contact(shape)

    def finish(self, estimate: Any) -> Status:
        points = poses.apply(self.T_base_moe, np.asarray(estimate.points_moe_m).reshape(-1, 3))
        self.write(keys.CONTACT_POINTS, points)
        if estimate.force_moe_n is not None:
            force = self.T_base_moe[:3, :3] @ np.asarray(estimate.force_moe_n)
            self.write(keys.CONTACT_FORCE, (force, self.stamp_s))
        self.feedback_message = f"{len(points)} contact points"
        return Status.SUCCESS


@register
class UpdateSurface(BackgroundSkill):
    """Condition the surface model on this probe's contact points."""

    NAME = "update_surface"
    READS = {
        keys.CONTACT_POINTS: "contact points in the base frame",
        keys.PROBE_TARGET: "the probe target (its normal gives the approach)",
    }
    WRITES = {keys.SURFACE: "the surface model's summary", keys.PROBE_OK: "the probe succeeded"}

    def start(self) -> Any:
        points = self.read(keys.CONTACT_POINTS)
        target = self.read(keys.PROBE_TARGET)
        if points is None or len(points) == 0:
            self.feedback_message = "no contact points to add"
            return Status.FAILURE
        approach = -np.asarray(target.normal_base) if target is not None else np.array([0, 0, -1.0])
        perception = self.context.perception
        return lambda: perception.update_surface(points, approach)

    def finish(self, summary: Any) -> Status:
        self.write(keys.SURFACE, summary)
        self.write(keys.PROBE_OK, True)
        self.feedback_message = (
            f"{summary.n_points} points, max variance {summary.max_variance:.3g}"
        )
        return Status.SUCCESS


@register
class UpdateFreeSpace(BackgroundSkill):
    """Tell the surface model that a press touched nothing along its path (so the surface is
    not where the model put it); succeeds at once when the probe had no such press."""

    NAME = "update_free_space"
    READS = {keys.FREE_PATH: "the fingertips' path of a press that touched nothing"}
    WRITES = {keys.SURFACE: "the surface model's summary"}

    def start(self) -> Any:
        path = self.read(keys.FREE_PATH)
        if path is None:
            self.feedback_message = "no empty press to add"
            return Status.SUCCESS
        perception = self.context.perception
        return lambda: perception.update_free_space(path[0], path[1])

    def finish(self, summary: Any) -> Status:
        self.write(keys.SURFACE, summary)
        self.feedback_message = f"free path added, max variance {summary.max_variance:.3g}"
        return Status.SUCCESS


NEW_PROBE_CLEARS = frozenset(
    {
        keys.PROBE_STANDOFF,
        keys.PROBE_THEN,
        keys.SHAPE,
        keys.CONTACT_POINTS,
        keys.CONTACT_FORCE,
        keys.FREE_PATH,
    }
)
"""What a new probe target makes stale: cleared when one is set."""
NEW_PROBE_WRITES = {
    keys.PROBE_STANDOFF: "cleared (the probe skill sets it on arrival)",
    keys.PROBE_THEN: "cleared (the skill that sets the target may set it next)",
    keys.PROBE_OK: "reset to false",
    keys.PROBE_FAILURE: "reset to ''",
    keys.SHAPE: "cleared",
    keys.CONTACT_POINTS: "cleared",
    keys.CONTACT_FORCE: "cleared",
    keys.FREE_PATH: "cleared",
}
"""The keys a skill that sets a new probe target writes besides it (see `start_probe`)."""


def start_probe(skill: Skill, target: ProbeTarget) -> None:
    """Set `target` as the probe target and reset what the previous probe left (the skill
    declares `NEW_PROBE_WRITES` and `NEW_PROBE_CLEARS`)."""
    skill.write(keys.PROBE_TARGET, target)
    skill.write(keys.PROBE_OK, False)
    skill.write(keys.PROBE_FAILURE, "")
    for key in sorted(NEW_PROBE_CLEARS):
        skill.write(key, None)


@register
class SelectProbe(BackgroundSkill):
    """Choose the next probe target where the surface is least certain; opens a probe record.

    With `region` it probes only there: a named part of the subject (head: crown, forehead,
    temples, back, nape; arm: arm, shoulder, upper_arm, elbow, forearm, wrist; see
    perception.regions), or a sphere in the subject frame.

    Candidates are skipped unless the arm can take the probe skill's way in from here (up to
    the home height, joint moves home and to above the stand-off, the straight line down) and
    then the press, and unless the surface estimate leaves the fingers clear of the subject
    all the way down to the stand-off.
    """

    NAME = "select_probe"
    PARAMS = {
        "standoff_m": Param(float, 0.03, "m", 0.005, 0.2, doc="stand-off used for reachability"),
        "press_depth_m": Param(
            float, 0.06, "m", 0.0, 0.2, doc="press travel the arm must be able to take"
        ),
        "min_clearance_m": Param(
            float, 0.0, "m", -0.05, 0.1, doc="fingers' least distance to the estimate on the way"
        ),
        "region": Param(
            str,
            "task",
            choices=("task", "sphere", *REGION_NAMES),
            doc="where to probe: the whole task region, a sphere, or a part of the subject",
        ),
        "sphere_center_m": Param(
            list, [0.0, 0.0, 0.0], "m", length=3, doc="region: sphere: its centre, subject frame"
        ),
        "sphere_radius_m": Param(float, 0.05, "m", 0.005, 0.5, doc="region: sphere: its radius"),
    }
    WRITES = {
        keys.PROBE_TARGET: "the chosen target (the previous one is excluded if it failed)",
        **NEW_PROBE_WRITES,
        keys.PROBE_THEN: "the press, `press_depth_m` past the stand-off",
    }
    CLEARS = NEW_PROBE_CLEARS

    EXCLUSION_M = 0.01
    """Candidates this close to a target that failed before are not offered again, m."""

    def __init__(self, name: str, context: Any, **params: Any):
        super().__init__(name, context, **params)
        self.failed_targets: list[np.ndarray] = []

    def start(self) -> Any:
        context = self.context
        arm, limits = context.rig.arm, context.rig.limits
        standoff_m, press_depth_m = self.params["standoff_m"], self.params["press_depth_m"]
        here = arm.state().T_base_tcp[:3, 3].copy()
        previous = self.read(keys.PROBE_TARGET)
        if previous is not None and not self.read(keys.PROBE_OK, False):
            self.failed_targets.append(np.asarray(previous.point_base_m))
        failed = np.array(self.failed_targets).reshape(-1, 3)
        home = np.asarray(context.home_T_base_tcp, float)
        # The probe skill's way in: up, home, above, down.
        lift = [(transit_pose(arm.state().T_base_tcp, float(home[2, 3])), False)]

        def clear_way_down(above: np.ndarray, pose: np.ndarray) -> bool:
            poses = poses_along(above, pose, 0.01)
            fingers = [
                finger_axis_points(T, context.T_tcp_moe, context.finger_length_m) for T in poses
            ]
            clearance = context.perception.surface_clearance(np.concatenate(fingers), 0.0)
            return bool(clearance.min() >= self.params["min_clearance_m"])

        def allowed(point: np.ndarray, normal: np.ndarray) -> bool:
            if len(failed) and np.linalg.norm(failed - point, axis=1).min() < self.EXCLUSION_M:
                return False
            pose = approach_pose(
                point, normal, standoff_m, context.T_tcp_moe, context.finger_length_m
            )
            above = transit_pose(pose, float(home[2, 3]))
            pressed = translated_along_tool_z(pose, press_depth_m)
            return (
                limits.in_workspace(pose[:3, 3])
                and clear_way_down(above, pose)
                and arm.can_reach(pressed, via=[*lift, (home, True), (above, True), (pose, False)])
            )

        region = self.region()
        return lambda: context.perception.select_probe(here, allowed, region)

    def region(self) -> ProbeRegion | None:
        """The region probes are limited to (None: the whole task region)."""
        name = self.params["region"]
        if name == "task":
            return None
        if name == "sphere":
            center = tuple(self.params["sphere_center_m"])
            return SphereRegion(center, self.params["sphere_radius_m"])
        return name

    def finish(self, target: Any) -> Status:
        # The previous probe is over; close its record if no end_probe did.
        self.context.recorder.end_probe(*unclosed_probe_outcome(self.read))
        if target is None:
            where = "" if self.params["region"] == "task" else f" in region {self.params['region']}"
            self.feedback_message = f"no reachable probe candidate left{where}"
            return Status.FAILURE
        start_probe(self, target)
        context, params = self.context, self.params
        standoff = approach_pose(
            target.point_base_m,
            target.normal_base,
            params["standoff_m"],
            context.T_tcp_moe,
            context.finger_length_m,
            target.reference_x,
        )
        self.write(keys.PROBE_THEN, [translated_along_tool_z(standoff, params["press_depth_m"])])
        index = self.context.recorder.begin_probe(target)
        self.feedback_message = f"probe {index}: score {target.score:.3g}"
        return Status.SUCCESS


@register
class SurfaceConverged(Skill):
    """Condition: SUCCESS when the largest posterior variance in the task region is below target."""

    NAME = "surface_converged"
    PARAMS = {
        "variance_target": Param(
            float, 1e-6, "m^2", 0.0, 1.0, doc="stop probing below this signed-distance variance"
        ),
    }
    READS = {keys.SURFACE: "the surface model's summary"}

    def update(self) -> Status:
        summary = self.read(keys.SURFACE)
        if summary is None:
            return Status.FAILURE
        self.feedback_message = f"max variance {summary.max_variance:.3g}"
        return (
            Status.SUCCESS
            if summary.max_variance < self.params["variance_target"]
            else Status.FAILURE
        )


@register
class ReconstructSurface(BackgroundSkill):
    """Reconstruct the hidden surface from all contacts so far."""

    NAME = "reconstruct_surface"
    PARAMS = {
        "min_contacts": Param(
            int, 3, "", 1, 1000, doc="probes with contact needed; fewer fail the reconstruction"
        ),
    }
    WRITES = {keys.RECONSTRUCTION: "the reconstructed surface"}

    def start(self) -> Any:
        had, needed = self.context.recorder.n_contact_probes(), self.params["min_contacts"]
        if had < needed:
            self.feedback_message = (
                f"too few contacts to reconstruct the surface: {had} probe(s) with contact, "
                f"{needed} needed (the surface would be the prior alone)"
            )
            self.context.recorder.event("reconstruction_refused", had=had, needed=needed)
            return Status.FAILURE
        return self.context.perception.reconstruct

    def finish(self, reconstruction: Any) -> Status:
        self.write(keys.RECONSTRUCTION, reconstruction)
        self.context.recorder.set_result("reconstruction", reconstruction)
        self.feedback_message = (
            f"{len(reconstruction.faces)} faces, watertight={reconstruction.watertight}"
        )
        return Status.SUCCESS
