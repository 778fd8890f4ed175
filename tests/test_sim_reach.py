"""The simulated arm's reachability check agrees with what its line moves accept."""

from __future__ import annotations

import numpy as np

from moecare_tasks.config import load_config
from moecare_tasks.rigs.interfaces import MotionRefused
from moecare_tasks.wiring import make_rig
from skills.poses import approach_pose, transit_pose, translated_along_tool_z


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


def _run(rig, legs, speed=0.25):
    """Drive the arm through legs (pose, joint) to the end; the legs it was refused."""
    refused = []
    for pose, joint in legs:
        try:
            (rig.arm.move_joint if joint else rig.arm.move_linear)(pose, speed, 0.5)
        except MotionRefused as exc:
            refused.append(str(exc))
            continue
        for _ in range(2000):
            if not rig.arm.state().moving:
                break
            rig.step(0.02)
        assert np.linalg.norm(rig.arm.state().T_base_tcp[:3, 3] - pose[:3, 3]) < 1e-3
    return refused


def test_transit_at_home_height_gets_between_probes_on_both_sides_and_home():
    config = load_config(None, {"subject.n_hair_strands": "0", "rig.limits.speed_mps": "0.25"})
    rig = make_rig(config)
    home = config.rig.home_T_base_tcp
    height = float(home[2, 3])
    centre = np.asarray(config.subject.pose.position_m) + np.array([0.0, 0.0, 0.02])
    side = np.array([-0.36, 0.92, -0.13]) / np.linalg.norm([-0.36, 0.92, -0.13])
    standoff = approach_pose(centre + 0.09 * side, side, 0.03, np.eye(4), 0.08)
    assert not _run(rig, [(transit_pose(standoff, height), True), (standoff, False)])
    assert not _run(rig, [(transit_pose(rig.arm.state().T_base_tcp, height), False)])
    # From here the straight line home turns through a wrist singularity; the joint move
    # across (move_home's second leg) does not.
    assert not rig.arm.can_reach(home)
    assert rig.arm.can_reach(home, joint=True)
    other = np.array([-0.3, -0.9, 0.2]) / np.linalg.norm([-0.3, -0.9, 0.2])
    far = approach_pose(centre + 0.09 * other, other, 0.03, np.eye(4), 0.08)
    above = transit_pose(far, height)
    # Planned from where the arm is not yet (as select_probe plans a probe's way in) ...
    assert rig.arm.can_reach(far, via=[(home, True), (above, True)])
    assert not rig.arm.can_reach(far)  # the straight line from the side
    # ... and then taken.
    assert not _run(rig, [(home, True), (above, True), (far, False)])
    assert not _run(rig, [(transit_pose(rig.arm.state().T_base_tcp, height), False), (home, True)])


def test_a_press_line_through_a_singularity_is_seen_before_the_probe_is_taken():
    """Behind the head, facing the robot: the way in is fine, the press is not (the bench
    met this: select_probe must not offer it)."""
    config = load_config(None, {"subject.n_hair_strands": "0", "rig.limits.speed_mps": "0.25"})
    rig = make_rig(config)
    home = config.rig.home_T_base_tcp
    normal = np.array([-0.969, -0.171, 0.179])
    standoff = approach_pose(np.array([0.383, -0.020, 0.181]), normal, 0.03, np.eye(4), 0.08)
    above = transit_pose(standoff, float(home[2, 3]))
    pressed = translated_along_tool_z(standoff, 0.06)
    way_in = [(home, True), (above, True), (standoff, False)]
    assert rig.arm.can_reach(standoff, via=way_in[:2])
    assert not rig.arm.can_reach(pressed, via=way_in)
    assert not _run(rig, way_in)
    assert _run(rig, [(pressed, False)])  # refused, as predicted
