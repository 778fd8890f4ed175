"""The small interfaces through which skills see a rig, simulated or real.

Units are SI. Poses are 4x4 homogeneous arrays named `T_a_b` (maps points from frame b to
frame a). Every reading carries `stamp_s`, the rig clock's time when it was taken, so that the
force guard can reject stale data.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


class RigFault(RuntimeError):
    """The rig cannot go on (protective stop, lost connection, servo error); says what to do."""


class MotionRefused(RuntimeError):
    """A motion command was refused before anything moved (unreachable, outside workspace)."""


@dataclass(frozen=True)
class Wrench:
    """Force (N) and torque (N m) at the TCP, expressed in the base frame."""

    force_n: np.ndarray
    torque_nm: np.ndarray
    stamp_s: float

    @property
    def force_magnitude_n(self) -> float:
        return float(np.linalg.norm(self.force_n))


@dataclass(frozen=True)
class ArmState:
    """A snapshot of the arm: TCP pose, whether a motion is in progress, and faults."""

    T_base_tcp: np.ndarray
    moving: bool
    stamp_s: float
    fault: str | None = None


@dataclass(frozen=True)
class TendonState:
    """Present state of the MOE servos, one entry per servo (two per finger).

    Attributes:
        displacement_m: tendon displacement of each servo's pair (spool radius x angle), m;
            positive pulls the first tendon of the antagonistic pair.
        current_a: present current of each servo, A.
        errors: hardware error descriptions by servo index (empty when healthy).
    """

    displacement_m: np.ndarray
    current_a: np.ndarray
    stamp_s: float
    errors: dict[int, str] = field(default_factory=dict)


@dataclass(frozen=True)
class RgbdFrame:
    """One wrist-camera frame.

    Attributes:
        color: HxWx3 uint8 RGB image.
        depth_m: HxW float32 depth in metres, 0 where there is no reading.
        K: 3x3 pinhole intrinsics (pixels).
        T_tcp_cam: camera pose in the TCP frame (hand-eye calibration).
        stamp_s: when it was taken, rig clock, s.
        T_base_tcp: the arm's TCP pose when it was taken, where the rig knows it (None: not
            known; a reader then takes the arm's pose when it reads the frame).
    """

    color: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    T_tcp_cam: np.ndarray
    stamp_s: float
    T_base_tcp: np.ndarray | None = None

    def depth_is_finite(self) -> bool:
        """Whether every depth reading is finite (no NaN or inf): what the force guard checks."""
        return bool(np.isfinite(self.depth_m).all())

    def prefetch(self) -> None:
        """Say that the pixels will be read soon: a simulated camera that renders in a
        process of its own starts on them; a real frame has them already."""


@runtime_checkable
class Clock(Protocol):
    """The rig's time source, s. Simulated rigs advance it; real rigs read the wall clock."""

    def now(self) -> float: ...


@runtime_checkable
class Arm(Protocol):
    """A robot arm that moves the TCP along straight lines or in joint space, without blocking."""

    def state(self) -> ArmState:
        """The latest arm state (pose, moving, fault)."""
        ...

    def can_reach(
        self,
        T_base_tcp: np.ndarray,
        joint: bool = False,
        via: Sequence[tuple[np.ndarray, bool]] = (),
    ) -> bool:
        """Whether `move_linear` (or, with `joint`, `move_joint`) to this TCP pose would be
        accepted after first taking the `via` legs (pose, joint) from the current pose, for
        planning a way in ahead (kinematics, joint limits, workspace and, where the backend
        can tell, the paths between them)."""
        ...

    def move_joint(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """Start a joint-space move (the UR's moveJ) to a joint solution of `T_base_tcp`
        near the present joints (the simulated arm takes the one its TCP travels least to, not
        a flip of the shoulder where a turn of the wrist would do, and takes any joint it would
        leave within a quarter turn of its limit a turn back, so a session's moves do not wind
        the wrist into its limit; the real arm's moveJ_IK keeps the controller's choice, the
        nearest in joint space); returns at once.
        For transit clear of the subject, where a straight line may cross a singularity; no
        point of the TCP moves faster than `speed_mps`.

        Raises:
            MotionRefused: as `move_linear`.
        """
        ...

    def move_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """Start a straight-line TCP move to `T_base_tcp`; returns at once.

        Raises:
            MotionRefused: the target is unreachable or outside the workspace, or the speed
                or acceleration exceeds the rig's limits.
        """
        ...

    def servo_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """Re-target the straight-line motion under way (or start one) without stopping
        first: the TCP carries its present speed into the line to the new target, for a path
        streamed a little ahead of the TCP every tick (a care stroke); without a new target
        the TCP stops at the last one. Checked and refused as `move_linear`.

        Raises:
            MotionRefused: as `move_linear`.
        """
        ...

    def stop(self) -> None:
        """Stop any motion now (decelerating at the rig's maximum)."""
        ...

    def wrench(self) -> Wrench:
        """The latest TCP wrench from the wrist force/torque sensor."""
        ...

    def zero_wrench(self) -> None:
        """Re-zero the wrist force/torque sensor (call before a press, out of contact)."""
        ...


@runtime_checkable
class Tendons(Protocol):
    """The MOE tendon servos: one antagonistic pair per servo, two servos per finger."""

    def set_goal(self, displacement_m: np.ndarray) -> None:
        """Command tendon displacements (one per servo), m; returns at once."""
        ...

    def state(self) -> TendonState:
        """The latest servo state."""
        ...

    def set_torque(self, enabled: bool) -> None:
        """Enable or disable servo torque."""
        ...


@runtime_checkable
class Camera(Protocol):
    """The wrist RGB-D camera."""

    def latest(self) -> RgbdFrame | None:
        """The newest frame, or None before the first one has arrived."""
        ...


class Rig(Protocol):
    """Everything a skill may touch, plus the control step the runner calls once per tick.

    Attributes:
        arm, tendons, camera, clock: the devices.
        limits: the safety limits this rig enforces itself.
        safety_events: messages of the stops the rig made itself (force ceiling, workspace),
            appended as they happen; the runner logs them.
        helper_cpu_s: CPU time of the rig's own helper processes so far (a simulator's
            solver), s; 0 where it has none. The run's CPU time counts it.
    """

    arm: Arm
    tendons: Tendons
    camera: Camera
    clock: Clock
    limits: SafetyLimits
    safety_events: list[str]
    helper_cpu_s: float

    def step(self, dt_s: float, beside: Callable[[], None] | None = None) -> None:
        """Advance one control period: a simulated rig integrates `dt_s` of simulated time;
        a real rig waits for the next period. Checks the rig's own safety limits and stops the
        arm if they are exceeded. `beside` (work of the runner's) is run during the step: at
        the same time as the simulator's solve where it has a process for that, else before."""
        ...

    def close(self) -> None:
        """Stop motion and release the devices."""
        ...


@runtime_checkable
class SimulatedRig(Rig, Protocol):
    """A rig that also knows the truth it simulates, for evaluation only: the runner scores a
    run against it; skills and perception never read it.

    Attributes:
        ground_truth: the subject's true surface, task region and contacts (base frame).
    """

    ground_truth: Any


HARD_MAXIMA: dict[str, tuple[float, str, str]] = {
    "speed_mps": (0.25, "m/s", "ISO 10218-1's reduced speed for collaborative operation"),
    "accel_mps2": (1.5, "m/s^2", "the skills' largest acceleration"),
    "force_ceiling_n": (
        10.0,
        "N",
        "the paper keeps forces on the head under 3 N; ISO/TS 15066's lowest quasi-static "
        "limit for the regions care touches is 65 N (face)",
    ),
    "sensor_max_age_s": (0.5, "s", "an older reading no longer guards the motion"),
}
"""The largest value each rig limit may be configured to: (maximum, unit, reference)."""
WORKSPACE_HARD_MAX_M = 2.0
"""No workspace corner may lie farther than this from the base on any axis (a UR20 reaches
1.75 m), m."""


@dataclass(frozen=True)
class SafetyLimits:
    """Limits the rig layer enforces itself; trees may tighten, never loosen, them.

    Every limit is positive and at most its hard maximum (`HARD_MAXIMA`,
    `WORKSPACE_HARD_MAX_M`); construction raises ValueError otherwise, so no config, override
    or caller can loosen them past it.

    Attributes:
        speed_mps: largest TCP speed a move may request, m/s.
        accel_mps2: largest TCP acceleration, m/s^2.
        force_ceiling_n: wrench magnitude at which the rig stops the arm on its own, N.
        workspace_min_m, workspace_max_m: corners of the allowed TCP box in the base frame, m.
        sensor_max_age_s: readings older than this are stale, s.
    """

    speed_mps: float = 0.1
    accel_mps2: float = 0.5
    force_ceiling_n: float = 10.0
    workspace_min_m: tuple[float, float, float] = (-0.8, -0.8, 0.0)
    workspace_max_m: tuple[float, float, float] = (0.8, 0.8, 1.0)
    sensor_max_age_s: float = 0.5

    def __post_init__(self) -> None:
        for name, (maximum, unit, reference) in HARD_MAXIMA.items():
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value} {unit}")
            if value > maximum:
                raise ValueError(
                    f"{name} = {value} {unit} is above its hard maximum of {maximum} {unit} "
                    f"({reference})"
                )
        lo, hi = self.workspace_min_m, self.workspace_max_m
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError("workspace_min_m must be below workspace_max_m on every axis")
        if max(abs(v) for v in (*lo, *hi)) > WORKSPACE_HARD_MAX_M:
            raise ValueError(
                f"workspace_max_m/workspace_min_m: the box {list(lo)}..{list(hi)} m reaches "
                f"beyond its hard maximum of {WORKSPACE_HARD_MAX_M} m from the base on an axis"
            )

    def in_workspace(self, position_m: np.ndarray) -> bool:
        lo, hi = np.asarray(self.workspace_min_m), np.asarray(self.workspace_max_m)
        return bool(np.all(position_m >= lo) and np.all(position_m <= hi))


def pose_from(position_m: tuple[float, ...], rpy_rad: tuple[float, ...]) -> np.ndarray:
    """A 4x4 pose from a position (m) and roll-pitch-yaw angles (rad, extrinsic xyz)."""
    T = np.eye(4)
    from scipy.spatial.transform import Rotation  # here: the CLI's light commands load no scipy

    T[:3, :3] = Rotation.from_euler("xyz", rpy_rad).as_matrix()
    T[:3, 3] = position_m
    return T


@dataclass(frozen=True)
class MountConfig:
    """Where MOE sits on the TCP and how long its fingers are.

    Attributes:
        tcp_to_moe_m: position of the MOE base in the TCP frame, m.
        tcp_to_moe_rpy_rad: orientation of the MOE base in the TCP frame, rad.
        finger_length_m: MOE base to fingertips along MOE z, m.
    """

    tcp_to_moe_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tcp_to_moe_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    finger_length_m: float = 0.08

    def __post_init__(self) -> None:
        if not 0.01 <= self.finger_length_m <= 0.3:
            raise ValueError("finger_length_m must be within [0.01, 0.3] m")

    @property
    def T_tcp_moe(self) -> np.ndarray:
        return pose_from(self.tcp_to_moe_m, self.tcp_to_moe_rpy_rad)
