"""The rig layer's own safety: speed, acceleration, workspace and force ceiling.

`SafeArm` wraps any backend's arm. It refuses moves that exceed the limits before anything is
sent, and `watch()` (called by the rig every control step) stops the arm when the wrench
exceeds the force ceiling; until the force drops below half the ceiling, only moves that back
away from the contact (along the measured force) are accepted.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from moecare_tasks.rigs.interfaces import Arm, ArmState, MotionRefused, SafetyLimits, Wrench


class SafeArm:
    """An Arm that enforces `limits` in front of another Arm."""

    def __init__(self, arm: Arm, limits: SafetyLimits):
        self.inner = arm
        self.limits = limits
        self.tripped_force_n: np.ndarray | None = None

    def state(self) -> ArmState:
        return self.inner.state()

    def can_reach(
        self,
        T_base_tcp: np.ndarray,
        joint: bool = False,
        via: Sequence[tuple[np.ndarray, bool]] = (),
    ) -> bool:
        """The inner arm's answer, and every leg's end inside the workspace box (as each move
        is refused otherwise; a straight line between two points in the box stays in it)."""
        ends = [pose for pose, _ in via] + [T_base_tcp]
        inside = all(self.limits.in_workspace(np.asarray(T)[:3, 3]) for T in ends)
        return inside and self.inner.can_reach(T_base_tcp, joint, via)

    def _check(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        """Refuse a move beyond the limits (MotionRefused)."""
        limits = self.limits
        if speed_mps > limits.speed_mps or speed_mps <= 0:
            raise MotionRefused(f"speed {speed_mps} m/s outside (0, {limits.speed_mps}] m/s")
        if accel_mps2 > limits.accel_mps2 or accel_mps2 <= 0:
            raise MotionRefused(f"acceleration {accel_mps2} m/s^2 outside (0, {limits.accel_mps2}]")
        target = T_base_tcp[:3, 3]
        if not limits.in_workspace(target):
            raise MotionRefused(
                f"target {np.round(target, 3).tolist()} m is outside the workspace box "
                f"{list(limits.workspace_min_m)}..{list(limits.workspace_max_m)} m"
            )
        if self.tripped_force_n is not None:
            step = target - self.state().T_base_tcp[:3, 3]
            if step @ self.tripped_force_n <= 0:
                raise MotionRefused(
                    "force ceiling tripped: only moves that back away from the contact are allowed"
                )

    def move_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        self._check(T_base_tcp, speed_mps, accel_mps2)
        self.inner.move_linear(T_base_tcp, speed_mps, accel_mps2)

    def move_joint(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        self._check(T_base_tcp, speed_mps, accel_mps2)
        self.inner.move_joint(T_base_tcp, speed_mps, accel_mps2)

    def servo_linear(self, T_base_tcp: np.ndarray, speed_mps: float, accel_mps2: float) -> None:
        self._check(T_base_tcp, speed_mps, accel_mps2)
        self.inner.servo_linear(T_base_tcp, speed_mps, accel_mps2)

    def stop(self) -> None:
        self.inner.stop()

    def wrench(self) -> Wrench:
        return self.inner.wrench()

    def zero_wrench(self) -> None:
        self.inner.zero_wrench()

    def watch(self) -> str | None:
        """Check the force ceiling; stop the arm if exceeded. Returns a message when tripped."""
        wrench = self.inner.wrench()
        magnitude = wrench.force_magnitude_n
        if magnitude > self.limits.force_ceiling_n:
            first = self.tripped_force_n is None
            self.tripped_force_n = wrench.force_n / magnitude
            self.inner.stop()
            if first:
                return (
                    f"force {magnitude:.2f} N above the rig ceiling {self.limits.force_ceiling_n} N"
                )
        elif self.tripped_force_n is not None and magnitude < 0.5 * self.limits.force_ceiling_n:
            self.tripped_force_n = None
        return None
