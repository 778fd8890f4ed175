"""The simulated rig: arm, tendons and camera, and the fingers solved against the subject."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from moecare_tasks.moe.moe_model import ContactSpec, MoeModel, MoeParams, SolveResult
from moecare_tasks.rigs.clock import SimClock
from moecare_tasks.rigs.interfaces import (
    RigFault,
    SafetyLimits,
)
from moecare_tasks.rigs.safety import SafeArm
from moecare_tasks.rigs.sim.arm import SimArm
from moecare_tasks.rigs.sim.camera import FrameState, SimCamera
from moecare_tasks.rigs.sim.config import SimRigConfig
from moecare_tasks.rigs.sim.tendons import SimTendons
from moecare_tasks.sim.camera import HairStrands, SceneMesh
from moecare_tasks.sim.hair_strands import HairTangles, draw_tangles
from moecare_tasks.sim.settings import SubjectConfig
from moecare_tasks.sim.sleeve import ArmAxis, Sleeve
from moecare_tasks.sim.subject_types import ToolTruth
from moecare_tasks.sim.subjects import build_subject, caught_hair_locks
from moecare_tasks.sim.ur5e import UR5e
from moecare_tasks.sim.variation import Variation, draw_variation
from moecare_tasks.sim.wrist_sensor import WristSensor
from perception import poses

GRAVITY_BASE_M_S2 = np.array([0.0, 0.0, -9.81])
FREE_CLEARANCE_M = 0.003
"""The free finger shape is reused while every vertex is this far outside the subject's layer."""
FREE_CELL_M = 0.01
"""Cell size of the vertex groups the free shape's clearance is bounded over, m."""
GRAVITY_STEP_M_S2 = 0.05
"""Gravity in the MOE frame is rounded to this step per axis before the fingers are solved, so
the free shape is solved again only when the wrist has turned by about 0.3 degrees, not at
every step of a turn (the whole of gravity sags the fingers by millimetres: the rounding
moves them by microns), m/s^2."""
TABLE_RGB = (0.55, 0.42, 0.30)
CONTINUATION_STEPS = (2, 4, 8)
"""A solve that fails to converge is tried again in this many pose steps from the last
converged pose, in turn (each from the furthest pose the one before reached)."""


class SimRig:
    """The simulated rig (see the module docstring).

    Args:
        config: the simulation.
        limits: safety limits the rig enforces (speed, acceleration, workspace, force ceiling).
        home_T_base_tcp: the TCP pose the arm starts at.
        T_tcp_moe: MOE base in the TCP frame (the mount); identity when None.
        subject: who sits in front of the robot; the default head when None.
        moe: the MOE as drawn (`AppConfig.moe`), which `config.variation` varies; the default
            MOE when None.

    Attributes:
        arm, tendons, camera, clock, limits: the rig interfaces.
        ground_truth: the subject's bald surface, task region and true contacts (evaluation only).
        sleeve: the gown sleeve handed to the fingers on an arm subject, its state the truth
            (evaluation only); None on other subjects or with `sleeve.enabled` false.
        tangles: the hair's tangles that catch the fingertips (`subject.tangles`), their
            state the truth (evaluation only); None without tangles or hair.
        variation: how the simulated MOE differs from its template (`config.variation`; all
            identity when off).
        safety_events: messages of force-ceiling trips.
        last_solve: convergence figures of the latest finger solve (iterations, residual_n,
            converged, max_penetration_m).
    """

    def __init__(
        self,
        config: SimRigConfig,
        limits: SafetyLimits,
        home_T_base_tcp: np.ndarray,
        T_tcp_moe: np.ndarray | None = None,
        subject: SubjectConfig | None = None,
        moe: MoeParams | None = None,
    ):
        self.config, self.limits = config, limits
        moe = MoeParams() if moe is None else moe
        self.subject_config = SubjectConfig() if subject is None else subject
        self.clock = SimClock()
        self.T_tcp_moe = np.eye(4) if T_tcp_moe is None else np.asarray(T_tcp_moe, float)
        T_flange_tcp = np.eye(4)
        T_flange_tcp[:3, 3] = config.flange_to_tcp_m
        kinematics = UR5e(T_flange_tcp)
        q0 = kinematics.ik(home_T_base_tcp, np.asarray(config.seed_joints_rad))
        if q0 is None:
            raise RigFault(
                f"the home pose {np.round(home_T_base_tcp[:3, 3], 3).tolist()} m is out of the "
                "UR5e's reach; choose a home pose within ~0.8 m of the base"
            )
        subject = build_subject(self.subject_config)
        self._subject = subject
        self.ground_truth = subject.ground_truth
        nominal = MoeModel(moe)
        variation = draw_variation(config.variation, len(nominal.marker_vertex_ids)) or Variation()
        self.variation = variation
        self._model = MoeModel(variation.moe_params(moe)) if config.variation.enabled else nominal
        self._tendon_zero_m = variation.tendon_zero_m
        self._tip_ids = _fingertip_ids(self._model.rest_surface_m)
        self._reach_m = _reach_radius(self._model)
        self._subject_centre, self._subject_radius = _bounding_sphere(subject)
        sensor = WristSensor(config.wrist_sensor, seed=config.seed)
        sensor.zero()  # the controller tares the sensor at start-up; drift builds up after
        self._raw_arm = SimArm(self.clock, kinematics, q0, sensor, limits, config.motion)
        self.arm = SafeArm(self._raw_arm, limits)
        self.tendons = SimTendons(self.clock, config.servos, moe.finger.spool_radius_m)
        # The camera reports the mount as configured; it sees from where it really sits.
        T_tcp_cam = self.T_tcp_moe @ config.camera.T_moe_cam()
        self._T_tcp_cam_true = self.T_tcp_moe @ variation.T_moe_cam(config.camera)
        self.camera = SimCamera(
            variation.camera(config.camera),
            T_tcp_cam,
            _scene_meshes(subject, config.table),
            None
            if subject.strands is None
            else subject.strands.transformed(subject.T_base_subject),
            self._model.surface_faces,
            self._model.rest_surface_m,
            variation.marker_points(self._model).at(self._model.rest_surface_m),
            seed=config.seed,
        )
        self.safety_events: list[str] = []
        self.last_solve: dict[str, float | bool] = {}
        self._warm = None
        self._warm_T_base_moe: np.ndarray | None = None
        self._free_result: tuple[tuple, SolveResult, _VertexGroups] | None = None
        self._last_result: SolveResult | None = None
        self._last_solve_s = 0.0
        self._hair_episode = 0
        self._in_hair = False
        self._caught_strands: HairStrands | None = None
        self._frame_index = 0
        self._next_frame_s = 0.0
        self.sleeve: Sleeve | None = None
        if config.sleeve.enabled and subject.axis_m is not None:
            self.sleeve = Sleeve(
                config.sleeve,
                subject.sdf,
                subject.layer_thickness_m,
                ArmAxis(subject.axis_m),
                subject.T_base_subject,
            )
        self.tangles = _tangles(subject, self.subject_config)
        tip = np.array([0.0, 0.0, float(self._model.rest_surface_m[:, 2].max()), 1.0])
        self._p_tcp_tip = (self.T_tcp_moe @ tip)[:3]
        self._update(0.0)

    def step(self, dt_s: float) -> None:
        if dt_s <= 0:
            raise ValueError("dt_s must be positive")
        self.clock.advance(dt_s)
        self._raw_arm.advance(dt_s)
        self.tendons.advance(dt_s)
        self._update(dt_s)
        message = self.arm.watch()
        if message:
            self.safety_events.append(message)

    def close(self) -> None:
        self._raw_arm.halt()

    def _update(self, dt_s: float) -> None:
        """Solve the fingers at the present pose and tendon state; feed the sensors."""
        T_base_tcp = self._raw_arm.T
        T_base_moe = T_base_tcp @ self.T_tcp_moe
        now = self.clock.now()
        held = self._last_result
        if held is None or now - self._last_solve_s >= self.config.solve_period_s - 1e-12:
            result = self._solve(T_base_moe)
            self._last_result, self._last_solve_s = result, now
        else:
            result = held
        # Force and torque the subject applies to the tool: MOE frame -> TCP frame.
        R_tcp_moe, p_tcp_moe = self.T_tcp_moe[:3, :3], self.T_tcp_moe[:3, 3]
        force_tcp = R_tcp_moe @ result.net_force_n
        torque_tcp = R_tcp_moe @ result.net_torque_nm + np.cross(p_tcp_moe, force_tcp)
        if self.sleeve is not None:
            sleeve_tcp = self._pull_sleeve(T_base_tcp, result, dt_s)
            force_tcp = force_tcp + sleeve_tcp
            torque_tcp = torque_tcp + np.cross(self._p_tcp_tip, sleeve_tcp)
        tips_base = poses.apply(T_base_moe, result.surface_m[self._tip_ids])
        if self.tangles is not None:
            pull_tcp, pull_torque_tcp = self._pull_tangles(T_base_tcp, tips_base)
            force_tcp, torque_tcp = force_tcp + pull_tcp, torque_tcp + pull_torque_tcp
        self._raw_arm.sense(force_tcp, torque_tcp, dt_s)
        self.tendons.sense(result.tendon_tension_n)
        force_base = T_base_tcp[:3, :3] @ force_tcp
        normal_force_base = T_base_moe[:3, :3] @ _normal_force(result)
        self.ground_truth.tool = ToolTruth(now, tips_base, force_base, normal_force_base)
        if np.any(result.contact_label):
            points = result.surface_m[result.contact_label]
            points_base = poses.apply(T_base_moe, points)
            self.ground_truth.record(now, points_base, force_base, normal_force_base)
        self._catch_hair(result)
        if now >= self._next_frame_s - 1e-9:
            self.camera.capture(
                FrameState(
                    self._frame_index,
                    now,
                    T_base_moe,
                    T_base_tcp @ self._T_tcp_cam_true,
                    result.surface_m,
                    self._caught_strands,
                )
            )
            self._frame_index += 1
            period = 1.0 / self.config.camera.fps
            self._next_frame_s = max(self._next_frame_s + period, now + 0.5 * period)

    def _pull_sleeve(self, T_base_tcp: np.ndarray, result: SolveResult, dt_s: float) -> np.ndarray:
        """Step the sleeve with its edge at the fingertips, held while the fingers are closed
        on it; its force on the tool in the TCP frame, N."""
        u = self.tendons.position
        held = 0.5 * (u[0] - u[2]) >= self.config.sleeve.grasp_displacement_m
        tip_base = T_base_tcp[:3, :3] @ self._p_tcp_tip + T_base_tcp[:3, 3]
        force_base = self.sleeve.step(bool(held), tip_base, dt_s)
        self.sleeve.observe_finger_clearance(float(np.min(result.surface_distance_m)))
        return T_base_tcp[:3, :3].T @ force_base

    def _pull_tangles(
        self, T_base_tcp: np.ndarray, tips_base: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Step the tangles with the fingertips where they are; their pull on the tool, force
        (N) and torque about the TCP (N m), TCP frame."""
        subject = self._subject
        T_subject_base = poses.invert(subject.T_base_subject)
        tips_subject = poses.apply(T_subject_base, tips_base)
        height_m, normal = subject.sdf(tips_subject)
        pull_subject = self.tangles.step(tips_subject, height_m, normal)
        R_tcp_subject = T_base_tcp[:3, :3].T @ subject.T_base_subject[:3, :3]
        pull_tcp = pull_subject @ R_tcp_subject.T
        tips_tcp = poses.apply(poses.invert(T_base_tcp), tips_base)
        return pull_tcp.sum(axis=0), np.cross(tips_tcp, pull_tcp).sum(axis=0)

    def _catch_hair(self, result: SolveResult) -> None:
        """Catch new locks of hair around the fingers when they enter the hair; drop them when
        the fingers leave it. Seeded per entry, so a press shows the same locks throughout."""
        subject = self._subject
        if subject.strands is None:
            return
        in_hair = float(np.min(result.surface_distance_m)) < subject.layer_thickness_m + 0.002
        entering = in_hair and not self._in_hair
        self._in_hair = in_hair
        if not in_hair:
            self._caught_strands = None
        elif entering:
            self._hair_episode += 1
            hair = self.subject_config
            rng = np.random.default_rng([hair.seed, 2, self._hair_episode])
            self._caught_strands = caught_hair_locks(rng, hair, self._model.params)

    def _solve(self, T_base_moe: np.ndarray) -> SolveResult:
        T_moe_base = poses.invert(T_base_moe)
        gravity_moe = T_moe_base[:3, :3] @ GRAVITY_BASE_M_S2
        gravity_moe = GRAVITY_STEP_M_S2 * np.round(gravity_moe / GRAVITY_STEP_M_S2)
        centre_moe = T_moe_base[:3, :3] @ self._subject_centre + T_moe_base[:3, 3]
        contact = None
        if np.linalg.norm(centre_moe) < self._subject_radius + self._reach_m + (
            self.config.contact_margin_m
        ):
            contact = self._contact_at(T_base_moe)
        key = (tuple(self.tendons.position), tuple(gravity_moe))
        reuse = self._free_result if self._free_result and self._free_result[0] == key else None
        if reuse is not None:  # the free shape for these tendons: reuse it while untouched
            free, groups = reuse[1], reuse[2]
            distance = None
            if contact is not None:
                clear_m = contact.layer_thickness_m + FREE_CLEARANCE_M
                distance = groups.distances(contact.sdf, free.surface_m, clear_m)
            if distance is None or distance.min() > clear_m:
                # The next contact starts from the free shape, not from the last press's.
                # Its distances are exact where a vertex may be near (`_VertexGroups`).
                self._warm, self._warm_T_base_moe = free.state, None
                return (
                    free
                    if distance is None
                    else dataclasses.replace(free, surface_distance_m=distance)
                )
        result = self._model.solve(
            self.tendons.position + self._tendon_zero_m,
            contact=contact,
            warm=self._warm,
            gravity_m_s2=gravity_moe,
            object_motion=self._subject_motion(self._warm_T_base_moe, T_base_moe),
        )
        if not result.converged and contact is not None and self._warm_T_base_moe is not None:
            result = self._solve_by_continuation(T_base_moe, gravity_moe) or result
        untouched = contact is None or (
            result.surface_distance_m.min() > contact.layer_thickness_m + FREE_CLEARANCE_M
        )
        if untouched:
            self._free_result = (key, result, _VertexGroups(result.surface_m, FREE_CELL_M))
        if result.converged:
            self._warm, self._warm_T_base_moe = result.state, T_base_moe.copy()
        self.last_solve = {
            "converged": result.converged,
            "iterations": result.iterations,
            "residual_n": result.residual_n,
            "max_penetration_m": result.max_penetration_m,
            "in_contact_range": contact is not None,
        }
        return result

    def _contact_at(self, T_base_moe: np.ndarray) -> ContactSpec:
        """The subject (its field and compliant layer) as the fingers see it from this pose."""
        subject = self._subject
        sdf = subject.sdf.moved(poses.compose(poses.invert(T_base_moe), subject.T_base_subject))
        return ContactSpec(
            sdf,
            layer_thickness_m=subject.layer_thickness_m,
            friction_coefficient=self.subject_config.friction_coefficient,
        )

    @staticmethod
    def _subject_motion(T_from: np.ndarray | None, T_to: np.ndarray) -> np.ndarray | None:
        """The subject's motion in the MOE frame when the MOE moves from pose T_from to T_to
        (base frame): the friction anchors of a solve at T_from, seen from T_to."""
        return None if T_from is None else poses.compose(poses.invert(T_to), T_from)

    def _solve_by_continuation(
        self, T_base_moe: np.ndarray, gravity_moe: np.ndarray
    ) -> SolveResult | None:
        """Solve again in smaller pose steps from the last converged pose (a step that is too
        large for Newton's method from the last shape, e.g. a finger caught on an edge);
        None if that fails too. Without it the unconverged shape's penalty forces (tens of
        newtons in the arm bench) reached the sensors. Each finer attempt goes on from the
        furthest pose a coarser one reached, and a failed continuation leaves that pose and
        its shape as the next solve's start (a converged shape on the way, nearer than the
        last step's), so a stuck finger does not solve the same steps again at every step."""
        start = self._warm_T_base_moe
        rotations = Slerp([0.0, 1.0], Rotation.from_matrix([start[:3, :3], T_base_moe[:3, :3]]))
        warm, T_warm, reached = self._warm, start, 0.0
        for n_steps in CONTINUATION_STEPS:
            for fraction in np.arange(1, n_steps + 1) / n_steps:
                if fraction <= reached + 1e-12:
                    continue
                T = np.eye(4)
                T[:3, :3] = rotations([fraction]).as_matrix()[0]
                T[:3, 3] = start[:3, 3] + fraction * (T_base_moe[:3, 3] - start[:3, 3])
                result = self._model.solve(
                    self.tendons.position + self._tendon_zero_m,
                    contact=self._contact_at(T),
                    warm=warm,
                    gravity_m_s2=gravity_moe,
                    object_motion=self._subject_motion(T_warm, T),
                )
                if not result.converged:
                    break
                warm, T_warm, reached = result.state, T, fraction
            if reached >= 1.0:
                return result
        self._warm, self._warm_T_base_moe = warm, T_warm.copy()
        return None


class _VertexGroups:
    """The vertices of a shape grouped in cubic cells, each group's centre and radius, for
    bounding their distances to a subject from the distances of the centres alone.

    Args:
        points_m: (N, 3) vertices, m.
        cell_m: cell size, m.
    """

    def __init__(self, points_m: np.ndarray, cell_m: float) -> None:
        _, self.group = np.unique(np.floor(points_m / cell_m), axis=0, return_inverse=True)
        self.group = self.group.ravel()
        count = np.bincount(self.group)
        self.centres_m = np.stack(
            [np.bincount(self.group, points_m[:, k]) / count for k in range(3)], axis=1
        )
        spread = np.linalg.norm(points_m - self.centres_m[self.group], axis=1)
        self.radii_m = np.zeros(len(count))
        np.maximum.at(self.radii_m, self.group, spread)

    def distances(self, sdf, points_m: np.ndarray, clear_m: float) -> np.ndarray:
        """Signed distances of `points_m` (these vertices) to `sdf` where one may be within
        `clear_m`; elsewhere a lower bound above `clear_m` (its centre's distance less its
        radius: a distance exact outside the surface changes no faster than the point). So
        the minimum and whether it exceeds any level up to `clear_m` are those of the
        distances themselves. Exact everywhere for a distance not known to be exact."""
        if not getattr(sdf, "exact_outside", False):
            return sdf(points_m)[0]
        bound = (sdf(self.centres_m)[0] - self.radii_m)[self.group]
        near = bound <= clear_m
        if near.any():
            bound[near] = sdf(points_m[near])[0]
        return bound


def _normal_force(result: SolveResult) -> np.ndarray:
    """The normal part of the subject's force on the fingers (its friction left out), MOE
    frame, N (zero out of contact)."""
    normal = result.state.normal_force_n
    return np.zeros(3) if normal is None else normal.sum(axis=0)


def _tangles(subject, config: SubjectConfig) -> HairTangles | None:
    """The hair's tangles on a head or mesh under hair (None on others or without them)."""
    if config.resolved_cover != "hair":
        return None
    truth = subject.ground_truth
    vertices = np.asarray(truth.surface.vertices)[truth.region_mask]
    normals = np.asarray(truth.surface.vertex_normals)[truth.region_mask]
    return draw_tangles(config.tangles, vertices, normals, subject.layer_thickness_m, config.seed)


def _fingertip_ids(rest_surface_m: np.ndarray) -> np.ndarray:
    """The vertex at each finger's tip (highest at rest; finger 0's vertices first), (2,)."""
    half = len(rest_surface_m) // 2
    tips = np.argmax(rest_surface_m[:half, 2]), half + np.argmax(rest_surface_m[half:, 2])
    return np.array(tips)


def _reach_radius(model: MoeModel) -> float:
    """Largest distance from the MOE origin the fingers can reach, m."""
    return float(np.linalg.norm(model.rest_surface_m, axis=1).max())


def _bounding_sphere(subject) -> tuple[np.ndarray, float]:
    """Centre (base frame) and radius (m) of a sphere around the subject's bald surface."""
    v = subject.ground_truth.surface.vertices
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    radius = float(np.linalg.norm(v - centre, axis=1).max()) + subject.layer_thickness_m
    T = subject.T_base_subject
    return T[:3, :3] @ centre + T[:3, 3], radius


def _scene_meshes(subject, table: bool) -> list[SceneMesh]:
    """The static scene in the base frame: subject appearance and the table."""
    meshes = [mesh.transformed(subject.T_base_subject) for mesh in subject.visuals]
    if table:
        half = 1.5
        vertices = np.array(
            [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0.0]]
        )
        faces = np.array([[0, 1, 2], [0, 2, 3]])
        meshes.append(SceneMesh(vertices, faces, np.broadcast_to(TABLE_RGB, (4, 3)).copy()))
    return meshes
