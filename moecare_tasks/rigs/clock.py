"""Clocks: simulated time that only advances when the rig steps, and the wall clock."""

from __future__ import annotations

import time


class SimClock:
    """Simulated time, s; advanced by the rig's `step()`."""

    def __init__(self, start_s: float = 0.0):
        self.t_s = start_s

    def now(self) -> float:
        return self.t_s

    def advance(self, dt_s: float) -> None:
        self.t_s += dt_s


class WallClock:
    """Monotonic wall-clock time, s."""

    def now(self) -> float:
        return time.monotonic()
