"""The simulated tendon servos: position goals tracked at the servo speed, with their load."""

from __future__ import annotations

import math

import numpy as np

from moecare_tasks.rigs.clock import SimClock
from moecare_tasks.rigs.interfaces import (
    TendonState,
)
from moecare_tasks.rigs.sim.config import ServoConfig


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
