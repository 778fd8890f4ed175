"""The non-probabilistic baseline: fit a sphere, deform it to the contacts, smooth it.

Section III-D-1 of the paper: least-squares sphere by L-BFGS from the centroid / mean-distance
initial guess, a sampled sphere mesh, residuals to the contacts averaged through a k-d tree,
then a Laplacian filter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.optimize import minimize
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class SphereFitConfig:
    """Settings of the baseline.

    Attributes:
        subdivisions: icosphere subdivisions of the sampled sphere (4 gives 2,562 vertices).
        neighbours: contacts averaged per vertex (k of the k-d tree query).
        influence_radius_m: contacts farther than this from a vertex do not move it.
        smoothing_iterations: Laplacian filter iterations.
        smoothing_lambda: Laplacian filter step, in (0, 1].
    """

    subdivisions: int = 4
    neighbours: int = 8
    influence_radius_m: float = 0.02
    smoothing_iterations: int = 10
    smoothing_lambda: float = 0.5


def _check_points(points_m: np.ndarray, at_least: int) -> np.ndarray:
    points = np.asarray(points_m, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < at_least:
        raise ValueError(f"need an (N, 3) array with N >= {at_least} points, got {points.shape}")
    return points


def fit_sphere(points_m: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares sphere: minimise sum_i (|P_i - c| - r)^2 by L-BFGS.

    Returns:
        centre (3,) in m and radius in m.
    """
    points = _check_points(points_m, 4)
    c0 = points.mean(axis=0)
    r0 = np.linalg.norm(points - c0, axis=1).mean()

    # Optimise in units of r0 about c0 (scaled objective): same minimum, well-conditioned steps.
    scaled = (points - c0) / r0

    def objective(x: np.ndarray) -> tuple[float, np.ndarray]:
        offset = scaled - x[:3]
        dist = np.maximum(np.linalg.norm(offset, axis=1), 1e-12)
        res = dist - x[3]
        grad_c = -2.0 * (res / dist) @ offset
        return float(res @ res) / len(points), np.append(grad_c, -2.0 * res.sum()) / len(points)

    result = minimize(objective, np.array([0.0, 0.0, 0.0, 1.0]), jac=True, method="L-BFGS-B")
    return c0 + r0 * result.x[:3], float(r0 * abs(result.x[3]))


def deformed_sphere_mesh(
    points_m: np.ndarray,
    config: SphereFitConfig = SphereFitConfig(),
    given_sphere: tuple[np.ndarray, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """The baseline surface: fitted sphere, moved radially by the nearby contacts' residuals.

    Each sphere vertex takes the mean radial residual (|P - c| - r) of its k nearest contacts
    within `influence_radius_m`; the mesh is then Laplacian-smoothed (it stays watertight).
    ``given_sphere`` (centre m, radius m), if given, is used instead of fitting one (which needs at
    least four points).

    Returns:
        vertices (V, 3) m, faces (F, 3), the sphere's centre (3,) m and radius m.
    """
    points = _check_points(points_m, 1 if given_sphere is not None else 4)
    if given_sphere is None:
        centre, radius = fit_sphere(points)
    else:
        centre, radius = np.asarray(given_sphere[0], dtype=np.float64), float(given_sphere[1])
    sphere = trimesh.creation.icosphere(subdivisions=config.subdivisions, radius=radius)
    directions = sphere.vertices / radius
    vertices = sphere.vertices + centre
    residual = np.linalg.norm(points - centre, axis=1) - radius
    k = min(config.neighbours, len(points))
    dist, idx = cKDTree(points).query(vertices, k=k, distance_upper_bound=config.influence_radius_m)
    dist, idx = dist.reshape(len(vertices), k), idx.reshape(len(vertices), k)
    found = np.isfinite(dist)
    values = np.where(found, residual[np.minimum(idx, len(points) - 1)], 0.0)
    count = found.sum(axis=1)
    shift = np.where(count > 0, values.sum(axis=1) / np.maximum(count, 1), 0.0)
    mesh = trimesh.Trimesh(vertices + shift[:, None] * directions, sphere.faces, process=False)
    trimesh.smoothing.filter_laplacian(
        mesh, lamb=config.smoothing_lambda, iterations=config.smoothing_iterations
    )
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), centre, radius
