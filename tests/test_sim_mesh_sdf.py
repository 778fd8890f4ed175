"""MeshSdf's pseudonormal sign against the reference sign (a majority of three rays' parity)
on points near several head meshes, a sphere and a box."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from moecare_tasks.sim import shapes, subjects
from moecare_tasks.sim.settings import HeadShapeConfig

SIGN_FLOOR_M = 1e-5
"""Below this distance from the surface the two signs may differ (float32 closest points)."""


def _meshes() -> list[tuple[np.ndarray, np.ndarray]]:
    heads = [
        subjects.random_head(HeadShapeConfig(randomize=seed > 0), np.random.default_rng(seed))
        for seed in range(3)
    ]
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    box = trimesh.creation.box((0.10, 0.05, 0.03))
    return [(v, f) for v, f, _, _ in heads] + [
        (sphere.vertices, sphere.faces),
        (box.vertices, box.faces),
    ]


@pytest.mark.parametrize("index", range(5))
def test_pseudonormal_sign_agrees_with_ray_parity(index: int):
    vertices, faces = _meshes()[index]
    rng = np.random.default_rng(index)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight
    near_vertices = vertices[rng.integers(0, len(vertices), 4000)]
    points = np.concatenate(
        [
            near_vertices + rng.normal(0.0, 0.003, (4000, 3)),  # vertices and edges, mm away
            mesh.sample(4000, seed=index) + rng.normal(0.0, 2e-4, (4000, 3)),  # in contact
        ]
    )
    pose = np.eye(4)
    pose[:3, :3] = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])[:3, :3]
    pose[:3, 3] = (0.1, -0.2, 0.3)
    sdf = shapes.MeshSdf(vertices, faces, pose=pose)
    world = points @ pose[:3, :3].T + pose[:3, 3]
    d, n = sdf(world)
    inside = sdf.inside_by_rays(world)
    clear = np.abs(d) > SIGN_FLOOR_M
    assert clear.mean() > 0.95 and (d < 0).any() and (d > 0).any()
    np.testing.assert_array_equal(d[clear] < 0, inside[clear])
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)


def test_pseudonormals_of_a_cube_are_its_corner_and_edge_diagonals():
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    vertex_n, edge_n = shapes._pseudonormals(box.vertices, box.faces)
    corners = vertex_n / np.linalg.norm(vertex_n, axis=1, keepdims=True)
    np.testing.assert_allclose(corners, box.vertices / np.sqrt(3.0), atol=1e-12)
    for face, normals in zip(box.faces, edge_n, strict=True):
        for i, normal in enumerate(normals):
            ends = box.vertices[face[[(i + 1) % 3, (i + 2) % 3]]]
            midpoint = ends.mean(axis=0)  # a cube edge's midpoint, or a face's centre
            np.testing.assert_allclose(
                normal / np.linalg.norm(normal), midpoint / np.linalg.norm(midpoint), atol=1e-12
            )


def test_distances_are_float64_exact_and_smooth():
    """Distances match float64 closest points (brute force over the triangles), and a move of
    a nanometre changes them by the normal's share of it (float32 closest points change in
    steps of about 1e-8 m)."""
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    rng = np.random.default_rng(7)
    points = sphere.sample(200, seed=7) + rng.normal(0.0, 0.003, (200, 3))
    pose = np.eye(4)
    pose[:3, 3] = (0.3, -0.2, 0.4)  # float32 steps grow with the coordinates
    sdf = shapes.MeshSdf(sphere.vertices, sphere.faces, pose=pose)
    d, n = sdf(points + pose[:3, 3])
    triangles = np.tile(sphere.triangles, (len(points), 1, 1))
    closest = trimesh.triangles.closest_point(triangles, np.repeat(points, len(sphere.faces), 0))
    gaps = np.linalg.norm(np.repeat(points, len(sphere.faces), 0) - closest, axis=1)
    np.testing.assert_allclose(np.abs(d), gaps.reshape(len(points), -1).min(axis=1), atol=1e-13)
    direction = rng.normal(size=(200, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    step = 1e-9
    moved, _ = sdf(points + pose[:3, 3] + step * direction)
    slope = np.einsum("pi,pi->p", n, direction)
    np.testing.assert_allclose((moved - d) / step, slope, atol=1e-3)


def test_a_pickled_mesh_sdf_is_its_pose_and_a_key_to_the_mesh_held_here():
    """A MeshSdf travels to the simulated rig's forked solver processes as its pose and a key:
    unpickled where its mesh is held, it gives the same distances at its own pose; where the
    mesh is not held (another process, or once every MeshSdf of it is gone) it says so."""
    import pickle

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    sdf = shapes.MeshSdf(sphere.vertices, sphere.faces)
    shift = np.eye(4)
    shift[:3, 3] = (0.01, 0.0, 0.0)
    moved = sdf.moved(shift)
    blob = pickle.dumps(moved)
    assert len(blob) < 1000  # not the mesh
    points = np.random.default_rng(3).normal(0.0, 0.05, (50, 3))
    copy = pickle.loads(blob)
    np.testing.assert_array_equal(copy(points)[0], moved(points)[0])
    np.testing.assert_array_equal(copy.pose, moved.pose)
    del sdf, moved, copy
    with pytest.raises(RuntimeError, match="not held by this process"):
        pickle.loads(blob)
