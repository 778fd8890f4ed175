"""The simulated rig's settings: the arm's motion, the tendon servos, the whole rig."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from moecare_tasks.sim.settings import (
    CameraConfig,
    SleeveConfig,
    VariationConfig,
    WristSensorConfig,
)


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
        seed: seeds sensor noise and camera noise (the subject has its own seed).
        flange_to_tcp_m: TCP position in the flange frame (MOE and camera mount), m.
        seed_joints_rad: joint angles that choose the IK branch of the home pose, rad.
        motion: the arm's line moves.
        servos: the tendon servos.
        contact_margin_m: skip the contact solve while the subject is this much farther than
            the fingers can reach, m.
        solve_period_s: re-solve the fingers at most this often, s (0 = every control step);
            between solves the shape and true wrench hold. Trades fidelity for speed.
        solve_tolerance_n: the fingers' equilibrium at each step is converged when no node's
            force imbalance exceeds this, N (the dataset's, `NewtonParams`). A looser one
            spares Newton iterations but sends the runs down other paths; why the default
            stays is in docs/simulator.md.
        stall_tolerance_n: a step's equilibrium is also accepted where its solve stalls (the
            line search makes next to no progress: the head mesh's distance has kinks) with
            no node's imbalance above this, N; without it a stalled solve is solved again from
            the free shape and then in smaller pose steps (docs/simulator.md). A value below
            solve_tolerance_n counts as that.
        warm_start: where each contact step's solve starts: 'predicted' (the last step's
            shape moved on by its change since the step before, where both were in contact:
            the same equilibrium in fewer Newton iterations) or 'last' (the last step's
            shape, the reference).
        table: render the table plane z = 0 of the base frame.
        sleeve: the gown sleeve handed to the fingers on an arm subject (`sim/sleeve.py`).
        variation: how the simulated MOE differs from the template perception fits (fingers,
            markers, tendon zero, camera mount, colour, light, depth); off by default.
    """

    camera: CameraConfig = field(default_factory=CameraConfig)
    wrist_sensor: WristSensorConfig = field(default_factory=WristSensorConfig)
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
    solve_tolerance_n: float = 1e-4
    stall_tolerance_n: float = 1e-3
    warm_start: Literal["predicted", "last"] = "predicted"
    table: bool = True
    sleeve: SleeveConfig = field(default_factory=SleeveConfig)
    variation: VariationConfig = field(default_factory=VariationConfig)

    def __post_init__(self) -> None:
        if not self.solve_tolerance_n > 0:
            raise ValueError("solve_tolerance_n must be > 0 N")
        if not self.stall_tolerance_n > 0:
            raise ValueError("stall_tolerance_n must be > 0 N")
        if self.warm_start not in ("predicted", "last"):
            raise ValueError(f"warm_start must be 'predicted' or 'last', not {self.warm_start!r}")
