"""The simulated rig: arm, tendons and camera, and the fingers solved against the subject."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from moecare_tasks.moe.moe_model import MoeModel, SolveResult
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.rigs.clock import SimClock
from moecare_tasks.rigs.interfaces import (
    RigFault,
    SafetyLimits,
)
from moecare_tasks.rigs.safety import SafeArm
from moecare_tasks.rigs.sim.arm import SimArm
from moecare_tasks.rigs.sim.camera import FrameState, SimCamera
from moecare_tasks.rigs.sim.config import SimRigConfig
from moecare_tasks.rigs.sim.finger_solver import FingerSolver
from moecare_tasks.rigs.sim.forked_server import ForkedServer
from moecare_tasks.rigs.sim.solver_process import SolverProcess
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

TABLE_RGB = (0.55, 0.42, 0.30)


@dataclasses.dataclass(frozen=True)
class SolveRequest:
    """A finger solve the rig asked for: the MOE's pose (base frame) and the servos' tendon
    displacements (4,), m, and the fingertips it gave ((2, 3), MOE frame, m)."""

    T_base_moe: np.ndarray
    tendon_m: np.ndarray
    fingertips_moe_m: np.ndarray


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
        solver_process: solve the fingers in a process of their own, so that the work `step`
            is given to do beside runs at the same time (a pipelined run); `close()` ends it.
        render_process: render the camera's frames in a process of their own, from when a
            reader asks for them ahead (`RgbdFrame.prefetch`); `close()` ends it.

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
        solver: the finger solver (`FingerSolver`, or a `SolverProcess` serving one).
        solve_log: where each finger solve the rig asks for is appended (`SolveRequest`),
            when a list; None (the default) keeps none.
    """

    def __init__(
        self,
        config: SimRigConfig,
        limits: SafetyLimits,
        home_T_base_tcp: np.ndarray,
        T_tcp_moe: np.ndarray | None = None,
        subject: SubjectConfig | None = None,
        moe: MoeParams | None = None,
        solver_process: bool = False,
        render_process: bool = False,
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
        moe = _with_tolerance(moe, config)
        nominal = MoeModel(moe)
        variation = draw_variation(config.variation, len(nominal.marker_vertex_ids)) or Variation()
        self.variation = variation
        self._model = MoeModel(variation.moe_params(moe)) if config.variation.enabled else nominal
        self._tip_ids = _fingertip_ids(self._model.rest_surface_m)
        solver = FingerSolver(
            self._model,
            subject,
            self.subject_config.friction_coefficient,
            variation.tendon_zero_m,
            config.contact_margin_m,
            predict=config.warm_start == "predicted",
        )
        self.solver: FingerSolver | SolverProcess = solver
        self._press_server: ForkedServer | None = None
        if solver_process:
            # Forked first, so that the solver's process, forked next, talks to it.
            self._press_server = ForkedServer(self._model.press_finger, "second finger's press")
            self._model.press_executor = self._press_server
            self.solver = SolverProcess(solver)
            self._model.press_executor = None  # the solver's process presses, not this one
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
            render_process=render_process,
        )
        self.safety_events: list[str] = []
        self._last_result: SolveResult | None = None
        self.solve_log: list[SolveRequest] | None = None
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

    @property
    def last_solve(self) -> dict[str, float | bool]:
        """Convergence figures of the latest finger solve (iterations, residual_n, converged,
        max_penetration_m, in_contact_range)."""
        return self.solver.last_solve

    @property
    def fingertip_ids(self) -> np.ndarray:
        """The fingertips' vertex ids on the fingers' surface (2,)."""
        return self._tip_ids

    @property
    def helper_cpu_s(self) -> float:
        """CPU time of the rig's own processes (the solvers' and the camera's, when it has
        them), s."""
        return self.solver.cpu_time_s + self.camera.cpu_time_s

    def step(self, dt_s: float, beside: Callable[[], None] | None = None) -> None:
        """Advance `dt_s` of simulated time; `beside` runs while the fingers are solved."""
        if dt_s <= 0:
            raise ValueError("dt_s must be positive")
        self.clock.advance(dt_s)
        self._raw_arm.advance(dt_s)
        self.tendons.advance(dt_s)
        self._update(dt_s, beside)
        message = self.arm.watch()
        if message:
            self.safety_events.append(message)

    def close(self) -> None:
        self._raw_arm.halt()
        self.solver.close()
        self.camera.close()
        if self._press_server is not None:
            self._press_server.close()

    def _update(self, dt_s: float, beside: Callable[[], None] | None = None) -> None:
        """Solve the fingers at the present pose and tendon state (running `beside` in the
        meantime); feed the sensors."""
        T_base_tcp = self._raw_arm.T
        T_base_moe = T_base_tcp @ self.T_tcp_moe
        now = self.clock.now()
        due = self._last_result is None or (
            now - self._last_solve_s >= self.config.solve_period_s - 1e-12
        )
        tendon_m = np.array(self.tendons.position, dtype=float)
        if due:
            self.solver.start(T_base_moe, tendon_m)
        if beside is not None:
            beside()
        if due:
            self._last_result, self._last_solve_s = self.solver.result(), now
            if self.solve_log is not None:
                tips_moe = self._last_result.surface_m[self._tip_ids].copy()
                self.solve_log.append(SolveRequest(T_base_moe.copy(), tendon_m, tips_moe))
        result = self._last_result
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
                    T_base_tcp.copy(),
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


def _with_tolerance(moe: MoeParams, config: SimRigConfig) -> MoeParams:
    """The MOE solved to the rig's tolerances (`SimRigConfig.solve_tolerance_n`,
    `SimRigConfig.stall_tolerance_n`)."""
    newton = dataclasses.replace(
        moe.newton,
        tolerance_n=config.solve_tolerance_n,
        stall_tolerance_n=max(config.stall_tolerance_n, config.solve_tolerance_n),
    )
    return dataclasses.replace(moe, newton=newton)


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
