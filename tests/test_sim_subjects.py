"""Subjects: the canonical head, seeded random heads, user meshes, hair, the arm and gown."""

import numpy as np
import pytest
import trimesh

from moecare_tasks.canonical_head import head_hair_weight
from moecare_tasks.errors import InputError
from moecare_tasks.sim.settings import ArmShapeConfig, HeadShapeConfig, SubjectConfig, SubjectPose
from moecare_tasks.sim.subjects import (
    DRAPE_BLEND_M,
    _smooth_head_arrays,
    build_subject,
    canonical_head,
    mesh_hair_weight,
    random_arm,
    random_head,
)


def test_canonical_head_is_the_closed_fsaverage_scalp_in_metres():
    head = canonical_head()
    assert 1900 <= len(head.vertices) <= 2200
    assert head.is_watertight and head.volume > 0
    assert 0.15 < head.extents[0] < 0.2  # ear to ear, m
    assert 0.2 < head.extents[1] < 0.25  # nose to back, m


def test_random_heads_are_seeded_smooth_closed_and_within_ranges():
    config = HeadShapeConfig()
    a = random_head(config, np.random.default_rng(3))
    b = random_head(config, np.random.default_rng(3))
    c = random_head(config, np.random.default_rng(4))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[2], b[2])
    assert not np.allclose(a[0], c[0])

    canonical = random_head(HeadShapeConfig(randomize=False), np.random.default_rng(0))[0]
    vertices, faces, T_jitter, params = a
    scale = np.asarray(params["scale"])
    lo, hi = config.scale_range
    assert np.all((scale >= lo) & (scale <= hi))
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    # The bumps: a displacement of a few mm at most, varying smoothly over the surface.
    scaled = trimesh.Trimesh(canonical * scale, faces, process=False)
    bump = np.sum((vertices - scaled.vertices) * scaled.vertex_normals, axis=1)
    assert np.abs(bump).max() <= config.n_bumps * config.bump_amplitude_m
    assert np.abs(bump).max() > 0.5 * config.bump_amplitude_m
    edges = mesh.edges_unique
    edge_length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    slope = np.abs(bump[edges[:, 0]] - bump[edges[:, 1]]) / edge_length
    assert np.max(slope) < 0.2  # bumps of mm over cm: no creases
    # Pose jitter within its bounds.
    jitter = np.asarray(params["jitter_rpy_rad"])
    assert np.all(np.abs(jitter) <= np.asarray(config.pose_jitter_rad))
    assert np.all(np.abs(T_jitter[:3, 3]) <= config.pose_jitter_m)


def test_head_subject_places_hair_layer_and_strands():
    pose = SubjectPose((0.5, 0.1, 0.2), (0.0, 0.0, 0.3))
    subject = build_subject(SubjectConfig(seed=2, pose=pose, n_hair_strands=50))
    assert subject.layer_thickness_m == pytest.approx(0.005)
    (skin_and_hair,) = subject.visuals
    strands = subject.strands.mesh()
    assert len(strands.faces) == 50 * 11 * 6  # 11 segments x 3 sides x 2 triangles
    # The hair surface stands off the bald scalp by the thickness where hair grows.
    truth = subject.ground_truth
    region = truth.region_mask
    offset = np.linalg.norm(skin_and_hair.vertices_m - truth.surface.vertices, axis=1)
    assert np.median(offset[region]) == pytest.approx(0.005, abs=1e-4)
    # Strands lie outside the bald head (SDF in the subject frame, positive outside).
    d, _ = subject.sdf(strands.vertices_m)
    assert np.percentile(d, 5) > 0.0
    # The placement: pose times a small seeded jitter.
    np.testing.assert_allclose(truth.T_base_subject[:3, 3], pose.position_m, atol=0.02)
    # Bald: no layer, no strands.
    bald = build_subject(SubjectConfig(seed=2, hair_thickness_m=0.0))
    assert bald.layer_thickness_m == 0.0 and bald.strands is None


def test_head_sdf_is_negative_inside_and_matches_the_surface():
    subject = build_subject(SubjectConfig(seed=5))
    surface = subject.ground_truth.surface
    d_centre, _ = subject.sdf(np.zeros((1, 3)))
    assert d_centre[0] < -0.05
    points = surface.vertices[::50] + surface.vertex_normals[::50] * 0.01
    d, n = subject.sdf(points)
    np.testing.assert_allclose(d, 0.01, atol=1.5e-3)
    assert np.all(np.sum(n * surface.vertex_normals[::50], axis=1) > 0.8)


def test_user_mesh_loads_and_is_placed(tmp_path):
    path = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=3, radius=0.1).export(path)
    pose = SubjectPose((0.4, 0.0, 0.1), (0.0, 0.0, 0.0))
    subject = build_subject(SubjectConfig(kind="mesh", mesh=str(path), pose=pose))
    d, _ = subject.sdf(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.15]]))
    assert d[0] == pytest.approx(-0.1, abs=2e-3) and d[1] == pytest.approx(0.05, abs=2e-3)
    np.testing.assert_allclose(
        subject.ground_truth.surface_base().centroid, (0.4, 0, 0.1), atol=1e-9
    )
    assert subject.ground_truth.region_mask.any()  # above the canonical hairline, mapped


def test_a_head_mesh_of_another_size_and_origin_has_hair_where_the_canonical_head_has():
    canonical, _ = _smooth_head_arrays()
    where = head_hair_weight(canonical) > 0.5
    bigger = canonical * [1.1, 1.05, 1.12] + [0.02, -0.01, -0.03]
    assert np.mean((mesh_hair_weight(bigger) > 0.5) == where) > 0.99
    hair = mesh_hair_weight(bigger)
    nose, crown, nape = np.argmax(bigger[:, 0]), np.argmax(bigger[:, 2]), np.argmin(bigger[:, 0])
    assert hair[nose] == 0.0 and hair[crown] == 1.0 and hair[nape] == 1.0


def test_a_user_mesh_with_flipped_faces_is_signed_as_a_closed_one(tmp_path):
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    faces = ball.faces.copy()
    faces[::7] = faces[::7, ::-1]  # every seventh face wound the wrong way
    path = tmp_path / "ball.ply"
    trimesh.Trimesh(ball.vertices, faces, process=False).export(path)
    pose = SubjectPose((0.4, 0.0, 0.1), (0.0, 0.0, 0.0))
    subject = build_subject(SubjectConfig(kind="mesh", mesh=str(path), pose=pose))
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(500, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    radii = rng.uniform(0.05, 0.15, 500)
    d, _ = subject.sdf(directions * radii[:, None])
    np.testing.assert_allclose(d, radii - 0.1, atol=2e-3)


def test_bad_user_meshes_are_rejected_clearly(tmp_path):
    with pytest.raises(InputError, match="not found"):
        build_subject(SubjectConfig(kind="mesh", mesh=str(tmp_path / "missing.stl")))
    with pytest.raises(InputError, match=r"subject\.mesh is empty"):
        build_subject(SubjectConfig(kind="mesh"))
    open_box = trimesh.creation.box((0.1, 0.1, 0.1))
    open_box.update_faces(np.arange(len(open_box.faces)) != 0)
    path = tmp_path / "open.stl"
    open_box.export(path)
    with pytest.raises(InputError, match="not closed"):
        build_subject(SubjectConfig(kind="mesh", mesh=str(path)))
    path = tmp_path / "millimetres.obj"
    trimesh.creation.icosphere(radius=100.0).export(path)
    with pytest.raises(InputError, match="metres"):
        build_subject(SubjectConfig(kind="mesh", mesh=str(path)))
    path = tmp_path / "garbage.ply"
    path.write_text("not a mesh")
    with pytest.raises(InputError):
        build_subject(SubjectConfig(kind="mesh", mesh=str(path)))


def test_arm_under_gown_is_seeded_within_ranges_and_covered():
    config = SubjectConfig(kind="arm", seed=7)
    subject = build_subject(config)
    truth = subject.ground_truth
    assert truth.params == random_arm(config.arm, np.random.default_rng(7))  # seeded
    assert truth.params != random_arm(config.arm, np.random.default_rng(8))
    ranges = ArmShapeConfig()
    for name, value in truth.params.items():
        lo, hi = getattr(ranges, name)
        assert lo <= value <= hi
    assert truth.surface.is_watertight
    assert subject.layer_thickness_m == pytest.approx(config.gown_thickness_m)
    # The skin mesh lies on the SDF's zero level; the gown floats loosely outside it (closer
    # by at most a quarter of the blend where it eases onto what it spans), runs on past the
    # wrist, and spans the inside of the elbow's bend farther out than the gap.
    d_skin, _ = subject.sdf(truth.surface.vertices[::20])
    assert np.max(np.abs(d_skin)) < 1.5e-3
    gown = subject.visuals[1]
    on_gown = gown.vertices_m[np.unique(gown.faces)]
    d_gown, _ = subject.sdf(on_gown)
    low = config.gown_gap_m - config.gown_fold_amplitude_m - DRAPE_BLEND_M / 4 - 2e-3
    assert d_gown.min() > low
    assert abs(np.median(d_gown) - config.gown_gap_m) < config.gown_fold_amplitude_m
    wrist, elbow = subject.axis_m[0], subject.axis_m[1]
    forearm = (wrist - elbow) / np.linalg.norm(wrist - elbow)
    along = (on_gown - elbow) @ forearm
    assert along.max() > np.linalg.norm(wrist - elbow) - config.gown_sleeve_end_m - 0.01
    half = truth.params["elbow_flexion_rad"] / 2
    inner = np.array([-np.sin(half), np.cos(half)])  # the bisector into the bend
    into_bend = on_gown[np.linalg.norm(on_gown[:, :2] - 0.06 * inner, axis=1) < 0.02]
    assert truth.params["elbow_flexion_rad"] > 0.5 and len(into_bend)  # seed 7 bends
    assert subject.sdf(into_bend)[0].max() > config.gown_gap_m + config.gown_fold_amplitude_m
    assert truth.region_mask.mean() > 0.5  # most of the arm is under the sleeve
    d_elbow, _ = subject.sdf(np.zeros((1, 3)))
    assert d_elbow[0] < -0.03
