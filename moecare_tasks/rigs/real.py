"""The real rig: the UR arm (behind SafeArm), the MOE servos and the wrist camera on the wall clock.

`step(dt_s)` waits for the next control period, then kicks the UR watchdog, runs one servo bus
step, checks the force ceiling (`SafeArm.watch`) and the devices' faults. A fault stops the arm
and raises RigFault once with what the operator must do; later steps go on (so that the runner
can still retract the arm after, say, a servo fault), and an arm fault refuses every move.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from moecare_tasks.rigs.dynamixel_tendons import DynamixelConfig, DynamixelTendons
from moecare_tasks.rigs.interfaces import Camera, Clock, RigFault, SafetyLimits
from moecare_tasks.rigs.realsense_camera import RealsenseCamera, RealsenseConfig
from moecare_tasks.rigs.replay_camera import ReplayCamera
from moecare_tasks.rigs.safety import SafeArm
from moecare_tasks.rigs.ur_arm import UrArm, UrConfig


class RunClock:
    """Monotonic wall-clock seconds since the rig was opened (run time limits count from 0)."""

    def __init__(self) -> None:
        self._t0_s = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0_s


@dataclass(frozen=True)
class RealRigConfig:
    """The real rig's devices (the safety limits and home pose stay in the rig config).

    Attributes:
        arm: the UR controller and its tool (TCP offset, payload, watchdog).
        tendons: the MOE servo bus.
        camera: the wrist D405 and its hand-eye transform.
        camera_backend: 'realsense' (the D405) or 'replay' (a recorded folder, for dry runs
            of perception with the real arm).
        replay_folder: the recording the 'replay' camera plays (looped).
    """

    arm: UrConfig = field(default_factory=UrConfig)
    tendons: DynamixelConfig = field(default_factory=DynamixelConfig)
    camera: RealsenseConfig = field(default_factory=RealsenseConfig)
    camera_backend: Literal["realsense", "replay"] = "realsense"
    replay_folder: str = ""

    def __post_init__(self) -> None:
        if self.camera_backend == "replay" and not self.replay_folder:
            raise ValueError("camera_backend 'replay' needs replay_folder (a recorded session)")


class RealRig:
    """The real rig from connected devices (see `RealRig.connect` to open them from a config).

    Args:
        arm: the UR arm (wrapped here in a SafeArm with `limits`).
        tendons: the MOE servos.
        camera: the wrist camera.
        limits: the rig's own safety limits.
        clock: the clock the devices stamp their readings with (default: a new RunClock).
    """

    def __init__(
        self,
        arm: UrArm,
        tendons: DynamixelTendons,
        camera: Camera,
        limits: SafetyLimits,
        clock: Clock | None = None,
    ):
        self.raw_arm = arm
        self.arm = SafeArm(arm, limits)
        self.tendons, self.camera, self.limits = tendons, camera, limits
        self.clock = clock or RunClock()
        self.safety_events: list[str] = []
        self.helper_cpu_s = 0.0  # the devices' drivers run in this process
        self.overruns = 0
        """Control periods that started late by more than a whole period."""
        self._next_s: float | None = None
        self._reported: set[str] = set()

    @classmethod
    def connect(cls, config: RealRigConfig, limits: SafetyLimits) -> RealRig:
        """Open the servos, the camera, then the arm (nothing moves); close them on failure."""
        clock = RunClock()
        opened: list = []
        try:
            tendons = DynamixelTendons(config.tendons, clock)
            opened.append(tendons)
            if config.camera_backend == "replay":
                camera: Camera = ReplayCamera(config.replay_folder, clock, loop=True)
            else:
                camera = RealsenseCamera(config.camera, clock)
                opened.append(camera)
            arm = UrArm.connect(config.arm, clock)
        except BaseException:
            for device in reversed(opened):
                device.close()
            raise
        return cls(arm, tendons, camera, limits, clock)

    def step(self, dt_s: float, beside: Callable[[], None] | None = None) -> None:
        """Run `beside`, wait for the next control period of `dt_s`, then run the devices'
        step and checks.

        Raises:
            RigFault: a device fault, the first time it is seen (the arm has been stopped).
        """
        if dt_s <= 0:
            raise ValueError("dt_s must be positive")
        if beside is not None:
            beside()
        self._wait(dt_s)
        self.raw_arm.kick()
        self.tendons.step()
        message = self.arm.watch()
        if message:
            self.safety_events.append(message)
        faults = []
        if arm_fault := self.raw_arm.check():
            faults.append(f"UR arm: {arm_fault}")
        if self.tendons.fault:
            faults.append(f"MOE servos: {self.tendons.fault}")
        errors = self.tendons.state().errors
        faults += [f"MOE servos: {errors[i]}" for i in sorted(errors)]
        new = [fault for fault in faults if fault not in self._reported]
        if new:
            self.raw_arm.stop()
            self._reported.update(new)
            raise RigFault("; ".join(new))

    def close(self) -> None:
        """Stop the arm and release every device."""
        try:
            self.raw_arm.close()
        finally:
            self.tendons.close()
            close_camera = getattr(self.camera, "close", None)
            if close_camera:
                close_camera()

    def _wait(self, dt_s: float) -> None:
        now = time.monotonic()
        if self._next_s is None or now > self._next_s + dt_s:
            if self._next_s is not None:
                self.overruns += 1
            self._next_s = now
        self._next_s += dt_s
        delay = self._next_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
