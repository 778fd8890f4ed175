"""The rig's layered render (a static scene built once, the moving meshes cast only where they
can appear) gives the frame the whole scene gives."""

from __future__ import annotations

import numpy as np
import pytest

from moecare_tasks.moe.moe_model import MoeModel, MoeParams
from moecare_tasks.sim.camera import StaticScene, finger_mesh, render
from moecare_tasks.sim.settings import CameraConfig, SubjectConfig
from moecare_tasks.sim.subjects import build_subject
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
