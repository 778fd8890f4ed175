"""The rig's layered render (a static scene built once, the moving meshes cast only where they
can appear) gives the frame the whole scene gives."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from moecare_tasks.moe.moe_model import MoeModel
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.sim.camera import StaticScene, finger_mesh, render
from moecare_tasks.sim.settings import CameraConfig, SubjectConfig
from moecare_tasks.sim.subjects import build_subject
from perception import poses
from perception.keypoints import marker_regions
from tests.test_sim_camera import scalp_pose

CAMERA = CameraConfig().resized(424, 240)


@pytest.fixture(scope="module")
def scene():
    model = MoeModel(MoeParams())
    result = model.solve(np.zeros(4))
    hairy = build_subject(SubjectConfig(seed=1, n_hair_strands=300))
    markers = model.rest_surface_m[model.marker_vertex_ids]
    moe = finger_mesh(result.surface_m, model.surface_faces, model.rest_surface_m, markers)
    return hairy, moe.transformed(scalp_pose(hairy)), scalp_pose(hairy) @ CAMERA.T_moe_cam()


def test_the_coarse_background_leaves_the_frame_exact_where_perception_looks(scene):
    hairy, fingers, T_s_cam = scene
    near = hairy.strands.near(fingers)
    static = StaticScene([*hairy.visuals, hairy.strands.subset(~near).mesh()])
    moving = [fingers, hairy.strands.subset(near).draped_over(fingers).mesh()]
    markers = fingers.vertices_m[
        np.argmin(
            ((fingers.rest_vertices_m[:, None] - fingers.marker_centres_rest_m[None]) ** 2).sum(-1),
            axis=0,
        )
    ]
    exact = replace(CAMERA, coarse_step_px=1)
    whole = render(exact, T_s_cam, moving, np.random.default_rng(4), static=static)
    fast = render(
        CAMERA, T_s_cam, moving, np.random.default_rng(4), static=static, sharp_points_m=markers
    )
    # Where perception looks (its marker rectangles, around markers it expects up to 4 mm
    # from where they are): the same pixels.
    K = CAMERA.K()
    off = np.random.default_rng(0).normal(size=markers.shape)
    off *= 0.004 / np.linalg.norm(off, axis=1, keepdims=True)
    expected = poses.apply(poses.invert(T_s_cam), markers + off)
    regions = marker_regions(expected, K, whole[1].shape, 0.012)
    assert regions
    for v0, v1, u0, u1 in regions:
        for a, b in zip(whole, fast, strict=True):
            assert np.array_equal(a[v0:v1, u0:u1], b[v0:v1, u0:u1])
    # Elsewhere the background is the scene on a coarser grid: close, not the same.
    levels = np.abs(whole[0].astype(int) - fast[0].astype(int)).max(axis=2)
    assert 0.9 < np.mean(levels <= 10) < 1.0
    assert np.mean((whole[1] > 0) == (fast[1] > 0)) > 0.95


def test_layered_render_is_the_whole_scene_render(scene):
    hairy, fingers, T_s_cam = scene
    near = hairy.strands.near(fingers)
    assert near.any() and not near.all()
    draped = hairy.strands.draped_over(fingers)
    # draped_over moves only the strands `near` picks out.
    assert np.array_equal(draped.centrelines_m[~near], hairy.strands.centrelines_m[~near])
    whole = [fingers, *hairy.visuals, draped.mesh()]
    color, depth = render(CAMERA, T_s_cam, whole, np.random.default_rng(4))
    static = StaticScene([*hairy.visuals, hairy.strands.subset(~near).mesh()])
    moving = [fingers, hairy.strands.subset(near).draped_over(fingers).mesh()]
    color2, depth2 = render(CAMERA, T_s_cam, moving, np.random.default_rng(4), static=static)
    # The same frame: each ray meets the same triangles whichever scene holds them.
    assert np.array_equal(color, color2) and np.array_equal(depth, depth2)


def test_the_kept_static_layer_gives_the_frame_a_fresh_one_gives(scene):
    hairy, fingers, T_s_cam = scene
    near = hairy.strands.near(fingers)
    static_meshes = [*hairy.visuals, hairy.strands.subset(~near).mesh()]
    moving = [fingers, hairy.strands.subset(near).draped_over(fingers).mesh()]
    kept = StaticScene(static_meshes)
    moved = T_s_cam.copy()
    moved[:3, 3] += (0.002, -0.001, 0.003)
    for k, T in enumerate([T_s_cam, T_s_cam, moved, moved, T_s_cam]):
        rng = np.random.default_rng(k)
        frame = render(CAMERA, T, moving, rng, static=kept)
        fresh = render(
            CAMERA, T, moving, np.random.default_rng(k), static=StaticScene(static_meshes)
        )
        assert all(np.array_equal(a, b) for a, b in zip(frame, fresh, strict=True))


def test_static_scenes_carry_no_markers(scene):
    _, fingers, _ = scene
    with pytest.raises(ValueError, match="no markers"):
        StaticScene([fingers])


def test_rig_frames_render_when_their_pixels_are_read(monkeypatch):
    import moecare_tasks.rigs.sim.camera as sim_rig
    from tests.test_sim_rig import make_rig

    calls = []
    real_render = sim_rig.render

    def counted(*args, **kwargs):
        calls.append(args[0])
        return real_render(*args, **kwargs)

    monkeypatch.setattr(sim_rig, "render", counted)
    rig = make_rig()
    for _ in range(3):
        rig.step(0.04)
        frame = rig.camera.latest()
        assert frame.stamp_s <= rig.clock.now()  # the guard's reads: no pixels
        assert frame.depth_is_finite()
    assert calls == []
    color = frame.color
    assert len(calls) == 1 and frame.depth_m.shape == color.shape[:2] and len(calls) == 1
    # The frame is what rendering its scene at once gives.
    camera = rig.camera
    eager = camera._render(camera.frame)
    assert np.array_equal(eager[0], color) and np.array_equal(eager[1], frame.depth_m)
    # What depth_is_finite promises unrendered: misses and out-of-range pixels read 0.
    assert np.isfinite(frame.depth_m).all() and (frame.depth_m == 0).any()
