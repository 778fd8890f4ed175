"""The mock rig: scripted and deterministic, for tests and `--rig mock` dry runs.

The arm moves the TCP kinematically along straight lines at the commanded speed; the subject
is a rigid sphere that pushes the fingertip back with a linear stiffness; the camera gives
blank frames. Faults are scripted in MockRigConfig (a force spike, a sensor going stale).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from moecare_tasks.rigs.clock import SimClock
from moecare_tasks.rigs.interfaces import (
    ArmState,
    MountConfig,
    RgbdFrame,
    SafetyLimits,
    TendonState,
    Wrench,
)
from moecare_tasks.rigs.safety import SafeArm

SLEEVE_GRASP_M = 0.0007
"""The mock's fingers hold a sleeve while each x-pair is bent in at least this far, m."""
REACH_M = 0.85
"""Largest distance from the base origin the mock arm reaches (about a UR5e's), m."""


@dataclass(frozen=True)
class MockRigConfig:
    """The scripted, deterministic mock rig: a rigid sphere subject and scripted faults.

    Attributes:
        subject_center_m, subject_radius_m: the sphere the fingertips touch (base frame), m.
        contact_stiffness_n_per_m: wrench per metre of fingertip penetration, N/m.
        force_spike_n: extra force added between force_spike_start_s and force_spike_end_s.
        sleeve_weight_n: weight on the fingertip (downwards) while the fingers are closed on a
            sleeve (each x-pair bent in by SLEEVE_GRASP_M), N; 0: no sleeve is handed over.
        sleeve_lost_s: the sleeve slips out of the fingers at this rig time, s (negative:
            never).
        sleeve_drag_n: while the arm moves holding the sleeve, it drags back against the
            motion by this (the fabric sliding over the arm), N.
        sleeve_on_arm: False: the hand missed the opening, so the held sleeve drags on
            nothing.
        wrench_stale_after_s, camera_stale_after_s: the sensor stops updating after this rig
            time, s (negative: never).
        tendon_time_constant_s: first-order servo response, s.
    """

    subject_center_m: tuple[float, float, float] = (0.5, 0.0, 0.2)
    subject_radius_m: float = 0.09
    contact_stiffness_n_per_m: float = 200.0
    force_spike_n: float = 0.0
    force_spike_start_s: float = -1.0
    force_spike_end_s: float = -1.0
    sleeve_weight_n: float = 0.5
    sleeve_lost_s: float = -1.0
    sleeve_drag_n: float = 0.15
    sleeve_on_arm: bool = True
    wrench_stale_after_s: float = -1.0
    camera_stale_after_s: float = -1.0
    tendon_time_constant_s: float = 0.05

    def __post_init__(self) -> None:
        if self.subject_radius_m <= 0:
            raise ValueError("subject_radius_m must be positive")
        if self.contact_stiffness_n_per_m <= 0:
            raise ValueError("contact_stiffness_n_per_m must be positive")


class MockArm:
    """A kinematic arm touching a sphere."""

    def __init__(
        self, clock: SimClock, config: MockRigConfig, mount: MountConfig, T_base_tcp: np.ndarray
    ):
        self.clock, self.config, self.mount = clock, config, mount
        self.tip_tcp = mount.T_tcp_moe @ np.array([0.0, 0.0, mount.finger_length_m, 1.0])
        self.T = T_base_tcp.copy()
        self.motion: tuple[np.ndarray, np.ndarray, Slerp, float, float] | None = None
        self.travelled_m = 0.0
        self.bias_n = np.zeros(3)
        self.commands: list[tuple[str, float]] = []
        self.tendons: MockTendons | None = None

    def state(self) -> ArmState:
        return ArmState(self.T.copy(), self.motion is not None, self.clock.now())

    def can_reach(
        self,
        T_base_tcp: np.ndarray,
        joint: bool = False,
        via: Sequence[tuple[np.ndarray, bool]] = (),
    ) -> bool:
        return bool(np.linalg.norm(T_base_tcp[:3, 3]) <= REACH_M)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """The mock has no joints: a joint move follows the straight line."""
        self.move_linear(T_base_tcp, speed_mps, accel_mps2)
        self.commands[-1] = ("move_joint", self.commands[-1][1])

    def move_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        self.commands.append(("move_linear", self.clock.now()))
        start, goal = self.T[:3, 3].copy(), T_base_tcp[:3, 3].copy()
        rotations = Rotation.from_matrix([self.T[:3, :3], T_base_tcp[:3, :3]])
        length = float(np.linalg.norm(goal - start))
        self.motion = (start, goal, Slerp([0.0, 1.0], rotations), length, speed_mps)
        self.travelled_m = 0.0
        if length < 1e-9:
            self.advance(0.0)

    def servo_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """The mock moves at constant speed: a re-target is a new straight line."""
        self.move_linear(T_base_tcp, speed_mps, accel_mps2)
        self.commands[-1] = ("servo_linear", self.commands[-1][1])

    def stop(self) -> None:
        self.commands.append(("stop", self.clock.now()))
        self.motion = None

    def advance(self, dt_s: float) -> None:
        """Move along the current straight line for `dt_s`."""
        if self.motion is None:
            return
        start, goal, slerp, length, speed = self.motion
        self.travelled_m = min(length, self.travelled_m + speed * dt_s)
        fraction = 1.0 if length < 1e-9 else self.travelled_m / length
        self.T[:3, 3] = start + fraction * (goal - start)
        self.T[:3, :3] = slerp([fraction]).as_matrix()[0]
        if fraction >= 1.0:
            self.motion = None

    def fingertip_m(self) -> np.ndarray:
        return (self.T @ self.tip_tcp)[:3]

    def contact_force_n(self) -> np.ndarray:
        """The true force on the fingertip from the sphere and any scripted spike, N."""
        cfg = self.config
        offset = self.fingertip_m() - np.asarray(cfg.subject_center_m)
        distance = float(np.linalg.norm(offset))
        force = np.zeros(3)
        if distance < cfg.subject_radius_m:
            force = (
                cfg.contact_stiffness_n_per_m
                * (cfg.subject_radius_m - distance)
                * offset
                / distance
            )
        now = self.clock.now()
        if cfg.force_spike_start_s <= now < cfg.force_spike_end_s:
            force = force - cfg.force_spike_n * self.T[:3, 2]
        if self.tendons is not None and (cfg.sleeve_lost_s < 0 or now < cfg.sleeve_lost_s):
            u = self.tendons.position
            if 0.5 * (u[0] - u[2]) >= SLEEVE_GRASP_M and cfg.sleeve_weight_n > 0:
                force = force - np.array([0.0, 0.0, cfg.sleeve_weight_n])
                if self.motion is not None and cfg.sleeve_on_arm:
                    start, goal = self.motion[0], self.motion[1]
                    along = (goal - start) / max(float(np.linalg.norm(goal - start)), 1e-9)
                    force = force - cfg.sleeve_drag_n * along
        return force

    def wrench(self) -> Wrench:
        stale_after = self.config.wrench_stale_after_s
        now = self.clock.now()
        stamp = min(now, stale_after) if stale_after >= 0 else now
        return Wrench(self.contact_force_n() - self.bias_n, np.zeros(3), stamp)

    def zero_wrench(self) -> None:
        self.bias_n = self.contact_force_n()


class MockTendons:
    """Servos that follow their goal with a first-order lag."""

    def __init__(self, clock: SimClock, time_constant_s: float):
        self.clock, self.tau = clock, time_constant_s
        self.goal = np.zeros(4)
        self.position = np.zeros(4)
        self.torque = True

    def set_goal(self, displacement_m: np.ndarray) -> None:
        self.goal = np.asarray(displacement_m, float).copy()

    def state(self) -> TendonState:
        return TendonState(self.position.copy(), np.zeros(4), self.clock.now())

    def set_torque(self, enabled: bool) -> None:
        self.torque = enabled

    def advance(self, dt_s: float) -> None:
        if self.torque:
            self.position += (self.goal - self.position) * (1.0 - np.exp(-dt_s / self.tau))


class MockCamera:
    """Blank 64x48 frames stamped with the rig clock (or frozen once stale)."""

    def __init__(self, clock: SimClock, stale_after_s: float):
        self.clock, self.stale_after_s = clock, stale_after_s
        self.K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])

    def latest(self) -> RgbdFrame:
        now = self.clock.now()
        stamp = min(now, self.stale_after_s) if self.stale_after_s >= 0 else now
        return RgbdFrame(
            np.zeros((48, 64, 3), np.uint8),
            np.zeros((48, 64), np.float32),
            self.K,
            np.eye(4),
            stamp,
        )


class MockRig:
    """The mock rig: arm (behind SafeArm), tendons, camera and a simulated clock."""

    def __init__(
        self,
        config: MockRigConfig,
        mount: MountConfig,
        limits: SafetyLimits,
        home_T_base_tcp: np.ndarray,
    ):
        self.clock = SimClock()
        self.raw_arm = MockArm(self.clock, config, mount, home_T_base_tcp)
        self.arm = SafeArm(self.raw_arm, limits)
        self.tendons = MockTendons(self.clock, config.tendon_time_constant_s)
        self.raw_arm.tendons = self.tendons
        self.camera = MockCamera(self.clock, config.camera_stale_after_s)
        self.limits = limits
        self.safety_events: list[str] = []
        self.helper_cpu_s = 0.0  # no helper processes

    def step(self, dt_s: float, beside: Callable[[], None] | None = None) -> None:
        if beside is not None:
            beside()
        self.clock.advance(dt_s)
        self.raw_arm.advance(dt_s)
        self.tendons.advance(dt_s)
        message = self.arm.watch()
        if message:
            self.safety_events.append(message)

    def close(self) -> None:
        self.raw_arm.stop()
