"""Wire the application: the rig and the perception service that a config names.

This sits above both the rigs and perception (they never import the application).
"""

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
        from moecare_tasks.rigs.sim.rig import SimRig

        pipelined = config.run.background == "pipelined"
        return SimRig(
            config.sim,
            rig.limits,
            rig.home_T_base_tcp,
            rig.mount.T_tcp_moe,
            config.subject,
            config.moe,
            solver_process=pipelined,
            render_process=pipelined and config.run.pipeline_latency_steps > 1,
        )
    from moecare_tasks.rigs.real import RealRig

    return RealRig.connect(rig.real, rig.limits)


def make_perception(config: AppConfig, rig: Rig) -> PerceptionService:
    """The perception service named by `config.perception.backend`."""
    if config.perception.backend == "mock":
        if config.rig.backend == "mock":
            center, radius = config.rig.mock.subject_center_m, config.rig.mock.subject_radius_m
        else:
            center, radius = config.subject.pose.position_m, MOCK_SUBJECT_RADIUS_M
        return MockPerception(center, radius, config.rig.mount.finger_length_m)
    from moecare_tasks.perception_setup import make_moecare_perception

    return make_moecare_perception(config)
