"""The force guard's two sources: the wrist sensor against `force_limit_n`, the deformation
estimate against its own `deformation_limit_n` (the same limit unless told)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import py_trees
import pytest
from py_trees.common import Status

from skills import keys
from skills.force import CheckForce


@pytest.fixture
def guard():
    def make(wrist_n: float, deformation_n: float, **params) -> tuple[CheckForce, list]:
        py_trees.blackboard.Blackboard.clear()
        stops: list[float] = []
        wrench = SimpleNamespace(
            force_n=np.array([0.0, 0.0, wrist_n]), stamp_s=10.0, force_magnitude_n=wrist_n
        )
        arm = SimpleNamespace(wrench=lambda: wrench, stop=lambda: stops.append(10.0))
        rig = SimpleNamespace(arm=arm, clock=SimpleNamespace(now=lambda: 10.0))
        recorder = SimpleNamespace(event=lambda *a, **k: None)
        context = SimpleNamespace(rig=rig, recorder=recorder)
        py_trees.blackboard.Blackboard.set(
            keys.CONTACT_FORCE, (np.array([deformation_n, 0.0, 0.0]), 9.95)
        )
        return CheckForce("guard", context, require_camera=False, **params), stops

    return make


def test_without_its_own_limit_the_estimate_trips_at_the_wrist_sensors(guard):
    check, stops = guard(0.5, 3.2, force_limit_n=3.0)
    assert check.update() == Status.FAILURE and stops
    assert "3.20 N (finger deformation) above the limit 3.0 N" in check.feedback_message


def test_the_estimate_within_its_own_limit_does_not_trip_and_beyond_it_does(guard):
    check, stops = guard(0.5, 3.2, force_limit_n=3.0, deformation_limit_n=6.0)
    assert check.update() == Status.RUNNING and not stops
    check, stops = guard(0.5, 6.5, force_limit_n=3.0, deformation_limit_n=6.0)
    assert check.update() == Status.FAILURE and stops
    assert "(finger deformation) above the limit 6.0 N" in check.feedback_message


def test_the_wrist_sensor_trips_at_its_limit_whatever_the_estimate_reads(guard):
    check, stops = guard(3.3, 5.0, force_limit_n=3.0, deformation_limit_n=6.0)
    assert check.update() == Status.FAILURE and stops
    assert "3.30 N (wrist sensor) above the limit 3.0 N" in check.feedback_message
