"""Tests of the smoothed-rotation ARAP shape estimator on synthetic finger-like meshes."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from perception.arap import (
    ArapShapeEstimator,
    deflection_m,
    horn_matrices,
    nearest_vertex_ids,
    quaternions_to_rotations,
)

RADIUS_M = 0.009
LENGTH_M = 0.06


def finger_mesh(offset_x_m: float, sections: int = 16, rings: int = 16) -> trimesh.Trimesh:
    """A closed capsule along +z (hemispherical ends), base at z = 0, finely ringed."""
    a = np.linspace(-np.pi / 2, 0, 5)
    bottom = np.c_[RADIUS_M * np.cos(a), RADIUS_M * np.sin(a)]
    z = np.linspace(0, LENGTH_M, rings + 1)[1:-1]
    middle = np.c_[np.full_like(z, RADIUS_M), z]
    top = np.c_[RADIUS_M * np.cos(a[::-1]), LENGTH_M - RADIUS_M * np.sin(a[::-1])]
    profile = np.vstack([bottom, middle, top])
    profile[[0, -1], 0] = 0.0
    mesh = trimesh.creation.revolve(profile, sections=sections)
    mesh.apply_translation([offset_x_m, 0.0, RADIUS_M])
    return mesh


@pytest.fixture(scope="module")
def fingers() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two capsules (two components), 7 markers each spiralling around the finger."""
    mesh = trimesh.util.concatenate([finger_mesh(-0.015), finger_mesh(0.015)])
    assert mesh.is_watertight
    vertices = np.asarray(mesh.vertices)
    markers = []
    for x0 in (-0.015, 0.015):
        for i, z in enumerate(np.linspace(0.004, 0.066, 7)):
            angle = -np.pi / 2 + 0.6 * (i % 3 - 1)
            markers.append(
                [x0 + RADIUS_M * np.cos(angle), RADIUS_M * np.sin(angle), z + RADIUS_M / 2]
            )
    ids = nearest_vertex_ids(vertices, np.array(markers))
    assert len(np.unique(ids)) == len(ids)
    return vertices, np.asarray(mesh.faces), ids


def bend(points: np.ndarray, curvature_per_m: float) -> np.ndarray:
    """Bend points about the x axis (finger base fixed): z along the finger, arc of curvature."""
    radius = 1.0 / curvature_per_m
    angle = curvature_per_m * points[:, 2]
    out = points.copy()
    out[:, 1] = (radius + points[:, 1]) * np.cos(angle) - radius
    out[:, 2] = (radius + points[:, 1]) * np.sin(angle)
    return out


def test_horn_matrix_gives_the_best_rotation() -> None:
    rng = np.random.default_rng(1)
    M = rng.normal(size=(20, 3, 3))
    _, eigenvectors = np.linalg.eigh(horn_matrices(M))
    R = quaternions_to_rotations(eigenvectors[:, :, -1])
    U, _, Vt = np.linalg.svd(M)
    D = np.ones((20, 3))
    D[:, 2] = np.sign(np.linalg.det(np.einsum("vji,vkj->vik", Vt, U)))
    R_svd = np.einsum("vji,vj,vkj->vik", Vt, D, U)  # argmax tr(R M) = V diag(1,1,det) U^T
    np.testing.assert_allclose(R, R_svd, atol=1e-9)
    np.testing.assert_allclose(
        np.einsum("vab,vcb->vac", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    quadratic = np.einsum("vi,vij,vj->v", q, horn_matrices(M), q)
    np.testing.assert_allclose(quadratic, np.einsum("vab,vba->v", quaternions_to_rotations(q), M))


def test_identity_when_nothing_moves(fingers) -> None:
    vertices, faces, ids = fingers
    estimator = ArapShapeEstimator(vertices, faces, ids)
    fitted = estimator.fit(vertices[ids])
    np.testing.assert_allclose(fitted, vertices, atol=1e-12)
    assert estimator.energy(fitted) < 1e-20
    assert deflection_m(fitted, vertices) < 1e-12


def test_handles_land_on_targets_and_energy_decreases(fingers) -> None:
    vertices, faces, ids = fingers
    targets = bend(vertices, 8.0)[ids]
    estimator = ArapShapeEstimator(vertices, faces, ids, iterations=1)
    energies = []
    for _ in range(40):
        fitted = estimator.fit(targets)
        energies.append(estimator.energy(fitted))
        assert estimator.last_energy == pytest.approx(energies[-1], rel=1e-9)
    np.testing.assert_allclose(fitted[ids], targets, atol=1e-15)
    assert np.all(np.diff(energies) <= 1e-12 * energies[0])
    assert energies[-1] < 0.5 * energies[0]
    # The same holds inside one accelerated fit with many iterations.
    estimator.reset()
    before = ArapShapeEstimator(vertices, faces, ids, iterations=1)
    e_short = before.energy(before.fit(targets), before.rotations)
    fitted = estimator.fit(targets, iterations=60)
    assert estimator.energy(fitted) < e_short


def test_rigid_motion_recovered_exactly(fingers) -> None:
    vertices, faces, ids = fingers
    R = Rotation.from_rotvec([0.3, -0.2, 0.4]).as_matrix()
    t = np.array([0.01, -0.02, 0.005])
    moved = vertices @ R.T + t
    estimator = ArapShapeEstimator(vertices, faces, ids)
    fitted = estimator.fit(moved[ids], iterations=300)
    assert np.abs(fitted - moved).max() < 1e-7
    np.testing.assert_allclose(
        estimator.rotations, np.broadcast_to(R, (len(vertices), 3, 3)), atol=1e-5
    )


def test_missing_markers_drop_out_and_unseen_finger_is_held(fingers) -> None:
    vertices, faces, ids = fingers
    bent = bend(vertices, 6.0)
    estimator = ArapShapeEstimator(vertices, faces, ids)
    first = estimator.fit(bent[ids], iterations=100)
    targets = bend(vertices, 8.0)[ids]
    targets[[2, 4]] = np.nan  # two markers of the first finger occluded
    targets[7:] = np.nan  # the whole second finger occluded
    fitted = estimator.fit(targets, iterations=100)
    seen = ~np.isnan(targets).any(axis=1)
    np.testing.assert_allclose(fitted[ids[seen]], targets[seen], atol=1e-15)
    assert np.all(np.isfinite(fitted))
    second = vertices[:, 0] > 0
    np.testing.assert_array_equal(fitted[second], first[second])
    # The occluded handles follow their finger rather than staying put.
    truth = bend(vertices, 8.0)
    assert np.linalg.norm(fitted[ids[[2, 4]]] - truth[ids[[2, 4]]], axis=1).max() < 1e-3


def test_free_shape_as_rest_gives_zero_deflection(fingers) -> None:
    vertices, faces, ids = fingers
    free = bend(vertices, 5.0)  # the tendon-only shape
    estimator = ArapShapeEstimator(vertices, faces, ids)
    fitted = estimator.fit(free[ids], rest_vertices_m=free, iterations=30)
    assert deflection_m(fitted, free) < 1e-9
    pressed = free[ids].copy()
    pressed[3, 1] += 0.002  # one marker pushed in by 2 mm
    fitted = estimator.fit(pressed, iterations=30)
    assert deflection_m(fitted, free) == pytest.approx(0.002, rel=1e-9)


def test_agrees_with_open3d_smoothed_arap(fingers) -> None:
    vertices, faces, ids = fingers
    targets = bend(vertices, 8.0)[ids]
    smoothness = 0.01
    ours = ArapShapeEstimator(vertices, faces, ids, smoothness=smoothness).fit(
        targets, iterations=300
    )
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces)
    )
    theirs = mesh.deform_as_rigid_as_possible(
        o3d.utility.IntVector(ids.tolist()),
        o3d.utility.Vector3dVector(targets),
        max_iter=1000,
        energy=o3d.geometry.DeformAsRigidAsPossibleEnergy.Smoothed,
        smoothed_alpha=smoothness,
    )
    difference = np.linalg.norm(ours - np.asarray(theirs.vertices), axis=1)
    displacement = np.linalg.norm(ours - vertices, axis=1)
    assert difference.max() < 0.02 * displacement.max()


def test_bad_input_is_refused(fingers) -> None:
    vertices, faces, ids = fingers
    with pytest.raises(ValueError, match="distinct"):
        ArapShapeEstimator(vertices, faces, np.r_[ids, ids[:1]])
    with pytest.raises(ValueError, match="indices"):
        ArapShapeEstimator(vertices, faces, np.r_[ids, len(vertices)])
    estimator = ArapShapeEstimator(vertices, faces, ids)
    with pytest.raises(ValueError, match=r"\(14, 3\)"):
        estimator.fit(np.zeros((13, 3)))


def test_anchored_base_holds_and_an_unseen_finger_relaxes_to_the_free_shape(fingers) -> None:
    vertices, faces, ids = fingers
    anchors = np.flatnonzero(vertices[:, 2] < 1e-9)  # the two base poles
    free = bend(vertices, 4.0)
    estimator = ArapShapeEstimator(vertices, faces, ids, anchor_vertex_ids=anchors)
    targets = bend(vertices, 8.0)[ids]
    targets[7:] = np.nan  # the second finger unseen
    fitted = estimator.fit(targets, rest_vertices_m=free, iterations=200)
    np.testing.assert_array_equal(fitted[anchors], free[anchors])
    second = vertices[:, 0] > 0
    assert np.abs(fitted[second] - free[second]).max() < 1e-6
    with pytest.raises(ValueError, match="anchor"):
        ArapShapeEstimator(vertices, faces, ids, anchor_vertex_ids=ids[:1])
