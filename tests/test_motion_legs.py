"""A motion skill's legs: split where the fingers come near the surface estimate, and the
probe's hop straight across where the way is clear."""

from __future__ import annotations

import numpy as np
import pytest

from moecare_tasks.testing import TreeSession
from skills.poses import finger_axis_points, interpolated_poses
from skills.ways import (
    Leg,
    across_clearance_m,
    can_take,
    duration_s,
    hop_legs,
    least_clearance_m,
    slowed_near_surface,
)


def at(z_m: float, x_m: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x_m, 0.0, z_m]
    return T


def above_floor(points: np.ndarray) -> np.ndarray:
    """Clearance to the plane z = 0, m."""
    return points[:, 2]


def tcp_only(T: np.ndarray) -> np.ndarray:
    return T[None, :3, 3]


def test_a_descent_is_split_where_it_comes_near_and_the_rest_keeps_its_speed():
    legs = slowed_near_surface(at(0.3), [Leg(at(0.05))], above_floor, tcp_only, 0.1, 0.01)
    assert [leg.speed_mps for leg in legs] == [None, 0.01]
    # The fast stretch ends at the last sample still clear of the near zone.
    assert 0.1 <= legs[0].pose[2, 3] < 0.1 + 0.005 + 1e-9
    np.testing.assert_array_equal(legs[-1].pose, at(0.05))


def test_a_rise_out_of_the_near_zone_is_slow_first_then_fast():
    legs = slowed_near_surface(
        at(0.02), [Leg(at(0.3), speed_mps=0.2)], above_floor, tcp_only, 0.1, 0.01
    )
    assert [leg.speed_mps for leg in legs] == [0.01, 0.2]
    assert 0.1 - 0.005 - 1e-9 < legs[0].pose[2, 3] <= 0.1 + 0.005


def test_a_pass_over_a_bump_is_slow_only_over_the_bump():
    def bump(points: np.ndarray) -> np.ndarray:
        return points[:, 2] - 0.15 * np.exp(-((points[:, 0] / 0.05) ** 2))

    legs = slowed_near_surface(at(0.2, -0.3), [Leg(at(0.2, 0.3))], bump, tcp_only, 0.1, 0.01)
    assert [leg.speed_mps for leg in legs] == [None, 0.01, None]
    xs = [leg.pose[0, 3] for leg in legs]
    assert xs[0] < 0 < xs[1] < xs[2] == pytest.approx(0.3)
    # Within the slow stretch's ends, and nowhere else, the clearance falls below 0.1 m.
    line = interpolated_poses(at(0.2, -0.3), at(0.2, 0.3), np.linspace(0, 1, 601))[:, :3, 3]
    near = line[bump(line) < 0.1]
    assert xs[0] <= near[:, 0].min() and near[:, 0].max() <= xs[1]


def test_joint_legs_and_clear_lines_are_left_alone():
    legs = [Leg(at(0.3, 0.2), joint=True), Leg(at(0.35, 0.1))]
    out = slowed_near_surface(at(0.3), legs, above_floor, tcp_only, 0.1, 0.01)
    assert out == legs


def test_interpolated_poses_keep_both_ends_and_turn_evenly():
    start, goal = np.eye(4), np.eye(4)
    goal[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # 90 deg about z
    goal[:3, 3] = [0.1, 0.2, 0.3]
    poses = interpolated_poses(start, goal, np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(poses[0], start, atol=1e-12)
    np.testing.assert_allclose(poses[2], goal, atol=1e-12)
    half = np.degrees(np.arctan2(poses[1][1, 0], poses[1][0, 0]))
    assert half == pytest.approx(45.0)
    np.testing.assert_allclose(poses[1][:3, 3], [0.05, 0.1, 0.15])


def test_a_hop_comes_in_along_the_approach_and_backs_off_only_in_its_second_way():
    here, standoff = at(0.3, -0.1), at(0.2, 0.1)  # both pointing down (tool z = base z)
    direct, backed_off = hop_legs(here, standoff, 0.05)
    np.testing.assert_allclose([leg.pose[2, 3] for leg in direct], [0.15, 0.2])
    np.testing.assert_allclose([leg.pose[2, 3] for leg in backed_off], [0.25, 0.15, 0.2])
    assert duration_s(here, direct, 0.1, 0.5) < duration_s(here, backed_off, 0.1, 0.5)
    assert hop_legs(here, standoff, 0.0) == [[Leg(standoff)]]


def test_the_least_clearance_sees_a_straight_line_through_the_subject():
    def ball(points: np.ndarray) -> np.ndarray:
        return np.linalg.norm(points, axis=1) - 0.1

    over = [Leg(at(0.2, 0.3))]
    through = [Leg(at(0.0, 0.3))]
    assert least_clearance_m(at(0.2, -0.3), over, ball, tcp_only) == pytest.approx(0.1, abs=1e-3)
    assert least_clearance_m(at(0.0, -0.3), through, ball, tcp_only) < -0.09


def test_probes_hop_where_the_way_is_clear_and_never_through_the_subject(tmp_path):
    session = TreeSession(
        "map_scalp", tmp_path / "run", overrides={"n_probes": 2, "min_contacts": 1}
    )
    assert session.run() == "success"
    run = np.load(tmp_path / "run" / "trajectory.npz")
    centre, radius = np.array([0.5, 0.0, 0.2]), 0.09  # configs/mock.yaml's subject
    moving = np.isin(run["phase"], ["travel", "approach"])
    tips = run["T_base_tcp"][moving][:, :3, 3] + 0.08 * run["T_base_tcp"][moving][:, :3, 2]
    assert (np.linalg.norm(tips - centre, axis=1) - radius).min() > 0.02
    # The first probe, on top, comes straight from home down its approach: no transit.
    first = np.flatnonzero(run["phase"] == "press")[0]
    path = np.diff(run["T_base_tcp"][:first, :3, 3], axis=0)
    straight = run["T_base_tcp"][first, :3, 3] - run["T_base_tcp"][0, :3, 3]
    assert np.linalg.norm(path, axis=1).sum() < np.linalg.norm(straight) + 0.11


def test_the_clearance_across_leaves_out_rises_back_offs_and_approaches():
    def floor(points: np.ndarray) -> np.ndarray:
        return points[:, 2] - 0.1

    down = at(0.11)  # the TCP alone stands for the fingers, 1 cm above the floor
    rise = [Leg(at(0.4)), Leg(at(0.4, 0.3)), Leg(at(0.11, 0.3))]
    assert across_clearance_m(down, rise, floor, tcp_only) == pytest.approx(0.3)
    skim = [Leg(at(0.11, 0.3))]
    assert across_clearance_m(down, skim, floor, tcp_only) == pytest.approx(0.01)
    assert across_clearance_m(down, [Leg(at(0.3))], floor, tcp_only) == np.inf


def test_a_way_with_a_leg_outside_the_workspace_is_not_taken():
    from types import SimpleNamespace

    from moecare_tasks.rigs.interfaces import SafetyLimits
    from moecare_tasks.rigs.safety import SafeArm

    inner = SimpleNamespace(can_reach=lambda pose, joint=False, via=(): True)
    limits = SafetyLimits(workspace_min_m=(-0.5, -0.5, 0.0), workspace_max_m=(0.5, 0.5, 0.5))
    arm = SafeArm(inner, limits)  # every backend's arm is wrapped so
    assert can_take(arm, [Leg(at(0.3)), Leg(at(0.2, 0.4))])
    assert not can_take(arm, [Leg(at(0.3, 0.6)), Leg(at(0.2, 0.4))])
    assert not can_take(arm, [Leg(at(0.3)), Leg(at(0.2, 0.6))])


def test_a_ways_duration_counts_each_legs_speed_and_its_start_and_stop():
    fast = [Leg(at(0.3, 0.5))]  # 0.5 m at 0.1 m/s: 5 s, and 0.2 s more to speed up and stop
    assert duration_s(at(0.3), fast, 0.1, 0.5) == pytest.approx(5.2)
    slow = [Leg(at(0.3, 0.1), speed_mps=0.01), Leg(at(0.3, 0.5))]
    assert duration_s(at(0.3), slow, 0.1, 0.5) == pytest.approx(0.1 / 0.01 + 0.02 + 4.0 + 0.2)
    # Too short to reach the speed: half the way speeding up, half braking.
    short = [Leg(at(0.3, 0.005))]
    assert duration_s(at(0.3), short, 0.1, 0.5) == pytest.approx(2 * np.sqrt(0.005 / 0.5))


def test_beside_the_subject_below_its_widest_the_probe_backs_off_before_it_rises(tmp_path):
    import py_trees

    from perception.service import ProbeTarget
    from skills import keys
    from skills.motion import Probe
    from skills.poses import approach_pose, finger_axis_points
    from skills.ways import transit_legs

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context
    centre, radius = np.array([0.5, 0.0, 0.2]), 0.09  # configs/mock.yaml's subject
    low = np.array([-np.cos(0.7), 0.0, -np.sin(0.7)])  # 40 degrees below the widest, at -x
    here = approach_pose(
        centre + radius * low, low, 0.03, context.T_tcp_moe, context.finger_length_m
    )
    session.runner.rig.raw_arm.T = here.copy()
    top = ProbeTarget(centre + np.array([0.0, 0.0, radius]), np.array([0.0, 0.0, 1.0]), 0.0)
    py_trees.blackboard.Blackboard.set(keys.PROBE_TARGET, top)
    probe = Probe(
        "probe", context, speed_mps=0.1, accel_mps2=0.5, via_home=False, approach_m=0.1,
        near_clearance_m=0.02,
    )  # fmt: skip
    legs = probe.motion_legs()
    # The first leg backs off against the tool axis (up it or level), away from the subject,
    # not up past it...
    first = legs[0].pose[:3, 3] - here[:3, 3]
    level = -here[:3, 2] * [1.0, 1.0, 0.0]
    along = [-here[:3, 2], level / np.linalg.norm(level)]
    assert max(first @ axis for axis in along) == pytest.approx(np.linalg.norm(first), rel=1e-6)
    assert np.linalg.norm(legs[0].pose[:3, 3] - centre) > np.linalg.norm(here[:3, 3] - centre)
    assert first[2] < 0.5 * np.linalg.norm(first)
    # ...as the rise straight up from here would skim the subject, slowly.
    rise = slowed_near_surface(
        here,
        transit_legs(here, legs[-1].pose, context.home_T_base_tcp, False, 0.1),
        lambda points: context.perception.surface_clearance(points, 2.0),
        lambda T: finger_axis_points(T, context.T_tcp_moe, context.finger_length_m),
        0.02,
        0.01,
    )
    assert any(leg.speed_mps == 0.01 for leg in rise[:2])
    assert duration_s(here, legs, 0.1, 0.5) < duration_s(here, rise, 0.1, 0.5)
    session.close()


def retract_beside(tmp_path, offset_m: list[float]):
    """A mock session and its context, the TCP pose and a stand-off `offset_m` from it on the
    blackboard, for a retract."""
    import py_trees

    from skills import keys

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context
    here = context.rig.arm.state().T_base_tcp
    standoff = here.copy()
    standoff[:3, 3] += offset_m
    py_trees.blackboard.Blackboard.set(keys.PROBE_STANDOFF, standoff)
    return session, context, here, standoff


def test_a_retract_the_arm_refuses_backs_off_up_the_tool_axis_as_far(tmp_path, monkeypatch):
    from skills.motion import Retract

    session, context, here, standoff = retract_beside(tmp_path, [0.02, 0.01, 0.03])
    retract = Retract("lift", context, speed_mps=0.05, accel_mps2=0.5, backoff_m=0.01)
    np.testing.assert_array_equal(retract.motion_legs()[-1].pose, standoff)
    refused = [standoff[:3, 3]]
    monkeypatch.setattr(
        context.rig.arm,
        "can_reach",
        lambda T, joint=False, via=(): not any(np.allclose(T[:3, 3], p) for p in refused),
    )
    goal = retract.motion_legs()[-1].pose
    back = goal[:3, 3] - here[:3, 3]
    assert back @ here[:3, 2] == pytest.approx(-np.linalg.norm(standoff[:3, 3] - here[:3, 3]))
    np.testing.assert_allclose(goal[:3, :3], here[:3, :3])
    session.close()


def test_where_up_the_tool_axis_is_refused_too_the_retract_backs_off_level(tmp_path, monkeypatch):
    import py_trees

    from skills import keys
    from skills.motion import Retract

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context
    # Under the back of a head: the fingers point up and forward, so up the tool axis is down.
    here = np.eye(4)
    tool_z = np.array([0.7, -0.55, 0.45]) / np.linalg.norm([0.7, -0.55, 0.45])
    x = np.cross([0.0, 0.0, 1.0], tool_z)
    x /= np.linalg.norm(x)
    here[:3, :3] = np.column_stack([x, np.cross(tool_z, x), tool_z])
    here[:3, 3] = [0.36, 0.08, 0.06]
    context.rig.raw_arm.T = here.copy()  # the mock arm is where a stroke ended
    standoff = here.copy()
    standoff[:3, 3] -= 0.04 * tool_z
    py_trees.blackboard.Blackboard.set(keys.PROBE_STANDOFF, standoff)
    # The arm refuses the stand-off and anything lower than where it is (the workspace floor).
    monkeypatch.setattr(
        context.rig.arm,
        "can_reach",
        lambda T, joint=False, via=(): not np.allclose(T, standoff) and T[2, 3] >= here[2, 3],
    )
    retract = Retract("lift", context, speed_mps=0.05, accel_mps2=0.5, backoff_m=0.01)
    goal = retract.motion_legs()[-1].pose
    back = goal[:3, 3] - here[:3, 3]
    assert back[2] == pytest.approx(0.0)  # level
    assert np.linalg.norm(back) == pytest.approx(0.04)  # as far as the stand-off
    assert back @ tool_z < 0  # away from where the fingers point
    np.testing.assert_allclose(goal[:3, :3], here[:3, :3])
    session.close()


def test_back_offs_run_up_the_tool_axis_and_level_against_it():
    from skills.ways import backed_off

    here = np.eye(4)
    here[:3, :3] = np.array([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0], [0.0, -0.8, 0.6]])  # z up, at +x
    here[:3, 3] = [0.3, 0.0, 0.1]
    poses = backed_off(here, 0.1)
    steps = np.array([T[:3, 3] - here[:3, 3] for T in poses])
    assert np.allclose(steps, [[-0.08, 0, -0.06], [-0.1, 0, 0], [-0.04, 0, -0.03], [-0.05, 0, 0]])
    assert all(np.allclose(T[:3, :3], here[:3, :3]) for T in poses)
    pointing_down = np.diag([1.0, -1.0, -1.0, 1.0])  # no level part: up the axis only
    assert len(backed_off(pointing_down, 0.1)) == 2
    assert backed_off(here, 0.0) == []


def test_a_probe_takes_only_ways_from_which_the_moves_after_it_are_possible(tmp_path, monkeypatch):
    import py_trees

    from perception.service import ProbeTarget
    from skills import keys
    from skills.motion import Probe
    from skills.poses import translated_along_tool_z

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context
    home = np.asarray(context.home_T_base_tcp, float)
    side = ProbeTarget(np.array([0.5, -0.09, 0.2]), np.array([0.0, -1.0, 0.0]), 0.0)
    py_trees.blackboard.Blackboard.set(keys.PROBE_TARGET, side)

    def probe_legs(then: list | None) -> list:
        py_trees.blackboard.Blackboard.set(keys.PROBE_THEN, then)
        probe = Probe(
            "probe", context, speed_mps=0.1, accel_mps2=0.5, via_home=False, approach_m=0.1
        )
        return probe.motion_legs()

    def through_home(legs) -> bool:
        return any(np.allclose(leg.pose, home) for leg in legs)

    quickest = probe_legs(None)
    standoff = quickest[-1].pose
    pressed = translated_along_tool_z(standoff, 0.06)

    # The arm ends the ways in joint configurations from which the press crosses a limit,
    # except for the ways through the home pose.
    def can_reach(T, joint=False, via=()):
        at_press = np.allclose(T, pressed)
        return not at_press or any(np.allclose(pose, home) for pose, _ in via)

    monkeypatch.setattr(context.rig.arm, "can_reach", can_reach)
    assert not through_home(quickest)
    legs = probe_legs([pressed])
    assert through_home(legs)
    np.testing.assert_allclose(legs[-1].pose, standoff)
    session.close()


def test_next_lane_and_select_probe_hand_the_probe_the_moves_after_the_stand_off(tmp_path):
    import py_trees

    from skills import keys
    from skills.care import fingertip
    from skills.care_plans import CarePlan, Lane, NextLane
    from skills.perception import SelectProbe

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context
    centre, radius = np.array([0.5, 0.0, 0.2]), 0.09  # configs/mock.yaml's subject
    angles = np.linspace(-0.4, 0.4, 9)
    normals = np.column_stack([np.sin(angles), np.zeros(9), np.cos(angles)])
    lane = Lane(1, centre + radius * normals, normals)
    plan = CarePlan("stroke", [lane], [], lane.points_m, 0.02, depth_m=0.015)
    py_trees.blackboard.Blackboard.set(keys.CARE_PLAN, plan)
    assert NextLane("next_lane", context).update() == py_trees.common.Status.SUCCESS
    handed = py_trees.blackboard.Blackboard.get(keys.CARE_LANE)
    then = py_trees.blackboard.Blackboard.get(keys.PROBE_THEN)
    assert len(then) == len(handed.points_m) > 1
    tips = np.array([fingertip(context, T) for T in then])
    np.testing.assert_allclose(tips, handed.points_m - 0.015 * handed.normals, atol=1e-9)

    select = SelectProbe("select_probe", context, standoff_m=0.03, press_depth_m=0.05)
    select.initialise()
    while select.update() == py_trees.common.Status.RUNNING:
        pass
    target = py_trees.blackboard.Blackboard.get(keys.PROBE_TARGET)
    (pressed,) = py_trees.blackboard.Blackboard.get(keys.PROBE_THEN)
    tip = fingertip(context, pressed)
    np.testing.assert_allclose(tip, target.point_base_m - 0.02 * target.normal_base, atol=1e-9)
    session.close()


def test_where_no_way_leaves_all_the_moves_after_it_possible_the_probe_takes_the_most(
    tmp_path, monkeypatch
):
    import py_trees

    from perception.service import ProbeTarget
    from skills import keys
    from skills.motion import Probe
    from skills.poses import translated_along_tool_z
    from skills.ways import followable

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context
    home = np.asarray(context.home_T_base_tcp, float)
    side = ProbeTarget(np.array([0.5, -0.09, 0.2]), np.array([0.0, -1.0, 0.0]), 0.0)
    py_trees.blackboard.Blackboard.set(keys.PROBE_TARGET, side)
    py_trees.blackboard.Blackboard.set(keys.PROBE_THEN, None)

    def probe() -> Probe:
        return Probe(
            "probe", context, speed_mps=0.1, accel_mps2=0.5, via_home=False, approach_m=0.1
        )

    quickest = probe().motion_legs()
    standoff = quickest[-1].pose
    then = [translated_along_tool_z(standoff, d) for d in (0.02, 0.04, 0.06)]

    # Never the last pose; the second only after a way that does not pass the home pose.
    def can_reach(T, joint=False, via=()):
        if np.allclose(T, then[2]):
            return False
        return not np.allclose(T, then[1]) or not any(np.allclose(p, home) for p, _ in via)

    monkeypatch.setattr(context.rig.arm, "can_reach", can_reach)
    assert followable(context.rig.arm, [], [Leg(T) for T in then]) == 2
    py_trees.blackboard.Blackboard.set(keys.PROBE_THEN, then)
    # No way allows all three; the quickest of those that allow two, not the fallback
    # through the home pose.
    legs = probe().motion_legs()
    assert not any(np.allclose(leg.pose, home) for leg in legs)
    np.testing.assert_allclose([leg.pose for leg in legs], [leg.pose for leg in quickest])
    session.close()


def test_where_the_arm_refuses_every_way_the_probe_fails_at_once(tmp_path, monkeypatch):
    import py_trees

    from perception.service import ProbeTarget
    from skills import keys
    from skills.motion import Probe

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context
    side = ProbeTarget(np.array([0.5, -0.09, 0.2]), np.array([0.0, -1.0, 0.0]), 0.0)
    py_trees.blackboard.Blackboard.set(keys.PROBE_TARGET, side)
    py_trees.blackboard.Blackboard.set(keys.PROBE_THEN, None)
    py_trees.blackboard.Blackboard.set(keys.PROBE_FAILURE, None)
    monkeypatch.setattr(context.rig.arm, "can_reach", lambda T, joint=False, via=(): False)
    probe = Probe("probe", context, speed_mps=0.1, accel_mps2=0.5, via_home=False, approach_m=0.1)
    probe.initialise()
    assert probe.update() == py_trees.common.Status.FAILURE
    assert "refuses every way" in py_trees.blackboard.Blackboard.get(keys.PROBE_FAILURE)
    # No leg was started: the arm never moved towards a way it would refuse.
    assert [name for name, _ in context.rig.raw_arm.commands if name != "stop"] == []
    session.close()


def test_a_probe_after_a_refused_retract_backs_off_the_subject_before_it_travels(tmp_path):
    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 3})
    session.script("retract", "failure", "real")  # the first press's retract goes nowhere
    arm = session.runner.rig.raw_arm
    assert session.run() == "success"
    leaves = [e for e in session.events if e["event"] == "leave_subject"]
    assert len(leaves) == 1 and "press" in leaves[0]["reason"]  # only after the refused one
    # Its first move was the slow back-off (`leave_speed_mps`: 3 cm in 3 s).
    start = leaves[0]["t_s"] - 1e-6
    moves = [(name, t) for name, t in arm.commands if t >= start and name != "stop"]
    assert moves[0][0] == "move_linear"
    assert moves[1][1] - moves[0][1] == pytest.approx(0.03 / 0.01, abs=0.1)
    with np.load(tmp_path / "run" / "trajectory.npz") as trajectory:
        t, phase = trajectory["t_s"], trajectory["phase"]
    backing_off = phase[(t > moves[0][1] + 0.05) & (t < moves[1][1] - 0.05)]
    assert len(backing_off) > 10 and set(backing_off) == {"retract"}
    assert not [e for e in session.events if e["event"] == "guard_tripped"]
    assert session.metrics["n_probes"] == 3
    session.close()


def test_where_the_arm_refuses_every_way_off_the_subject_the_travel_does_not_start(
    tmp_path, monkeypatch
):
    import py_trees

    from perception.service import ProbeTarget
    from skills import keys
    from skills.motion import MoveHome, Probe

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context
    side = ProbeTarget(np.array([0.5, -0.09, 0.2]), np.array([0.0, -1.0, 0.0]), 0.0)
    py_trees.blackboard.Blackboard.set(keys.PROBE_TARGET, side)
    py_trees.blackboard.Blackboard.set(keys.PROBE_THEN, None)
    py_trees.blackboard.Blackboard.set(keys.PROBE_FAILURE, None)
    py_trees.blackboard.Blackboard.set(keys.ON_SUBJECT, "the last stroke may have left them")
    here = context.rig.arm.state().T_base_tcp
    # Every way off is refused; the way to the stand-off (from here) is not.
    monkeypatch.setattr(
        context.rig.arm,
        "can_reach",
        lambda T, joint=False, via=(): bool(via) or np.allclose(T, here) or joint,
    )
    probe = Probe("probe", context, speed_mps=0.1, accel_mps2=0.5, via_home=False, approach_m=0.1)
    probe.initialise()
    assert probe.update() == py_trees.common.Status.FAILURE
    failure = py_trees.blackboard.Blackboard.get(keys.PROBE_FAILURE)
    assert "may have left them" in failure and "refuses every way off" in failure
    home = MoveHome("home", context, speed_mps=0.1, accel_mps2=0.5)
    home.initialise()
    assert home.update() == py_trees.common.Status.FAILURE
    assert [name for name, _ in context.rig.raw_arm.commands if name != "stop"] == []
    assert py_trees.blackboard.Blackboard.get(keys.ON_SUBJECT)  # still on it, as far as known
    session.close()


def test_the_ways_off_the_subject_run_up_the_tool_axis_then_straight_off_the_surface(tmp_path):
    from skills.ways import backed_off, ways_off

    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 1})
    context = session.runner.context
    here = context.rig.arm.state().T_base_tcp
    ways = ways_off(context, here, 0.02)
    tip = finger_axis_points(here, context.T_tcp_moe, context.finger_length_m)[-1:]
    normal = context.perception.project_to_surface(tip)[1][0]
    steps = [T[:3, 3] - here[:3, 3] for T in ways]
    np.testing.assert_allclose(steps[0], -0.02 * here[:3, 2], atol=1e-12)  # the way they came
    np.testing.assert_allclose(steps[1], 0.02 * normal, atol=1e-12)  # straight off the surface
    assert all(np.allclose(T[:3, :3], here[:3, :3]) for T in ways)
    # Last, 24 ways tilted off the normal all round it, each leaving at least a quarter as fast.
    fan = np.array(steps[len(backed_off(here, 0.02, normal)) :])
    assert len(fan) == 24
    np.testing.assert_allclose(np.linalg.norm(fan, axis=1), 0.02)
    assert (fan @ normal >= 0.02 * np.cos(np.radians(75.0)) - 1e-12).all()
    across = fan - np.outer(fan @ normal, normal)
    assert np.allclose(across.sum(axis=0), 0.0, atol=1e-9)  # all round the normal
    assert np.linalg.matrix_rank(across) == 2
    for ring in fan.reshape(3, 8, 3):  # each tilt's ring, the most rising first
        assert (np.diff(ring[:, 2]) <= 1e-12).all()
    session.close()


def test_a_tree_that_ends_with_the_fingers_maybe_on_the_subject_leaves_them_backed_off(tmp_path):
    session = TreeSession("map_scalp", tmp_path / "run", overrides={"n_probes": 3})
    session.script("retract", "failure")  # no retract arrives: the last press's mark stays
    session.script("move_home", "success")  # goes nowhere (the arm starts at home)
    arm = session.runner.rig.raw_arm
    assert session.run() == "success"
    (retract,) = [e for e in session.events if e["event"] == "safe_retract"]
    assert retract["outcome"] == "retracted" and "press" in retract["reason"]
    assert np.linalg.norm(arm.contact_force_n()) == 0.0  # off the subject
    # The next two probes and the last move_home (scripted: it started the back-off only)
    # each began with one.
    leaves = [e["skill"] for e in session.events if e["event"] == "leave_subject"]
    assert leaves == ["probe", "probe", "move_home"]
    session.close()


def test_a_retract_off_the_subject_already_does_not_back_off_again(tmp_path, monkeypatch):
    import py_trees

    from skills import keys
    from skills.motion import Retract

    session, context, _, _ = retract_beside(tmp_path, [0.0, 0.0, 0.05])
    monkeypatch.setattr(context.rig.arm, "can_reach", lambda T, joint=False, via=(): False)
    Status = py_trees.common.Status
    expected = {"": (Status.SUCCESS, 0), "on it": (Status.RUNNING, 1)}
    for mark, (status, moves) in expected.items():
        # Off it already: nothing to do. Maybe on it: it backs off (the mock arm moves anyway).
        py_trees.blackboard.Blackboard.set(keys.ON_SUBJECT, mark)
        before = len(context.rig.raw_arm.commands)
        retract = Retract("lift", context, speed_mps=0.05, accel_mps2=0.5)
        retract.initialise()
        assert retract.update() == status
        tried = [c for c, _ in context.rig.raw_arm.commands[before:] if c != "stop"]
        assert len(tried) == moves
        assert ("off the subject already" in retract.feedback_message) == (not mark)
        retract.stop_motion()
    session.close()
