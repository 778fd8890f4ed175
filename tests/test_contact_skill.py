"""The contact estimate's points are placed where the fingers were when the frame was taken
(the frame's arm pose), not where the arm has moved since; without one, at the arm's pose."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import py_trees
import pytest
from py_trees.common import Status

from moecare_tasks.background import inline_submit
from moecare_tasks.rigs.interfaces import ArmState, RgbdFrame
from perception.service import ContactEstimate
from skills import keys
from skills.perception import EstimateContact


def pose_at(x_m: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x_m, 0.0, 0.3]
    return T


@pytest.mark.parametrize(("frame_pose", "expected_x_m"), [(pose_at(0.40), 0.40), (None, 0.45)])
def test_contacts_are_placed_with_the_pose_the_frame_was_taken_at(frame_pose, expected_x_m):
    py_trees.blackboard.Blackboard.clear()
    estimate = ContactEstimate(np.array([[0.0, 0.0, 0.1]]), force_moe_n=np.array([0.0, 0.0, 1.0]))
    perception = SimpleNamespace(estimate_contact=lambda shape: estimate)
    arm = SimpleNamespace(state=lambda: ArmState(pose_at(0.45), True, 2.0))  # moved on since
    rig = SimpleNamespace(arm=arm, clock=SimpleNamespace(now=lambda: 2.0))
    recorder = SimpleNamespace(event=lambda *a, **k: None)
    context = SimpleNamespace(
        rig=rig, perception=perception, recorder=recorder, submit=inline_submit, T_tcp_moe=np.eye(4)
    )
    pixels = np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2))
    frame = RgbdFrame(*pixels, np.eye(3), np.eye(4), 1.96, frame_pose)
    py_trees.blackboard.Blackboard.set(keys.FRAME, frame)
    py_trees.blackboard.Blackboard.set(keys.SHAPE, object())
    skill = EstimateContact("contact", context)
    skill.initialise()
    assert skill.update() == Status.SUCCESS
    points = py_trees.blackboard.Blackboard.get(keys.CONTACT_POINTS)
    np.testing.assert_allclose(points, [[expected_x_m, 0.0, 0.4]])
    force, stamp = py_trees.blackboard.Blackboard.get(keys.CONTACT_FORCE)
    assert stamp == 1.96 and np.allclose(force, [0.0, 0.0, 1.0])
