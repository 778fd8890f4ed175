"""Variation in the simulator: seeded draws, each factor alone as among all, what each changes,
and the simulated rig built on a varied MOE while perception keeps the nominal template."""

from __future__ import annotations

import colorsys
import dataclasses

import numpy as np
import pytest

from moecare_tasks.config import load_config
from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.sim.camera import finger_mesh, render
from moecare_tasks.sim.settings import FACTORS, CameraConfig, VariationConfig
from moecare_tasks.sim.variation import Variation, draw_variation


def test_variation_is_off_by_default_and_seeded():
    assert draw_variation(VariationConfig(), 14) is None
    a, b = draw_variation(VariationConfig(seed=4), 14), draw_variation(VariationConfig(seed=4), 14)
    assert np.array_equal(a.marker_offsets_m, b.marker_offsets_m)
    assert a.length_scale == b.length_scale
    c = draw_variation(VariationConfig(seed=5), 14)
    assert not np.array_equal(a.marker_offsets_m, c.marker_offsets_m)
    assert 0.97 <= a.length_scale <= 1.03 and 0.7 <= a.youngs_scale <= 1.3
    assert np.abs(a.marker_offsets_m).max() <= 7e-4 and np.abs(a.tendon_zero_m).max() <= 5e-4
    assert np.abs(a.mount_translation_m).max() <= 1e-3
    assert np.abs(a.mount_rotvec_rad).max() <= np.deg2rad(0.5)
    assert abs(a.hue_deg) <= 8 and 0.7 <= a.brightness <= 1.3


def test_a_factor_alone_takes_the_value_it_takes_among_all():
    everything = draw_variation(VariationConfig(seed=9), 8)
    mount = draw_variation(VariationConfig(seed=9, factor="mount"), 8)
    assert np.array_equal(mount.mount_rotvec_rad, everything.mount_rotvec_rad)
    assert mount.length_scale == 1.0 and mount.marker_offsets_m is None
    assert np.array_equal(mount.tendon_zero_m, np.zeros(4))
    identity = Variation()
    for factor in FACTORS:  # every factor changes something on its own
        drawn = draw_variation(VariationConfig(seed=9, factor=factor), 8)
        changed = [
            f.name
            for f in dataclasses.fields(Variation)
            if getattr(drawn, f.name) is not None
            and not np.array_equal(getattr(drawn, f.name), getattr(identity, f.name))
        ]
        assert changed, factor
    with pytest.raises(ValueError, match="unknown variation factor"):
        draw_variation(VariationConfig(seed=9, factor="colour"), 8)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        VariationConfig(youngs_modulus_frac=1.5)


def test_the_varied_moe_camera_and_markers():
    drawn = Variation(
        length_scale=1.03,
        youngs_scale=0.7,
        marker_offsets_m=np.full((14, 2), 6e-4),
        mount_translation_m=np.array([1e-3, 0.0, 0.0]),
        hue_deg=8.0,
        brightness=0.7,
        depth_holes_per_m2=20.0,
    )
    params = drawn.moe_params(MoeParams())
    assert params.finger.length_m == pytest.approx(0.0824)
    assert params.finger.youngs_modulus_pa == pytest.approx(0.7 * 85e3)
    model = MoeModel(MoeParams())
    points = drawn.marker_points(model)
    rest = model.rest_surface_m
    moved = np.linalg.norm(points.at(rest) - rest[model.marker_vertex_ids], axis=1)
    assert np.all((moved > 5e-4) & (moved < 1e-3))
    camera = CameraConfig().resized(212, 120)
    varied = drawn.camera(camera)
    hue = colorsys.rgb_to_hsv(*varied.marker_rgb)[0] - colorsys.rgb_to_hsv(*camera.marker_rgb)[0]
    assert 360 * hue == pytest.approx(8.0, abs=0.01)
    assert np.allclose(drawn.T_moe_cam(camera)[:3, 3] - camera.T_moe_cam()[:3, 3],
                       camera.T_moe_cam()[:3, 0] * 1e-3)  # fmt: skip
    mesh = finger_mesh(rest, model.surface_faces, rest, points.at(rest))
    rng = np.random.default_rng(0)
    color, depth = render(camera, camera.T_moe_cam(), [mesh], rng)
    color_v, depth_v = render(varied, camera.T_moe_cam(), [mesh], np.random.default_rng(0))
    assert (depth_v > 0).sum() < 0.95 * (depth > 0).sum()  # holes
    both = (depth > 0) & (depth_v > 0)
    assert color_v[both].mean() < 0.8 * color[both].mean()  # dimmer light on the fingers


def test_the_simulated_rig_builds_the_varied_moe_and_reports_the_nominal_mount():
    from moecare_tasks.wiring import make_rig

    config = load_config(overrides={"sim.variation.seed": "3", "subject.hair_thickness_m": "0"})
    rig = make_rig(config)
    nominal = load_config(overrides={"subject.hair_thickness_m": "0"})
    assert rig.variation.length_scale != 1.0
    assert rig._model.params.finger.length_m != nominal.moe.finger.length_m
    T_nominal = config.rig.mount.T_tcp_moe @ config.sim.camera.T_moe_cam()
    assert np.allclose(rig.camera.T_tcp_cam, T_nominal)
    assert not np.allclose(rig._T_tcp_cam_true, T_nominal)
    rig.step(0.05)
    assert rig.camera.latest().depth_m.shape == (240, 424)
