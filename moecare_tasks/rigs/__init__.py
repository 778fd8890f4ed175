"""Rig interfaces and their backends (mock, sim, ur_rtde, dynamixel, realsense, replay)."""

from moecare_tasks.rigs.interfaces import (
    Arm,
    ArmState,
    Camera,
    Clock,
    MotionRefused,
    RgbdFrame,
    Rig,
    RigFault,
    SafetyLimits,
    Tendons,
    TendonState,
    Wrench,
)

__all__ = [
    "Arm",
    "ArmState",
    "Camera",
    "Clock",
    "MotionRefused",
    "RgbdFrame",
    "Rig",
    "RigFault",
    "SafetyLimits",
    "TendonState",
    "Tendons",
    "Wrench",
]
