"""Simulated D405: markers project where the model says, hair and gown hide them, depth noise."""

import numpy as np
import pytest
from scipy import ndimage

from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.sim.camera import (
    SceneMesh,
    depth_noise_std_m,
    finger_mesh,
    project,
    render,
    strands_around_fingers,
)
from moecare_tasks.sim.settings import CameraConfig, SubjectConfig, SubjectPose
from moecare_tasks.sim.subjects import build_subject

CAMERA = CameraConfig().resized(424, 240)


@pytest.fixture(scope="module")
def model():
    return MoeModel(MoeParams())


def fingers(model, result) -> SceneMesh:
    markers = model.rest_surface_m[model.marker_vertex_ids]
    return finger_mesh(result.surface_m, model.surface_faces, model.rest_surface_m, markers)


def red_mask(color: np.ndarray) -> np.ndarray:
    c = color.astype(int)
    return (c[..., 0] > 60) & (c[..., 0] > 2.5 * c[..., 1]) & (c[..., 0] > 2.5 * c[..., 2])


def test_rendered_markers_project_where_the_model_says(model):
    result = model.solve(np.array([0.003, 0.0, -0.002, 0.001]))
    T_moe_cam = CAMERA.T_moe_cam()
    color, depth = render(CAMERA, T_moe_cam, [fingers(model, result)])
    assert color.shape == (240, 424, 3) and color.dtype == np.uint8
    assert depth.shape == (240, 424) and depth.dtype == np.float32
    mask = red_mask(color)
    labels, n = ndimage.label(mask)
    assert n == len(result.marker_m) == 14  # every marker is a separate visible blob
    sizes = ndimage.sum(mask, labels, range(1, n + 1))
    assert sizes.min() >= 6  # several pixels even at half resolution
    centroids = np.array(ndimage.center_of_mass(mask, labels, range(1, n + 1)))[:, ::-1]
    T_cam_moe = np.linalg.inv(T_moe_cam)
    markers_cam = result.marker_m @ T_cam_moe[:3, :3].T + T_cam_moe[:3, 3]
    uv = project(CAMERA.K(), markers_cam)
    error_px = np.linalg.norm(uv[:, None] - centroids[None], axis=2).min(axis=1)
    assert error_px.max() < 1.0
    # Depth over each blob is the marker's depth (no noise requested), within the range.
    nearest = np.linalg.norm(uv[:, None] - centroids[None], axis=2).argmin(axis=1)
    blob_depth = ndimage.median(depth, labels, nearest + 1)
    np.testing.assert_allclose(blob_depth, markers_cam[:, 2], atol=1.5e-3)
    assert markers_cam[:, 2].min() >= CAMERA.min_range_m


def scalp_pose(subject) -> np.ndarray:
    """MOE straight down over the top of the head with the fingertips 1 mm above the scalp."""
    v = subject.ground_truth.surface.vertices
    top = v[np.argmax(v[:, 2])]
    return SubjectPose((top[0], top[1], top[2] + 0.08 + 0.001), (np.pi, 0.0, 0.0)).matrix()


def test_hair_locks_around_the_fingers_hide_markers(model):
    result = model.solve(np.zeros(4))
    hairy = build_subject(SubjectConfig(seed=1, n_hair_strands=300))
    T_s_moe = scalp_pose(hairy)
    T_s_cam = T_s_moe @ CAMERA.T_moe_cam()
    moe = fingers(model, result)
    on_head = moe.transformed(T_s_moe)
    bare_color, _ = render(CAMERA, T_s_cam, [on_head, *hairy.visuals])
    locks = strands_around_fingers(
        np.random.default_rng(0), (-0.015, 0.015), 0.08, 0.009, 3, 0.02, 0.0004, np.zeros(3)
    )
    scene = [
        on_head,
        *hairy.visuals,
        hairy.strands.draped_over(on_head).mesh(),
        locks.draped_over(moe).transformed(T_s_moe).mesh(),
    ]
    hair_color, _ = render(CAMERA, T_s_cam, scene)
    bare, hidden = red_mask(bare_color).sum(), red_mask(hair_color).sum()
    assert bare > 300
    assert hidden < 0.97 * bare
    # Draped strands stay outside the fingers.
    draped = hairy.strands.draped_over(on_head)
    moved = np.linalg.norm(draped.centrelines_m - hairy.strands.centrelines_m, axis=-1) > 0
    assert moved.any()


def test_gown_hides_fingertip_markers(model):
    result = model.solve(np.zeros(4))
    config = SubjectConfig(kind="arm", seed=1, gown_gap_m=0.015, gown_fold_amplitude_m=0.002)
    gowned = build_subject(config)
    bare = build_subject(SubjectConfig(kind="arm", seed=1, cover="none"))
    top = np.array([[-0.08, 0.0, 0.1]])
    d, _ = bare.sdf(top)
    top[0, 2] -= d[0]  # on the skin above the upper arm
    T_s_moe = SubjectPose(tuple(top[0] + [0, 0, 0.08 + 0.001]), (np.pi, 0.0, 0.0)).matrix()
    T_s_cam = T_s_moe @ CAMERA.T_moe_cam()
    moe = fingers(model, result).transformed(T_s_moe)
    with_gown, _ = render(CAMERA, T_s_cam, [moe, *gowned.visuals])
    without, _ = render(CAMERA, T_s_cam, [moe, *bare.visuals])
    seen_bare = ndimage.label(red_mask(without))[1]
    seen_gown = ndimage.label(red_mask(with_gown))[1]
    assert seen_bare == 14
    assert seen_gown <= 12  # at least the tip marker of each finger is under the gown


def wall(distance_m: float) -> SceneMesh:
    """A large plane facing the camera at `distance_m` (camera frame)."""
    h = 1.0
    v = np.array(
        [[-h, -h, distance_m], [h, -h, distance_m], [h, h, distance_m], [-h, h, distance_m]]
    )
    return SceneMesh(v, np.array([[0, 1, 2], [0, 2, 3]]), np.full((4, 3), 0.5))


def test_depth_noise_follows_the_d405_stereo_model():
    rng = np.random.default_rng(0)
    _, depth = render(CAMERA, np.eye(4), [wall(0.1)], rng)
    sigma = depth_noise_std_m(CAMERA, np.array(0.1))
    assert 5e-5 < sigma < 5e-4  # the D405's sub-millimetre order at 10 cm
    assert np.all(depth > 0)
    assert np.std(depth) == pytest.approx(sigma, rel=0.1)
    assert np.mean(depth) == pytest.approx(0.1, abs=2e-5)
    _, far = render(CAMERA, np.eye(4), [wall(0.2)], rng)
    assert np.std(far) == pytest.approx(4 * sigma, rel=0.1)  # grows with z^2


def test_depth_is_invalid_below_the_minimum_range_and_on_misses():
    _, near = render(CAMERA, np.eye(4), [wall(0.05)])
    assert np.all(near == 0.0)
    _, nothing = render(CAMERA, np.eye(4), [wall(-0.1)])  # behind the camera
    assert np.all(nothing == 0.0)


def test_resized_camera_keeps_the_field_of_view():
    full = CameraConfig()
    half = full.resized(424, 240)
    point = np.array([[0.02, -0.01, 0.1]])
    np.testing.assert_allclose(project(half.K(), point) + 0.5, (project(full.K(), point) + 0.5) / 2)
