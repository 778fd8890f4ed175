"""The per-frame chain's fast paths give what the reference paths give.

- EdgeConv in eval mode pools before its batch norm (exact for any sign of the norm's scale);
- marker detection inside rectangles around the tracker's expected markers finds the markers
  a whole-frame search finds;
- the pipeline bench replays recorded presses through both paths of the rig's pipeline: the
  same visible markers, contact points and shapes (within 1 µm), force within 1 mN.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from moecare_tasks.benches import pipeline as bench
from perception.dgcnn import EdgeConv
from perception.keypoints import marker_regions


@pytest.fixture
def reference_edge_conv():
    yield
    EdgeConv.pool_first = True


def test_pooling_before_the_norm_is_the_edge_wise_layer(reference_edge_conv):
    torch.manual_seed(3)
    layer = EdgeConv(6, 16, 7)
    with torch.no_grad():  # running statistics and scales of both signs
        layer.norm.weight.copy_(torch.randn(16))
        layer.norm.bias.copy_(torch.randn(16))
        layer.norm.running_mean.copy_(torch.randn(16))
        layer.norm.running_var.copy_(torch.rand(16) + 0.1)
    layer.eval()
    x = torch.randn(2, 6, 50)
    assert (layer.norm.weight < 0).any() and (layer.norm.weight > 0).any()
    EdgeConv.pool_first = True
    fast = layer(x)
    EdgeConv.pool_first = False
    reference = layer(x)
    assert torch.allclose(fast, reference, atol=1e-5)


def test_marker_regions_hold_the_margin_around_each_marker():
    K = np.array([[430.0, 0.0, 424.0], [0.0, 430.0, 240.0], [0.0, 0.0, 1.0]])
    markers = np.array([[0.0, 0.0, 0.1], [0.004, 0.0, 0.1], [-0.03, 0.02, 0.12], [np.nan] * 3])
    regions = marker_regions(markers, K, (480, 848), 0.01)
    assert len(regions) == 2  # the first two overlap and merge
    rng = np.random.default_rng(0)
    for centre in markers[:3]:
        offsets = rng.normal(size=(200, 3))
        offsets *= 0.01 * rng.uniform(0, 1, (200, 1)) / np.linalg.norm(offsets, axis=1)[:, None]
        uvw = (centre + offsets) @ K.T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        inside = np.zeros(len(u), bool)
        for v0, v1, u0, u1 in regions:
            inside |= (v >= v0) & (v < v1) & (u >= u0) & (u < u1)
        assert inside.all()
    assert marker_regions(np.full((2, 3), np.nan), K, (480, 848), 0.01) == []


def test_fast_and_reference_paths_agree_on_recorded_presses(reference_edge_conv):
    config = bench.PipelineBenchConfig(presses=1, frames=4, resolutions=((424, 240),), repeats=1)
    rows, agreement = bench.run_pipeline_bench(config)
    agree = agreement["424x240"]
    assert agree["frames"] == 4
    assert agree["visibility_flags_differing"] == 0
    assert agree["frames_with_other_contacts"] == 0
    assert agree["marker_max_diff_m"] <= 1e-9 and agree["shape_max_diff_m"] <= 1e-6
    assert agree["force_max_diff_n"] <= 1e-3
    stages = {(r["path"], r["stage"]) for r in rows}
    assert stages == {(p, s) for p in bench.PATHS for s in (*bench.STAGES, "total")}
    for r in rows:
        assert 0 < r["ms_median"] <= r["ms_p95"] and r["frames"] == 4
    assert bench.goals(rows, agreement)["fast path agrees with the reference"]
    assert "424x240" in bench.format_table(rows)


def test_mesh_sdf_is_open3d_signed_distance():
    import open3d as o3d
    import trimesh

    from moecare_tasks.sim.shapes import MeshSdf

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    sdf = MeshSdf(sphere.vertices, sphere.faces)
    points = np.random.default_rng(2).normal(0.0, 0.04, (500, 3))
    d, normals = sdf(points)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(sphere.vertices.astype(np.float32)),
        o3d.core.Tensor(sphere.faces.astype(np.uint32)),
    )
    query = o3d.core.Tensor(points.astype(np.float32))
    expected = scene.compute_signed_distance(query, nthreads=1, nsamples=3).numpy()
    # open3d's distances are float32; MeshSdf's are float64 on the feature open3d finds.
    np.testing.assert_allclose(d, expected.astype(float), rtol=0, atol=1e-7)
    np.testing.assert_array_equal(np.sign(d), np.sign(expected))
    assert (d < 0).any() and (d > 0).any()
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
