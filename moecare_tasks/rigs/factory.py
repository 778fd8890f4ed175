"""Build the rig and the perception service that a config names."""

from __future__ import annotations

from moecare_tasks.config import AppConfig
from moecare_tasks.mock_perception import MockPerception
from moecare_tasks.rigs.interfaces import Rig
from moecare_tasks.rigs.mock import MockRig
from perception.service import PerceptionService

MOCK_SUBJECT_RADIUS_M = 0.09
"""Sphere the mock perception assumes around the configured subject position, m."""


def make_rig(config: AppConfig) -> Rig:
    """The rig backend named by `config.rig.backend`."""
    rig = config.rig
    if rig.backend == "mock":
        return MockRig(rig.mock, rig.mount, rig.limits, rig.home_T_base_tcp)
    if rig.backend == "sim":
        from moecare_tasks.rigs.sim import SimRig

        return SimRig(
            config.sim, rig.limits, rig.home_T_base_tcp, rig.mount.T_tcp_moe, config.subject
        )
    from moecare_tasks.rigs.real import RealRig

    return RealRig.connect(rig.real, rig.limits)


def make_perception(config: AppConfig, rig: Rig) -> PerceptionService:
    """The perception service named by `config.perception.backend`."""
    if config.perception.backend == "mock":
        mock = config.rig.mock
        return MockPerception(
            mock.subject_center_m, mock.subject_radius_m, config.rig.mount.finger_length_m
        )
    raise NotImplementedError(
        f"perception backend '{config.perception.backend}' is not available yet"
    )
