"""The finger-template calibration: recovering known marker offsets and camera mount from views
of the free fingers, the calibration file and its refusals, and the template perception fits."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from moecare_tasks.errors import InputError
from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.moe.params import FingerParams, MoeParams
from moecare_tasks.sim.camera import finger_mesh, render
from moecare_tasks.sim.settings import CameraConfig, VariationConfig
from moecare_tasks.sim.variation import draw_variation
from moecare_tasks.template_calibration import (
    CLOUD_POINTS,
    MarkerFrames,
    TemplateCalibration,
    TemplateView,
    finger_cloud,
    fit_markers_and_mount,
    identify_markers,
    load_template_calibration,
    template_fingerprint,
)
from perception import poses

POSTURES = [np.zeros(4), np.array([0.002, 0.0, -0.002, 0.0]), np.array([0.0, 0.002, 0.0, -0.002])]
GRAVITIES = [np.array([0.0, 0.0, 9.81]), np.array([0.0, 8.0, 5.7]), np.array([8.0, 0.0, 5.7])]


def _views(model, points, T_moe_cam, rng, noise_m=5e-5):
    """Views of the free fingers with the markers at `points` seen from `T_moe_cam`, and the
    free surfaces."""
    views, surfaces = [], []
    for g in GRAVITIES:
        for u in POSTURES:
            surface = model.solve(u, gravity_m_s2=g).surface_m
            seen = poses.apply(poses.invert(T_moe_cam), points.at(surface))
            seen = seen + rng.normal(0.0, noise_m, seen.shape)
            seen[rng.random(len(seen)) < 0.1] = np.nan  # some markers hidden
            views.append(TemplateView(u, g, seen))
            surfaces.append(surface)
    return views, surfaces


@pytest.fixture(scope="module")
def recovered():
    """Markers and mount varied (the default magnitudes, 0.7 mm and 1 mm / 0.5 deg per axis),
    the fingers' size and stiffness nominal, fitted from nine noisy views."""
    # A coarse free-shape grid: each posture solved in one step from the straight fingers.
    params = MoeParams(
        finger=dataclasses.replace(FingerParams(), n_markers=4), free_grid_step_m=0.002
    )
    model = MoeModel(params)
    camera = CameraConfig()
    drawn = draw_variation(VariationConfig(seed=5), len(model.marker_vertex_ids))
    points = drawn.marker_points(model)
    T_true = drawn.T_moe_cam(camera)
    views, surfaces = _views(model, points, T_true, np.random.default_rng(0))
    frames = MarkerFrames(model.rest_surface_m, model.surface_faces, model.marker_vertex_ids)
    fit = fit_markers_and_mount(frames, surfaces, views, camera.T_moe_cam())
    return model, frames, fit, points, T_true, camera


def test_calibration_recovers_marker_offsets_and_the_camera_mount(recovered):
    model, frames, fit, points, T_true, camera = recovered
    estimated = frames.points(frames.offsets(fit.coefficients)).at(model.rest_surface_m)
    truth = points.at(model.rest_surface_m)
    nominal_error = np.linalg.norm(model.rest_surface_m[model.marker_vertex_ids] - truth, axis=1)
    assert nominal_error.max() > 0.4e-3  # the variation moved the markers
    assert np.linalg.norm(estimated - truth, axis=1).max() < 0.2e-3
    delta = poses.invert(fit.T_moe_cam) @ T_true
    assert np.linalg.norm(delta[:3, 3]) < 0.3e-3
    assert np.rad2deg(Rotation.from_matrix(delta[:3, :3]).magnitude()) < 0.2
    start = poses.invert(camera.T_moe_cam()) @ T_true
    assert np.linalg.norm(start[:3, 3]) > 0.5e-3  # it started a millimetre off
    assert np.sqrt(np.mean(fit.residual**2)) < 1e-4


def _mount_error(T_fit: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """The fitted camera mount's error: shift (m) and turn (deg)."""
    delta = poses.invert(T_fit) @ T_true
    return np.linalg.norm(delta[:3, 3]), np.rad2deg(Rotation.from_matrix(delta[:3, :3]).magnitude())


def test_the_skins_depth_points_place_the_camera_on_the_fingers(recovered):
    """The views again, with the fingers' depth points as the camera renders them:
    every kept point lies on the true skin, and with them the mount comes out closer than
    from the markers alone."""
    model, frames, markers_only, points, T_true, camera = recovered
    camera = camera.resized(424, 240)
    views, surfaces = _views(model, points, T_true, np.random.default_rng(0))
    with_skin = []
    for view, surface in zip(views, surfaces, strict=True):
        markers = points.at(model.rest_surface_m)
        mesh = finger_mesh(surface, model.surface_faces, model.rest_surface_m, markers)
        _, depth = render(camera, T_true, [mesh], np.random.default_rng(1))
        nominal = poses.apply(poses.invert(camera.T_moe_cam()), surface)
        skin = finger_cloud(depth, camera.K(), nominal)
        assert 50 < len(skin) <= CLOUD_POINTS
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(surface.astype(np.float32), model.surface_faces.astype(np.uint32))
        off_skin = scene.compute_distance(poses.apply(T_true, skin).astype(np.float32)).numpy()
        assert np.percentile(off_skin, 95) < 1e-3  # the depth noise at about 0.1 m
        with_skin.append(dataclasses.replace(view, surface_cam_m=skin))
    fit = fit_markers_and_mount(frames, surfaces, with_skin, camera.T_moe_cam())
    shift, turn = _mount_error(fit.T_moe_cam, T_true)
    shift_markers, _ = _mount_error(markers_only.T_moe_cam, T_true)
    assert shift < min(0.05e-3, shift_markers) and turn < 0.05
    estimated = frames.points(frames.offsets(fit.coefficients)).at(model.rest_surface_m)
    assert np.linalg.norm(estimated - points.at(model.rest_surface_m), axis=1).max() < 0.2e-3


def test_a_calibration_file_round_trips_and_mismatches_are_refused(recovered, tmp_path):
    model, frames, fit, *_ = recovered
    offsets = frames.offsets(fit.coefficients)
    calibration = TemplateCalibration(
        0.99, 0.9, offsets, fit.T_moe_cam, template_fingerprint(model.params), 0.05, 9
    )
    path = tmp_path / "template.json"
    calibration.save(path)
    loaded = load_template_calibration(path, model.params)
    assert np.allclose(loaded.marker_offsets_m, offsets, atol=1e-6)
    assert np.allclose(loaded.T_moe_cam, fit.T_moe_cam, atol=1e-8)
    assert loaded.moe_params(model.params).finger.length_m == pytest.approx(0.99 * 0.08)
    with pytest.raises(InputError, match=r"made for another finger template.*n_markers"):
        load_template_calibration(path, MoeParams())  # seven markers per finger, not four
    with pytest.raises(InputError, match="no calibration file"):
        load_template_calibration(tmp_path / "missing.json", model.params)
    (tmp_path / "other.json").write_text(json.dumps({"format": "contact-offset"}))
    with pytest.raises(InputError, match="not a template calibration"):
        load_template_calibration(tmp_path / "other.json", model.params)
    data = json.loads(path.read_text())
    data["marker_offsets_m"] = data["marker_offsets_m"][:3]
    (tmp_path / "short.json").write_text(json.dumps(data))
    with pytest.raises(InputError, match="marker_offsets_m must be 8"):
        load_template_calibration(tmp_path / "short.json", model.params)


def test_markers_are_identified_by_the_nearest_expected_marker_within_the_gate():
    expected = np.array([[0.0, 0.0, 0.1], [0.01, 0.0, 0.1], [0.02, 0.0, 0.1]])
    detections = np.array([[0.0102, 0.0, 0.1], [0.0003, 0.0, 0.1], [0.05, 0.0, 0.1]])
    seen = identify_markers(detections, expected, gate_m=0.004)
    assert np.allclose(seen[0], detections[1]) and np.allclose(seen[1], detections[0])
    assert np.isnan(seen[2]).all()  # the far detection is nobody's


def test_perception_template_loads_the_calibration_and_refuses_another_templates(tmp_path):
    from moecare_tasks.config import load_config
    from moecare_tasks.perception_setup import finger_template, template_model

    config = load_config()
    nominal = config.moe
    n = 2 * nominal.finger.n_markers
    offsets = np.zeros((n, 3))
    offsets[0] = [4e-4, 0.0, -3e-4]
    T = config.sim.camera.T_moe_cam()
    T[:3, 3] += [1e-3, 0.0, 0.0]
    path = tmp_path / "template.json"
    TemplateCalibration(1.02, 0.8, offsets, T, template_fingerprint(nominal)).save(path)
    model, T_moe_cam, calibration = template_model(
        load_config(overrides={"perception.template": str(path)})
    )
    loaded = calibration.marker_offsets_m
    assert np.array_equal(calibration.tendon_zero_m, np.zeros(4))
    assert model.params.finger.length_m == pytest.approx(1.02 * nominal.finger.length_m)
    assert model.params.finger.youngs_modulus_pa == pytest.approx(0.8 * 85e3)
    assert np.allclose(T_moe_cam, T)
    template = finger_template(model, T_moe_cam, loaded)
    marker = model.marker_vertex_ids[0]
    moved = template.rest_vertices_m[marker] - model.rest_surface_m[marker]
    assert np.linalg.norm(moved) == pytest.approx(5e-4, abs=5e-5)  # onto the calibrated marker
    assert np.allclose(template.rest_vertices_m[model.marker_vertex_ids[1]],
                       model.rest_surface_m[model.marker_vertex_ids[1]])  # fmt: skip
    other = dataclasses.replace(nominal.finger, n_markers=4)
    TemplateCalibration(
        1.0,
        1.0,
        np.zeros((8, 3)),
        T,
        template_fingerprint(dataclasses.replace(nominal, finger=other)),
    ).save(tmp_path / "four.json")
    with pytest.raises(InputError, match="made for another finger template"):
        template_model(load_config(overrides={"perception.template": str(tmp_path / "four.json")}))


@pytest.mark.slow
def test_the_whole_fit_on_rendered_views_recovers_every_factor_it_fits():
    """Every factor the calibration fits varied together (minutes: free solves per step), the
    views rendered and detected as the shape bench's calibration takes them, the skin's depth
    points with them: the tendon zeros, the length, the markers seen throughout and the mount
    come back."""
    from moecare_tasks.benches.varied import bench_moe, calibration_views
    from moecare_tasks.template_calibration import fit_template

    params = MoeParams(finger=dataclasses.replace(FingerParams(), n_markers=4))
    camera = CameraConfig()
    # The width is not fitted (it reads as a shift of the mount), so it stays nominal here.
    variation = VariationConfig(seed=8, width_frac=0.0)
    moe = bench_moe(params, camera, variation, calibrated=False)
    views = calibration_views(moe, np.random.default_rng(1))
    cal = fit_template(views, params, camera.T_moe_cam())
    drawn = moe.variation
    shift, turn = _mount_error(cal.T_moe_cam, moe.T_moe_cam_true)
    model = MoeModel(cal.moe_params(params))
    frames = MarkerFrames(model.rest_surface_m, model.surface_faces, model.marker_vertex_ids)
    estimated = frames.points(cal.marker_offsets_m).at(model.rest_surface_m)
    truth = moe.markers.at(moe.truth.rest_surface_m)
    sightings = (~np.isnan(np.array([v.markers_cam_m[:, 0] for v in views]))).sum(axis=0)
    marker_error = np.linalg.norm(estimated - truth, axis=1)
    nominal = MoeModel(params).rest_surface_m[model.marker_vertex_ids]
    errors = {
        "tendon zero, mm": 1e3 * np.abs(cal.tendon_zero_m - drawn.tendon_zero_m).max(),
        "length scale": abs(cal.length_scale - drawn.length_scale),
        "mount, mm": 1e3 * shift,
        "mount, deg": turn,
        "markers seen in every view, mm": 1e3 * marker_error[sightings == len(views)].max(),
    }
    limits = {
        "tendon zero, mm": 0.1,
        "length scale": 0.3 * abs(1.0 - drawn.length_scale),
        "mount, mm": 0.3,
        "mount, deg": 0.2,
        "markers seen in every view, mm": 0.2,
    }
    assert (sightings == len(views)).sum() >= 4
    assert all(errors[k] < limits[k] for k in limits), errors
    # A marker seen in fewer views, placed far by hand, is drawn only part of the way by the
    # 0.7 mm prior, but always closer.
    seen = sightings >= len(views) // 2
    assert np.all(marker_error[seen] < np.linalg.norm(nominal - truth, axis=1)[seen])
