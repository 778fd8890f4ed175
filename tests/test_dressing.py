"""Dressing: the simulated sleeve, a mesh arm under a gown, the sleeve's path and following it."""

from __future__ import annotations

import json

import numpy as np
import py_trees
import pytest
import trimesh
from py_trees.common import Status

from moecare_tasks.errors import InputError
from moecare_tasks.rigs.interfaces import MountConfig, SafetyLimits
from moecare_tasks.rigs.mock import MockRig, MockRigConfig
from moecare_tasks.sim import shapes
from moecare_tasks.sim.settings import SleeveConfig, SubjectConfig
from moecare_tasks.sim.sleeve import ArmAxis, Sleeve
from moecare_tasks.sim.subjects import build_subject
from perception.priors import ElbowArmPrior, PlacedPrior, SpherePrior
from perception.sleeve_path import SleevePath, plan_sleeve_path
from skills import keys
from skills.base import SkillContext
from skills.dressing import FollowPath

RADIUS_M = 0.05


def straight_arm() -> tuple[shapes.TaperedCapsule, ArmAxis]:
    """A straight arm of radius 5 cm along +x from the origin (its distal end) to x = 0.5 m."""
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]  # capsule z along +x
    sdf = shapes.TaperedCapsule(pose=pose, radius_0_m=RADIUS_M, radius_1_m=RADIUS_M, length_m=0.5)
    return sdf, ArmAxis(np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]))


def sleeve_on(sdf, axis, **config) -> Sleeve:
    return Sleeve(SleeveConfig(**config), sdf, 0.0, axis, np.eye(4))


def pull(sleeve: Sleeve, heights_m, xs_m) -> list:
    """Step the sleeve with the held edge at (x, 0, height) in turn; the states."""
    states = []
    for x, z in zip(xs_m, heights_m, strict=True):
        sleeve.step(True, np.array([x, 0.0, z]), 0.02)
        states.append(sleeve.state)
    return states


def test_the_opening_enters_only_past_the_hand_and_its_tension_grows_with_stretch():
    sdf, axis = straight_arm()
    circumference = 2 * np.pi * RADIUS_M
    # Held above the middle of the arm from the start: the arm is not in the opening.
    beside = sleeve_on(sdf, axis, rest_circumference_m=circumference)
    assert all(s.tension_n == 0 and not s.on_arm for s in pull(beside, [0.1] * 3, [0.25] * 3))
    tensions = []
    for height in (0.01, 0.02, 0.04, 0.06):
        sleeve = sleeve_on(sdf, axis, rest_circumference_m=circumference, max_strain=2.0)
        xs = np.linspace(-0.1, 0.25, 30)
        states = pull(sleeve, [RADIUS_M + height] * 30, xs)
        assert states[-1].on_arm and sleeve.n_catches == 0
        tensions.append(states[-1].tension_n)
        # The held point's extra loop: 2 sqrt(d^2 - r^2) less the arc it skips.
        d = RADIUS_M + height
        loop = 2 * np.sqrt(d**2 - RADIUS_M**2) + RADIUS_M * (
            2 * np.pi - 2 * np.arccos(RADIUS_M / d)
        )
        assert states[-1].loop_m == pytest.approx(loop, rel=0.02)
    assert np.all(np.diff(tensions) > 0) and tensions[0] > 0
    # The tension pulls the held point towards the arm (down), and drags back along it.
    force = sleeve.state.force_base_n
    assert force[2] < 0 and force[0] < 0
    # A wide opening hangs slack.
    slack = sleeve_on(sdf, axis, rest_circumference_m=1.0)
    assert pull(slack, [0.08] * 30, np.linspace(-0.1, 0.25, 30))[-1].tension_n == 0.0


def test_driving_the_edge_into_the_arm_catches_and_pulling_on_snags_until_drawn_back():
    sdf, axis = straight_arm()
    sleeve = sleeve_on(sdf, axis)
    xs = np.linspace(-0.1, 0.2, 31)
    heights = np.where(xs < 0.1, RADIUS_M + 0.015, RADIUS_M + 0.001)  # dips onto the skin
    states = pull(sleeve, heights, xs)
    assert sleeve.n_catches == 1
    caught = [s for s in states if s.caught]
    assert caught and all(s.progress_m == pytest.approx(caught[0].progress_m) for s in caught)
    assert np.linalg.norm(caught[-1].force_base_n) > np.linalg.norm(caught[0].force_base_n)
    assert sleeve.dressed_fraction < 0.25
    # Drawn back clear of the skin, the opening is freed and slides on.
    back = pull(sleeve, [RADIUS_M + 0.015] * 2, [0.05, 0.06])
    assert not back[-1].caught and sleeve.n_catches == 1


def test_a_hand_beside_the_hanging_opening_misses_it():
    sdf, axis = straight_arm()
    xs = np.linspace(-0.1, 0.25, 30)
    for side_m, enters in ((0.03, True), (0.06, False)):
        sleeve = sleeve_on(sdf, axis, entry_tolerance_m=0.04)
        for x in xs:
            sleeve.step(True, np.array([x, side_m, RADIUS_M + 0.02]), 0.02)
        assert sleeve.state.on_arm == enters and sleeve.n_misses == int(not enters)
    # Held below the hand, the opening hangs beneath it: a miss too.
    sleeve = sleeve_on(sdf, axis)
    pull(sleeve, [-(RADIUS_M + 0.02)] * 30, xs)
    assert sleeve.n_misses == 1 and sleeve.dressed_fraction == 0.0


def test_an_opening_too_narrow_for_the_hand_catches():
    sdf, axis = straight_arm()
    sleeve = sleeve_on(sdf, axis, rest_circumference_m=0.2, max_strain=0.3)
    pull(sleeve, [RADIUS_M + 0.02] * 20, np.linspace(-0.1, 0.1, 20))
    assert sleeve.n_catches == 1


def bent_arm(elbow_rad: float) -> PlacedPrior:
    arm = ElbowArmPrior(0.31, 0.25, (0.05, 0.038, 0.027), elbow_rad)
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 0.165]
    return PlacedPrior(arm, T)


def test_the_path_follows_a_bent_elbow_at_the_clearance():
    arm = bent_arm(0.9)
    axis = arm.prior.axis_m[::-1] + arm.translation_m
    path = plan_sleeve_path(axis, arm.prior.radii_m[::-1], arm.sdf, 0.015, spacing_m=0.01)
    held = path.held_points()
    on_arm = (path.arc_m >= 0) & (path.arc_m <= path.arm_length_m)
    # Held at the clearance above the arm wherever the arm is (the elbow's inside included),
    # never closer, and above the axis.
    clearance = arm.sdf(held[on_arm])
    assert clearance.min() >= 0.015 - 1e-3 and np.median(clearance) == pytest.approx(
        0.015, abs=1e-3
    )
    assert np.all(held[:, 2] > path.stations_m[:, 2])
    # Over the hand, where an opening catches most, 1 cm farther.
    hand = (path.arc_m >= 0) & (path.arc_m <= 0.06)
    np.testing.assert_allclose(arm.sdf(held[hand]), 0.025, atol=1e-3)
    # The forearm stations turn with the elbow: beyond the hand they run on the forearm's line.
    forearm = np.array([np.cos(0.9), np.sin(0.9), 0.0])
    start = path.stations_m[0] - arm.translation_m
    assert np.cross(start / np.linalg.norm(start), forearm) == pytest.approx(np.zeros(3), abs=1e-6)
    assert path.fraction(int(np.argmax(path.arc_m))) == 1.0


def arm_service(nominal: PlacedPrior, truth: PlacedPrior):
    """A surface service on the `nominal` arm prior and the upward-facing skin of `truth`
    (about 1 cm apart) to probe."""
    from perception.gp_surface import GpConfig
    from perception.priors import surface_samples
    from perception.surface_service import SurfaceService, SurfaceServiceConfig

    service = SurfaceService(
        SurfaceServiceConfig(gp=GpConfig()),
        nominal.prior,
        nominal.T_base_prior,
        lambda p: np.ones(len(p), bool),
    )
    points, normals = surface_samples(truth, 0.01, max_points=4000, seed=1)
    return service, points[normals[:, 2] > 0.5]


def test_the_registered_arm_prior_bends_the_path(tmp_path):
    truth, nominal = bent_arm(0.95), bent_arm(0.5)
    service, top = arm_service(nominal, truth)
    rng = np.random.default_rng(0)
    for _ in range(4):
        probe = top[rng.choice(len(top), 1)]
        near = top[np.linalg.norm(top - probe, axis=1) < 0.02]
        service.update_surface(near, np.array([0.0, 0.0, -1.0]))
    axis, radii = service.arm_axis()
    wrist_truth = truth.prior.axis_m[-1] + truth.translation_m
    wrist_nominal = nominal.prior.axis_m[-1] + nominal.translation_m
    assert np.linalg.norm(axis[0] - wrist_truth) < 0.3 * np.linalg.norm(wrist_nominal - wrist_truth)
    path = plan_sleeve_path(axis, radii, lambda p: service.surface_clearance(p, 1.0), 0.015)
    on_arm = (path.arc_m >= 0) & (path.arc_m <= path.arm_length_m)
    assert truth.sdf(path.held_points()[on_arm]).min() > 0.005


def test_probes_go_where_the_registered_arm_is_least_certain_the_hands_end_of_the_forearm():
    from perception.registration import elbow_std_rad

    truth, nominal = bent_arm(0.8), bent_arm(0.5)
    service, top = arm_service(nominal, truth)
    local = top - truth.translation_m
    upper = top[local[:, 0] < -0.08]  # the upper arm only: the bend is not seen
    for x in (-0.1, -0.17, -0.24):
        near = upper[np.abs(upper[:, 0] - truth.translation_m[0] - x) < 0.01]
        service.update_surface(near, np.array([0.0, 0.0, -1.0]))
    assert service.elbow_std_rad == pytest.approx(0.5)
    target = service.select_probe(np.array([0.3, -0.2, 0.4]), lambda point, normal: True)
    forearm = np.array([np.cos(0.5), np.sin(0.5), 0.0])
    assert (target.point_base_m - nominal.translation_m) @ forearm > 0.12
    # Contacts on the forearm pin the bend down.
    fore = top[local @ np.array([np.cos(0.8), np.sin(0.8), 0.0]) > 0.15]
    spread = elbow_std_rad(truth.prior, np.concatenate([upper, fore]), truth.T_base_prior, 0.5)
    assert spread < 0.05


def test_the_arm_axis_probes_touch_the_ridge_outward_from_the_elbow_and_pin_the_bend():
    import dataclasses

    from perception.arm_probes import ARM_STATIONS
    from perception.probe_selection import ProbeSelectionConfig
    from perception.surface_service import SurfaceService, SurfaceServiceConfig

    truth, nominal = bent_arm(0.9), bent_arm(0.5)
    _, top = arm_service(nominal, truth)
    config = SurfaceServiceConfig(selection=ProbeSelectionConfig(strategy="arm_axis"))
    service = SurfaceService(
        config, nominal.prior, nominal.T_base_prior, lambda p: np.ones(len(p), bool)
    )
    _, elbow, wrist = truth.prior.axis_m + truth.translation_m
    along_forearm = []
    for _ in range(len(ARM_STATIONS)):
        target = service.select_probe(np.array([0.45, 0.0, 0.38]), lambda point, normal: True)
        near = top[np.linalg.norm(top[:, :2] - target.point_base_m[:2], axis=1) < 0.015]
        assert len(near), f"the probe at {target.point_base_m} is off the arm"  # it touches
        service.update_surface(near, np.array([0.0, 0.0, -1.0]))
        offset = target.point_base_m - elbow
        along_forearm.append(offset @ (wrist - elbow) / np.linalg.norm(wrist - elbow) ** 2)
    # The forearm's stations in order outward from the elbow, the last one near the wrist.
    on_forearm = [segment == "forearm" for segment, _ in ARM_STATIONS]
    forearm = [a for a, mine in zip(along_forearm, on_forearm, strict=True) if mine]
    assert forearm == sorted(forearm) and forearm[-1] == pytest.approx(0.9, abs=0.1)
    assert service.canonical_prior.elbow_rad == pytest.approx(0.9, abs=0.1)
    # Used up, the stations give way to the variance's choice.
    assert service.select_probe(np.array([0.45, 0.0, 0.38]), lambda p, n: True) is not None
    with pytest.raises(ValueError, match="'arm_axis' probe strategy needs an arm prior"):
        SurfaceService(
            dataclasses.replace(config, register_from_probes=99),
            SpherePrior((0.0, 0.0, 0.0), 0.09),
            np.eye(4),
            lambda p: np.ones(len(p), bool),
        ).select_probe(np.zeros(3), lambda p, n: True)


class Recorder:
    def __init__(self):
        self.events: list[tuple[str, dict]] = []
        self.results: dict = {}

    def event(self, kind, **fields):
        self.events.append((kind, fields))

    def set_result(self, key, value):
        self.results[key] = value


def straight_path(z_m: float = 0.35) -> SleevePath:
    """A path in free space above the mock rig's sphere, from x = 0.34 to 0.60 m."""
    arc = np.linspace(-0.06, 0.2, 14)
    n = len(arc)
    stations = np.column_stack([0.4 + arc, np.zeros(n), np.full(n, z_m - 0.05)])
    return SleevePath(
        stations, np.tile([1.0, 0, 0], (n, 1)), np.tile([0, 0, 1.0], (n, 1)), np.full(n, 0.05),
        arc, 0.2,
    )  # fmt: skip


def mock_context(**config):
    """The mock rig (MockRigConfig `config`) at a home pose and a skill context on it."""
    py_trees.blackboard.Blackboard.clear()
    home = np.eye(4)
    home[:3, :3] = np.diag([1.0, -1.0, -1.0])
    home[:3, 3] = [0.5, 0.0, 0.45]
    mount = MountConfig(finger_length_m=0.08)
    rig = MockRig(MockRigConfig(**config), mount, SafetyLimits(), home)
    recorder = Recorder()
    return rig, recorder, SkillContext(rig, None, recorder, None, mount.T_tcp_moe, 0.08, home)


def follow_on_mock(
    spike_n: float,
    spike_s: tuple[float, float],
    weight_n: float | None = None,
    lost_s: float = -1.0,
    on_arm: bool = True,
    **params,
):
    """Tick follow_path on the mock rig with a force spike between two rig times (and, with
    `weight_n`, the fingers closed on a sleeve of that weight that is lost at `lost_s`); the
    skill, its statuses, the TCP's x per tick and the recorder."""
    rig, recorder, context = mock_context(
        force_spike_n=spike_n,
        force_spike_start_s=spike_s[0],
        force_spike_end_s=spike_s[1],
        sleeve_weight_n=weight_n or 0.0,
        sleeve_lost_s=lost_s,
        sleeve_on_arm=on_arm,
    )
    writer = py_trees.blackboard.Client(name="test")
    writer.register_key(keys.SLEEVE_PATH, access=py_trees.common.Access.WRITE)
    writer.set(keys.SLEEVE_PATH, straight_path())
    if weight_n is not None:
        closed = np.array([0.001, 0.0, -0.001, 0.0])
        rig.tendons.goal, rig.tendons.position = closed.copy(), closed.copy()
        writer.register_key(keys.SLEEVE_WEIGHT_N, access=py_trees.common.Access.WRITE)
        writer.set(keys.SLEEVE_WEIGHT_N, weight_n)
    skill = FollowPath("follow_path", context, **params)
    statuses, xs = [], []
    for _ in range(3000):
        skill.tick_once()
        statuses.append(skill.status)
        xs.append(rig.arm.state().T_base_tcp[0, 3])
        if skill.status != Status.RUNNING:
            break
        rig.step(0.02)
    return skill, statuses, np.array(xs), recorder


def test_a_tension_spike_stops_backs_off_and_the_path_goes_on():
    # The travel to the start takes about 8 s of rig time; the spike comes on the path.
    skill, statuses, xs, recorder = follow_on_mock(2.5, (11.0, 11.5))
    assert statuses[-1] == Status.SUCCESS
    assert skill.backoffs == 1
    backoff = [fields for kind, fields in recorder.events if kind == "sleeve_backoff"]
    assert len(backoff) == 1 and backoff[0]["snag"]  # pulled back along the path: a snag
    assert backoff[0]["offset_m"] == pytest.approx(0.004)
    # The arm went back along the path after the spike, then on to the end.
    on_path = xs[np.argmax(xs > 0.36) :]
    assert np.min(np.diff(on_path)) < -1e-4
    assert xs[-1] == pytest.approx(0.6, abs=1e-3)
    assert recorder.results["dressed_fraction"] == 1.0
    assert recorder.results["dress_backoffs"] == 1


def test_a_tension_that_stays_high_stops_at_the_limit():
    skill, statuses, _, recorder = follow_on_mock(2.5, (11.0, 1e9), max_backoffs=2)
    assert statuses[-1] == Status.FAILURE
    assert "stopped at the limit" in skill.feedback_message
    assert skill.backoffs == 3 and recorder.results["dressed_fraction"] < 1.0


def test_a_tension_at_the_shoulder_ends_the_pull_there():
    # The last waypoints: the sleeve is past done_fraction when the tension rises.
    skill, statuses, _, recorder = follow_on_mock(2.5, (16.9, 1e9))
    assert statuses[-1] == Status.SUCCESS and skill.backoffs == 0
    assert "at the shoulder" in skill.feedback_message
    assert recorder.results["dressed_fraction"] >= 0.95


def test_a_tension_above_the_limit_fails_at_once():
    skill, statuses, _, _ = follow_on_mock(5.0, (11.0, 1e9))
    assert statuses[-1] == Status.FAILURE and skill.backoffs == 0
    assert "above" in skill.feedback_message


def test_a_held_sleeve_is_followed_to_the_shoulder_and_one_that_slips_out_fails_with_why():
    # Held throughout: its weight is tared away at the start and the pull goes on.
    skill, statuses, _, recorder = follow_on_mock(0.0, (-1.0, -1.0), weight_n=0.5)
    assert statuses[-1] == Status.SUCCESS and recorder.results["sleeve_lost"] is False
    # Lost on the path (11 s: past the start): the wrist feels the weight go.
    skill, statuses, _, recorder = follow_on_mock(0.0, (-1.0, -1.0), weight_n=0.5, lost_s=11.0)
    assert statuses[-1] == Status.FAILURE
    assert "slipped out of the fingers" in skill.feedback_message
    assert recorder.results["sleeve_lost"] is True
    assert recorder.results["dressed_fraction"] < 1.0 and not skill.moving
    # Held, but the hand missed the opening: nothing drags back past the wrist.
    skill, statuses, _, recorder = follow_on_mock(0.0, (-1.0, -1.0), weight_n=0.5, on_arm=False)
    assert statuses[-1] == Status.FAILURE
    assert "not on the arm" in skill.feedback_message and "missed" in skill.feedback_message
    assert recorder.results["sleeve_lost"] is True
    assert recorder.results["dressed_fraction"] <= 0.6  # judged 0.1 m past the wrist
    # Lost on the way to the path: it does not start.
    skill, statuses, _, recorder = follow_on_mock(0.0, (-1.0, -1.0), weight_n=0.5, lost_s=1.0)
    assert statuses[-1] == Status.FAILURE
    assert "not in the fingers at the path's start" in skill.feedback_message
    assert recorder.results["dressed_fraction"] == 0.0


def grasp_on_mock(weight_n: float):
    from skills.dressing import GraspSleeve

    rig, _, context = mock_context(sleeve_weight_n=weight_n)
    skill = GraspSleeve("grasp_sleeve", context)
    reader = py_trees.blackboard.Client(name="test")
    reader.register_key(keys.SLEEVE_WEIGHT_N, access=py_trees.common.Access.READ)
    for _ in range(200):
        skill.tick_once()
        if skill.status != Status.RUNNING:
            break
        rig.step(0.02)
    return skill, reader


def test_grasp_sleeve_weighs_the_sleeve_and_fails_when_the_fingers_hold_nothing():
    skill, reader = grasp_on_mock(0.5)
    assert skill.status == Status.SUCCESS
    assert reader.get(keys.SLEEVE_WEIGHT_N) == pytest.approx(0.5)
    skill, _ = grasp_on_mock(0.0)
    assert skill.status == Status.FAILURE
    assert "no sleeve between the fingers" in skill.feedback_message


def test_the_simulated_sleeve_weighs_on_the_fingers_slips_out_when_torn_and_can_be_absent():
    sdf, axis = straight_arm()
    sleeve = sleeve_on(sdf, axis, weight_n=0.5)
    force = sleeve.step(True, np.array([-0.1, 0.0, 0.1]), 0.02)  # beyond the hand, slack
    np.testing.assert_allclose(force, [0.0, 0.0, -0.5])
    # Driven into the arm and pulled on, the snag tears the edge out of the fingers.
    sleeve = sleeve_on(sdf, axis, hold_force_n=3.0)
    xs = np.linspace(-0.1, 0.3, 41)
    states = pull(sleeve, np.where(xs < 0.1, RADIUS_M + 0.015, RADIUS_M + 0.001), xs)
    assert states[-1].slipped and not states[-1].held and states[-1].tension_n == 0.0
    assert sleeve.max_force_n <= 3.0 and sleeve.dressed_fraction < 0.25
    # On the arm, even slack, the fabric drags back along it as it slides.
    slack = sleeve_on(sdf, axis, rest_circumference_m=1.0, weight_n=0.5)
    pull(slack, [RADIUS_M + 0.02] * 20, np.linspace(-0.1, 0.2, 20))
    assert slack.state.on_arm and slack.state.tension_n == 0.0
    assert slack.state.force_base_n[0] == pytest.approx(-0.3 * 0.5)
    # Closed on nothing: no weight, no pull, no progress.
    none = sleeve_on(sdf, axis, handed_over=False)
    states = pull(none, [RADIUS_M + 0.015] * 20, np.linspace(-0.1, 0.3, 20))
    assert all(s.slipped and s.tension_n == 0 for s in states)
    assert none.dressed_fraction == 0.0


def arm_mesh(tmp_path, scale: float = 1.0, holes: bool = False):
    """The seeded parametric arm's skin as a PLY in the arm frame (optionally mm or open)."""
    subject = build_subject(SubjectConfig(kind="arm", seed=3))
    mesh = subject.ground_truth.surface.copy()
    if holes:
        mesh.update_faces(np.arange(len(mesh.faces)) % 50 != 0)
    mesh.apply_scale(scale)
    path = tmp_path / "arm.ply"
    mesh.export(path)
    return path, subject


def test_a_mesh_arm_under_a_gown_builds_like_the_parametric_arm(tmp_path):
    path, parametric = arm_mesh(tmp_path)
    subject = build_subject(SubjectConfig(kind="mesh", mesh=str(path), cover="gown", seed=3))
    assert subject.layer_thickness_m == pytest.approx(SubjectConfig().gown_thickness_m)
    assert len(subject.visuals) == 2  # skin and gown
    assert subject.strands is None
    # Its axis (wrist end, elbow, shoulder end) from the mesh: the ends reach the caps.
    np.testing.assert_allclose(subject.axis_m[1], 0.0)
    for end, cap_radius in ((0, "wrist_radius_m"), (2, "shoulder_radius_m")):
        gap = np.linalg.norm(subject.axis_m[end] - parametric.axis_m[end])
        assert gap <= parametric.ground_truth.params[cap_radius] + 0.01
    # The sleeve goes on it: held above the axis, it enters past the hand and stretches.
    axis = ArmAxis(subject.axis_m)
    sleeve = Sleeve(SleeveConfig(), subject.sdf, subject.layer_thickness_m, axis, np.eye(4))
    for s in np.linspace(-0.05, axis.length_m, 60):
        centre, _ = axis.at(s)
        sleeve.step(True, centre + np.array([0.0, 0.0, 0.1]), 0.1)
    assert sleeve.dressed_fraction == pytest.approx(1.0) and sleeve.max_tension_n > 0
    # Bare, the same mesh has no gown.
    bare = build_subject(SubjectConfig(kind="mesh", mesh=str(path), cover="none"))
    assert bare.layer_thickness_m == 0.0 and len(bare.visuals) == 1


def test_a_sculpted_arm_mesh_the_project_does_not_ship_is_worn_under_a_gown(tmp_path):
    from moecare_tasks.benches.arm_meshes import write_sculpted_arm

    path, _ = write_sculpted_arm(tmp_path, 201, 0.87)
    subject = build_subject(SubjectConfig(kind="mesh", mesh=str(path), cover="gown", seed=1))
    assert subject.ground_truth.surface.is_watertight
    assert subject.ground_truth.params["elbow_flexion_rad"] == pytest.approx(0.87, abs=0.05)
    # Its sections are ellipses, not the prior's circles: wider across than deep at the wrist.
    wrist = subject.axis_m[0] * (1 - 0.1 / np.linalg.norm(subject.axis_m[0]))
    across = np.cross([0.0, 0.0, 1.0], subject.axis_m[0] / np.linalg.norm(subject.axis_m[0]))
    width = -subject.sdf(wrist[None] + np.linspace(0, 0.06, 61)[:, None] * across)[0]
    height = -subject.sdf(wrist[None] + np.linspace(0, 0.06, 61)[:, None] * [0, 0, 1.0])[0]
    assert (width > 0).sum() > (height > 0).sum() + 3


def test_bad_arm_meshes_and_covers_are_rejected_clearly(tmp_path):
    path, _ = arm_mesh(tmp_path, holes=True)
    with pytest.raises(InputError, match=r"arm\.ply is not closed"):
        build_subject(SubjectConfig(kind="mesh", mesh=str(path), cover="gown"))
    path, _ = arm_mesh(tmp_path, scale=1000.0)
    with pytest.raises(InputError, match=r"arm\.ply is .* across; it must be in metres") as info:
        build_subject(SubjectConfig(kind="mesh", mesh=str(path), cover="gown"))
    assert "an arm about 0.6 m long" in info.value.hint
    sphere = tmp_path / "ball.ply"
    trimesh.creation.icosphere(radius=0.1).export(sphere)
    with pytest.raises(InputError, match=r"ball\.ply does not look like an arm") as info:
        build_subject(SubjectConfig(kind="mesh", mesh=str(sphere), cover="gown"))
    assert "shoulder along -x" in info.value.hint
    with pytest.raises(ValueError, match="valid covers are hair or none for a head"):
        SubjectConfig(kind="head", cover="gown")
    assert SubjectConfig(kind="arm").resolved_cover == "gown"
    assert SubjectConfig(kind="head").resolved_cover == "hair"


def test_the_dressing_tree_dresses_on_the_mock_rig_and_its_trajectory_shows_the_pull(
    mock_session,
):
    outcome = mock_session("dressing", "n_probes=3").run()
    assert outcome.status == "success"
    metrics = json.loads((outcome.folder / "metrics.json").read_text())
    assert metrics["dressed_fraction"] == 1.0 and metrics["n_catches"] == 0
    assert metrics["dress_backoffs"] == 0 and metrics["dress_time_s"] > 0
    trajectory = np.load(outcome.folder / "trajectory.npz")
    phases = list(trajectory["phase"])
    assert "dress" in phases
    # The pull comes after the probes' presses, and the arm goes home after it.
    assert phases.index("dress") > len(phases) - 1 - phases[::-1].index("press")
    assert phases[-1] in ("travel", "idle")


def test_run_check_refuses_a_bad_arm_mesh_with_exit_2(tmp_path, capsys):
    from moecare_tasks.cli import main

    ball = tmp_path / "ball.ply"
    trimesh.creation.icosphere(radius=0.1).export(ball)
    millimetres = tmp_path / "arm_mm.ply"
    trimesh.creation.capsule(height=500.0, radius=40.0).export(millimetres)
    for path, says in ((ball, "does not look like an arm"), (millimetres, "must be in metres")):
        sets = ["subject.kind=mesh", f"subject.mesh={path}", "subject.cover=gown"]
        argv = ["run", "dressing", "--check", *[a for s in sets for a in ("--set", s)]]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"subject.mesh: subject mesh {path}" in err and says in err
