"""Narrow band grid, marching cubes + Poisson, the service's reconstruction, Chamfer metrics."""

import numpy as np
import pytest
import trimesh

from perception.metrics import chamfer_mm, sample_mesh, unidirectional_chamfer_mm
from perception.priors import PlacedPrior, SpherePrior
from perception.reconstruction import (
    ReconstructionConfig,
    mesh_from_sdf,
    narrow_band_grid,
    poisson_mesh,
)
from perception.surface_service import SurfaceService, SurfaceServiceConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


AXES = np.array([0.08, 0.1, 0.12])


def ellipsoid_sdf(points):
    """First-order signed distance of an ellipsoid (exact on the surface)."""
    k0 = np.linalg.norm(points / AXES, axis=1)
    k1 = np.linalg.norm(points / AXES**2, axis=1)
    return k0 * (k0 - 1.0) / k1


@pytest.mark.parametrize("poisson", [False, True])
def test_analytic_sdf_gives_watertight_mesh_within_tolerance(poisson):
    result = mesh_from_sdf(
        ellipsoid_sdf, -AXES, AXES, ReconstructionConfig(resolution_m=0.004, poisson=poisson)
    )
    assert result.watertight
    error = np.abs(ellipsoid_sdf(result.vertices_m))
    assert error.mean() < 2e-4
    assert error.max() < 1.5e-3
    volume = trimesh.Trimesh(result.vertices_m, result.faces).volume
    assert volume == pytest.approx(4 / 3 * np.pi * AXES.prod(), rel=0.01)


def test_narrow_band_evaluates_only_near_the_surface():
    calls = []

    def counted(points):
        calls.append(len(points))
        return ellipsoid_sdf(points)

    values, origin, fraction = narrow_band_grid(
        counted, -2 * AXES, 2 * AXES, ReconstructionConfig(resolution_m=0.004)
    )
    assert fraction < 0.15
    assert sum(calls) < 0.25 * values.size
    idx = np.argwhere(np.abs(values) < 0.002)
    assert np.abs(ellipsoid_sdf(origin + 0.004 * idx)).max() < 0.004  # zero crossings are real


def test_no_surface_in_box_is_an_error():
    with pytest.raises(ValueError, match="no zero crossing"):
        mesh_from_sdf(lambda p: np.ones(len(p)), -AXES, AXES, ReconstructionConfig(poisson=False))


@pytest.mark.parametrize("method", ["sphere", "gp_sphere", "gp_prior"])
def test_service_reconstructs_a_watertight_surface_near_the_contacts(method):
    rng = np.random.default_rng(0)
    truth = SpherePrior((0.0, 0.0, 0.0), 0.09)
    prior = SpherePrior((0.0, 0.0, 0.0), 0.085)
    nominal = np.eye(4)
    nominal[:3, 3] = [0.01, -0.01, 0.0]
    config = SurfaceServiceConfig(
        method=method,
        reconstruction=ReconstructionConfig(resolution_m=0.005),
        candidate_spacing_m=0.012,
    )
    service = SurfaceService(config, prior, nominal, region=lambda p: p[:, 2] > -0.03)
    for _ in range(8):
        d = rng.normal(size=3)
        d[2] = abs(d[2])
        d /= np.linalg.norm(d)
        patch = d + 0.1 * rng.uniform(-1, 1, size=(60, 3))
        patch = 0.09 * patch / np.linalg.norm(patch, axis=1, keepdims=True)
        summary = service.update_surface(patch + rng.normal(scale=5e-4, size=patch.shape), -d)
    assert summary.n_points == 480
    result = service.reconstruct()
    assert result.watertight
    top = sample_mesh(result.vertices_base_m, result.faces, 5000)
    top = top[top[:, 2] > 0.03]
    assert np.abs(truth.sdf(top)).mean() < 2.5e-3


def test_chamfer_of_concentric_spheres_is_the_gap():
    inner = trimesh.creation.icosphere(subdivisions=5, radius=0.1)
    outer = trimesh.creation.icosphere(subdivisions=5, radius=0.105)
    cd = chamfer_mm((inner.vertices, inner.faces), (outer.vertices, outer.faces))
    assert cd["mean_mm"] == pytest.approx(5.0, abs=0.05)
    assert cd["max_mm"] == pytest.approx(5.0, abs=0.1)
    assert cd["to_truth_mean_mm"] == pytest.approx(cd["from_truth_mean_mm"], abs=0.05)


def test_chamfer_is_directional_and_respects_the_region():
    rng = np.random.default_rng(0)
    truth = rng.uniform(-0.1, 0.1, size=(2000, 3))
    estimate = np.concatenate([truth[truth[:, 2] > 0], [[0.0, 0.0, 0.5]]])  # half, plus an outlier
    to_truth = unidirectional_chamfer_mm(estimate, truth)
    outlier_gap = np.linalg.norm(truth - [0.0, 0.0, 0.5], axis=1).min()
    assert to_truth[1] == pytest.approx(1e3 * outlier_gap, rel=1e-6)
    from_truth = unidirectional_chamfer_mm(truth, estimate, region=lambda p: p[:, 2] > 0)
    assert from_truth == (0.0, 0.0)
    assert unidirectional_chamfer_mm(truth, estimate)[1] > 10.0
    with pytest.raises(ValueError, match="no source points"):
        unidirectional_chamfer_mm(truth, estimate, region=lambda p: p[:, 2] > 1.0)


def test_a_box_too_large_for_memory_is_refused_with_its_size():
    config = ReconstructionConfig(resolution_m=0.003, max_nodes=1_000_000)
    with pytest.raises(ValueError, match=r"needs [\d,]+ grid nodes, more than max_nodes 1,000,000"):
        narrow_band_grid(ellipsoid_sdf, -np.ones(3), np.ones(3), config)


def test_a_nearly_flat_sphere_fit_is_reconstructed_in_the_task_box():
    from perception.priors import ElbowArmPrior

    arm = ElbowArmPrior(0.31, 0.255, (0.05, 0.038, 0.027), 0.0)  # straight: a cylinder
    rng = np.random.default_rng(2)
    config = SurfaceServiceConfig(method="gp_sphere", register_from_probes=3)
    service = SurfaceService(config, arm, np.eye(4), lambda p: np.ones(len(p), dtype=bool))
    for x in np.linspace(-0.25, 0.2, 6):  # probes along the top of the arm
        t = x + 0.01 * rng.uniform(-1, 1, 20)
        u = rng.uniform(1.3, 1.85, 20)
        r = np.interp(t, [-0.31, 0.0, 0.255], [0.05, 0.038, 0.027])
        service.update_surface(np.column_stack([t, r * np.cos(u), r * np.sin(u)]), [0, 0, -1.0])
    sphere_lower, _ = service._prior().bounds_m()
    lower, upper = service._reconstruction_box()
    task_lower, task_upper = PlacedPrior(arm, np.eye(4)).bounds_m()
    assert np.all(lower >= task_lower - config.surface_margin_m - 1e-9)
    assert np.all(upper <= task_upper + config.surface_margin_m + 1e-9)
    assert (sphere_lower < lower - 0.1).any()  # the sphere's own box is far larger
    vertices = service.reconstruct().vertices_base_m
    assert len(vertices) and np.all(vertices >= lower - 0.02) and np.all(vertices <= upper + 0.02)
    gaps = np.linalg.norm(service.contacts_base_m[:, None] - vertices[None], axis=2).min(axis=1)
    assert np.median(gaps) < 0.005  # the surface passes through the contacts


@pytest.mark.parametrize("method", ["sphere", "gp_sphere"])
def test_the_sphere_waits_for_four_contacts(method):
    """One contact a probe (the contact network's least) gives three points after three probes:
    too few for a sphere, so the starting sphere stays until the fourth."""
    from perception.priors import ElbowArmPrior

    arm = ElbowArmPrior(0.31, 0.255, (0.05, 0.038, 0.027), 0.0)
    config = SurfaceServiceConfig(method=method, register_from_probes=3)
    service = SurfaceService(config, arm, np.eye(4), lambda p: np.ones(len(p), dtype=bool))
    start = service._prior()
    for x in (-0.2, -0.1, 0.0):
        service.update_surface(np.array([[x, 0.0, 0.045]]), [0, 0, -1.0])
    assert service._prior() == start
    assert len(service.reconstruct().vertices_base_m)  # no error for want of a sphere
    service.update_surface(np.array([[0.1, 0.01, 0.035]]), [0, 0, -1.0])
    assert service._prior() != start


def test_poisson_gives_the_same_mesh_for_the_same_points_by_default():
    """A run's map, and so its figures, do not change from one run of the same trajectory to
    the next: on two threads open3d's Poisson gives another mesh at every call."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.08)
    points, faces = trimesh.sample.sample_surface(sphere, 1500, seed=0)
    normals = sphere.face_normals[faces]
    meshes = [poisson_mesh(points, normals, 5, ReconstructionConfig()) for _ in range(3)]
    for vertices, triangles in meshes[1:]:
        np.testing.assert_array_equal(vertices, meshes[0][0])
        np.testing.assert_array_equal(triangles, meshes[0][1])
