"""The non-probabilistic baseline: sphere fit, k-d tree residuals, Laplacian smoothing."""

import numpy as np
import pytest
import trimesh

from perception.sphere_fit import SphereFitConfig, deformed_sphere_mesh, fit_sphere


def _cap(centre, radius, n, noise_m, rng, min_z=0.3):
    d = rng.normal(size=(4 * n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > min_z][:n]
    return centre + radius * d + rng.normal(scale=noise_m, size=d.shape)


def test_fit_recovers_known_sphere_from_noisy_cap():
    rng = np.random.default_rng(1)
    centre, radius = np.array([0.4, -0.1, 0.3]), 0.09
    points = _cap(centre, radius, 800, 0.001, rng)
    c, r = fit_sphere(points)
    assert np.linalg.norm(c - centre) < 1.5e-3
    assert abs(r - radius) < 1.5e-3


def test_fit_rejects_too_few_points():
    with pytest.raises(ValueError, match="N >= 4"):
        fit_sphere(np.zeros((3, 3)))


def test_deformed_mesh_moves_toward_contacts_and_stays_closed():
    rng = np.random.default_rng(2)
    # An ellipsoidal cap: the sphere alone cannot fit it.
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] > 0.2]
    points = d * np.array([0.08, 0.1, 0.09]) + rng.normal(scale=0.0005, size=d.shape)
    vertices, faces, centre, radius = deformed_sphere_mesh(points, SphereFitConfig(subdivisions=4))
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight
    sphere_error = np.abs(np.linalg.norm(points - centre, axis=1) - radius).mean()
    distance = trimesh.proximity.closest_point_naive(mesh, points[::10])[1]
    assert distance.mean() < 0.5 * sphere_error
