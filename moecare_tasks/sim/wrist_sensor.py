"""Wrist force/torque sensor model: bias, drift, white noise and resolution, with zeroing.

A reading is `true + (bias + drift - zero_offset) + noise`, quantised to the resolution. The
bias is drawn once per sensor (magnitude about the published accuracy), the drift is a random
walk, the noise is white; `zero()` stores the present bias + drift as the offset, so a reading
right after zeroing is unbiased and then drifts away again.
"""

from __future__ import annotations

import numpy as np

from moecare_tasks.sim.settings import WristSensorConfig


class WristSensor:
    """A seeded wrist F/T sensor; `advance(dt)` evolves the drift, `read()` gives a reading."""

    def __init__(self, config: WristSensorConfig, seed: int = 0):
        self.config = config.resolved()
        self._rng = np.random.default_rng(seed)
        c = self.config
        self._bias = np.concatenate(
            [
                self._rng.normal(0.0, c.force_bias_std_n, 3),
                self._rng.normal(0.0, c.torque_bias_std_nm, 3),
            ]
        )
        self._drift = np.zeros(6)
        self._offset = np.zeros(6)
        self._noise_std = np.array([c.force_noise_std_n] * 3 + [c.torque_noise_std_nm] * 3)
        self._drift_rate = np.array(
            [c.force_drift_n_per_sqrt_s] * 3 + [c.torque_drift_nm_per_sqrt_s] * 3
        )
        self._resolution = np.array([c.force_resolution_n] * 3 + [c.torque_resolution_nm] * 3)

    def advance(self, dt_s: float) -> None:
        """Let `dt_s` seconds of drift accumulate."""
        self._drift += self._rng.normal(0.0, 1.0, 6) * self._drift_rate * np.sqrt(max(dt_s, 0.0))

    def offset(self) -> np.ndarray:
        """The offset the last zeroing removes (force N (3), torque N m (3))."""
        return self._offset.copy()

    def zero(self) -> None:
        """Re-zero: remove the present bias and drift from later readings."""
        self._offset = self._bias + self._drift

    def read(self, force_n: np.ndarray, torque_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A reading (force N (3,), torque N m (3,)) of the true wrench, in the same frame."""
        true = np.concatenate([np.asarray(force_n, float), np.asarray(torque_nm, float)])
        value = true + self._bias + self._drift - self._offset
        value = value + self._rng.normal(0.0, 1.0, 6) * self._noise_std
        step = self._resolution
        value = np.where(step > 0, np.round(value / np.where(step > 0, step, 1.0)) * step, value)
        return value[:3], value[3:]
