"""The simulated UR5e: straight-line and joint-space TCP motions, advanced by the rig."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from moecare_tasks.rigs.clock import SimClock
from moecare_tasks.rigs.interfaces import (
    ArmState,
    MotionRefused,
    SafetyLimits,
    Wrench,
)
from moecare_tasks.rigs.sim.config import MotionConfig
from moecare_tasks.sim.ur5e import UR5e
from moecare_tasks.sim.wrist_sensor import WristSensor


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
        radius = self.motion_config.rotation_radius_m
        if not joint:  # a line follows the joints on from where they are
            motion = _LineMotion(self.kin.fk(q_start), T_goal, speed_mps, accel_mps2, radius)
            return motion, self._check_path(motion, q_start, T_goal)
        # A joint move ends in the configuration the TCP travels least to (the nearest in
        # joint space can flip the shoulder where a turn of the wrist would do).
        levers = self.kin.tcp_levers_m(q_start, radius)
        q_goal = self.kin.ik(T_goal, q_start, weights=levers)
        if q_goal is None:
            raise _out_of_reach(T_goal)
        q_goal = self.kin.unwound(q_goal)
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

    def servo_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """A straight line to the new target that starts at the present line's speed (its
        part along the new direction, at most `speed_mps`), not from rest."""
        before = self._motion
        self._start(T_base_tcp, speed_mps, accel_mps2, joint=False)
        if type(before) is _LineMotion and not before.stopping:
            self._motion.carry(before)

    def _start(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float, joint: bool):
        if speed_mps <= 0 or accel_mps2 <= 0:
            raise MotionRefused("speed_mps and accel_mps2 must be positive")
        T_goal = np.asarray(T_base_tcp, dtype=float)
        self._motion = self._plan(T_goal, speed_mps, accel_mps2, joint, self.q)[0]
        self.fault = None

    def _check_path(
        self, motion: _LineMotion, q_start: np.ndarray, T_goal: np.ndarray
    ) -> np.ndarray:
        """The joints at the end of a line to `T_goal` followed from `q_start` (MotionRefused
        if the goal is out of reach, or the line crosses a singularity or a joint limit)."""
        n = max(2, int(np.ceil(motion.length_m / self.motion_config.path_check_step_m)) + 1)
        poses = motion.poses_at(np.linspace(0.0, motion.length_m, n)[1:])
        q = self.kin.ik_along(poses, q_start)
        jumps = np.abs(np.diff(np.vstack([q_start, q]), axis=0)).max(axis=1)
        refused = ~(jumps <= self.motion_config.max_joint_step_rad)  # NaN: no solution
        if refused.any():
            if self.kin.ik(T_goal, q_start) is None:
                raise _out_of_reach(T_goal)
            where_m = poses[int(np.argmax(refused)), :3, 3]
            raise MotionRefused(
                "the straight line to the target passes through a singularity or a joint "
                f"limit near {np.round(where_m, 3).tolist()} m"
            )
        return q[-1]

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


def _out_of_reach(T_goal: np.ndarray) -> MotionRefused:
    return MotionRefused(
        f"target {np.round(T_goal[:3, 3], 3).tolist()} m is out of the UR5e's reach "
        "(no joint solution within the joint limits)"
    )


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

    def carry(self, before: _LineMotion) -> None:
        """Start at the speed of the line `before` along this one's direction (at most this
        one's speed limit)."""
        old, new = before.p1 - before.p0, self.p1 - self.p0
        lengths = np.linalg.norm(old) * np.linalg.norm(new)
        along = 1.0 if lengths < 1e-12 else max(float(old @ new) / lengths, 0.0)
        self.v_mps = min(before.v_mps * along, self.v_max)

    def stop(self, accel_mps2: float) -> None:
        self.stopping = True
        self.a_max = max(self.a_max, accel_mps2)

    def pose_at(self, s_m: float) -> np.ndarray:
        return self.poses_at(np.array([s_m]))[0]

    def poses_at(self, s_m: np.ndarray) -> np.ndarray:
        """The TCP poses (n, 4, 4) at path lengths `s_m` (n,), m."""
        if self.length_m < 1e-12:
            f = np.ones(len(s_m))
        else:
            f = np.clip(np.asarray(s_m, dtype=float) / self.length_m, 0.0, 1.0)
        T = np.broadcast_to(np.eye(4), (len(f), 4, 4)).copy()
        T[:, :3, :3] = self.slerp(f).as_matrix()
        T[:, :3, 3] = self.p0 + f[:, None] * (self.p1 - self.p0)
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
        poses = kinematics.fk(self.q0 + self.fractions[:, None] * (self.q1 - self.q0))
        self.positions_m = poses[:, :3, 3]
        rotations = Rotation.from_matrix(poses[:, :3, :3])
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
