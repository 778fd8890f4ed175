"""The sim rig: line moves within limits, refusals, stops, pressing the head, force ceiling,
ground truth kept apart from the sensors, seeded reproducibility, the wrist-sensor model."""

import dataclasses
import math

import numpy as np
import pytest

from moecare_tasks.moe.params import FingerParams, MoeParams
from moecare_tasks.rigs.interfaces import Arm, Camera, MotionRefused, SafetyLimits, Tendons
from moecare_tasks.rigs.sim.config import SimRigConfig
from moecare_tasks.rigs.sim.rig import SimRig
from moecare_tasks.sim.settings import CameraConfig, SubjectConfig, SubjectPose, WristSensorConfig
from moecare_tasks.sim.subject_types import GroundTruth, Subject
from moecare_tasks.sim.wrist_sensor import WristSensor

# A coarser finger and a tiny camera keep every step cheap.
MOE = MoeParams(
    contact_stiffness_pa_m=3e8,
    finger=FingerParams(
        coarse_cells_across=4, coarse_cells_along=10, fine_cells_across=4, fine_cells_along=16
    ),
)
HOME = (0.45, 0.0, 0.45)


def pose(position_m, rpy_rad=(math.pi, 0.0, 0.0)) -> np.ndarray:
    return SubjectPose(tuple(position_m), rpy_rad).matrix()


def make_rig(limits: SafetyLimits | None = None, **changes) -> SimRig:
    fields = {"camera": CameraConfig().resized(106, 60)}
    fields.update(changes)
    bald = SubjectConfig(hair_thickness_m=0.0)
    config = SimRigConfig(**fields)
    return SimRig(config, limits or SafetyLimits(), pose(HOME), subject=bald, moe=MOE)


def run_until_still(rig: SimRig, dt_s: float, max_steps: int = 2000) -> list[np.ndarray]:
    positions = [rig.arm.state().T_base_tcp[:3, 3].copy()]
    for _ in range(max_steps):
        rig.step(dt_s)
        positions.append(rig.arm.state().T_base_tcp[:3, 3].copy())
        if not rig.arm.state().moving:
            break
    return positions


def test_sim_rig_offers_the_rig_interfaces():
    rig = make_rig()
    assert isinstance(rig.arm, Arm) and isinstance(rig.tendons, Tendons)
    assert isinstance(rig.camera, Camera)
    np.testing.assert_allclose(rig.arm.state().T_base_tcp, pose(HOME), atol=1e-9)


def test_straight_move_respects_speed_and_acceleration_and_reaches_the_target():
    rig = make_rig()
    start = np.array(HOME)
    goal = np.array([0.35, 0.15, 0.38])
    speed, accel, dt = 0.08, 0.4, 0.01
    rig.arm.move_linear(pose(goal), speed, accel)
    positions = np.array(run_until_still(rig, dt))
    np.testing.assert_allclose(rig.arm.state().T_base_tcp, pose(goal), atol=1e-9)
    # On the straight segment throughout.
    direction = (goal - start) / np.linalg.norm(goal - start)
    off_line = positions - start - np.outer((positions - start) @ direction, direction)
    assert np.abs(off_line).max() < 1e-9
    speeds = np.linalg.norm(np.diff(positions, axis=0), axis=1) / dt
    assert speeds.max() <= speed + 1e-9
    assert speeds.max() > 0.99 * speed  # it does cruise at the commanded speed
    accels = np.abs(np.diff(speeds)) / dt
    assert accels.max() <= accel * 1.05
    duration = (len(positions) - 1) * dt
    ideal = np.linalg.norm(goal - start) / speed + speed / accel
    assert duration == pytest.approx(ideal, abs=3 * dt)


def test_moves_outside_the_workspace_beyond_reach_or_too_fast_are_refused():
    limits = SafetyLimits(workspace_min_m=(-2.0, -2.0, 0.0), workspace_max_m=(0.7, 2.0, 2.0))
    rig = make_rig(limits)
    before = rig.arm.state().T_base_tcp
    with pytest.raises(MotionRefused, match="workspace"):
        rig.arm.move_linear(pose((0.75, 0.0, 0.4)), 0.05, 0.2)
    unreachable = pose((-1.2, 0.5, 0.4))  # inside the box, 1.3 m from the base
    assert not rig.arm.can_reach(unreachable)
    with pytest.raises(MotionRefused, match="reach"):
        rig.arm.move_linear(unreachable, 0.05, 0.2)
    with pytest.raises(MotionRefused, match="speed"):
        rig.arm.move_linear(pose((0.4, 0.0, 0.4)), limits.speed_mps * 2, 0.2)
    rig.step(0.02)
    np.testing.assert_allclose(rig.arm.state().T_base_tcp, before, atol=1e-12)
    assert rig.arm.can_reach(pose((0.4, 0.1, 0.35)))


def up(height_m: float) -> np.ndarray:
    return np.array([0.0, 0.0, height_m])


def scalp_top(rig: SimRig) -> np.ndarray:
    v = rig.ground_truth.surface_base().vertices
    return v[np.argmax(v[:, 2])]


def test_pressing_into_the_head_raises_the_wrench_with_depth():
    rig = make_rig()
    top = scalp_top(rig)
    tip = MOE.finger.length_m
    rig.arm.move_linear(pose(top + up(tip + 0.001)), 0.1, 0.5)
    run_until_still(rig, 0.05)
    rig.arm.zero_wrench()
    assert abs(rig.arm.wrench().force_n[2]) < 0.15
    forces = []
    for depth in (0.002, 0.004):
        rig.arm.move_linear(pose(top + up(tip - depth)), 0.05, 0.5)
        run_until_still(rig, 0.1)
        forces.append(rig.arm.wrench().force_n[2])  # the head pushes the tool up (+z)
    assert 0.0 < forces[0] < forces[1]
    true = rig.ground_truth.contacts[-1]
    assert true.force_n[2] == pytest.approx(forces[1], abs=0.2)
    d, _ = rig._subject.sdf(
        np.linalg.solve(
            rig.ground_truth.T_base_subject,
            np.c_[true.points_base_m, np.ones(len(true.points_base_m))].T,
        ).T[:, :3]
    )
    assert np.all(np.abs(d) < 1e-3)  # true contacts lie on the bald surface


def test_force_ceiling_stops_the_arm_and_only_backing_away_is_allowed():
    rig = make_rig(SafetyLimits(force_ceiling_n=0.15))
    top = scalp_top(rig)
    tip = MOE.finger.length_m
    rig.arm.move_linear(pose(top + up(tip + 0.001)), 0.1, 0.5)
    run_until_still(rig, 0.05)
    rig.arm.zero_wrench()
    target = top + up(tip - 0.02)
    rig.arm.move_linear(pose(target), 0.02, 0.5)
    run_until_still(rig, 0.05, max_steps=40)
    assert rig.safety_events and "ceiling" in rig.safety_events[0]
    assert not rig.arm.state().moving
    assert rig.arm.state().T_base_tcp[2, 3] > target[2] + 0.01  # stopped well short
    with pytest.raises(MotionRefused):
        rig.arm.move_linear(pose(target), 0.02, 0.5)
    rig.arm.move_linear(pose(top + up(tip + 0.02)), 0.05, 0.5)  # retreat is accepted


def test_ground_truth_is_not_reachable_from_the_sensor_interfaces():
    rig = make_rig()
    rig.step(0.02)
    assert rig.camera.latest() is not None
    forbidden = (GroundTruth, Subject, SimRigConfig, SubjectConfig, SimRig)
    truth_arrays = {id(rig.ground_truth.surface.vertices), id(rig.ground_truth.region_mask)}
    seen: set[int] = set()
    stack = [rig.arm, rig.tendons, rig.camera, rig.clock]
    while stack:
        obj = stack.pop()
        if (
            id(obj) in seen
            or isinstance(obj, type)
            or (callable(obj) and not hasattr(obj, "__dict__"))
        ):
            continue
        seen.add(id(obj))
        assert not isinstance(obj, forbidden), f"{type(obj).__name__} reachable from a sensor"
        assert id(obj) not in truth_arrays
        if isinstance(obj, dict):
            stack.extend(obj.values())
        elif isinstance(obj, list | tuple | set):
            stack.extend(obj)
        elif hasattr(obj, "__dict__"):
            stack.extend(vars(obj).values())
        elif hasattr(obj, "__slots__"):
            stack.extend(getattr(obj, name) for name in obj.__slots__ if hasattr(obj, name))
    assert len(seen) > 10


def trace(rig: SimRig) -> list[np.ndarray]:
    rig.tendons.set_goal(np.array([0.003, 0.0, -0.002, 0.0]))
    rig.arm.move_linear(pose((0.44, 0.02, 0.44)), 0.05, 0.5)
    readings = []
    for _ in range(5):
        rig.step(0.02)
        readings += [rig.arm.wrench().force_n, rig.tendons.state().displacement_m]
    readings.append(rig.camera.latest().color.astype(float))
    readings.append(rig.camera.latest().depth_m.astype(float))
    return readings


def test_seeded_runs_are_reproducible():
    a, b = trace(make_rig()), trace(make_rig())
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    c = trace(make_rig(seed=1))
    assert any(not np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_tendons_follow_their_goal_and_draw_current_under_tension():
    rig = make_rig()
    idle = rig.tendons.state().current_a.copy()
    rig.tendons.set_goal(np.array([0.004, 0.0, 0.0, 0.0]))
    previous = 0.0
    for _ in range(15):
        rig.step(0.02)
        now = rig.tendons.state().displacement_m[0]
        assert previous <= now <= 0.004 + 1e-12
        previous = now
    assert previous == pytest.approx(0.004, abs=2e-4)
    assert rig.tendons.state().current_a[0] > idle[0]
    rig.tendons.set_goal(np.array([1.0, 0.0, 0.0, 0.0]))  # clamped to the servo range
    assert rig.tendons.goal[0] == pytest.approx(rig.config.servos.limit_m)


def test_camera_frames_are_stamped_with_the_sim_clock_at_the_frame_rate():
    rig = make_rig()
    first = rig.camera.latest()
    assert first.stamp_s == 0.0 and first is rig.camera.latest()  # cached until a new frame
    for _ in range(5):
        rig.step(0.02)
    frame = rig.camera.latest()
    now = rig.clock.now()
    assert 0.0 < frame.stamp_s <= now < frame.stamp_s + 1.0 / rig.config.camera.fps + 0.02
    np.testing.assert_allclose(frame.K, rig.config.camera.K())
    assert frame.color.shape == (60, 106, 3)
    np.testing.assert_allclose(first.T_base_tcp, pose(HOME), atol=1e-12)  # the arm when taken
    np.testing.assert_array_equal(frame.T_base_tcp, rig.arm.state().T_base_tcp)


def test_stop_decelerates_at_the_rig_limit_and_holds():
    rig = make_rig()
    rig.arm.move_linear(pose((0.3, 0.0, 0.45)), 0.1, 0.5)
    for _ in range(30):
        rig.step(0.01)
    assert rig.arm.state().moving
    rig.arm.stop()
    positions = np.array(run_until_still(rig, 0.01))
    speeds = np.linalg.norm(np.diff(positions, axis=0), axis=1) / 0.01
    assert np.all(np.diff(speeds) <= 1e-12)  # only slowing down
    assert np.abs(np.diff(speeds)).max() <= rig.limits.accel_mps2 * 0.01 * 1.05
    held = rig.arm.state().T_base_tcp
    rig.step(0.1)
    np.testing.assert_array_equal(rig.arm.state().T_base_tcp, held)
    assert held[0, 3] > 0.3 + 1e-3  # stopped before the target


def test_a_streamed_path_is_followed_without_stopping_and_within_the_limits():
    """servo_linear re-targets every tick a little ahead: the TCP cruises on at the speed
    (move_linear's re-targets each start from rest), and the rig's limits still refuse."""
    speed, dt = 0.02, 0.02

    def follow(command: str) -> np.ndarray:
        rig = make_rig()
        start = np.array(HOME)
        positions = [start]
        for k in range(60):
            ahead = start + np.array([-0.006 - speed * dt * k, 0.0, 0.0])
            getattr(rig.arm, command)(pose(ahead), speed, 0.5)
            rig.step(dt)
            positions.append(rig.arm.state().T_base_tcp[:3, 3].copy())
        return np.linalg.norm(np.diff(positions, axis=0), axis=1) / dt

    streamed, restarted = follow("servo_linear"), follow("move_linear")
    assert streamed[5:].min() > 0.95 * speed and streamed.max() <= speed + 1e-9
    assert restarted[5:].mean() < 0.7 * speed
    rig = make_rig()
    with pytest.raises(MotionRefused, match="speed"):
        rig.arm.servo_linear(pose((0.4, 0.0, 0.4)), rig.limits.speed_mps * 2, 0.2)
    with pytest.raises(MotionRefused, match="workspace"):
        rig.arm.servo_linear(pose((0.45, 0.0, -0.1)), 0.02, 0.2)


@pytest.mark.parametrize(("preset", "noise_n"), [("ur_builtin", 1.2), ("addon", 0.03)])
def test_wrist_sensor_presets_and_zeroing(preset, noise_n):
    sensor = WristSensor(WristSensorConfig(preset=preset), seed=3)
    zero = np.zeros(3)
    raw = np.array([sensor.read(zero, zero)[0] for _ in range(400)])
    sensor.zero()
    tared = np.array([sensor.read(zero, zero)[0] for _ in range(400)])
    assert np.linalg.norm(raw.mean(axis=0)) > 0.3  # a start-up bias of the preset's order
    np.testing.assert_allclose(tared.mean(axis=0), 0.0, atol=max(0.2 * noise_n, 0.02))
    assert np.std(tared) == pytest.approx(noise_n, rel=0.3, abs=0.05)
    sensor.advance(100.0)  # drift builds up again after zeroing
    drifted = np.array([sensor.read(zero, zero)[0] for _ in range(400)]).mean(axis=0)
    assert np.linalg.norm(drifted) > np.linalg.norm(tared.mean(axis=0))
    force, _ = sensor.read(np.array([0.0, 0.0, 2.0]), zero)
    assert force[2] == pytest.approx(2.0, abs=6 * noise_n + 0.1 + np.linalg.norm(drifted))


def test_an_unconverged_solve_is_retried_in_smaller_pose_steps(monkeypatch):
    rig = make_rig()
    top = scalp_top(rig)
    tip = MOE.finger.length_m
    rig.arm.move_linear(pose(top + up(tip - 0.002)), 0.05, 0.5)
    run_until_still(rig, 0.1)
    assert rig.last_solve["converged"]
    real_solve = rig.solver._model.solve
    calls = []

    def fails_once(*args, **kwargs):
        # Newton giving up on one step: an unconverged shape with huge penalty forces.
        result = real_solve(*args, **kwargs)
        calls.append(kwargs.get("contact") is not None)
        if len(calls) == 1:
            return dataclasses.replace(result, converged=False, net_force_n=np.array([0, 0, 60.0]))
        return result

    monkeypatch.setattr(rig.solver._model, "solve", fails_once)
    rig.arm.move_linear(pose(top + up(tip - 0.003)), 0.05, 0.5)
    run_until_still(rig, 0.1)
    assert len(calls) >= 3  # the failed step, then its two half steps (and any later steps)
    assert rig.last_solve["converged"]
    assert rig._last_result.converged
    assert float(np.linalg.norm(rig._last_result.net_force_n)) < 5.0
    assert not rig.safety_events


def test_friction_on_the_subject_holds_the_fingertips_while_the_arm_slides_on(tmp_path):
    """On a flat top, frictionless fingertips slide along with the arm (4 mm here, measured);
    with friction they stay where they touched and the soft fingers bend instead."""
    import trimesh

    slab = tmp_path / "slab.ply"
    trimesh.creation.box(extents=(0.2, 0.2, 0.1)).export(slab)
    subject = SubjectConfig(
        kind="mesh",
        mesh=str(slab),
        pose=SubjectPose((0.5, 0.0, 0.15)),
        hair_thickness_m=0.0,
        friction_coefficient=0.8,
    )
    config = SimRigConfig(camera=CameraConfig().resized(106, 60))
    rig = SimRig(config, SafetyLimits(), pose(HOME), subject=subject, moe=MOE)
    top = np.array([0.5, 0.0, 0.2 + MOE.finger.length_m])
    rig.arm.move_linear(pose(top + up(0.001)), 0.1, 0.5)
    run_until_still(rig, 0.1)
    rig.arm.move_linear(pose(top - up(0.002)), 0.02, 0.5)
    run_until_still(rig, 0.1)
    before = rig.ground_truth.contacts[-1]
    rig.arm.move_linear(pose(top - up(0.002) + [0.004, 0.0, 0.0]), 0.01, 0.5)
    run_until_still(rig, 0.1)
    after = rig.ground_truth.contacts[-1]
    # (The box's float32 mesh field leaves a force imbalance of a few 1e-4 N on flat faces.)
    assert rig.last_solve["residual_n"] < 1e-3 and after.stamp_s > before.stamp_s + 0.3
    travel = after.points_base_m.mean(axis=0) - before.points_base_m.mean(axis=0)
    assert abs(travel[0]) < 0.001, travel
    assert after.force_n[0] < -5e-4  # the bent fingers pull the tool back (about 1 mN)


def test_a_joint_move_unwinds_a_wrist_near_its_limit():
    rig = make_rig()
    arm = rig._raw_arm
    q = arm.q.copy()
    q[5] -= 2 * np.pi  # the same pose with the last wrist joint a turn round, near its limit
    arm.q = q
    assert abs(arm.q[5]) > 1.5 * np.pi
    target = pose((0.45, 0.05, 0.4), (math.pi, 0.0, 0.3))
    arm.move_joint(target, 0.1, 0.5)
    run_until_still(rig, 0.02)
    assert abs(arm.q[5]) < 1.5 * np.pi
    np.testing.assert_allclose(rig.arm.state().T_base_tcp, target, atol=1e-6)
    # A line move keeps to the nearest solution: it does not turn a joint round on its own.
    arm.move_linear(pose((0.45, 0.0, 0.38), (math.pi, 0.0, 0.3)), 0.1, 0.5)
    before = arm.q[5]
    run_until_still(rig, 0.02)
    assert abs(arm.q[5] - before) < 0.2
