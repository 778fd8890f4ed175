"""UR5e kinematics: published FK at zero, IK round trips, limits and reachability."""

import numpy as np
import pytest

from moecare_tasks.sim.ur5e import UR5E_JOINT_LIMITS_RAD, UR5e


def test_fk_at_zero_matches_the_published_geometry():
    T = UR5e().fk(np.zeros(6))
    # Arm stretched along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
    np.testing.assert_allclose(T[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-9)


def test_ik_round_trip_recovers_the_joints():
    robot = UR5e(
        T_flange_tcp=np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.06], [0, 0, 0, 1.0]])
    )
    rng = np.random.default_rng(1)
    for _ in range(200):
        q = rng.uniform(-np.pi, np.pi, 6)
        T = robot.fk(q)
        solutions = robot.ik_all(T)
        assert len(solutions) >= 1
        for s in solutions:  # every branch reaches the pose
            np.testing.assert_allclose(robot.fk(s), T, atol=1e-9)
        wrapped = (solutions - q + np.pi) % (2 * np.pi) - np.pi
        assert np.min(np.abs(wrapped).max(axis=1)) < 1e-7  # the original is one of them
        q_ik = robot.ik(T, q + rng.normal(0.0, 0.02, 6))
        assert q_ik is not None
        np.testing.assert_allclose(robot.fk(q_ik), T, atol=1e-9)
        assert np.all(np.abs(q_ik) <= UR5E_JOINT_LIMITS_RAD + 1e-12)


def test_ik_prefers_the_solution_nearest_the_current_joints():
    robot = UR5e()
    q = np.array([0.3, -1.2, 1.4, -1.8, -1.6, 0.4])
    q_far = q + 2 * np.pi * np.array([-1, 0, 0, 0, 1, 0])
    assert np.allclose(robot.ik(robot.fk(q), q_far), q_far, atol=1e-8)


@pytest.mark.parametrize(
    "position_m",
    [
        (1.2, 0.0, 0.3),  # beyond the arm's reach (~0.85 m)
        (0.0, 0.0, 1.2),  # straight up, too high
        (0.05, 0.0, 0.4),  # wrist centre inside the shoulder offset cylinder
    ],
)
def test_unreachable_poses_are_refused(position_m):
    robot = UR5e()
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool pointing down
    T[:3, 3] = position_m
    assert not robot.reachable(T)
    assert robot.ik(T, np.zeros(6)) is None


def test_elbow_limit_excludes_solutions_beyond_pi():
    robot = UR5e(joint_limits_rad=np.array([2 * np.pi] * 2 + [0.5] + [2 * np.pi] * 3))
    q = np.array([0.2, -1.0, 1.5, -1.0, -1.5, 0.0])  # elbow at 1.5 rad > 0.5 rad limit
    q_ik = robot.ik(UR5e().fk(q), q)
    assert q_ik is None or abs(q_ik[2]) <= 0.5


def test_ik_is_the_nearest_branch_whose_fk_matches():
    """ik checks FK cheapest-first; the reference checks every branch and keeps the nearest."""
    kin, rng = UR5e(), np.random.default_rng(3)
    for _ in range(40):
        T = kin.fk(rng.uniform(-np.pi, np.pi, 6))
        q_near = rng.uniform(-np.pi, np.pi, 6)
        best, best_cost = None, np.inf
        for q in kin.ik_all(T):
            shifted = q + 2 * np.pi * np.round((q_near - q) / (2 * np.pi))
            shifted = np.where(shifted > kin.joint_limits_rad, shifted - 2 * np.pi, shifted)
            shifted = np.where(shifted < -kin.joint_limits_rad, shifted + 2 * np.pi, shifted)
            if np.any(np.abs(shifted) > kin.joint_limits_rad + 1e-12):
                continue
            fk = kin.fk(shifted)
            if np.linalg.norm(fk[:3, 3] - T[:3, 3]) >= 1e-6 or np.linalg.norm(fk - T) >= 1e-4:
                continue
            cost = float(np.sum((shifted - q_near) ** 2))
            if cost < best_cost:
                best, best_cost = shifted, cost
        assert best is not None and np.array_equal(kin.ik(T, q_near), best)


def test_unwound_takes_joints_near_their_limit_a_turn_back_and_keeps_the_pose():
    robot = UR5e()
    q = np.array([0.3, -1.0, 2.9, -6.0, 5.2, -6.2])
    unwound = robot.unwound(q)
    # Wrist 1 and 3 lie within a quarter turn of 2 pi, the second wrist too: all turned back;
    # the elbow's limit is pi, so it has no turn to spare and stays.
    np.testing.assert_allclose(unwound, [0.3, -1.0, 2.9, -6.0 + 2 * np.pi, 5.2 - 2 * np.pi,
                                         -6.2 + 2 * np.pi])  # fmt: skip
    np.testing.assert_allclose(robot.fk(unwound), robot.fk(q), atol=1e-12)
    calm = np.array([0.3, -1.0, 1.0, -4.0, 2.0, 3.0])
    np.testing.assert_array_equal(robot.unwound(calm), calm)


def test_weighted_ik_turns_the_wrist_where_the_nearest_solution_flips_the_shoulder():
    # A wrist-flipped start (q5 = -270 deg) and a goal in the other wrist branch: nearest in
    # joint space swings the base half a turn; by the TCP's travel the wrist turns instead.
    tool = np.eye(4)
    tool[2, 3] = 0.06
    robot = UR5e(tool)
    start = np.radians([163.0, -71.0, 64.0, 97.0, -270.0, 73.0])
    goal = robot.fk(np.radians([162.0, -41.0, 12.0, -12.0, -83.0, 238.0]))
    nearest = robot.ik(goal, start)
    travelled = robot.ik(goal, start, weights=robot.tcp_levers_m(start, 0.1))
    assert abs(nearest[0] - start[0]) > 2.0
    assert abs(travelled[0] - start[0]) < 0.1
    np.testing.assert_allclose(robot.fk(travelled), goal, atol=1e-6)


def test_tcp_levers_are_the_distances_from_each_joint_axis_plus_the_turn():
    robot = UR5e()
    q = np.array([0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0, 0.0])
    levers = robot.tcp_levers_m(q, 0.1)
    p = robot.fk(q)[:3, 3]
    assert levers[0] == pytest.approx(np.hypot(p[0], p[1]) + 0.1)
    assert levers[5] == pytest.approx(0.1)  # the flange turns about the TCP's own axis
    assert np.all(levers >= 0.1)


def test_ik_along_gives_what_ik_gives_pose_after_pose():
    """The whole path's choices made at once are those made one pose after another, bit for
    bit, up to the first pose without a solution (NaN from there on)."""
    kin, rng = UR5e(), np.random.default_rng(5)
    for trial in range(30):
        q0 = rng.uniform(-np.pi, np.pi, 6)
        q1 = q0 + rng.normal(0.0, 0.6 if trial % 3 else 2.0, 6)
        path = kin.fk(q0 + np.linspace(0.0, 1.0, 25)[:, None] * (q1 - q0))
        if trial % 5 == 0:
            path[15:, :3, 3] += np.array([5.0, 0.0, 0.0])  # beyond reach from pose 15 on
        q_start = q0 + rng.normal(0.0, 0.05, 6)
        expected, q = np.full((len(path), 6), np.nan), q_start
        for k, T in enumerate(path):
            q = kin.ik(T, q)
            if q is None:
                break
            expected[k] = q
        np.testing.assert_array_equal(kin.ik_along(path, q_start), expected)
        if trial % 5 == 0:
            assert np.isnan(expected[15:]).all() and not np.isnan(expected[:15]).any()
