"""The simulated arm's reachability check agrees with what its line moves accept."""

from __future__ import annotations

import numpy as np

from moecare_tasks.config import load_config
from moecare_tasks.rigs.factory import make_rig
from moecare_tasks.rigs.interfaces import MotionRefused
from skills.poses import approach_pose


def test_can_reach_predicts_move_linear_on_probes_around_the_head():
    config = load_config(None, {"subject.n_hair_strands": "0"})
    rig = make_rig(config)
    centre = np.asarray(config.subject.pose.position_m) + np.array([0.0, 0.0, 0.02])
    rng = np.random.default_rng(3)
    agreed, refused = 0, 0
    for _ in range(40):
        normal = rng.normal(size=3)
        normal[2] = abs(normal[2]) - 0.3
        normal /= np.linalg.norm(normal)
        pose = approach_pose(centre + 0.1 * normal, normal, 0.03, np.eye(4), 0.08)
        predicted = rig.arm.can_reach(pose)
        try:
            rig.arm.move_linear(pose, 0.05, 0.25)
            accepted = True
            rig.arm.stop()
            rig._raw_arm.halt()
        except MotionRefused:
            accepted = False
        agreed += predicted == accepted
        refused += not accepted
    assert agreed == 40
    assert 0 < refused < 40, "the sample should hold both reachable and refused probes"
