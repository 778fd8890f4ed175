"""The `sim` rig: a simulated UR5e carrying MOE over a simulated subject, with a wrist D405.

Every `step(dt_s)` advances simulated time (nothing else does), moves the TCP along its
straight-line trapezoidal profile, servos the tendons, re-solves both fingers against the
subject (warm-started; the contact is skipped while the subject is out of reach of the
fingers), feeds the contact wrench through the wrist-sensor model and checks the force ceiling
(`SafeArm.watch`). The camera renders lazily: frames are taken at the camera's frame rate and
rendered when their pixels are first read (the force guard reads only their stamps).

Default placement (SubjectConfig.pose): the head centre 0.5 m in front of the robot base (+x),
0.165 m above the base plane (the table) so the neck rests on it, face turned away from the
robot; the home pose (0.45, 0, 0.45) m with the TCP z axis down puts the fingertips ~10 cm
above the scalp. The TCP sits `flange_to_tcp_m` off the flange; MOE sits at `T_tcp_moe`.

Ground truth (the bald surface, the task region, the true contacts) lives in
`SimRig.ground_truth` only; `arm`, `tendons` and `camera` hold sensor-side state only.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from moecare_tasks.rigs.clock import SimClock
from moecare_tasks.rigs.interfaces import (
    ArmState,
    MotionRefused,
    RgbdFrame,
    RigFault,
    SafetyLimits,
    TendonState,
    Wrench,
)
from moecare_tasks.rigs.safety import SafeArm
from moecare_tasks.sim.camera import (
    CameraConfig,
    HairStrands,
    SceneMesh,
    StaticScene,
    finger_mesh,
    render,
)
from moecare_tasks.sim.moe_model import ContactSpec, MoeModel, MoeParams, SolveResult
from moecare_tasks.sim.subjects import SubjectConfig, build_subject, caught_hair_locks
from moecare_tasks.sim.ur5e import UR5e
from moecare_tasks.sim.wrist_sensor import WristSensor, WristSensorConfig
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
converged pose, in turn."""


@dataclass(frozen=True)
class MotionConfig:
    """Line moves of the simulated UR5e.

    Attributes:
        rotation_radius_m: a rotation of theta rad counts as theta x this much path, so
            rotations are speed-limited too, m.
        path_check_step_m: spacing of the IK checks along a requested line, m.
        max_joint_step_rad: a larger joint change between two checks means the line crosses a
            singularity or a joint limit, and the move is refused, rad.
    """

    rotation_radius_m: float = 0.1
    path_check_step_m: float = 0.01
    max_joint_step_rad: float = 0.5


@dataclass(frozen=True)
class ServoConfig:
    """The four XC330 tendon servos.

    Attributes:
        time_constant_s: first-order response towards the goal, s.
        max_speed_mps: speed limit as tendon speed (XC330-M288 ~100 rpm x 5 mm spool), m/s.
        limit_m: tendon displacement range, +-m (goals are clamped to it).
        torque_constant_nm_per_a: servo torque per ampere (current = torque / this).
        idle_current_a: current drawn without load, A.
    """

    time_constant_s: float = 0.05
    max_speed_mps: float = 0.05
    limit_m: float = 0.008
    torque_constant_nm_per_a: float = 0.5
    idle_current_a: float = 0.05


@dataclass(frozen=True)
class SimRigConfig:
    """The simulated rig.

    The subject is configured apart (`SubjectConfig`, passed to `SimRig`).

    Attributes:
        camera: the wrist D405 model.
        wrist_sensor: the F/T sensor error model ('addon' by default; 'ur_builtin' is coarse).
        moe: the MOE fingers and their solver.
        seed: seeds sensor noise and camera noise (the subject has its own seed).
        flange_to_tcp_m: TCP position in the flange frame (MOE and camera mount), m.
        seed_joints_rad: joint angles that choose the IK branch of the home pose, rad.
        motion: the arm's line moves.
        servos: the tendon servos.
        contact_margin_m: skip the contact solve while the subject is this much farther than
            the fingers can reach, m.
        solve_period_s: re-solve the fingers at most this often, s (0 = every control step);
            between solves the shape and true wrench hold. Trades fidelity for speed.
        table: render the table plane z = 0 of the base frame.
    """

    camera: CameraConfig = field(default_factory=CameraConfig)
    wrist_sensor: WristSensorConfig = field(default_factory=WristSensorConfig)
    moe: MoeParams = field(default_factory=MoeParams)
    seed: int = 0
    flange_to_tcp_m: tuple[float, float, float] = (0.0, 0.0, 0.06)
    seed_joints_rad: tuple[float, float, float, float, float, float] = (
        math.pi,
        -math.pi / 2,
        math.pi / 2,
        -math.pi / 2,
        -math.pi / 2,
        0.0,
    )
    motion: MotionConfig = field(default_factory=MotionConfig)
    servos: ServoConfig = field(default_factory=ServoConfig)
    contact_margin_m: float = 0.02
    solve_period_s: float = 0.0
    table: bool = True


class SimArm:
    """The UR5e: straight-line TCP moves with a trapezoidal speed profile, analytic IK each step.

    Speed, acceleration and workspace limits are enforced by the `SafeArm` in front of it; this
    class refuses what the robot itself would: unreachable targets and lines through a
    singularity or joint limit.
    """

    def __init__(
        self,
        clock: SimClock,
        kinematics: UR5e,
        q0_rad: np.ndarray,
        sensor: WristSensor,
        limits: SafetyLimits,
        motion: MotionConfig,
    ):
        self.clock, self.kin, self.sensor, self.limits = clock, kinematics, sensor, limits
        self.motion_config = motion
        self.q = np.asarray(q0_rad, dtype=float).copy()
        self.T = kinematics.fk(self.q)
        self.fault: str | None = None
        self._motion: _LineMotion | None = None
        self._force_n, self._torque_nm, self._stamp = np.zeros(3), np.zeros(3), clock.now()

    def state(self) -> ArmState:
        return ArmState(self.T.copy(), self._motion is not None, self.clock.now(), self.fault)

    def can_reach(
        self,
        T_base_tcp: np.ndarray,
        joint: bool = False,
        via: Sequence[tuple[np.ndarray, bool]] = (),
    ) -> bool:
        """Whether a straight line (or, with `joint`, a joint-space move) to the pose, after the
        `via` legs (pose, joint) from here, has joint solutions all along (and, for joint
        moves, stays in the workspace): each leg is planned from where the last one ends."""
        q = self.q
        try:
            for pose, leg_joint in (*via, (T_base_tcp, joint)):
                q = self._plan(np.asarray(pose, dtype=float), 0.05, 0.5, leg_joint, q)[1]
        except MotionRefused:
            return False
        return True

    def _plan(
        self,
        T_goal: np.ndarray,
        speed_mps: float,
        accel_mps2: float,
        joint: bool,
        q_start: np.ndarray,
    ) -> tuple[_LineMotion, np.ndarray]:
        """The checked motion from `q_start` to `T_goal` and the joints it ends at
        (MotionRefused if the robot would refuse it)."""
        q_goal = self.kin.ik(T_goal, q_start)
        if q_goal is None:
            raise MotionRefused(
                f"target {np.round(T_goal[:3, 3], 3).tolist()} m is out of the UR5e's reach "
                "(no joint solution within the joint limits)"
            )
        radius = self.motion_config.rotation_radius_m
        if not joint:
            motion = _LineMotion(self.kin.fk(q_start), T_goal, speed_mps, accel_mps2, radius)
            return motion, self._check_path(motion, q_start)
        motion = _JointMotion(self.kin, q_start, q_goal, speed_mps, accel_mps2, radius)
        outside = [p for p in motion.positions_m if not self.limits.in_workspace(p)]
        if outside:
            raise MotionRefused(
                "the joint move would take the TCP out of the workspace near "
                f"{np.round(outside[0], 3).tolist()} m"
            )
        return motion, q_goal

    def move_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        self._start(T_base_tcp, speed_mps, accel_mps2, joint=False)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        self._start(T_base_tcp, speed_mps, accel_mps2, joint=True)

    def _start(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float, joint: bool):
        if speed_mps <= 0 or accel_mps2 <= 0:
            raise MotionRefused("speed_mps and accel_mps2 must be positive")
        T_goal = np.asarray(T_base_tcp, dtype=float)
        self._motion = self._plan(T_goal, speed_mps, accel_mps2, joint, self.q)[0]
        self.fault = None

    def _check_path(self, motion: _LineMotion, q_start: np.ndarray) -> np.ndarray:
        """The joints at the end of a line followed from `q_start` (MotionRefused if it
        crosses a singularity or a joint limit)."""
        n = max(2, int(np.ceil(motion.length_m / self.motion_config.path_check_step_m)) + 1)
        q = q_start
        for s in np.linspace(0.0, motion.length_m, n)[1:]:
            q_next = self.kin.ik(motion.pose_at(s), q)
            jump = np.inf if q_next is None else np.max(np.abs(q_next - q))
            if jump > self.motion_config.max_joint_step_rad:
                raise MotionRefused(
                    "the straight line to the target passes through a singularity or a joint "
                    f"limit near {np.round(motion.pose_at(s)[:3, 3], 3).tolist()} m"
                )
            q = q_next
        return q

    def stop(self) -> None:
        if self._motion is not None:
            self._motion.stop(self.limits.accel_mps2)

    def halt(self) -> None:
        """End any motion at once (the rig shutting down)."""
        self._motion = None

    def wrench(self) -> Wrench:
        return Wrench(self._force_n.copy(), self._torque_nm.copy(), self._stamp)

    def zero_wrench(self) -> None:
        before = self.sensor.offset()
        self.sensor.zero()
        shift_tcp = self.sensor.offset() - before
        R = self.T[:3, :3]
        self._force_n = self._force_n - R @ shift_tcp[:3]
        self._torque_nm = self._torque_nm - R @ shift_tcp[3:]

    def advance(self, dt_s: float) -> None:
        """Move along the current motion for `dt_s` (lines: follow them with the joints)."""
        if self._motion is None:
            return
        done = self._motion.advance(dt_s)
        if isinstance(self._motion, _JointMotion):
            q_next = self._motion.q_at(self._motion.s_m)
        else:
            q_next = self.kin.ik(self._motion.pose_at(self._motion.s_m), self.q)
        if q_next is None:  # cannot happen for a checked path; behave like a protective stop
            self._motion = None
            self.fault = "protective stop: lost the joint solution along the line"
            return
        self.q, self.T = q_next, self.kin.fk(q_next)
        if done:
            self._motion = None

    def sense(self, force_tcp_n: np.ndarray, torque_tcp_nm: np.ndarray, dt_s: float) -> None:
        """Take one sensor reading of the true TCP wrench (TCP frame), stored in the base frame."""
        self.sensor.advance(dt_s)
        force, torque = self.sensor.read(force_tcp_n, torque_tcp_nm)
        R = self.T[:3, :3]
        self._force_n, self._torque_nm, self._stamp = R @ force, R @ torque, self.clock.now()


class _LineMotion:
    """A straight TCP line with a trapezoidal profile over the path length s (m)."""

    def __init__(
        self,
        T_start: np.ndarray,
        T_goal: np.ndarray,
        speed_mps: float,
        accel_mps2: float,
        rotation_radius_m: float,
    ):
        self.p0, self.p1 = T_start[:3, 3].copy(), T_goal[:3, 3].copy()
        rotations = Rotation.from_matrix([T_start[:3, :3], T_goal[:3, :3]])
        self.slerp = Slerp([0.0, 1.0], rotations)
        angle = (rotations[0].inv() * rotations[1]).magnitude()
        self.length_m = max(float(np.linalg.norm(self.p1 - self.p0)), angle * rotation_radius_m)
        self.v_max, self.a_max = speed_mps, accel_mps2
        self.s_m, self.v_mps = 0.0, 0.0
        self.stopping = False

    def stop(self, accel_mps2: float) -> None:
        self.stopping = True
        self.a_max = max(self.a_max, accel_mps2)

    def pose_at(self, s_m: float) -> np.ndarray:
        f = 1.0 if self.length_m < 1e-12 else min(max(s_m / self.length_m, 0.0), 1.0)
        T = np.eye(4)
        T[:3, :3] = self.slerp([f]).as_matrix()[0]
        T[:3, 3] = self.p0 + f * (self.p1 - self.p0)
        return T

    def advance(self, dt_s: float) -> bool:
        """Integrate `dt_s`; True when the motion has ended (target reached or stopped)."""
        remaining = self.length_m - self.s_m
        v, a = self.v_mps, self.a_max
        if self.stopping:
            v_next = max(v - a * dt_s, 0.0)
        else:
            # The fastest next speed from which the rest of the line can still be stopped at a:
            # remaining - (v + v_next) dt / 2 >= v_next^2 / (2 a).
            slack = max(remaining - 0.5 * v * dt_s, 0.0)
            v_stop = a * (-0.5 * dt_s + math.sqrt(0.25 * dt_s**2 + 2.0 * slack / a))
            v_next = max(min(self.v_max, v + a * dt_s, v_stop), 0.0)
        step = 0.5 * (v + v_next) * dt_s
        self.v_mps = v_next
        if step >= remaining - 1e-7:
            self.s_m, self.v_mps = self.length_m, 0.0
            return True
        self.s_m += step
        return self.stopping and v_next == 0.0


class _JointMotion(_LineMotion):
    """Joints interpolated together from q0 to q1, with the trapezoidal profile over the TCP's
    path length (position, or rotation times the rotation radius, whichever is longer), so
    the TCP keeps under the speed limit; the path is sampled at `samples` points."""

    def __init__(
        self,
        kinematics: UR5e,
        q0_rad: np.ndarray,
        q1_rad: np.ndarray,
        speed_mps: float,
        accel_mps2: float,
        rotation_radius_m: float,
        samples: int = 64,
    ):
        self.kin, self.q0, self.q1 = kinematics, q0_rad.copy(), q1_rad.copy()
        self.fractions = np.linspace(0.0, 1.0, samples)
        poses = [kinematics.fk(self.q0 + f * (self.q1 - self.q0)) for f in self.fractions]
        self.positions_m = np.array([T[:3, 3] for T in poses])
        rotations = Rotation.from_matrix([T[:3, :3] for T in poses])
        steps = np.maximum(
            np.linalg.norm(np.diff(self.positions_m, axis=0), axis=1),
            (rotations[:-1].inv() * rotations[1:]).magnitude() * rotation_radius_m,
        )
        self.cumulative_m = np.concatenate([[0.0], np.cumsum(steps)])
        super().__init__(poses[0], poses[-1], speed_mps, accel_mps2, rotation_radius_m)
        self.length_m = float(self.cumulative_m[-1])

    def q_at(self, s_m: float) -> np.ndarray:
        f = np.interp(s_m, self.cumulative_m, self.fractions) if self.length_m > 1e-12 else 1.0
        return self.q0 + f * (self.q1 - self.q0)

    def pose_at(self, s_m: float) -> np.ndarray:
        return self.kin.fk(self.q_at(s_m))


class SimTendons:
    """Four XC330 servos: first-order towards the goal with a speed limit; current from the
    cable tensions of the latest solve; without torque the fingers spring back to zero."""

    def __init__(self, clock: SimClock, config: ServoConfig, spool_radius_m: float):
        self.clock, self.config, self.spool_radius_m = clock, config, spool_radius_m
        self.goal = np.zeros(4)
        self.position = np.zeros(4)
        self.current = np.full(4, config.idle_current_a)
        self.torque = True

    def set_goal(self, displacement_m: np.ndarray) -> None:
        goal = np.asarray(displacement_m, dtype=float).reshape(-1)
        if goal.shape != (4,) or not np.all(np.isfinite(goal)):
            raise ValueError("tendon goal must be 4 finite displacements, m")
        limit = self.config.limit_m
        self.goal = np.clip(goal, -limit, limit)

    def state(self) -> TendonState:
        return TendonState(self.position.copy(), self.current.copy(), self.clock.now())

    def set_torque(self, enabled: bool) -> None:
        self.torque = bool(enabled)

    def advance(self, dt_s: float) -> None:
        target = self.goal if self.torque else np.zeros(4)
        tau = self.config.time_constant_s
        step = (target - self.position) * (1.0 - math.exp(-dt_s / tau))
        max_step = self.config.max_speed_mps * dt_s
        self.position = self.position + np.clip(step, -max_step, max_step)

    def sense(self, tension_n: np.ndarray) -> None:
        """Currents from the eight cable tensions ([f0 +x, f0 -x, f0 +y, f0 -y, f1 ...], N)."""
        torque_nm = np.abs(tension_n[0::2] - tension_n[1::2]) * self.spool_radius_m
        idle = self.config.idle_current_a
        active = torque_nm / self.config.torque_constant_nm_per_a if self.torque else 0.0
        self.current = idle + active


@dataclass
class _FrameState:
    """What the camera sees at one frame time: finger surface and hair locks caught around the
    fingers (MOE frame), and poses."""

    index: int
    stamp_s: float
    T_base_moe: np.ndarray
    T_base_cam: np.ndarray
    finger_surface_m: np.ndarray
    caught_strands: HairStrands | None = None


class SimCamera:
    """The wrist D405: frames at the camera rate, rendered lazily on `latest()`."""

    def __init__(
        self,
        config: CameraConfig,
        T_tcp_cam: np.ndarray,
        scene: list[SceneMesh],
        strands: HairStrands | None,
        finger_faces: np.ndarray,
        finger_rest_m: np.ndarray,
        marker_rest_m: np.ndarray,
        seed: int,
    ):
        self.config, self.T_tcp_cam, self.scene, self.strands = config, T_tcp_cam, scene, strands
        self.finger_faces, self.finger_rest_m, self.marker_rest_m = (
            finger_faces,
            finger_rest_m,
            marker_rest_m,
        )
        self.seed = seed
        self.frame: _FrameState | None = None
        self._cached: RgbdFrame | None = None
        self._cached_index = -1
        self._static: StaticScene | None = None
        self._static_near = np.zeros(0, dtype=bool)
        self.K = config.K()

    def capture(self, frame: _FrameState) -> None:
        """Take a frame of the present scene (called by the rig at the camera rate)."""
        self.frame = frame

    def latest(self) -> RgbdFrame | None:
        """The newest frame; its pixels are rendered when first read (the force guard reads
        only its stamp)."""
        if self.frame is None:
            return None
        if self._cached_index != self.frame.index:
            frame = self.frame
            self._cached = _RenderedOnRead(
                lambda: self._render(frame), self.K.copy(), self.T_tcp_cam.copy(), frame.stamp_s
            )
            self._cached_index = frame.index
        return self._cached

    def _render(self, frame: _FrameState) -> tuple[np.ndarray, np.ndarray]:
        """The frame: the fingers, the strands they may push and the locks caught around them
        move; the rest of the scene (subject, table, the other strands) is cast as a static
        scene, rebuilt only when the set of strands near the fingers changes."""
        finger_moe = finger_mesh(
            frame.finger_surface_m, self.finger_faces, self.finger_rest_m, self.marker_rest_m
        )
        finger = finger_moe.transformed(frame.T_base_moe)
        meshes = [finger]
        near = np.zeros(0, dtype=bool)
        if self.strands is not None:
            near = self.strands.near(finger)
            if near.any():
                meshes.append(self.strands.subset(near).draped_over(finger).mesh())
        if self._static is None or not np.array_equal(near, self._static_near):
            static = list(self.scene)
            if self.strands is not None and not near.all():
                static.append(self.strands.subset(~near).mesh())
            self._static, self._static_near = StaticScene(static), near
        if frame.caught_strands is not None:
            caught = frame.caught_strands.draped_over(finger_moe)
            meshes.append(caught.transformed(frame.T_base_moe).mesh())
        rng = np.random.default_rng([self.seed, frame.index])
        return render(self.config, frame.T_base_cam, meshes, rng, static=self._static)


class _RenderedOnRead(RgbdFrame):
    """An RgbdFrame whose colour and depth are rendered when first read (then kept); the
    frame's content is fixed when it is taken, so when it is rendered changes nothing."""

    def __init__(
        self,
        render_fn: Callable[[], tuple[np.ndarray, np.ndarray]],
        K: np.ndarray,
        T_tcp_cam: np.ndarray,
        stamp_s: float,
    ) -> None:
        for name, value in (("K", K), ("T_tcp_cam", T_tcp_cam), ("stamp_s", stamp_s)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "_render_fn", render_fn)
        object.__setattr__(self, "_pixels", None)

    def _rendered(self) -> tuple[np.ndarray, np.ndarray]:
        if self._pixels is None:
            object.__setattr__(self, "_pixels", self._render_fn())
            object.__setattr__(self, "_render_fn", None)
        return self._pixels

    def depth_is_finite(self) -> bool:
        """True without rendering: `render` writes 0 where there is no reading, never NaN or
        inf, so the guard's per-frame check need not render every frame."""
        return True

    @property
    def color(self) -> np.ndarray:
        return self._rendered()[0]

    @property
    def depth_m(self) -> np.ndarray:
        return self._rendered()[1]


class SimRig:
    """The simulated rig (see the module docstring).

    Args:
        config: the simulation.
        limits: safety limits the rig enforces (speed, acceleration, workspace, force ceiling).
        home_T_base_tcp: the TCP pose the arm starts at.
        T_tcp_moe: MOE base in the TCP frame (the mount); identity when None.
        subject: who sits in front of the robot; the default head when None.

    Attributes:
        arm, tendons, camera, clock, limits: the rig interfaces.
        ground_truth: the subject's bald surface, task region and true contacts (evaluation only).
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
    ):
        self.config, self.limits = config, limits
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
        self._model = MoeModel(config.moe)
        self._reach_m = _reach_radius(self._model)
        self._subject_centre, self._subject_radius = _bounding_sphere(subject)
        sensor = WristSensor(config.wrist_sensor, seed=config.seed)
        sensor.zero()  # the controller tares the sensor at start-up; drift builds up after
        self._raw_arm = SimArm(self.clock, kinematics, q0, sensor, limits, config.motion)
        self.arm = SafeArm(self._raw_arm, limits)
        self.tendons = SimTendons(self.clock, config.servos, config.moe.finger.spool_radius_m)
        T_tcp_cam = self.T_tcp_moe @ config.camera.T_moe_cam()
        self.camera = SimCamera(
            config.camera,
            T_tcp_cam,
            _scene_meshes(subject, config.table),
            None
            if subject.strands is None
            else subject.strands.transformed(subject.T_base_subject),
            self._model.surface_faces,
            self._model.rest_surface_m,
            self._model.rest_surface_m[self._model.marker_vertex_ids],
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
        self._raw_arm.sense(force_tcp, torque_tcp, dt_s)
        self.tendons.sense(result.tendon_tension_n)
        if np.any(result.contact_label):
            points = result.surface_m[result.contact_label]
            points_base = poses.apply(T_base_moe, points)
            self.ground_truth.record(self.clock.now(), points_base, T_base_tcp[:3, :3] @ force_tcp)
        self._catch_hair(result)
        if now >= self._next_frame_s - 1e-9:
            self.camera.capture(
                _FrameState(
                    self._frame_index,
                    now,
                    T_base_moe,
                    T_base_tcp @ self.camera.T_tcp_cam,
                    result.surface_m,
                    self._caught_strands,
                )
            )
            self._frame_index += 1
            period = 1.0 / self.config.camera.fps
            self._next_frame_s = max(self._next_frame_s + period, now + 0.5 * period)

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
            self._caught_strands = caught_hair_locks(rng, hair, self.config.moe)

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
            self.tendons.position,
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
        newtons in the arm bench) reached the sensors."""
        start = self._warm_T_base_moe
        rotations = Slerp([0.0, 1.0], Rotation.from_matrix([start[:3, :3], T_base_moe[:3, :3]]))
        for n_steps in CONTINUATION_STEPS:
            warm, result, T_warm = self._warm, None, start
            for fraction in np.arange(1, n_steps + 1) / n_steps:
                T = np.eye(4)
                T[:3, :3] = rotations([fraction]).as_matrix()[0]
                T[:3, 3] = start[:3, 3] + fraction * (T_base_moe[:3, 3] - start[:3, 3])
                result = self._model.solve(
                    self.tendons.position,
                    contact=self._contact_at(T),
                    warm=warm,
                    gravity_m_s2=gravity_moe,
                    object_motion=self._subject_motion(T_warm, T),
                )
                if not result.converged:
                    break
                warm, T_warm = result.state, T
            if result is not None and result.converged:
                return result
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
